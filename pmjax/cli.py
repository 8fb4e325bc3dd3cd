"""`pmjax`: train, evaluate, predict, inspect and benchmark the JAX twin.

    pmjax train   --config FILE [--set k=v]... (--data DIR | --synthetic N) --out DIR
                  [--resume | --overwrite] [--no-progress]
    pmjax eval    --config FILE [--set k=v]... (--data DIR | --synthetic N) --out DIR
                  [--ckpt DIR] [--split val]
    pmjax predict --config FILE [--set k=v]... (--data DIR | --synthetic N) --out DIR
                  [--ckpt DIR] [--split test]
    pmjax info    --config FILE [--set k=v]... [--json FILE]
    pmjax bench   (pmbench.args.add_bench_arguments flags; pmjax.bench.run_bench)
    pmjax stream  --config FILE [--set k=v]... [--ckpt DIR] --scenario DIR --out DIR
                  (pmcore.replay.add_stream_arguments flags)
    pmjax export  --config FILE [--set k=v]... [--ckpt DIR] --out DIR [--shape NxM]...
                  (pmjax.export: serialized jax.export steps, first and with memory)

The same flags, folders and files as `pmtorch` (pmcore.rundata): --data is a preprocessed
folder (index.json) or a raw AV2 folder <raw>/<split>/<id>/... (preprocessed once into
<out>/data/processed, the split taken from the folder); --synthetic N writes N train and N//4
val and test scenes under <out>/data. Training needs a val split and writes <out>/log.jsonl,
<out>/metrics.json (printed as a table), <out>/config.json, <out>/learning_curve.png, scene
plots under <out>/plots and checkpoints under <out>/checkpoints; --ckpt defaults to
<out>/checkpoints (best checkpoint, else latest).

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
from pmcore.errors import RunDirError, add_debug_flag, cli_main, positive_int

__all__ = ["main"]



def _parser(argv=None) -> argparse.ArgumentParser:
    """The parser; with `argv`, the `stream` flags are added only when argv names `stream`
    (pmcore.replay imports av2 and through it torch: `--help` and the other commands stay
    fast)."""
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
        src.add_argument("--data", help="preprocessed (index.json) or raw AV2 folder "
                         "(<raw>/<split>/<id>/...)")
        src.add_argument("--synthetic", type=positive_int, metavar="N",
                         help="N synthetic train scenes (and N//4 val and test scenes)")
        s.add_argument("--out", required=True, help="output folder")
        s.add_argument("--no-progress", action="store_true", help="no progress bars")
        if name == "train":
            again = s.add_mutually_exclusive_group()
            again.add_argument("--resume", action="store_true", help="continue the run in "
                               "--out from its newest intact checkpoint")
            again.add_argument("--overwrite", action="store_true", help="replace the run in "
                               "--out (its checkpoints, log and plots are deleted first)")
        else:
            s.add_argument("--ckpt", "--checkpoint", dest="ckpt",
                           help="checkpoint folder (default <out>/checkpoints)")
            s.add_argument("--split", default="val" if name == "eval" else "test")
    from pmbench.args import add_bench_arguments
    add_bench_arguments(sub.add_parser(
        "bench", help="throughput, latency, compile time, LLM block rate (pmjax.bench)"))
    st = sub.add_parser("stream", help="replay a raw AV2 scenario through the online path: "
                        "per-step latency, predictions.jsonl, an animation (pmcore.replay)")
    st.add_argument("--config", required=True, help="preset name or TOML file")
    st.add_argument("--set", action="append", default=[], metavar="K=V",
                    help="override section.key=value (repeatable)")
    st.add_argument("--ckpt", help="checkpoint folder (default: the preset's seeded initial "
                    "weights, untrained)")
    if argv is None or "stream" in argv:
        from pmcore.replay import add_stream_arguments
        add_stream_arguments(st)
    ex = sub.add_parser("export", help="the stream step as serialized jax.export artefacts "
                        "(StableHLO): first.jaxexport, step.jaxexport, manifest.json")
    ex.add_argument("--config", required=True, help="preset name or TOML file")
    ex.add_argument("--set", action="append", default=[], metavar="K=V",
                    help="override section.key=value (repeatable)")
    ex.add_argument("--ckpt", help="checkpoint folder (default: the preset's seeded initial "
                    "weights, untrained)")
    ex.add_argument("--out", required=True, help="output folder")
    ex.add_argument("--shape", action="append", default=[], type=_shape, metavar="NxM",
                    help="agent and lane counts of one exported pair (repeatable: one "
                         "subfolder n<N>_m<M> each; default one pair at the minimum buckets)")
    for s in sub.choices.values():
        if s.prog.split()[-1] != "info":
            s.add_argument("--compile-cache", metavar="DIR", default=None,
                           help="persistent XLA compilation cache folder (default "
                                "$PMJAX_COMPILE_CACHE; off without either): a re-run "
                                "loads the compiled train step instead of compiling it")
    return p


def _shape(text: str) -> tuple[int, int]:
    try:
        n, m = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected NxM (agents x lanes), got {text!r}") \
            from None
    if n < 2 or m < 1:
        raise argparse.ArgumentTypeError(f"N must be >= 2 and M >= 1, got {text!r}")
    return n, m


def _data_root(args, cfg, prog: str, need) -> Path:
    """The index.json folder of --data / --synthetic (pmcore.rundata; each host writes its
    own copy, as it reads its own shard)."""
    from pmcore.rundata import prepare_data

    return prepare_data(Path(args.out).resolve(), args.data, args.synthetic, cfg,
                        progress=not args.no_progress, prog=prog, need=need)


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
    """Grain (pmjax.data): data.num_workers worker processes for training; evaluation, read
    again at every validation, in this process (no worker start-up per pass)."""
    import jax
    from pmjax.data import make_loader

    return make_loader(ds, cfg, batch_size=batch_size, seed=cfg.train.seed, shuffle=shuffle,
                       drop_last=shuffle and jax.device_count() > 1,
                       rank=jax.process_index(), world=jax.process_count(),
                       num_workers=None if shuffle else 0)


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
            if out is None:  # a process other than the first: predictions only
                done += 1
                continue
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
    print(f"pmjax {args.cmd}: restored step {meta['step']} from {meta['restored_from']}")
    ck.close()


def _cmd_train(args, cfg) -> int:
    from pmcore.viz import plot_learning_curve
    from pmjax.checkpoint import Checkpointer
    from pmjax.train import fit

    import jax
    from pmcore.config import config_to_dict
    from pmcore.rundata import (CONFIG_NAME, CURVE_NAME, LOG_NAME, METRICS_NAME, RUN_MARKERS,
                                RUN_OUTPUTS, metrics_table, split_dataset)
    from pmcore.rundir import claim_run_dir, truncate_log, write_atomic

    out = Path(args.out).resolve()
    main_process = jax.process_index() == 0
    say = print if main_process else (lambda *a, **k: None)
    if main_process:
        claim_run_dir(out, RUN_MARKERS, args.resume, args.overwrite, RUN_OUTPUTS, "pmjax train")
    root = _data_root(args, cfg, "pmjax train", ("train", "val"))
    train_ds = split_dataset(root, cfg, "train")
    val_ds = split_dataset(root, cfg, "val", why=" (train validates on the val split, never on "
                           "training scenes)")
    say(f"pmjax train: {len(train_ds)} train / {len(val_ds)} val scenes from {root}")
    train_loader = _loader(train_ds, cfg, shuffle=True)
    val_loader = _loader(val_ds, cfg, False, cfg.eval.batch_size)
    trainer = _trainer(cfg, len(train_loader))
    ck = Checkpointer(out / "checkpoints", keep_best=cfg.train.keep_best)
    start_epoch = start_batch = 0
    if args.resume:
        if ck.candidates():
            meta = ck.restore_newest(trainer)
            start_epoch, start_batch = meta["epoch"], meta["batch_in_epoch"]
            train_loader.restore(meta.get("loader"))  # the Grain iterator's saved state
            say(f"pmjax train: resumed from {meta['restored_from']} at step {meta['step']}, "
                f"epoch {start_epoch}, batch {start_batch}")
        else:
            meta = {"step": 0}
            say(f"pmjax train: --resume: no checkpoint in {ck.directory}; starting at step 0")
        if main_process:
            dropped = truncate_log(out / LOG_NAME, meta["step"])
            if dropped:
                say(f"pmjax train: dropped {dropped} log rows after step {meta['step']} from "
                    f"{out / LOG_NAME}")
        if start_epoch >= cfg.train.epochs:
            say(f"pmjax train: the run in {out} is complete (epoch {start_epoch} of "
                f"{cfg.train.epochs}); nothing to train")
            ck.close()
            return 0
    if main_process:
        write_atomic(out / CONFIG_NAME, json.dumps(config_to_dict(cfg), indent=1))
    val = fit(trainer, train_loader, out, val_loader, ck, start_epoch, start_batch,
              progress=not args.no_progress, echo=say)
    ck.close()
    if not main_process:  # the plots' predictions are collective: every process runs them
        _plots(trainer, val_loader, None, cfg.eval.plot_scenes)
        return 0
    write_atomic(out / METRICS_NAME, json.dumps(val, indent=1) + "\n")
    plot_learning_curve(out / LOG_NAME, out / CURVE_NAME, title=f"{out.name}: learning curve "
                        f"(pmjax, {cfg.name})")
    _plots(trainer, val_loader, out / "plots", cfg.eval.plot_scenes)
    print(metrics_table(f"pmjax train: validation metrics after step {trainer.step_count} "
                        f"({len(val_ds)} val scenes; {out / METRICS_NAME})", val))
    return 0


def _restored_split(args, cfg):
    """The (out dir, loader over --split, restored trainer, scene count) that eval and predict
    share."""
    from pmcore.rundata import split_dataset

    out = Path(args.out).resolve()
    _ckpt_dir(args)  # before any data is written into --out
    ds = split_dataset(_data_root(args, cfg, f"pmjax {args.cmd}", (args.split,)), cfg,
                       args.split)
    loader = _loader(ds, cfg, False, cfg.eval.batch_size)
    trainer = _trainer(cfg, 1)
    _restore(trainer, args)
    return out, loader, trainer, len(ds)


def _cmd_eval(args, cfg) -> int:
    from pmcore.rundata import metrics_table
    from pmjax.train import evaluate

    out, loader, trainer, n = _restored_split(args, cfg)
    metrics = evaluate(trainer, loader, progress=not args.no_progress)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"eval_{args.split}.json"
    path.write_text(json.dumps(metrics, indent=1) + "\n")
    _plots(trainer, loader, out / "plots", cfg.eval.plot_scenes)
    print(metrics_table(f"pmjax eval: {args.split} metrics ({n} scenes; {path})", metrics))
    return 0


def _cmd_predict(args, cfg) -> int:
    import jax
    from tqdm import tqdm

    from pmjax.submission import to_global, write_submission

    out, loader, trainer, _ = _restored_split(args, cfg)
    rows = []
    for batch in tqdm(loader.epoch(0), total=len(loader), disable=args.no_progress):
        pred = jax.device_get(trainer.predict(batch))
        traj = to_global(pred["y_hat"], batch["origin"][-1], batch["theta"][-1])
        for b in range(traj.shape[0]):
            rows.append((batch["scenario_id"][b], batch["focal_track_id"][b], traj[b],
                         pred["pi"][b]))
    path = write_submission(out / "submission.parquet", rows)
    print(f"pmjax predict: wrote {len(rows)} scenario predictions to {path}")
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


def _model_and_weights(args, cfg):
    """(model, what its weights are) for `stream` and `export`: --ckpt's, or the preset's
    seeded initial weights."""
    from pmcore.rundata import weights_note

    if args.ckpt:
        trainer = _trainer(cfg, 1)
        _restore(trainer, args)
        model = trainer.model
    else:
        from pmjax.model import build_model

        model = build_model(cfg, seed=cfg.train.seed)
    return model, weights_note(cfg, args.ckpt)


def _cmd_stream(args, cfg) -> int:
    from pmcore.replay import check_scenario, run_stream
    from pmjax.model import Forecaster

    check_scenario(args.scenario)  # before the model is built
    model, weights = _model_and_weights(args, cfg)
    run_stream(args, cfg, lambda: Forecaster(model), "pmjax stream", weights)
    return 0


def _cmd_export(args, cfg) -> int:
    from pmjax.export import export_steps

    model, weights = _model_and_weights(args, cfg)
    print(f"pmjax export: {weights}")
    shapes = args.shape or [(max(8, cfg.data.agent_bucket), max(16, cfg.data.lane_bucket))]
    out = Path(args.out)
    for n, m in shapes:
        folder = out / f"n{n}_m{m}" if args.shape else out
        export_steps(model, cfg, folder, n, m, weights=weights)
        print(f"pmjax export: wrote {folder} (N {n}, M {m}: first.jaxexport, step.jaxexport, "
              "manifest.json)")
    return 0


def main(argv=None) -> int:
    """The CLI; every error is one line on stderr with exit status 2 (pmcore.errors)."""
    return cli_main("pmjax", _main, argv)


def _main(argv) -> int:
    args = _parser(argv).parse_args(argv)  # before any heavy import: --help answers at once
    from pmcore.config import load_config

    if args.cmd != "info":
        from pmjax.compile_cache import enable_compile_cache
        from pmjax.host import tune_host
        tune_host()  # before any JAX computation (pmjax/host.py); PM_MALLOC_TUNE=0: off
        enable_compile_cache(args.compile_cache)
    if args.cmd == "bench":
        from pmbench.report import bench_cli
        from pmjax.bench import run_bench
        return bench_cli(args, run_bench)
    cfg = load_config(args.config, args.set)
    run = {"train": _cmd_train, "eval": _cmd_eval, "predict": _cmd_predict,
           "info": _cmd_info, "stream": _cmd_stream, "export": _cmd_export}[args.cmd]
    if args.cmd == "info":
        return run(args, cfg)
    if args.cmd in ("eval", "predict") or (args.cmd in ("stream", "export") and args.ckpt):
        _ckpt_dir(args)  # no checkpoint: refused before anything is written into --out
    from pmjax.train import init_distributed
    init_distributed()  # before any JAX computation
    with _lock(args, f"pmjax {args.cmd}"):
        return run(args, cfg)


if __name__ == "__main__":
    sys.exit(main())
