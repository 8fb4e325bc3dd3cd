"""`pmtorch`: train, evaluate, predict and inspect the PyTorch twin.

    pmtorch train   --config NAME [--set k=v ...] (--data DIR | --synthetic N) --out DIR
                    [--resume | --overwrite] [--no-progress] [--device auto|npu|cuda|cpu]
                    [--json [FILE]] [--quiet] [--threads N]
    pmtorch eval    [--checkpoint CKPT] [--config NAME] (--data DIR | --synthetic N) --out DIR
                    [--split val] [--json [FILE]]
    pmtorch predict [--checkpoint CKPT] [--config NAME] (--data DIR | --synthetic N) --out DIR
                    [--split test] [--json [FILE]]      -> DIR/submission.parquet (AV2 format)
    pmtorch info    --config NAME [--set k=v ...] [--json [FILE]]
    pmtorch bench   [--config NAME] [--set k=v ...] [--batch B] [--steps S]
                    [--data DIR | --synthetic N] [--json [FILE]]    (pmtorch.bench.run_bench)
    pmtorch stream  --config NAME [--set k=v ...] [--ckpt CKPT] --scenario DIR --out DIR
                    [--device ...] [--json [FILE]] (pmcore.replay.add_stream_arguments flags)
    pmtorch export  --config NAME [--set k=v ...] [--ckpt CKPT] --out model.onnx
                    [--static N,M] [--json [FILE]]   (pmtorch.export: the ONNX stream step)

The same flags, folders and files as `pmjax` (pmcore.rundata): --data is a preprocessed folder
(index.json) or a raw AV2 folder <raw>/<split>/<id>/... (preprocessed once into
<out>/data/processed, the split taken from the folder); --synthetic N writes N train and N//4
val and test scenes under <out>/data. Training needs a val split and writes <out>/log.jsonl,
<out>/metrics.json (printed as a table), <out>/config.json, <out>/learning_curve.png, scene
plots under <out>/plots and checkpoints under <out>/checkpoints.

Data parallel training: `torchrun --nproc-per-node N -m pmtorch train ...` (hccl on NPU, nccl on
CUDA, gloo on CPU). Exit status 2 for a usage or data error, with the reason in one line on
stderr (pmcore.errors; --debug or PM_DEBUG=1 for the traceback).

An output folder belongs to one run (pmcore.rundir): a command holds <out>/.lock while it
writes, and `train` into a folder that holds a run needs --resume (continue from the newest
intact checkpoint; the log is cut back to its step) or --overwrite (start again).
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path

import pmtorch  # noqa: F401  (sets TORCH_DEVICE_BACKEND_AUTOLOAD before torch is imported)
from pmcore.envhelp import environment_help
from pmcore.errors import add_debug_flag, cli_main, positive_int

__all__ = ["main", "build_parser"]



def _emit(args, obj: dict) -> None:
    if args.json is None:
        return
    text = json.dumps(obj, indent=1, sort_keys=True, default=str)
    if args.json == "-":
        print(text)
    else:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(text + "\n")


def _config(args, side: dict | None = None):
    from pmcore.config import apply_overrides, config_from_dict, load_config

    if args.config is not None or side is None:
        return load_config(args.config or "pangumotion", args.set)
    return config_from_dict(apply_overrides(side["config"], args.set), where="checkpoint config")


def _model_from(args, info):
    """(model, cfg) from --checkpoint (its config unless --config is given) or --config."""
    from pmtorch.checkpoint import CheckpointError, _read_side, restore_checkpoint
    from pmtorch.model import build_model

    side = None
    if not args.checkpoint:  # default: the best (else last) checkpoint of a run in --out
        ck = Path(args.out) / "checkpoints"
        best = None
        if (ck / "best.json").exists():
            try:
                best = json.loads((ck / "best.json").read_text())[0]["name"]
            except (ValueError, LookupError, TypeError):
                raise CheckpointError(f"{ck / 'best.json'}: damaged or empty best list; pass "
                                      "--checkpoint CKPT") from None
        if best:
            args.checkpoint = str(ck / best)
        elif (ck / "last.json").exists():
            args.checkpoint = str(ck / "last")
        if args.checkpoint:
            print(f"pmtorch {args.command}: using checkpoint {args.checkpoint}", file=sys.stderr)
    if args.checkpoint:
        p = Path(args.checkpoint)
        jp = Path(str(p)[: -len(".safetensors")] + ".json") if str(p).endswith(".safetensors") \
            else (p if str(p).endswith(".json") else Path(str(p) + ".json"))
        if not jp.is_file():
            raise CheckpointError(f"--checkpoint {p}: no sidecar {jp}")
        side = _read_side(jp)
    cfg = _config(args, side)
    model = build_model(cfg, seed=cfg.train.seed)
    if args.checkpoint:
        restore_checkpoint(args.checkpoint, model, restore_rng=False)
    else:
        warnings.warn("no --checkpoint: the model is untrained (random initialisation)",
                      stacklevel=2)
    return model.to(info.device), cfg


def _loader(ds, cfg, info, train: bool):
    """torch DataLoader (pmtorch.data): data.num_workers worker processes for training;
    evaluation, read again at every validation, in this process."""
    from pmtorch.data import make_loader

    bs = cfg.data.batch_size if train else cfg.eval.batch_size
    return make_loader(ds, cfg, batch_size=bs, seed=cfg.train.seed, shuffle=train,
                       rank=info.rank, world=info.world, num_workers=None if train else 0)


def _plots(model, cfg, loader, out: Path, limit: int) -> list[str]:

    from pmcore.metrics import softmax
    from pmcore.viz import batch_item, plot_scene
    from pmtorch.train import run_clip

    paths: list[str] = []
    if limit <= 0:
        return paths
    for batch in loader.epoch(0):
        o = run_clip(model, batch)
        for b in range(o["y_hat"].shape[0]):
            sid = str(batch["scenario_id"][b])
            p = plot_scene(batch_item(batch, b), o["y_hat"][b], softmax(o["pi"][b:b + 1])[0],
                           path=out / "plots" / f"scene_{sid}.png")
            paths.append(str(p))
            if len(paths) >= limit:
                return paths
    return paths

def _single_process(args):
    """eval / predict run in one process: under torchrun, rank 0 works and the others exit."""
    import os

    from pmtorch.device import select_device
    from pmtorch.train import DistInfo

    if int(os.environ.get("RANK", "0")) != 0:
        return None
    device, msg = select_device(args.device)
    return DistInfo(device=device, message=msg)


def _lock(out: Path, prog: str, main: bool):
    import contextlib

    from pmcore.rundir import RunLock

    return RunLock(out, prog) if main else contextlib.nullcontext()


def _train(args) -> int:
    import os

    cfg = _config(args)
    out = Path(args.out)
    main = int(os.environ.get("RANK", "0")) == 0
    with _lock(out, "pmtorch train", main):
        if main:
            from pmcore.rundata import RUN_MARKERS, RUN_OUTPUTS
            from pmcore.rundir import claim_run_dir

            claim_run_dir(out, RUN_MARKERS, args.resume, args.overwrite, RUN_OUTPUTS,
                          "pmtorch train")
        return _train_locked(args, cfg, out)


def _train_locked(args, cfg, out: Path) -> int:
    import torch

    from pmcore.config import config_to_dict
    from pmcore.rundata import (CONFIG_NAME, LOG_NAME, METRICS_NAME, metrics_table,
                                split_dataset)
    from pmcore.rundir import write_atomic
    from pmtorch.data import prepare_data
    from pmtorch.info import param_counts
    from pmtorch.model import build_model
    from pmtorch.train import DistInfo, fit, init_distributed

    info = init_distributed(args.device)
    say = print if info.main and not args.quiet else (lambda *a, **k: None)
    say(f"pmtorch train: {info.message}; {getattr(args, 'threads_note', '')}")
    root = prepare_data(cfg, out, args.data, args.synthetic, info.main, _progress(args),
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
    res = fit(model, cfg, _loader(train_ds, cfg, info, True), _loader(val_ds, cfg, info, False),
              out, info, resume="latest" if args.resume else None, progress=_progress(args),
              echo=say)
    if info.world > 1:
        torch.distributed.destroy_process_group()
    if res.get("complete") or not info.main:
        return 0
    plots = _plots(model, cfg, _loader(val_ds, cfg, DistInfo(device=info.device), False), out,
                   cfg.eval.plot_scenes)
    final = {k: v for k, v in res["history"][-1].items() if k not in ("step", "epoch", "split")}
    write_atomic(out / METRICS_NAME, json.dumps(final, indent=1) + "\n")
    if not args.quiet:
        print(metrics_table(f"pmtorch train: validation metrics after step {res['step']} "
                            f"({len(val_ds)} val scenes; {out / METRICS_NAME})", final))
    _emit(args, {"command": "train", "device": info.message, "world": info.world,
                 "steps": res["step"], "best_checkpoint": res["best"],
                 "last_checkpoint": str(out / "checkpoints" / "last"),
                 "metrics": final, "history": res["history"], "params": counts,
                 "plots": plots, "log": str(out / LOG_NAME)})
    return 0


def _progress(args) -> bool:
    return not (args.quiet or getattr(args, "no_progress", False))


def _restored_split(args):
    """What eval and predict share: (info, restored model, cfg, out dir, dataset of --split),
    or None on the ranks other than 0 under torchrun."""
    from pmtorch.data import prepare_data, split_dataset

    info = _single_process(args)
    if info is None:
        return None
    model, cfg = _model_from(args, info)
    out = Path(args.out)
    root = prepare_data(cfg, out, args.data, args.synthetic, True, _progress(args),
                        f"pmtorch {args.command}", need=(args.split,))
    return info, model, cfg, out, split_dataset(root, cfg, args.split)


def _locked(run):
    """eval / predict under the lock of --out (rank 0; the other ranks exit at once)."""
    import os

    def wrapped(args) -> int:
        if int(os.environ.get("RANK", "0")) != 0:
            return 0
        with _lock(Path(args.out), f"pmtorch {args.command}", True):
            return run(args)
    return wrapped


@_locked
def _eval(args) -> int:
    from pmtorch.train import evaluate

    setup = _restored_split(args)
    if setup is None:
        return 0
    info, model, cfg, out, ds = setup
    from pmcore.rundata import metrics_table

    metrics = evaluate(model, _loader(ds, cfg, info, False).epoch(0), cfg, info)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"eval_{args.split}.json"
    path.write_text(json.dumps(metrics, indent=1) + "\n")
    if not args.quiet:
        print(f"pmtorch eval: {info.message}")
        print(metrics_table(f"pmtorch eval: {args.split} metrics ({len(ds)} scenes; {path})",
                            metrics))
    plots = _plots(model, cfg, _loader(ds, cfg, info, False), out, cfg.eval.plot_scenes)
    _emit(args, {"command": "eval", "split": args.split, "scenes": len(ds), "metrics": metrics,
                 "plots": plots, "device": info.message})
    return 0

@_locked
def _predict(args) -> int:
    from pmtorch.submission import add_predictions, write_submission
    from pmtorch.train import run_clip

    setup = _restored_split(args)
    if setup is None:
        return 0
    info, model, cfg, out, ds = setup
    predictions: dict = {}
    for batch in _loader(ds, cfg, info, False).epoch(0):
        add_predictions(predictions, batch, run_clip(model, batch))
    path = write_submission(predictions, out / "submission.parquet")
    if not args.quiet:
        print(f"pmtorch predict: wrote {len(predictions)} scenario predictions to {path}")
    _emit(args, {"command": "predict", "split": args.split, "scenes": len(predictions),
                 "submission": str(path), "device": info.message})
    return 0

def _info(args) -> int:
    import torch

    from pmtorch.info import param_counts
    from pmtorch.model import PanguMotion

    cfg = _config(args)
    with torch.device("meta"):  # counts only: no memory, no LLM weights needed
        model = PanguMotion(cfg)
    counts = param_counts(model)
    if args.json is None:
        print(f"{cfg.name}: {counts['trainable']:,} trainable, {counts['frozen']:,} frozen")
        for k, v in counts["modules"].items():
            print(f"  {k:18s} {v:>12,}")
    _emit(args, counts)
    return 0

def _model_and_weights(args, cfg):
    """(model, what its weights are) for `stream` and `export`: the preset's seeded initial
    weights, or --ckpt's."""
    from pmcore.rundata import weights_note
    from pmtorch.model import build_model

    model = build_model(cfg, seed=cfg.train.seed)
    if args.ckpt:
        from pmtorch.checkpoint import restore_checkpoint

        restore_checkpoint(args.ckpt, model, restore_rng=False)
    return model, weights_note(cfg, args.ckpt)


