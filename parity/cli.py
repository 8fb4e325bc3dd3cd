"""`parity`: weight converters and the twin parity check.

    parity convert pangu --hf DIR --layers 25 [--out FILE]
    parity convert llama (--hf DIR | --meta DIR) --layers 31 [--out FILE]
    parity convert torch2jax SRC DST        pmtorch checkpoint -> pmjax checkpoint
    parity convert jax2torch SRC DST        pmjax checkpoint -> pmtorch checkpoint
    parity convert upstream CKPT DST --config NAME [--framework torch|jax]
    parity check --config NAME [NAME ...] | --all  [--ckpt FILE] [--data DIR | --synthetic N]
                 [--json FILE] [--direction torch2jax|jax2torch|both] [--width full|ci]
                 [--precision float64|float32] [--tol tap=value] [--forward-only] [--fast-compile]
    parity bench --config NAME --batch B --steps N [--data DIR | --synthetic N] [--json FILE]
                 [--twins jax,torch] [--llm config|both]    (parity.bench)

--config, --set, --ckpt, --debug and the one-line errors (exit 2) are those of pmjax and
pmtorch (pmcore.clispec, pmcore.errors).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from pmcore.envhelp import environment_help

__all__ = ["main", "build_parser"]


def _layers(text: str) -> list[int]:
    try:
        return [int(x) for x in text.replace(" ", "").split(",") if x]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--layers {text!r}: expected e.g. 25 or 23,24,25") from None


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="parity", description=__doc__.split("\n")[0],
                                 epilog=environment_help("XLA_FLAGS",
                                                         "PM_DEBUG"),
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    from pmcore.clispec import Deprecated, add_config_flag, add_set_flag
    from pmcore.errors import add_debug_flag

    add_debug_flag(ap)
    sub = ap.add_subparsers(dest="cmd", required=True)
    conv = sub.add_parser("convert", help="convert weights").add_subparsers(dest="what", required=True)
    for kind, default in (("pangu", "25"), ("llama", "31")):
        p = conv.add_parser(kind, help=f"source {kind} checkpoint -> LLM weights file")
        src = p.add_mutually_exclusive_group(required=True)
        src.add_argument("--hf", type=Path, help="HF model directory (config.json + weights)")
        if kind == "llama":
            src.add_argument("--meta", type=Path, help="Meta directory (params.json + consolidated.00.pth)")
        p.add_argument("--layers", type=_layers, default=_layers(default),
                       help=f"source layer indices, comma separated (default {default})")
        p.add_argument("--out", type=Path, default=None,
                       help=f"output file (default weights/{kind}_layers_<L>.safetensors)")
    for what in ("torch2jax", "jax2torch"):
        p = conv.add_parser(what, help="trained checkpoint between the twins (config and step kept)")
        p.add_argument("src", type=Path)
        p.add_argument("dst", type=Path)
    p = conv.add_parser("upstream", help="upstream Lightning checkpoint -> our checkpoint")
    p.add_argument("ckpt", type=Path)
    p.add_argument("dst", type=Path)
    add_config_flag(p)
    add_set_flag(p)
    p.add_argument("--framework", choices=("torch", "jax"), default="torch")
    c = sub.add_parser(
        "check", help="run both twins on one batch and compare every tap",
        description="Both twins on one three-frame batch: every tap, the outputs, the loss, "
        "the gradients, the BatchNorm statistics and one optimizer step compared, in float64 "
        "by default (every row twin against twin at 1e-9; --precision float32: DESIGN.md "
        "Tolerances, with the lane encoder's gradients judged against float64, see "
        "docs/parity/README.md). One preset and one direction print the table; several print "
        "one summary line per check. "
        "Exit status: 0 all within tolerance, 1 any row failed, 2 bad arguments.")
    cg = c.add_mutually_exclusive_group(required=True)
    cg.add_argument("--config", nargs="+", metavar="NAME",
                    help="preset names (configs/) or TOML files, several allowed (commas also "
                    "split); 'all' = every preset in configs/")
    cg.add_argument("--all", action="store_true", help="every preset in configs/ (= --config all)")
    add_set_flag(c)
    c.add_argument("--ckpt", dest="weights", type=Path, default=None, metavar="PATH",
                   help="pmtorch checkpoint to start from (default: the preset's seeded "
                        "initial weights)")
    c.add_argument("--weights", dest="weights", type=Path, action=Deprecated, new="--ckpt")
    g = c.add_mutually_exclusive_group()
    g.add_argument("--data", type=Path, default=None, help="preprocessed .npz directory")
    g.add_argument("--synthetic", type=int, default=None, metavar="N", help="N synthetic scenarios")
    c.add_argument("--json", type=Path, default=None,
                   help="write the table as JSON (several checks: {ok, checks: [...]})")
    c.add_argument("--direction", choices=("torch2jax", "jax2torch", "both"), default="torch2jax",
                   help="which twin is seeded and converted into the other (default torch2jax)")
    c.add_argument("--width", choices=("full", "ci"), default="full",
                   help="full: each preset as written; ci: tiny's widths, the preset's tree "
                   "kept (parity.sweep)")
    from parity.precision import DEFAULT_PRECISION, PRECISIONS

    c.add_argument("--precision", choices=PRECISIONS, default=DEFAULT_PRECISION,
                   help="float64 (default): both twins and the batch in float64, every row "
                   "twin against twin at ~1e-9 (parity.check.FLOAT64_TOLS); float32: the "
                   "float32 tolerances, the gradients behind the lane encoder's max-pools "
                   "judged against a float64 run (each twin's error within "
                   "parity.check.MAX_POOL_BUDGET of the gradient's norm) and the float64 "
                   "twins against each other")
    c.add_argument("--tol", action="append", default=[], metavar="tap=value",
                   help="override a tolerance: fnmatch pattern on the row name = value "
                   "(max_pool=value: the float32 max-pool budget)")
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--torch-device", default="cpu", choices=["cpu", "cuda", "npu", "auto"],
                   help="where pmtorch's twin runs (default cpu; JAX runs where JAX_PLATFORMS "
                   "puts it): with JAX on the same accelerator, the check compares the two "
                   "accelerator twins")
    c.add_argument("--forward-only", action="store_true",
                   help="compare the forward taps only (skip loss, gradients and the step)")
    c.add_argument("--fast-compile", action="store_true",
                   help="set XLA_FLAGS (when unset) for this process to "
                   "parity.precision.FAST_COMPILE_FLAGS: about half the compile time, float32 "
                   "numerics unchanged within the tolerances (default: XLA's own options)")
    _add_bench_parser(sub)
    return ap


def _add_bench_parser(sub) -> None:
    """`parity bench`: the twins' bench flags plus --twins, --llm, --baseline, --timeout."""
    from pmbench.args import add_bench_arguments

    p = sub.add_parser("bench", help="run pmjax bench and pmtorch bench, print them side by side")
    add_bench_arguments(p)
    p.add_argument("--twins", default="jax,torch", help="comma separated: jax, torch (in order)")
    p.add_argument("--llm", choices=("config", "both"), default="config",
                   help="both: also run the RealMotion counterpart (latency ratio)")
    p.add_argument("--baseline", default=None,
                   help="the counterpart config for --llm both (default: see counterpart)")
    p.add_argument("--timeout", type=float, default=None, help="seconds per child process")


