"""`parity check` over several presets and both directions, a summary line per check.

Width: "full" runs each preset as written; "ci" shrinks only the widths to tiny's and keeps
the preset's tree (what is compiled and compared): encoder levels and depths, streams,
attention kind and biases, the LLM kind, its layer count and its query : key-value head ratio
(GQA or not), history length and frame count. CI widths: embed 32 (4 heads, agent dims 8/16/32
with 1/2/4 heads), LLM 4 query heads of 16 (hidden 64, intermediate 128). Presets of one tree at
one width (tiny, demo, pangumotion and its one-layer ablations at the CI width) share one XLA
compile of each checked program (parity.check, parity.train_parts).
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path

from parity import check
from parity.precision import FAST_COMPILE_FLAGS
from pmcore.config import Config, list_presets, load_config

__all__ = ["CI_MODEL", "CI_LLM", "ci_width", "resolve_names", "Summary", "check_one",
           "worst_by_kind", "summary_line", "WIDTHS", "main_check"]

WIDTHS = ("full", "ci")
CI_MODEL = {"embed_dim": 32, "num_heads": 4, "agent_dims": (8, 16, 32), "agent_heads": (1, 2, 4)}
CI_LLM = {"hidden_size": 64, "intermediate_size": 128, "num_heads": 4, "head_dim": 16}
KINDS = ("tap", "loss", "grad", "bn", "step", "max_pool", "grad64")


def ci_width(cfg: Config) -> Config:
    """cfg with tiny's widths and its own tree (the module docstring); widths already at or
    below them are kept."""
    m, llm = cfg.model, cfg.llm
    if m.embed_dim > CI_MODEL["embed_dim"]:
        m = dataclasses.replace(m, **CI_MODEL)
    if llm.enabled and llm.hidden_size > CI_LLM["hidden_size"]:
        ratio = llm.num_heads // llm.num_kv_heads                     # 1: MHA (LLaMA), 2: Pangu GQA
        if CI_LLM["num_heads"] % ratio:
            raise ValueError(f"{cfg.name}: llm head ratio {llm.num_heads}:{llm.num_kv_heads} "
                             f"does not fit {CI_LLM['num_heads']} query heads at the CI width")
        llm = dataclasses.replace(llm, **CI_LLM, num_kv_heads=CI_LLM["num_heads"] // ratio)
    return dataclasses.replace(cfg, model=m, llm=llm)


def resolve_names(items) -> list[str]:
    """Preset names or TOML paths; "all" is every preset in configs/ (sorted), commas split."""
    out = []
    for it in items:
        for name in str(it).split(","):
            name = name.strip()
            if name == "all":
                out += [p for p in list_presets() if p not in out]
            elif name and name not in out:
                out.append(name)
    if not out:
        raise ValueError("--config: no preset named")
    return out


@dataclasses.dataclass
class Summary:
    """One check: preset, direction, width, verdict, worst error per row kind, wall seconds."""

    config: str
    direction: str
    width: str
    precision: str
    ok: bool
    rows: int
    failed: int
    first_failure: str | None
    worst: dict
    seconds: float


def worst_by_kind(rows) -> dict[str, float]:
    """The largest bounded error (Row.max_abs for taps and steps, Row.max_rel for the relative
    and norm-relative kinds) per kind: tap (frame*/...), loss, grad, bn, step; a float32 check
    adds max_pool (the max-pool rule's float32 gradients against float64) and grad64 (those
    gradients' float64 twins against each other)."""
    out: dict[str, float] = {}
    for r in rows:
        if r.note.startswith("skipped"):
            continue
        kind = "tap" if r.name.startswith("frame") else r.name.split("/")[0]
        if r.note.startswith("max-pool rule"):
            kind = "max_pool"               # a float32 gradient against float64, not a twin
        err = r.max_abs if r.metric == "abs" else r.max_rel
        out[kind] = max(out.get(kind, 0.0), err)
    return {k: out[k] for k in KINDS if k in out} | {k: v for k, v in out.items() if k not in KINDS}


def check_one(name: str, direction: str, width: str = "full", *, overrides=(), batch_fn=None,
              **kw) -> tuple[Summary, list]:
    """(Summary, rows) of run_check for preset `name`. batch_fn(cfg) gives the batch (default
    check.load_batch(cfg, seed=kw seed)); kw go to check.run_check."""
    if width not in WIDTHS:
        raise ValueError(f"width must be one of {WIDTHS}, got {width!r}")
    start = time.perf_counter()
    cfg = load_config(name, list(overrides))
    cfg = check.parity_config(ci_width(cfg) if width == "ci" else cfg)
    batch = (batch_fn or (lambda c: check.load_batch(c, seed=kw.get("seed", 0))))(cfg)
    rows = check.run_check(cfg, batch, direction=direction, **kw)
    bad = check.first_failure(rows)
    s = Summary(name, direction, width, kw.get("precision", check.DEFAULT_PRECISION), bad is None,
                len(rows), sum(not r.ok for r in rows),
                None if bad is None else bad.name, worst_by_kind(rows),
                time.perf_counter() - start)
    return s, rows


def summary_line(s: Summary, name_width: int = 26) -> str:
    worst = "  ".join(f"{k} {v:.1e}" for k, v in s.worst.items())
    verdict = "ok  " if s.ok else f"FAIL {s.failed} rows, first {s.first_failure};"
    return (f"{s.config:<{name_width}} {s.direction:<9} {s.width:<4} {s.precision:<7} {verdict} "
            f"{s.rows} rows  "
            f"{worst}  {s.seconds:.1f} s")


def _parse_tols(items) -> dict[str, float]:
    out = {}
    for it in items or ():
        if "=" not in it:
            raise ValueError(f"--tol {it!r}: expected tap=value")
        k, v = it.split("=", 1)
        out[k.strip()] = float(v)
    return out


def _write_json(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=1))


