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
import time

from pmcore.config import Config, list_presets, load_config

__all__ = ["CI_MODEL", "CI_LLM", "ci_width", "resolve_names", "Summary", "check_one",
           "worst_by_kind", "summary_line", "WIDTHS"]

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
    from parity import check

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