def _convert(args) -> int:
    if args.what in ("pangu", "llama"):
        from parity import hf

        spec = hf.PANGU if args.what == "pangu" else hf.LLAMA
        out = args.out or Path("weights") / (
            f"{args.what}_layers_{'_'.join(map(str, args.layers))}.safetensors")
        if getattr(args, "meta", None) is not None:
            path = hf.convert_meta(args.meta, args.layers, out, spec)
        else:
            path = hf.convert_hf(args.hf, args.layers, out, spec)
        print(f"wrote {path} ({args.what} layers {args.layers})")
        return 0
    if args.what in ("torch2jax", "jax2torch"):
        from parity import ckpt

        path = (ckpt.torch_ckpt_to_jax if args.what == "torch2jax" else ckpt.jax_ckpt_to_torch)(
            args.src, args.dst)
        print(f"wrote {path}")
        return 0
    from parity import upstream

    path = upstream.convert_checkpoint(args.ckpt, args.dst, args.config, args.set, args.framework)
    print(f"wrote {path}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """The CLI; every error is one line on stderr with exit status 2 (pmcore.errors)."""
    from pmcore.errors import cli_main

    return cli_main("parity", _main, argv)


def _main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    if args.cmd == "convert":
        return _convert(args)
    if args.cmd == "bench":
        from parity.bench import main_bench

        return main_bench(args)
    from parity import sweep

    return sweep.main_check(args)


if __name__ == "__main__":
    sys.exit(main())
