"""The command line of both twins, defined once: `pmjax` and `pmtorch` have the same
subcommands, flags, help texts, error handling and exit codes; a twin adds only the flags its
framework needs (pmtorch: --device, --threads; pmjax: --compile-cache) through `extra`.

    <twin> train   --config NAME [--set K=V]... (--data DIR | --synthetic N) --out DIR
                   [--resume | --overwrite] [--quiet] [--json [FILE]]
    <twin> eval    --config NAME [--set K=V]... (--data DIR | --synthetic N) --out DIR
                   [--ckpt PATH] [--split val] [--quiet] [--json [FILE]]
    <twin> predict (as eval, --split test)          -> <out>/submission.parquet
    <twin> info    --config NAME [--set K=V]... [--json [FILE]]
    <twin> bench   (pmbench.args flags)
    <twin> stream  --config NAME [--set K=V]... [--ckpt PATH] --scenario DIR --out DIR ...
    <twin> export  --config NAME [--set K=V]... [--ckpt PATH] --out PATH ...

--ckpt is a checkpoint folder (a run's <out>/checkpoints: its best checkpoint, else its latest;
the default for eval and predict) or one checkpoint of it. --resume continues the run in --out
from its newest intact checkpoint (pmcore.rundir); --overwrite starts it again. --quiet: no
progress bars and no progress lines (warnings, errors and the final results still print).
--json [FILE]: the command's report as JSON (stdout without FILE).

Old spellings (`--checkpoint`, `--no-progress`) are hidden aliases that print a one-line
deprecation on stderr. Errors are one line on stderr with exit status 2 (pmcore.errors;
--debug or PM_DEBUG=1 for the traceback). Building the parser imports no framework, so
`--help` answers at once. parity's CLI shares --config / --set / --ckpt help and the errors.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from pmcore.errors import RunDirError, add_debug_flag, positive_int

__all__ = ["COMMANDS", "COMMAND_HELP", "build_parser", "add_config_flag", "add_set_flag",
           "add_ckpt_flag", "add_json_flag", "add_quiet_flag", "emit_json", "missing_ckpt",
           "echo_for", "Deprecated", "CONFIG_HELP", "SET_HELP", "CKPT_HELP"]

COMMANDS = ("train", "eval", "predict", "info", "bench", "stream", "export")
COMMAND_HELP = {
    "train": "train on --data or --synthetic scenes, validating on the val split",
    "eval": "evaluate a checkpoint on a split (default val): minADE/minFDE/MR/brier",
    "predict": "predict a split (default test) into an AV2 submission parquet",
    "info": "parameter counts per top-level module",
    "bench": "throughput, latency, compile time, LLM block rate",
    "stream": "replay a raw AV2 scenario through the online path: per-step latency, "
              "predictions.jsonl, an animation (pmcore.replay)",
    "export": "the stream step as deployable artefacts (first frame and with memory)",
}
CONFIG_HELP = "preset name (configs/) or TOML file"
SET_HELP = "override a config value, section.key=value (repeatable)"
CKPT_HELP = ("checkpoint folder (a run's <out>/checkpoints: its best, else its latest) or one "
             "checkpoint in it")


class Deprecated(argparse.Action):
    """A hidden old spelling: stores into the new flag's dest and says so on stderr."""

    def __init__(self, option_strings, dest, new: str = "", **kw):
        self.new = new
        super().__init__(option_strings, dest, help=argparse.SUPPRESS, **kw)

    def __call__(self, parser, namespace, values, option_string=None):
        print(f"{parser.prog}: warning: {option_string} is deprecated; use {self.new}",
              file=sys.stderr)
        setattr(namespace, self.dest, True if self.nargs == 0 else values)


def add_config_flag(p, required: bool = True) -> None:
    p.add_argument("--config", required=required, help=CONFIG_HELP)


def add_set_flag(p) -> None:
    p.add_argument("--set", action="append", default=[], metavar="K=V", help=SET_HELP)


def add_ckpt_flag(p, help: str = CKPT_HELP, old: str | None = "--checkpoint") -> None:
    p.add_argument("--ckpt", default=None, metavar="PATH", help=help)
    if old:
        p.add_argument(old, dest="ckpt", action=Deprecated, new="--ckpt")


def add_json_flag(p) -> None:
    p.add_argument("--json", nargs="?", const="-", default=None, metavar="FILE",
                   help="write the command's report as JSON to FILE (stdout without FILE)")


def add_quiet_flag(p) -> None:
    p.add_argument("--quiet", action="store_true",
                   help="no progress bars and no progress lines (warnings, errors and the "
                        "final results still print)")
    p.add_argument("--no-progress", dest="quiet", action=Deprecated, nargs=0, new="--quiet")


def _data_flags(s) -> None:
    src = s.add_mutually_exclusive_group(required=True)
    src.add_argument("--data", help="a `pmcore preprocess` folder (index.json) or a raw AV2 "
                     "folder <raw>/<split>/<id>/scenario_<id>.parquet (preprocessed once into "
                     "<out>/data/processed)")
    src.add_argument("--synthetic", type=positive_int, metavar="N",
                     help="N synthetic train scenes (and N//4 val and test scenes) under "
                          "<out>/data")
    s.add_argument("--out", required=True, help="the run's output folder")