def _check_report(cfg_name: str, direction: str, rows: list[check.Row], width: str = "full",
            precision: str = check.DEFAULT_PRECISION) -> dict:
    bad = check.first_failure(rows)
    return {"config": cfg_name, "direction": direction, "width": width,
            "precision": precision, "ok": bad is None,
            "first_failure": None if bad is None else bad.name,
            "rows": [dataclasses.asdict(r) for r in rows]}


def main_check(args) -> int:
    """`parity check`: one preset and direction prints the table, several a line per check."""
    if getattr(args, "fast_compile", False) and not os.environ.get("XLA_FLAGS"):
        os.environ["XLA_FLAGS"] = FAST_COMPILE_FLAGS   # before JAX's first computation
    names = resolve_names(["all"] if getattr(args, "all", False) else args.config)
    directions = ["torch2jax", "jax2torch"] if args.direction == "both" else [args.direction]
    width = getattr(args, "width", "full")
    if args.weights is not None and (len(names) > 1 or directions != ["torch2jax"]):
        raise ValueError("--weights is a pmtorch checkpoint of one preset: give one --config "
                         "and --direction torch2jax")
    kw = dict(weights=args.weights, tols=_parse_tols(args.tol), seed=args.seed,
              precision=getattr(args, "precision", check.DEFAULT_PRECISION),
              train=not getattr(args, "forward_only", False), overrides=args.set,
              torch_device=getattr(args, "torch_device", "cpu"),
              batch_fn=lambda c: check.load_batch(c, args.data, args.synthetic, args.seed))
    if len(names) == 1 and len(directions) == 1:
        s, rows = check_one(names[0], directions[0], width, **kw)
        print(check.format_table(rows))
        if args.json is not None:
            _write_json(args.json, _check_report(names[0], directions[0], rows, width, kw["precision"]))
        bad = check.first_failure(rows)
        if bad is not None:
            print(f"FAILED: {s.failed} of {len(rows)} rows; first failing tap: {bad.name} "
                  f"(max abs {bad.max_abs:.3g}, tol {bad.tol:g})")
            return 1
        print(f"ok: {len(rows)} rows within tolerance ({directions[0]}, {kw['precision']})")
        return 0
    reports, n_bad = [], 0
    w = max(len(n) for n in names)
    for name in names:
        for d in directions:
            s, rows = check_one(name, d, width, **kw)
            n_bad += not s.ok
            print(summary_line(s, w), flush=True)
            reports.append(_check_report(name, d, rows, width, kw["precision"]))
    n = len(names) * len(directions)
    if args.json is not None:
        _write_json(args.json, {"ok": n_bad == 0, "checks": reports})
    print(f"{'FAILED' if n_bad else 'ok'}: {n - n_bad} of {n} checks within tolerance "
          f"({width} width, {kw['precision']})")
    return 1 if n_bad else 0
