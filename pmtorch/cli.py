"""`pmtorch`: train, evaluate, predict, inspect, benchmark, stream and export the PyTorch twin.

The command line is pmcore.clispec's, the same as `pmjax`'s (subcommands, flags, help,
errors, exit codes), and the files are pmcore.rundata's; pmtorch adds --device
(auto|npu|cuda|cpu) and --threads (torch's CPU threads) where a model runs, and export's
--static N,M (an ONNX file: --out model.onnx).

Data parallel training: `torchrun --nproc-per-node N -m pmtorch train ...` (hccl on NPU, nccl on
CUDA, gloo on CPU). eval, predict, stream and export run in one process.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import pmtorch  # noqa: F401  (sets TORCH_DEVICE_BACKEND_AUTOLOAD before torch is imported)
from pmcore.clispec import (build_parser as _build, echo_for, emit_json, missing_ckpt,
                            report_eval, report_info, report_predict, report_train,
                            write_eval, write_final_metrics)
from pmcore.envhelp import environment_help
from pmcore.errors import cli_main

__all__ = ["main", "build_parser"]

_THREADS_HELP = ("torch intra-op CPU threads (0: OMP_NUM_THREADS if set, else every core of "
                 "this process's CPU set, with OpenMP threads that sleep while they wait, "
                 "OMP_WAIT_POLICY=PASSIVE; pmtorch.device.cpu_threads)")


def _extra(name: str, s) -> None:
    if name in ("train", "eval", "predict", "stream", "bench"):
        s.add_argument("--device", default="auto", choices=["auto", "npu", "cuda", "cpu"],
                       help="where the model runs (default: an NPU, else CUDA, else the CPU; "
                            "bench: its train step, latency and frozen-block timings, not "
                            "--latency, which times the CPU deployment step)")
    if name in ("train", "eval", "predict", "stream", "bench"):
        s.add_argument("--threads", type=int, default=0, help=_THREADS_HELP)
    if name in ("stream", "export"):
        from pmcore.clispec import add_json_flag
        add_json_flag(s)


def _export_flags(s) -> None:
    s.add_argument("--out", required=True, help="ONNX file to write, e.g. model.onnx")
    s.add_argument("--static", type=_static_shape, default=None, metavar="N,M",
                   help="fixed agent and lane counts (default: dynamic axes N and M)")


def build_parser(argv=None) -> argparse.ArgumentParser:
    return _build("pmtorch", __doc__.split("\n\n")[0], environment_help(
        "OMP_WAIT_POLICY", "OMP_NUM_THREADS",
        "TORCH_DEVICE_BACKEND_AUTOLOAD", "PM_DEBUG"), extra=_extra, export_flags=_export_flags,
        argv=argv)


def _static_shape(text: str) -> tuple[int, int]:
    try:
        n, m = (int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected N,M (agents,lanes), got {text!r}") from None
    if n < 2 or m < 2:
        raise argparse.ArgumentTypeError(f"N and M must be >= 2, got {text!r}")
    return n, m


def _ckpt_path(args) -> Path:
    """--ckpt (default <out>/checkpoints) as one checkpoint: a folder gives its best (best.json),
    else its last; checked before any work."""
    from pmtorch.checkpoint import CheckpointError, _paths

    d = Path(args.ckpt) if args.ckpt else Path(args.out) / "checkpoints"
    if d.is_dir():
        best = None
        if (d / "best.json").exists():
            try:
                best = json.loads((d / "best.json").read_text())[0]["name"]
            except (ValueError, LookupError, TypeError):
                raise CheckpointError(f"{d / 'best.json'}: damaged or empty best list; pass "
                                      "--ckpt PATH") from None
        for name in ([best] if best else []) + ["last"]:
            if _paths(d / name)[1].exists():
                return d / name
        raise missing_ckpt("pmtorch", d, args.out)
    if not any(p.exists() for p in _paths(d)):
        raise missing_ckpt("pmtorch", d, args.out)
    return _paths(d)[0].with_suffix("")


def _restored(args, cfg, device):
    from pmtorch.checkpoint import restore_checkpoint
    from pmtorch.model import build_model

    path = _ckpt_path(args)
    model = build_model(cfg, seed=cfg.train.seed)
    side = restore_checkpoint(path, model, restore_rng=False)
    echo_for(args)(f"pmtorch {args.command}: restored step {side.get('step', 0)} from {path}")
    return model.to(device)


def _loader(ds, cfg, info, train: bool):
    """torch DataLoader (pmtorch.data): data.num_workers worker processes for training;
    evaluation, read again at every validation, in this process."""
    from pmtorch.data import make_loader

    bs = cfg.data.batch_size if train else cfg.eval.batch_size
    return make_loader(ds, cfg, batch_size=bs, seed=cfg.train.seed, shuffle=train,
                       rank=info.rank, world=info.world, num_workers=None if train else 0)


def _plots(model, loader, out: Path, n: int) -> list[str]:
    from pmcore.viz import plot_batch_scene
    from pmtorch.train import run_clip

    paths: list[str] = []
    if n <= 0:
        return paths
    for batch in loader.epoch(0):
        o = run_clip(model, batch)
        for b in range(o["y_hat"].shape[0]):
            paths.append(plot_batch_scene(batch, o, b, out))
            if len(paths) >= n:
                return paths
    return paths


def _main_rank() -> bool:
    return int(os.environ.get("RANK", "0")) == 0


def _cmd_train(args, cfg) -> int:
    from pmcore.rundata import RUN_MARKERS, RUN_OUTPUTS
    from pmcore.rundir import RunLock, claim_run_dir

    out = Path(args.out)
    if not _main_rank():
        return _train_locked(args, cfg, out)
    with RunLock(out, "pmtorch train"):
        claim_run_dir(out, RUN_MARKERS, args.resume, args.overwrite, RUN_OUTPUTS, "pmtorch train")
        return _train_locked(args, cfg, out)


def _train_locked(args, cfg, out: Path) -> int:
    import torch

    from pmcore.config import config_to_dict
    from pmcore.rundata import CONFIG_NAME, split_dataset
    from pmcore.rundir import write_atomic
    from pmtorch.data import prepare_data
    from pmtorch.info import param_counts
    from pmtorch.model import build_model
    from pmtorch.train import DistInfo, fit, init_distributed

    info = init_distributed(args.device)
    say = echo_for(args, info.main)
    say(f"pmtorch train: {info.message}; {getattr(args, 'threads_note', '')}")
    root = prepare_data(cfg, out, args.data, args.synthetic, info.main, not args.quiet,
                        "pmtorch train", need=("train", "val"))
    train_ds = split_dataset(root, cfg, "train")
    val_ds = split_dataset(root, cfg, "val", why=" (train validates on the val split, never "
                           "on training scenes)")
    say(f"pmtorch train: {len(train_ds)} train / {len(val_ds)} val scenes from {root}")
    torch.manual_seed(cfg.train.seed + info.rank)
    model = build_model(cfg, seed=cfg.train.seed)
    counts = param_counts(model)
    say(f"pmtorch train: parameters: {counts['trainable']:,} trainable, "
        f"{counts['frozen']:,} frozen")
    if info.main:
        write_atomic(out / CONFIG_NAME, json.dumps(config_to_dict(cfg), indent=1))
    train_loader = _loader(train_ds, cfg, info, True)
    try:
        res = fit(model, cfg, train_loader, _loader(val_ds, cfg, info, False), out, info,
                  resume="latest" if args.resume else None, progress=not args.quiet, echo=say)
    finally:
        train_loader.close()  # its workers and their shared memory, also after max_steps
    if info.world > 1:
        torch.distributed.destroy_process_group()
    if res["complete"] or not info.main:
        return 0
    final = write_final_metrics(out, res)
    plots = _plots(model, _loader(val_ds, cfg, DistInfo(device=info.device), False), out,
                   cfg.eval.plot_scenes)
    return report_train("pmtorch", args, out, res, final, len(val_ds), counts, plots,
                        info.message, info.world)


def _restored_split(args, cfg, info):
    """What eval and predict share: (out dir, restored model, dataset of --split)."""
    from pmtorch.data import prepare_data, split_dataset

    _ckpt_path(args)  # before any data is written into --out
    out = Path(args.out)
    root = prepare_data(cfg, out, args.data, args.synthetic, True, not args.quiet,
                        f"pmtorch {args.command}", need=(args.split,))
    return out, _restored(args, cfg, info.device), split_dataset(root, cfg, args.split)


def _cmd_eval(args, cfg, info) -> int:
    from pmtorch.train import evaluate

    out, model, ds = _restored_split(args, cfg, info)
    loader = _loader(ds, cfg, info, False)
    metrics = evaluate(model, loader.epoch(0), cfg, info)
    path = write_eval(out, args.split, metrics)
    plots = _plots(model, loader, out, cfg.eval.plot_scenes)
    return report_eval("pmtorch", args, path, metrics, len(ds), plots, info.message)


def _cmd_predict(args, cfg, info) -> int:
    from pmcore.submission import add_predictions
    from pmtorch.train import run_clip

    out, model, ds = _restored_split(args, cfg, info)
    predictions: dict = {}
    for batch in _loader(ds, cfg, info, False).epoch(0):
        add_predictions(predictions, batch, run_clip(model, batch))
    return report_predict("pmtorch", args, predictions, out, info.message)


def _cmd_info(args, cfg, info=None) -> int:
    import torch

    from pmtorch.info import param_counts
    from pmtorch.model import PanguMotion

    with torch.device("meta"):  # counts only: no memory, no LLM weights needed
        return report_info(args, cfg, param_counts(PanguMotion(cfg)))


def _model_and_weights(args, cfg, info):
    """(model, what its weights are) for `stream` and `export`: --ckpt's, or the preset's
    seeded initial weights."""
    from pmcore.rundata import weights_note
    from pmtorch.model import build_model

    if args.ckpt:
        return _restored(args, cfg, info.device), weights_note(cfg, args.ckpt)
    return build_model(cfg, seed=cfg.train.seed).to(info.device), weights_note(cfg, args.ckpt)


def _cmd_stream(args, cfg, info) -> int:
    from pmcore.replay import check_scenario, run_stream
    from pmcore.rundir import RunLock
    from pmtorch.model import Forecaster

    check_scenario(args.scenario)  # before the model is built
    model, weights = _model_and_weights(args, cfg, info)
    with RunLock(Path(args.out), "pmtorch stream"):
        summary = run_stream(args, cfg, lambda: Forecaster(model), "pmtorch stream",
                             f"{weights}; {info.message}")
    emit_json(args, summary)
    return 0


def _cmd_export(args, cfg, info) -> int:
    from pmtorch.export import export_onnx, onnx_paths

    model, weights = _model_and_weights(args, cfg, info)
    print(f"pmtorch export: {weights}")
    manifest = export_onnx(model, args.out, static=args.static, weights=weights)
    paths = onnx_paths(args.out)
    print(f"pmtorch export: wrote {paths['first']} (first frame), {paths['step']} (with "
          f"memory), {paths['manifest']}; shapes: {manifest['shapes']}")
    emit_json(args, {"command": "export", **{k: str(v) for k, v in paths.items()},
                     "weights": weights, "shapes": manifest["shapes"]})
    return 0


COMMANDS = {"eval": _cmd_eval, "predict": _cmd_predict, "info": _cmd_info,
            "stream": _cmd_stream, "export": _cmd_export}


def _one_process(args):
    """DistInfo of a command that runs in one process (the device of --device; CPU without
    it); None on the ranks other than 0 under torchrun."""
    from pmtorch.device import select_device
    from pmtorch.train import DistInfo

    if not _main_rank():
        return None
    if not hasattr(args, "device"):
        return DistInfo()
    device, msg = select_device(args.device)
    return DistInfo(device=device, message=msg)


def _passive_openmp() -> None:
    """OMP_WAIT_POLICY=PASSIVE unless it is set, while torch (and with it OpenMP, which reads
    the variable once) is not imported yet: waiting OpenMP threads sleep instead of spinning,
    so a team of every core does not lose its parallel regions to the batch loader's thread
    or other processes (pmtorch.device.cpu_threads)."""
    if "torch" not in sys.modules:
        os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def main(argv=None) -> int:
    """The CLI; every error is one line on stderr with exit status 2 (pmcore.errors)."""
    return cli_main("pmtorch", _main, argv)


def _main(argv) -> int:
    args = build_parser(argv).parse_args(argv)  # before any heavy import: --help answers at once
    if args.command in ("train", "eval", "predict", "stream") or getattr(args, "latency", False):
        _passive_openmp()   # bench --latency times the deployment step as `stream` runs it
        from pmtorch.device import set_cpu_threads

        args.threads_note = set_cpu_threads(args.threads)  # 0: pmtorch.device.cpu_threads
    elif getattr(args, "threads", 0) > 0:
        import torch

        torch.set_num_threads(args.threads)
    if args.command == "bench":
        from pmbench.report import bench_cli
        from pmtorch.bench import run_bench
        return bench_cli(args, run_bench)
    from pmcore.config import load_config

    cfg = load_config(args.config, args.set)
    if args.command == "train":
        return _cmd_train(args, cfg)
    if args.command in ("eval", "predict") or (args.command in ("stream", "export")
                                               and args.ckpt):
        _ckpt_path(args)  # no checkpoint: refused before anything is written into --out
    info = _one_process(args)
    if info is None:
        return 0
    if args.command in ("eval", "predict"):
        from pmcore.rundir import RunLock
        with RunLock(Path(args.out), f"pmtorch {args.command}"):
            return COMMANDS[args.command](args, cfg, info)
    return COMMANDS[args.command](args, cfg, info)


if __name__ == "__main__":
    sys.exit(main())
