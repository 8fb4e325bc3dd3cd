"""`pmcore`: data tools.

    pmcore synth --out DIR --scenes N --seed S [--split train]
    pmcore preprocess --raw DIR --out DIR [--workers N] [--config FILE] [--split SPLIT]
    pmcore bench preprocess [--raw DIR] [--synthetic N] [--json FILE]
    pmcore bench loader --data DIR [--workers W] [--batch B] [--json FILE]

New subcommands: add a `_add_<name>(sub)` parser builder and a handler to COMMANDS. Errors
are one line on stderr with exit status 2 (pmcore.errors; --debug or PM_DEBUG=1 for the
traceback).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from pmcore.envhelp import environment_help
from pmcore.errors import DataError, add_debug_flag, cli_main, positive_int

__all__ = ["main", "build_parser", "COMMANDS"]


def _data_config(config: str | None, overrides: list[str]):
    from pmcore.config import DataConfig, load_config

    if config is None and not overrides:
        return DataConfig()
    return load_config(config or "pangumotion", overrides).data


def _synth(args) -> int:
    from pmcore.synthetic import write_synthetic

    paths = write_synthetic(args.out, args.scenes, seed=args.seed, split=args.split)
    print(f"wrote {len(paths)} synthetic scenarios to {Path(args.out) / args.split}")
    return 0


def _preprocess(args) -> int:
    from pmcore.preprocess import preprocess

    if not Path(args.raw).is_dir():
        raise DataError(f"--raw {args.raw}: no such directory (the unpacked AV2 tree)")
    cfg = _data_config(args.config, args.set)
    s = preprocess(args.raw, args.out, workers=args.workers, cfg=cfg,
                   progress=not args.quiet, split=args.split)
    print(f"preprocess {args.raw} -> {args.out}: {len(s.done)} done, {len(s.skipped)} skipped, "
          f"{len(s.failed)} failed ({s.seconds:.1f} s)")
    for sid, rep in sorted(s.repairs.items()):
        print(f"  repaired {sid}: " + ", ".join(f"{k}={v}" for k, v in rep.items()))
    for f in s.failed:
        print(f"  FAILED {f['id']}: {f['reason']}")
    if s.total == 0:
        raise DataError(f"--raw {args.raw}: no scenario_*.parquet files under it (the AV2 "
                        "layout is <raw>/<split>/<id>/scenario_<id>.parquet)")
    if not (s.done or s.skipped):
        raise DataError(f"--raw {args.raw}: every one of the {len(s.failed)} scenarios failed "
                        "(reasons above)")
    return 0


def _bench(args) -> int:
    if args.what == "loader":
        from pmbench.loader import run_loader_bench
        return run_loader_bench(args)
    from pmbench.preprocess import bench_preprocess, format_bench

    res = bench_preprocess(args.raw, synthetic=args.synthetic, repeats=args.repeats,
                           cfg=_data_config(args.config, []))
    print(format_bench(res))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(res, indent=1))
        print(f"wrote {args.json}")
    return 0 if (res["real"] or res["synthetic"]) else 2


COMMANDS = {"synth": _synth, "preprocess": _preprocess, "bench": _bench}


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="pmcore", description=__doc__.split("\n")[0],
                                 epilog=__doc__.split("\n\n")[1] + "\n\n"
                                 + environment_help("PM_DEBUG"),
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    add_debug_flag(ap)
    sub = ap.add_subparsers(dest="cmd", required=True)

    p = sub.add_parser("synth", help="write synthetic AV2 scenarios (parquet + map JSON)",
                       description="Writes <out>/<split>/<id>/scenario_<id>.parquet and "
                                   "log_map_archive_<id>.json, deterministic in --seed.")
    p.add_argument("--out", type=Path, required=True, help="root directory of the raw tree")
    p.add_argument("--scenes", type=positive_int, required=True, help="number of scenarios")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--split", choices=("train", "val", "test"), default="train",
                   help="split folder; test writes the 50 observed steps only (default train)")

    p = sub.add_parser("preprocess", help="raw AV2 tree -> one .npz per scenario + index.json",
                       description="Finds **/scenario_*.parquet under --raw and writes "
                                   "<out>/<split>/<id>.npz, index.json and failures.json. "
                                   "Finished scenarios are skipped on a re-run. Exit code 0 "
                                   "(also with failures), 2 when nothing could be processed.")
    p.add_argument("--raw", type=Path, required=True, help="raw AV2 directory")
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument("--workers", type=positive_int, default=1,
                   help="worker processes (default 1)")
    p.add_argument("--config", default=None,
                   help="preset name or TOML file whose [data] section is used "
                        "(default: DataConfig defaults)")
    p.add_argument("--set", action="append", default=[], metavar="data.key=value",
                   help="config override, repeatable")
    p.add_argument("--split", choices=("train", "val", "test"), default=None,
                   help="split for scenarios outside a <split>/<id>/ layout (default: train "
                        "when future steps exist, else test)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")

    b = sub.add_parser("bench", help="benchmarks").add_subparsers(dest="what", required=True)
    p = b.add_parser("preprocess", help="ingest time per scenario vs the upstream extractor",
                     description="Single-process ingest time (ms/scenario, scenarios/s) on the "
                                 "real samples and on N synthetic scenes, compared with the "
                                 "upstream Av2Extractor figures of ANCHORS.md.")
    p.add_argument("--raw", type=Path, default=None,
                   help="raw AV2 directory (default ../shared/data/av2_samples)")
    p.add_argument("--synthetic", type=int, default=0, metavar="N",
                   help="also time N synthetic scenes (default 0)")
    p.add_argument("--repeats", type=int, default=5, help="timed calls per scenario (default 5)")
    p.add_argument("--config", default=None, help="preset name or TOML file ([data] used)")
    p.add_argument("--json", type=Path, default=None, help="write the results as JSON")
    from pmbench.loader import add_loader_parser
    add_loader_parser(b)
    return ap


def main(argv: list[str] | None = None) -> int:
    """The CLI; every error is one line on stderr with exit status 2 (pmcore.errors)."""
    return cli_main("pmcore", _main, argv)


def _main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    return COMMANDS[args.cmd](args)


if __name__ == "__main__":
    sys.exit(main())