def build_parser(prog: str, description: str, epilog: str, extra=None, stream_flags=None,
                 export_flags=None, argv=None) -> argparse.ArgumentParser:
    """The twin's parser. extra(command, subparser): the twin's own flags; stream_flags /
    export_flags(subparser): the twin's flags of those commands. With `argv`, the stream flags
    (pmcore.replay, which imports av2) are added only when argv names `stream`."""
    p = argparse.ArgumentParser(prog=prog, description=description, epilog=epilog,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_debug_flag(p)
    sub = p.add_subparsers(dest="command", required=True, metavar="{" + ",".join(COMMANDS) + "}")
    for name in COMMANDS:
        s = sub.add_parser(name, help=COMMAND_HELP[name], description=COMMAND_HELP[name])
        if name == "bench":
            from pmbench.args import add_bench_arguments
            add_bench_arguments(s)
        else:
            add_config_flag(s)
            add_set_flag(s)
        if name in ("train", "eval", "predict"):
            _data_flags(s)
            add_quiet_flag(s)
        if name == "train":
            again = s.add_mutually_exclusive_group()
            again.add_argument("--resume", action="store_true", help="continue the run in "
                               "--out from its newest intact checkpoint (the log is cut back "
                               "to its step)")
            again.add_argument("--overwrite", action="store_true", help="replace the run in "
                               "--out (its checkpoints, log and plots are deleted first)")
        if name in ("eval", "predict"):
            add_ckpt_flag(s, CKPT_HELP + " (default <out>/checkpoints)")
            s.add_argument("--split", default="val" if name == "eval" else "test",
                           help=f"the split to {name} (default %(default)s)")
        if name in ("stream", "export"):
            add_ckpt_flag(s, CKPT_HELP + " (default: the preset's seeded initial weights, "
                          "untrained)", old=None)
        if name in ("train", "eval", "predict", "info"):
            add_json_flag(s)
        if name == "stream":
            if argv is None or "stream" in argv:
                from pmcore.replay import add_stream_arguments
                add_stream_arguments(s)
            if stream_flags is not None:
                stream_flags(s)
        if name == "export" and export_flags is not None:
            export_flags(s)
        if extra is not None:
            extra(name, s)
    return p


def emit_json(args, obj: dict) -> None:
    """--json: the report to FILE, or to stdout with `--json` alone."""
    if getattr(args, "json", None) is None:
        return
    text = json.dumps(obj, indent=1, sort_keys=True, default=str)
    if args.json == "-":
        print(text)
    else:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(text + "\n")


def missing_ckpt(prog: str, where: Path, out) -> RunDirError:
    """The error of eval / predict / stream / export when --ckpt names no checkpoint."""
    return RunDirError(f"no {prog} checkpoint in {where}: train first (`{prog} train --out "
                       f"{Path(out)}`) or pass --ckpt PATH")


def echo_for(args, main: bool = True):
    """print, or nothing with --quiet or on a process other than the first."""
    if getattr(args, "quiet", False) or not main:
        return lambda *a, **k: None
    return print


# What train, eval and predict do with their results, the same in both twins: the files they
# write, the table they print and the --json report.

def write_final_metrics(out: Path, res: dict) -> dict:
    """`fit`'s last validation row as <out>/metrics.json (pmcore.rundata.METRICS_NAME)."""
    from pmcore.rundata import METRICS_NAME
    from pmcore.rundir import write_atomic

    final = {k: v for k, v in res["history"][-1].items() if k not in ("step", "epoch", "split")}
    write_atomic(out / METRICS_NAME, json.dumps(final, indent=1) + "\n")
    return final


def report_train(prog: str, args, out: Path, res: dict, final: dict, val_scenes: int,
                 counts: dict, plots, device: str, world: int) -> int:
    """The final validation table and the train --json report."""
    from pmcore.rundata import LOG_NAME, METRICS_NAME, metrics_table

    print(metrics_table(f"{prog} train: validation metrics after step {res['step']} "
                        f"({val_scenes} val scenes; {out / METRICS_NAME})", final))
    emit_json(args, {"command": "train", "device": device, "world": world,
                     "steps": res["step"], "best_checkpoint": res["best"],
                     "last_checkpoint": str(out / "checkpoints" / "last"), "metrics": final,
                     "history": res["history"], "params": counts, "plots": plots,
                     "log": str(out / LOG_NAME)})
    return 0


def write_eval(out: Path, split: str, metrics: dict) -> Path:
    """eval's metrics as <out>/eval_<split>.json."""
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"eval_{split}.json"
    path.write_text(json.dumps(metrics, indent=1) + "\n")
    return path


def report_eval(prog: str, args, path: Path, metrics: dict, scenes: int, plots,
                device: str) -> int:
    """eval's table and --json report."""
    from pmcore.rundata import metrics_table

    print(metrics_table(f"{prog} eval: {args.split} metrics ({scenes} scenes; {path})", metrics))
    emit_json(args, {"command": "eval", "split": args.split, "scenes": scenes,
                     "metrics": metrics, "plots": plots, "device": device})
    return 0


def report_predict(prog: str, args, predictions: dict, out: Path, device: str) -> int:
    """predict's AV2 submission parquet (pmcore.submission), its line and --json report."""
    from pmcore.submission import SUBMISSION_NAME, write_submission

    path = write_submission(predictions, out / SUBMISSION_NAME)
    print(f"{prog} predict: wrote {len(predictions)} scenario predictions to {path}")
    emit_json(args, {"command": "predict", "split": args.split, "scenes": len(predictions),
                     "submission": str(path), "device": device})
    return 0


def report_info(args, cfg, counts: dict) -> int:
    """info's parameter table (pmcore.rundata.param_table) or, with --json, its report."""
    from pmcore.rundata import param_table

    if args.json is None:
        print(param_table(cfg.name, counts))
    emit_json(args, counts)
    return 0
