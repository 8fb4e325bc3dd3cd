"""The flags of `pmjax bench` and `pmtorch bench`, in a module of its own: the CLIs build their
parsers from it without importing NumPy or the bench itself (`--help` answers at once)."""

from __future__ import annotations

__all__ = ["add_bench_arguments"]


def add_bench_arguments(parser) -> None:
    """The flags of `pmjax bench` and `pmtorch bench` (the same for both twins)."""
    import argparse

    parser.add_argument("--config", default="pangumotion", help="preset name or TOML path")
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    parser.add_argument("--batch", type=int, default=8, help="train batch size B")
    parser.add_argument("--steps", type=int, default=8, help="timed calls (median) after warm-up")
    parser.add_argument("--json", nargs="?", const="-", default=None, metavar="FILE",
                        help="write the report to FILE (stdout without FILE)")
    g = parser.add_mutually_exclusive_group()
    g.add_argument("--data", default=None,
                   help="preprocessed scenes (index.json), or 'wide' (8 scenes of 10-80 agents "
                        "and 40-200 lanes: padding vs packing); default: the anchor batch of "
                        "the real AV2 samples in ../shared")
    g.add_argument("--synthetic", type=int, default=0, metavar="N", help="N synthetic scenes")
    parser.add_argument("--latency-baseline", default=None, metavar="CONFIG",
                        help="also build this config's model (e.g. realmotion) and time its "
                             "batch-1 clip and stream step interleaved with the model's, in "
                             "this process: the JSON's paired_latency (PanguMotion / "
                             "RealMotion latency on one machine phase)")
    parser.add_argument("--latency-baseline-set", action="append", default=[],
                        metavar="SECTION.KEY=VALUE", help="overrides for --latency-baseline")
    parser.add_argument("--latency", action="store_true",
                        help="deployment latency only: the batch-1 stream step of --config "
                             "(and --latency-baseline) p50 / p99 on every runtime of the twin "
                             "(pmtorch: eager and ONNX Runtime with the SessionOptions tried; "
                             "pmjax: jit), interleaved, and the online builder + Forecaster "
                             "overhead (pmbench/latency.py)")
    # tests: the twins' quick mode (only the model's LLM path, a 512^3 matmul, 2 loader batches)
    parser.add_argument("--quick", action="store_true", help=argparse.SUPPRESS)
