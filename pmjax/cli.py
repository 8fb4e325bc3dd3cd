"""`pmjax`: train, evaluate, predict, inspect and benchmark the JAX twin.

    pmjax train   --config FILE [--set k=v]... (--data DIR | --synthetic N) --out DIR
                  [--resume | --overwrite]
    pmjax eval    --config FILE [--set k=v]... (--data DIR | --synthetic N) --out DIR [--ckpt DIR]
    pmjax predict --config FILE [--set k=v]... (--data DIR | --synthetic N) --out DIR [--ckpt DIR]
    pmjax info    --config FILE [--set k=v]... [--json FILE]
    pmjax bench   (pmcore.bench.add_bench_arguments flags; pmjax.bench.run_bench)
    pmjax stream  --config FILE [--set k=v]... [--ckpt DIR] --scenario DIR --out DIR
                  (pmcore.replay.add_stream_arguments flags)

--data: a preprocessed folder (pmcore preprocess; index.json with splits). --synthetic N:
N synthetic AV2 scenes (plus N//4 val and test scenes) are written to <out>/data/raw and
preprocessed into <out>/data/processed. Training writes <out>/metrics.jsonl,
<out>/learning_curve.png, checkpoints under <out>/checkpoints and scene plots under
<out>/plots; --ckpt defaults to <out>/checkpoints (best checkpoint, else latest).

An output folder belongs to one run (pmcore.rundir): a command holds <out>/.lock while it
writes, and `train` into a folder that holds a run needs --resume (continue from the newest
intact checkpoint; the log is cut back to its step) or --overwrite (start again). Errors are one
line on stderr with exit status 2 (pmcore.errors; --debug or PM_DEBUG=1 for the traceback).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from pmcore.envhelp import environment_help
from pmcore.errors import DataError, RunDirError, add_debug_flag, cli_main, positive_int

__all__ = ["main"]

# what makes a folder a run's, and what --overwrite removes (the synthetic data cache stays)
RUN_MARKERS = ("checkpoints", "metrics.jsonl")
RUN_OUTPUTS = ("checkpoints", "metrics.jsonl", "config.json", "learning_curve.png", "plots")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="pmjax", description=__doc__.split("\n\n")[0],
                                epilog=environment_help("PM_MALLOC_TUNE", "PMJAX_COMPILE_CACHE",
                                                       "JAX_COORDINATOR_ADDRESS", "XLA_FLAGS",
                                                       "PM_DEBUG"),
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_debug_flag(p)
    sub = p.add_subparsers(dest="cmd", required=True)
    helps = {"train": "train (data parallel over every device; JAX_COORDINATOR_ADDRESS for hosts)",
             "eval": "evaluate a checkpoint on a split (default val): minADE/minFDE/MR/brier",
             "predict": "predict a split (default test) into an AV2 submission parquet",
             "info": "parameter counts per top-level module"}
    for name in ("train", "eval", "predict", "info"):
        s = sub.add_parser(name, help=helps[name])
        s.add_argument("--config", required=True, help="preset name or TOML file")
        s.add_argument("--set", action="append", default=[], metavar="K=V",
                       help="override section.key=value (repeatable)")
        if name == "info":
            s.add_argument("--json", help="write the counts as JSON to this file")
            continue
        src = s.add_mutually_exclusive_group(required=True)
        src.add_argument("--data", help="preprocessed data folder (index.json)")
        src.add_argument("--synthetic", type=positive_int,
                         help="generate N synthetic training scenes")
        s.add_argument("--out", required=True, help="output folder")
        s.add_argument("--no-progress", action="store_true")
        if name == "train":
            again = s.add_mutually_exclusive_group()
            again.add_argument("--resume", action="store_true", help="continue the run in "
                               "--out from its newest intact checkpoint")
            again.add_argument("--overwrite", action="store_true", help="replace the run in "
                               "--out (its checkpoints, log and plots are deleted first)")
        else:
            s.add_argument("--ckpt", help="checkpoint folder (default <out>/checkpoints)")
            s.add_argument("--split", default="val" if name == "eval" else "test")
    from pmcore.bench import add_bench_arguments
    add_bench_arguments(sub.add_parser(
        "bench", help="throughput, latency, compile time, LLM block rate (pmjax.bench)"))
    from pmcore.replay import add_stream_arguments
    st = sub.add_parser("stream", help="replay a raw AV2 scenario through the online path: "
                        "per-step latency, predictions.jsonl, an animation (pmcore.replay)")
    st.add_argument("--config", required=True, help="preset name or TOML file")
    st.add_argument("--set", action="append", default=[], metavar="K=V",
                    help="override section.key=value (repeatable)")
    st.add_argument("--ckpt", help="checkpoint folder (default: the preset's seeded initial "
                    "weights, untrained)")
    add_stream_arguments(st)
    for s in sub.choices.values():
        if s.prog.split()[-1] != "info":
            s.add_argument("--compile-cache", metavar="DIR", default=None,
                           help="persistent XLA compilation cache folder (default "
                                "$PMJAX_COMPILE_CACHE; off without either): a re-run "
                                "loads the compiled train step instead of compiling it")
    return p


def _synthetic(out: Path, n: int, cfg) -> Path:
    from pmcore.preprocess import preprocess
    from pmcore.synthetic import write_synthetic

    raw, proc = out / "data" / "raw", out / "data" / "processed"
    if not (proc / "index.json").exists():
        write_synthetic(raw, n, seed=cfg.train.seed, split="train")
        write_synthetic(raw, max(1, n // 4), seed=cfg.train.seed + 1, split="val")
        write_synthetic(raw, max(1, n // 4), seed=cfg.train.seed + 2, split="test")
        summary = preprocess(raw, proc, workers=1, cfg=cfg.data, progress=True)
        if summary.failed:
            print(f"pmjax: {len(summary.failed)} synthetic scenes failed: {summary.failed}",
                  file=sys.stderr)
    return proc


def _data_root(data: str) -> Path:
    """A --data folder with an index.json, or a DataError that says what the folder holds."""
    from pmcore.preprocess import find_scenarios

    root = Path(data)
    if not root.is_dir():
        raise DataError(f"--data {root}: no such directory (give a `pmcore preprocess` output "
                        "folder, or --synthetic N)")
    if not (root / "index.json").is_file():
        n = len(find_scenarios(root))
        if n:
            raise DataError(f"--data {root}: {n} raw AV2 scenarios and no index.json: "
                            f"preprocess them first (`pmcore preprocess --raw {root} --out "
                            "DIR`) and pass --data DIR")
        raise DataError(f"--data {root}: no index.json and no scenario_*.parquet under it "
                        "(give a `pmcore preprocess` output folder)")
    return root


def _datasets(args, cfg):
    from pmcore.dataset import SceneDataset

    root = (_synthetic(Path(args.out), args.synthetic, cfg) if args.synthetic
            else _data_root(args.data))
    return lambda split: SceneDataset(root, cfg.data, split=split)


def _lock(args, prog: str):
    """The run lock of --out (process 0 only; the other hosts write nothing)."""
    import contextlib

    import jax
    from pmcore.rundir import RunLock

    if jax.process_index() != 0:
        return contextlib.nullcontext()
    return RunLock(Path(args.out), prog)


def _trainer(cfg, steps_per_epoch: int):
    from pmjax.model import build_model
    import jax

    from pmjax.train import Trainer, make_mesh

    mesh = make_mesh() if jax.device_count() > 1 else None
    return Trainer(build_model(cfg, seed=cfg.train.seed), cfg, steps_per_epoch, mesh=mesh)


def _loader(ds, cfg, shuffle: bool, batch_size=None):
    import jax
    from pmcore.batching import BatchLoader

    return BatchLoader(ds, cfg, batch_size=batch_size, seed=cfg.train.seed, shuffle=shuffle,
                       drop_last=shuffle and jax.device_count() > 1,
                       rank=jax.process_index(), world=jax.process_count())


def _plots(trainer, loader, out: Path, n: int) -> None:
    import jax
    from pmcore.metrics import softmax
    from pmcore.viz import batch_item, plot_scene

    done = 0
    for batch in loader.epoch(0):
        pred = jax.device_get(trainer.predict(batch))
        for b in range(batch["x_valid"].shape[1]):
            if done >= n:
                return
            plot_scene(batch_item(batch, b), pred["y_hat"][b], softmax(pred["pi"][b:b + 1])[0],
                       path=out / f"scene_{batch['scenario_id'][b]}.png")
            done += 1


def _ckpt_dir(args) -> Path:
    """--ckpt (default <out>/checkpoints), checked to hold a checkpoint before any work."""
    from pmjax.checkpoint import has_checkpoint

    d = Path(args.ckpt) if args.ckpt else Path(args.out) / "checkpoints"
    if not has_checkpoint(d):
        raise RunDirError(f"no pmjax checkpoint in {d}: train first (`pmjax train --out "
                          f"{Path(args.out)}`) or pass --ckpt DIR")
    return d


def _restore(trainer, args):
    from pmjax.checkpoint import Checkpointer

    ck = Checkpointer(_ckpt_dir(args))
    meta = ck.restore_newest(trainer, prefer_best=True)
    print(f"pmjax: restored step {meta['step']} from {meta['restored_from']}")
    ck.close()


def _cmd_train(args, cfg) -> int:
    from pmcore.viz import plot_learning_curve
    from pmjax.checkpoint import Checkpointer
    from pmjax.train import fit

    import jax
    from pmcore.config import config_to_dict
    from pmcore.rundir import claim_run_dir, truncate_log, write_atomic

    out = Path(args.out).resolve()
    main_process = jax.process_index() == 0
    if main_process:
        claim_run_dir(out, RUN_MARKERS, args.resume, args.overwrite, RUN_OUTPUTS, "pmjax train")
    datasets = _datasets(args, cfg)
    train_ds = datasets("train")
    if len(train_ds) == 0:
        raise DataError(f"{train_ds_root(args, out)}: no train scenes in its index.json")
    val_ds = datasets("val")
    train_loader = _loader(train_ds, cfg, shuffle=True)
    val_loader = _loader(val_ds if len(val_ds) else train_ds, cfg, False, cfg.eval.batch_size)
    trainer = _trainer(cfg, len(train_loader))
    ck = Checkpointer(out / "checkpoints", keep_best=cfg.train.keep_best)
    start_epoch = start_batch = 0
    if args.resume:
        if ck.candidates():
            meta = ck.restore_newest(trainer)
            start_epoch, start_batch = meta["epoch"], meta["batch_in_epoch"]
            print(f"pmjax: resumed at step {meta['step']}, epoch {start_epoch} from "
                  f"{meta['restored_from']}")
        else:
            meta = {"step": 0}
            print(f"pmjax: --resume: no checkpoint in {ck.directory}; starting at step 0")
        if main_process:
            dropped = truncate_log(out / "metrics.jsonl", meta["step"])
            if dropped:
                print(f"pmjax: dropped {dropped} log rows after step {meta['step']} from "
                      f"{out / 'metrics.jsonl'}")
        if start_epoch >= cfg.train.epochs:
            print(f"pmjax: the run in {out} is complete (epoch {start_epoch} of "
                  f"{cfg.train.epochs}); nothing to train")
            ck.close()
            return 0
    if main_process:
        write_atomic(out / "config.json", json.dumps(config_to_dict(cfg), indent=1))
    val = fit(trainer, train_loader, out, val_loader, ck, start_epoch, start_batch,
              progress=not args.no_progress)
    ck.close()
    plot_learning_curve(out / "metrics.jsonl", out / "learning_curve.png")
    _plots(trainer, val_loader, out / "plots", cfg.eval.plot_scenes)
    print(json.dumps(val, indent=1))
    return 0


def _restored_split(args, cfg):
    """The (out dir, loader over --split, restored trainer) that eval and predict share, or
    None when the split holds no scenes (reported)."""
    out = Path(args.out).resolve()
    _ckpt_dir(args)  # before any data is written into --out
    ds = _datasets(args, cfg)(args.split)
    if len(ds) == 0:
        raise DataError(f"{train_ds_root(args, out)}: no {args.split} scenes in its index.json")
    loader = _loader(ds, cfg, False, cfg.eval.batch_size)
    trainer = _trainer(cfg, 1)
    _restore(trainer, args)
    return out, loader, trainer


def _cmd_eval(args, cfg) -> int:
    from pmjax.train import evaluate

    out, loader, trainer = _restored_split(args, cfg)
    metrics = evaluate(trainer, loader, progress=not args.no_progress)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"eval_{args.split}.json").write_text(json.dumps(metrics, indent=1))
    _plots(trainer, loader, out / "plots", cfg.eval.plot_scenes)
    print(json.dumps(metrics, indent=1))
    return 0


def _cmd_predict(args, cfg) -> int:
    import jax
    from tqdm import tqdm

    from pmjax.submission import to_global, write_submission

    out, loader, trainer = _restored_split(args, cfg)
    rows = []
    for batch in tqdm(loader.epoch(0), total=len(loader), disable=args.no_progress):
        pred = jax.device_get(trainer.predict(batch))
        traj = to_global(pred["y_hat"], batch["origin"][-1], batch["theta"][-1])
        for b in range(traj.shape[0]):
            rows.append((batch["scenario_id"][b], batch["focal_track_id"][b], traj[b],
                         pred["pi"][b]))
    path = write_submission(out / "submission.parquet", rows)
    print(f"pmjax: wrote {len(rows)} scenario predictions to {path}")
    return 0


def _cmd_info(args, cfg) -> int:
    from flax import nnx

    from pmjax.info import param_counts
    from pmjax.model import PanguMotion

    model = nnx.eval_shape(lambda: PanguMotion(cfg, rngs=nnx.Rngs(0)))
    counts = param_counts(model)
    text = json.dumps(counts, indent=1)
    if args.json:
        Path(args.json).write_text(text)
    print(text)
    return 0


def train_ds_root(args, out: Path) -> Path:
    return out / "data" / "processed" if args.synthetic else Path(args.data)


def _cmd_stream(args, cfg) -> int:
    from pmcore.replay import check_scenario, run_stream
    from pmjax.model import Forecaster, build_model

    check_scenario(args.scenario)  # before the model is built
    if args.ckpt:
        trainer = _trainer(cfg, 1)
        _restore(trainer, args)
        model, weights = trainer.model, f"weights of checkpoint {args.ckpt}"
    else:
        model = build_model(cfg, seed=cfg.train.seed)
        weights = (f"no --ckpt: the {cfg.name} preset's seeded initial weights (seed "
                   f"{cfg.train.seed}), untrained")
    run_stream(args, cfg, lambda: Forecaster(model), "pmjax stream", weights)
    return 0


def main(argv=None) -> int:
    """The CLI; every error is one line on stderr with exit status 2 (pmcore.errors)."""
    return cli_main("pmjax", _main, argv)


def _main(argv) -> int:
    from pmcore.config import load_config

    args = _parser().parse_args(argv)
    if args.cmd != "info":
        from pmjax.compile_cache import enable_compile_cache
        from pmjax.host import tune_host
        tune_host()  # before any JAX computation (pmjax/host.py); PM_MALLOC_TUNE=0: off
        enable_compile_cache(args.compile_cache)
    if args.cmd == "bench":
        from pmcore.bench import bench_cli
        from pmjax.bench import run_bench
        return bench_cli(args, run_bench)
    cfg = load_config(args.config, args.set)
    run = {"train": _cmd_train, "eval": _cmd_eval, "predict": _cmd_predict,
           "info": _cmd_info, "stream": _cmd_stream}[args.cmd]
    if args.cmd == "info":
        return run(args, cfg)
    if args.cmd in ("eval", "predict") or (args.cmd == "stream" and args.ckpt):
        _ckpt_dir(args)  # no checkpoint: refused before anything is written into --out
    from pmjax.train import init_distributed
    init_distributed()  # before any JAX computation
    with _lock(args, f"pmjax {args.cmd}"):
        return run(args, cfg)


if __name__ == "__main__":
    sys.exit(main())
