"""`pmjax`: train, evaluate, predict, inspect, benchmark, stream and export the JAX twin.

The command line is pmcore.clispec's, the same as `pmtorch`'s (subcommands, flags, help,
errors, exit codes), and the files are pmcore.rundata's; pmjax adds --compile-cache (a
persistent XLA compilation cache) to every command but info, and export's --shape NxM
(serialized jax.export steps, first and with memory, one subfolder per shape).

Data parallel over every local device; several hosts with JAX_COORDINATOR_ADDRESS,
JAX_NUM_PROCESSES and JAX_PROCESS_ID (pmjax.train). Only process 0 writes.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from pmcore.clispec import (build_parser as _build, echo_for, missing_ckpt,
                            report_eval, report_info, report_predict, report_train,
                            write_eval, write_final_metrics)
from pmcore.envhelp import environment_help
from pmcore.errors import cli_main

__all__ = ["main", "build_parser"]


def _extra(name: str, s) -> None:
    if name != "info":
        s.add_argument("--compile-cache", metavar="DIR", default=None,
                       help="persistent XLA compilation cache folder (default "
                            "$PMJAX_COMPILE_CACHE; off without either): a re-run loads the "
                            "compiled train step instead of compiling it")


def _export_flags(s) -> None:
    s.add_argument("--out", required=True, help="output folder")
    s.add_argument("--shape", action="append", default=[], type=_shape, metavar="NxM",
                   help="agent and lane counts of one exported pair (repeatable: one "
                        "subfolder n<N>_m<M> each; default one pair at the minimum buckets)")


def build_parser(argv=None) -> argparse.ArgumentParser:
    return _build("pmjax", __doc__.split("\n\n")[0], environment_help(
        "PM_MALLOC_TUNE", "PMJAX_COMPILE_CACHE", "JAX_COORDINATOR_ADDRESS", "XLA_FLAGS",
        "PM_DEBUG"), extra=_extra, export_flags=_export_flags, argv=argv)


def _shape(text: str) -> tuple[int, int]:
    try:
        n, m = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected NxM (agents x lanes), got {text!r}") \
            from None
    if n < 2 or m < 1:
        raise argparse.ArgumentTypeError(f"N must be >= 2 and M >= 1, got {text!r}")
    return n, m


def _data_root(args, cfg, info, need) -> Path:
    """The index.json folder of --data / --synthetic (pmcore.rundata; each host writes its
    own copy, as it reads its own shard)."""
    from pmcore.rundata import prepare_data

    return prepare_data(Path(args.out).resolve(), args.data, args.synthetic, cfg,
                        progress=not args.quiet and info.main, prog=f"pmjax {args.command}",
                        need=need)


def _loader(ds, cfg, info, train: bool):
    """Grain (pmjax.data): data.num_workers worker processes for training; evaluation, read
    again at every validation, in this process (no worker start-up per pass)."""
    from pmjax.data import make_loader

    bs = cfg.data.batch_size if train else cfg.eval.batch_size
    return make_loader(ds, cfg, batch_size=bs, seed=cfg.train.seed, shuffle=train,
                       drop_last=train and info.mesh is not None, rank=info.rank,
                       world=info.world, num_workers=None if train else 0)


def _plots(model, loader, out: Path, n: int, info) -> list[str]:
    from pmcore.viz import plot_batch_scene
    from pmjax.train import run_clip

    paths: list[str] = []
    if n <= 0:
        return paths
    for batch in loader.epoch(0):
        o = run_clip(model, batch, info.mesh)
        for b in range(o["y_hat"].shape[0]):
            if not info.main:  # a process other than the first: the collective predictions only
                paths.append("")
                if len(paths) >= n:
                    return []
                continue
            paths.append(plot_batch_scene(batch, o, b, out))
            if len(paths) >= n:
                return paths
    return paths


def _ckpt_dir(args) -> Path:
    """--ckpt (default <out>/checkpoints), checked to hold a checkpoint before any work."""
    from pmjax.checkpoint import has_checkpoint

    d = Path(args.ckpt) if args.ckpt else Path(args.out) / "checkpoints"
    if not has_checkpoint(d):
        raise missing_ckpt("pmjax", d, args.out)
    return d


def _restored(args, cfg, info):
    """The model of cfg with the weights of --ckpt (its best checkpoint, else its latest)."""
    from pmjax.checkpoint import Checkpointer
    from pmjax.model import build_model
    from pmjax.train import Trainer

    trainer = Trainer(build_model(cfg, seed=cfg.train.seed), cfg, 1, mesh=info.mesh)
    ck = Checkpointer(_ckpt_dir(args))
    try:
        meta = ck.restore_newest(trainer, prefer_best=True)
    finally:
        ck.close()
    echo_for(args, info.main)(f"pmjax {args.command}: restored step {meta['step']} from "
                              f"{meta['restored_from']}")
    return trainer.model


def _cmd_train(args, cfg, info) -> int:
    from pmcore.config import config_to_dict
    from pmcore.rundata import CONFIG_NAME, RUN_MARKERS, RUN_OUTPUTS, split_dataset
    from pmcore.rundir import claim_run_dir, write_atomic
    from pmjax.info import param_counts
    from pmjax.model import build_model
    from pmjax.train import fit

    out = Path(args.out).resolve()
    say = echo_for(args, info.main)
    say(f"pmjax train: {info.message}")
    if info.main:
        claim_run_dir(out, RUN_MARKERS, args.resume, args.overwrite, RUN_OUTPUTS, "pmjax train")
    root = _data_root(args, cfg, info, ("train", "val"))
    train_ds = split_dataset(root, cfg, "train")
    val_ds = split_dataset(root, cfg, "val", why=" (train validates on the val split, never on "
                           "training scenes)")
    say(f"pmjax train: {len(train_ds)} train / {len(val_ds)} val scenes from {root}")
    model = build_model(cfg, seed=cfg.train.seed)
    counts = param_counts(model)
    say(f"pmjax train: parameters: {counts['trainable']:,} trainable, {counts['frozen']:,} "
        "frozen")
    if info.main:
        write_atomic(out / CONFIG_NAME, json.dumps(config_to_dict(cfg), indent=1))
    val_loader, train_loader = _loader(val_ds, cfg, info, False), _loader(train_ds, cfg, info, True)
    try:
        res = fit(model, cfg, train_loader, val_loader, out, info,
                  resume="latest" if args.resume else None, progress=not args.quiet, echo=say)
    finally:
        train_loader.close()  # its workers and their shared memory, also after max_steps
    if res["complete"]:
        return 0
    plots = _plots(model, val_loader, out, cfg.eval.plot_scenes, info)  # collective
    if not info.main:
        return 0
    final = write_final_metrics(out, res)
    return report_train("pmjax", args, out, res, final, len(val_ds), counts, plots, info.message,
                        info.world)


def _restored_split(args, cfg, info):
    """What eval and predict share: (out dir, restored model, dataset of --split)."""
    from pmcore.rundata import split_dataset

    _ckpt_dir(args)  # before any data is written into --out
    ds = split_dataset(_data_root(args, cfg, info, (args.split,)), cfg, args.split)
    return Path(args.out).resolve(), _restored(args, cfg, info), ds


def _cmd_eval(args, cfg, info) -> int:
    from pmjax.train import evaluate

    out, model, ds = _restored_split(args, cfg, info)
    loader = _loader(ds, cfg, info, False)
    metrics = evaluate(model, loader.epoch(0), cfg, info)
    path = write_eval(out, args.split, metrics)
    plots = _plots(model, loader, out, cfg.eval.plot_scenes, info)
    return report_eval("pmjax", args, path, metrics, len(ds), plots, info.message)


def _cmd_predict(args, cfg, info) -> int:
    from pmcore.submission import add_predictions
    from pmjax.train import run_clip

    out, model, ds = _restored_split(args, cfg, info)
    predictions: dict = {}
    for batch in _loader(ds, cfg, info, False).epoch(0):
        add_predictions(predictions, batch, run_clip(model, batch, info.mesh))
    return report_predict("pmjax", args, predictions, out, info.message)


def _cmd_info(args, cfg, info=None) -> int:
    from flax import nnx

    from pmjax.info import param_counts
    from pmjax.model import PanguMotion

    return report_info(args, cfg, param_counts(
        nnx.eval_shape(lambda: PanguMotion(cfg, rngs=nnx.Rngs(0)))))


def _model_and_weights(args, cfg, info):
    """(model, what its weights are) for `stream` and `export`: --ckpt's, or the preset's
    seeded initial weights."""
    from pmcore.rundata import weights_note
    from pmjax.model import build_model

    model = _restored(args, cfg, info) if args.ckpt else build_model(cfg, seed=cfg.train.seed)
    return model, weights_note(cfg, args.ckpt)


def _cmd_stream(args, cfg, info) -> int:
    from pmcore.replay import check_scenario, run_stream
    from pmjax.model import Forecaster

    check_scenario(args.scenario)  # before the model is built
    model, weights = _model_and_weights(args, cfg, info)
    run_stream(args, cfg, lambda: Forecaster(model), "pmjax stream", weights)
    return 0


def _cmd_export(args, cfg, info) -> int:
    from pmjax.export import export_steps

    model, weights = _model_and_weights(args, cfg, info)
    print(f"pmjax export: {weights}")
    shapes = args.shape or [(max(8, cfg.data.agent_bucket), max(16, cfg.data.lane_bucket))]
    out = Path(args.out)
    for n, m in shapes:
        folder = out / f"n{n}_m{m}" if args.shape else out
        export_steps(model, cfg, folder, n, m, weights=weights)
        print(f"pmjax export: wrote {folder} (N {n}, M {m}: first.jaxexport, step.jaxexport, "
              "manifest.json)")
    return 0


COMMANDS = {"train": _cmd_train, "eval": _cmd_eval, "predict": _cmd_predict, "info": _cmd_info,
            "stream": _cmd_stream, "export": _cmd_export}


def main(argv=None) -> int:
    """The CLI; every error is one line on stderr with exit status 2 (pmcore.errors)."""
    return cli_main("pmjax", _main, argv)


def _main(argv) -> int:
    args = build_parser(argv).parse_args(argv)  # before any heavy import: --help answers at once
    from pmcore.config import load_config

    if args.command != "info":
        from pmjax.compile_cache import enable_compile_cache
        from pmjax.host import tune_host
        tune_host()  # before any JAX computation (pmjax/host.py); PM_MALLOC_TUNE=0: off
        enable_compile_cache(args.compile_cache)
    if args.command == "bench":
        from pmbench.report import bench_cli
        from pmjax.bench import run_bench
        return bench_cli(args, run_bench)
    cfg = load_config(args.config, args.set)
    run = COMMANDS[args.command]
    if args.command == "info":
        return run(args, cfg)
    if args.command in ("eval", "predict") or (args.command in ("stream", "export")
                                               and args.ckpt):
        _ckpt_dir(args)  # no checkpoint: refused before anything is written into --out
    from pmjax.train import init_distributed
    info = init_distributed()  # before any JAX computation
    if args.command == "export" or not info.main:
        return run(args, cfg, info)
    from pmcore.rundir import RunLock
    with RunLock(Path(args.out), f"pmjax {args.command}"):
        return run(args, cfg, info)


if __name__ == "__main__":
    sys.exit(main())