def _stream(args) -> int:
    from pmcore.replay import check_scenario, run_stream
    from pmtorch.device import select_device
    from pmtorch.model import Forecaster

    check_scenario(args.scenario)  # before the model is built
    cfg = _config(args)
    device, msg = select_device(args.device)
    model, weights = _model_and_weights(args, cfg)
    model.to(device)
    with _lock(Path(args.out), "pmtorch stream", True):
        summary = run_stream(args, cfg, lambda: Forecaster(model), "pmtorch stream",
                             f"{weights}; {msg}")
    _emit(args, summary)
    return 0


def _export(args) -> int:
    from pmtorch.export import export_onnx, onnx_paths

    cfg = _config(args)
    model, weights = _model_and_weights(args, cfg)
    print(f"pmtorch export: {weights}")
    manifest = export_onnx(model, args.out, static=args.static, weights=weights)
    paths = onnx_paths(args.out)
    print(f"pmtorch export: wrote {paths['first']} (first frame), {paths['step']} (with "
          f"memory), {paths['manifest']}; shapes: {manifest['shapes']}")
    _emit(args, {"command": "export", **{k: str(v) for k, v in paths.items()},
                 "weights": weights, "shapes": manifest["shapes"]})
    return 0


def _static_shape(text: str) -> tuple[int, int]:
    try:
        n, m = (int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected N,M (agents,lanes), got {text!r}") from None
    if n < 2 or m < 2:
        raise argparse.ArgumentTypeError(f"N and M must be >= 2, got {text!r}")
    return n, m


def _bench(args) -> int:
    from pmbench.report import bench_cli
    from pmtorch.bench import run_bench

    return bench_cli(args, run_bench)


COMMANDS = {"train": _train, "eval": _eval, "predict": _predict, "info": _info,
            "bench": _bench, "stream": _stream, "export": _export}

def build_parser(argv=None) -> argparse.ArgumentParser:
    """The parser; with `argv`, the `stream` flags are added only when argv names `stream`
    (pmcore.replay imports av2 and through it torch: `--help` and the other commands stay
    fast)."""
    p = argparse.ArgumentParser(prog="pmtorch", description=__doc__.split("\n")[0],
                                epilog=environment_help(
                                                        "OMP_WAIT_POLICY", "OMP_NUM_THREADS",
                                                        "TORCH_DEVICE_BACKEND_AUTOLOAD",
                                                        "PM_DEBUG"),
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_debug_flag(p)
    sub = p.add_subparsers(dest="command", required=True)

    def common(s, data: bool = True):
        s.add_argument("--config", default=None, help="preset name or TOML path")
        s.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
        s.add_argument("--json", nargs="?", const="-", default=None, metavar="FILE",
                       help="write a JSON report to FILE (stdout without FILE)")
        if data:
            g = s.add_mutually_exclusive_group(required=True)
            g.add_argument("--data", default=None, help="preprocessed (index.json) or raw AV2 dir")
            g.add_argument("--synthetic", type=positive_int, default=0, metavar="N",
                           help="train on N synthetic scenes")
            s.add_argument("--out", required=True, help="output directory")
            s.add_argument("--device", default="auto", choices=["auto", "npu", "cuda", "cpu"])
            s.add_argument("--quiet", action="store_true", help="print nothing but errors")
            s.add_argument("--no-progress", action="store_true", help="no progress bars")
            s.add_argument("--threads", type=int, default=0,
                           help="torch intra-op CPU threads (0: OMP_NUM_THREADS if set, "
                                "else every core of this process's CPU set, with OpenMP "
                                "threads that sleep while they wait, OMP_WAIT_POLICY=PASSIVE; "
                                "pmtorch.device.cpu_threads)")

    t = sub.add_parser("train", help="train (torchrun for data parallelism)")
    common(t)
    again = t.add_mutually_exclusive_group()
    again.add_argument("--resume", action="store_true",
                       help="continue the run in --out from its newest intact checkpoint")
    again.add_argument("--overwrite", action="store_true",
                       help="replace the run in --out (its checkpoints, log and plots are "
                            "deleted first)")
    for name, split in (("eval", "val"), ("predict", "test")):
        s = sub.add_parser(name, help=f"{name} on a split (default {split})")
        common(s)
        s.add_argument("--checkpoint", "--ckpt", dest="checkpoint", default=None,
                       help="pmtorch checkpoint (default: best, else last, in --out/checkpoints)")
        s.add_argument("--split", default=split)
    common(sub.add_parser("info", help="parameter counts per top-level module"), data=False)
    from pmbench.args import add_bench_arguments

    b = sub.add_parser("bench", help="throughput, latency, LLM block rate")
    add_bench_arguments(b)
    b.add_argument("--threads", type=int, default=0,
                   help="torch intra-op threads (0: every core of this process's CPU set)")

    st = sub.add_parser("stream", help="replay a raw AV2 scenario through the online path: "
                        "per-step latency, predictions.jsonl, an animation (pmcore.replay)")
    st.add_argument("--config", required=True, help="preset name or TOML path")
    st.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    st.add_argument("--ckpt", default=None, help="pmtorch checkpoint (default: the preset's "
                    "seeded initial weights, untrained)")
    st.add_argument("--device", default="auto", choices=["auto", "npu", "cuda", "cpu"])
    st.add_argument("--threads", type=int, default=0, help="torch intra-op CPU threads (0: as "
                    "train: OMP_NUM_THREADS if set, else every core with OMP_WAIT_POLICY=PASSIVE)")
    st.add_argument("--json", nargs="?", const="-", default=None, metavar="FILE",
                    help="write the summary as JSON to FILE (stdout without FILE)")
    if argv is None or "stream" in argv:
        from pmcore.replay import add_stream_arguments
        add_stream_arguments(st)

    ex = sub.add_parser("export", help="the ONNX stream step: <out> (with memory), "
                        "<stem>.first.onnx, <stem>.json (pmtorch.export, docs/DEPLOY.md)")
    ex.add_argument("--config", required=True, help="preset name or TOML path")
    ex.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    ex.add_argument("--ckpt", default=None, help="pmtorch checkpoint (default: the preset's "
                    "seeded initial weights, untrained)")
    ex.add_argument("--out", required=True, help="ONNX file to write, e.g. model.onnx")
    ex.add_argument("--static", type=_static_shape, default=None, metavar="N,M",
                    help="fixed agent and lane counts (default: dynamic axes N and M)")
    ex.add_argument("--json", nargs="?", const="-", default=None, metavar="FILE",
                    help="write the file list as JSON to FILE (stdout without FILE)")
    return p

def _passive_openmp() -> None:
    """OMP_WAIT_POLICY=PASSIVE unless it is set, while torch (and with it OpenMP, which reads
    the variable once) is not imported yet: waiting OpenMP threads sleep instead of spinning,
    so a team of every core no longer loses its parallel regions to the batch loader's thread
    or other processes (pmtorch.device.cpu_threads)."""
    import os

    if "torch" not in sys.modules:
        os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def main(argv=None) -> int:
    """The CLI; every error is one line on stderr with exit status 2 (pmcore.errors)."""
    return cli_main("pmtorch", _main, argv)


def _main(argv) -> int:
    args = build_parser(argv).parse_args(argv)
    if args.command in ("train", "eval", "predict", "stream") or getattr(args, "latency", False):
        _passive_openmp()   # bench --latency times the deployment step as `stream` runs it
        from pmtorch.device import set_cpu_threads

        args.threads_note = set_cpu_threads(args.threads)  # 0: pmtorch.device.cpu_threads
    elif getattr(args, "threads", 0) > 0:
        import torch

        torch.set_num_threads(args.threads)
    return COMMANDS[args.command](args)

if __name__ == "__main__":
    sys.exit(main())
