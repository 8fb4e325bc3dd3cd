"""Preprocessing benchmark: ingest time per scenario, single process, vs the upstream extractor.

What is timed is `ingest_scenario(path)` (parquet read, map load, track arrays, centrelines), the
same work as upstream `Av2Extractor.process` (ANCHORS.md "Preprocessing"); writing the `.npz` is
timed apart. Each scenario: one warm-up, then the median of `repeats` calls.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

from pmcore.config import DataConfig
from pmcore.ingest import ScenarioError, ingest_scenario
from pmcore.preprocess import find_scenarios, save_npz

__all__ = ["UPSTREAM_EXTRACTOR_MS", "bench_preprocess", "default_samples_dir", "format_bench"]

# ANCHORS.md "Preprocessing": upstream Av2Extractor.process, median of 5, ms (same CPU kind).
UPSTREAM_EXTRACTOR_MS = {
    "00a0ec58-1fb9-4a2b-bfd7-f4e5da7a9eff": 154.0,
    "0a0a2bb7-c4f4-44cd-958a-9ee15cb34aca": 86.0,
    "0a0af725-fbc3-41de-b969-3be718f694e2": 77.0,
    "0a1e6f0a-1817-4a98-b02e-db8c9327d151": 121.0,
}


def default_samples_dir() -> Path:
    """`../shared/data/av2_samples` next to the repository root."""
    return Path(__file__).resolve().parents[2] / "shared" / "data" / "av2_samples"


def _time(fn, repeats: int) -> float:
    fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(ts)


def _bench_dir(raw: Path, cfg: DataConfig, repeats: int, tmp: Path) -> dict:
    rows, failed = [], []
    for parquet in find_scenarios(raw):
        sid = parquet.stem.rsplit("_", 1)[-1]
        try:
            d, _ = ingest_scenario(parquet, cfg=cfg)
        except ScenarioError as e:
            failed.append({"id": sid, "reason": e.reason})
            continue
        ms = _time(lambda: ingest_scenario(parquet, cfg=cfg), repeats)
        write_ms = _time(lambda: save_npz(tmp / f"{sid}.npz", d), repeats)
        row = {"id": sid, "actors": int(len(d["agent_ids"])), "lanes": int(len(d["lane_attr"])),
               "ingest_ms": round(ms, 2), "write_ms": round(write_ms, 2)}
        if sid in UPSTREAM_EXTRACTOR_MS:
            row["upstream_ms"] = UPSTREAM_EXTRACTOR_MS[sid]
            row["speedup"] = round(UPSTREAM_EXTRACTOR_MS[sid] / ms, 2)
        rows.append(row)
    if not rows:
        return {"scenarios": 0, "rows": [], "failed": failed}
    mean = statistics.fmean(r["ingest_ms"] for r in rows)
    out = {"scenarios": len(rows), "ms_per_scenario": round(mean, 2),
           "scenarios_per_s": round(1e3 / mean, 1),
           "write_ms_per_scenario": round(statistics.fmean(r["write_ms"] for r in rows), 2),
           "rows": rows, "failed": failed}
    up = [r for r in rows if "upstream_ms" in r]
    if up:
        up_mean = statistics.fmean(r["upstream_ms"] for r in up)
        ours = statistics.fmean(r["ingest_ms"] for r in up)
        out["upstream_ms_per_scenario"] = round(up_mean, 2)
        out["speedup_vs_upstream"] = round(up_mean / ours, 2)
    return out


def bench_preprocess(raw: str | Path | None = None, synthetic: int = 0, repeats: int = 5,
                     cfg: DataConfig | None = None, seed: int = 0) -> dict:
    """{"real": ..., "synthetic": ...} timing dicts (see module doc); absent parts are None."""
    from pmcore.synthetic import write_synthetic

    cfg = cfg or DataConfig()
    raw = Path(raw) if raw is not None else default_samples_dir()
    result = {"real": None, "synthetic": None, "repeats": repeats, "raw": str(raw)}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        if raw.is_dir():
            result["real"] = _bench_dir(raw, cfg, repeats, tmp)
        if synthetic > 0:
            t0 = time.perf_counter()
            write_synthetic(tmp / "syn", synthetic, seed=seed)
            gen = time.perf_counter() - t0
            result["synthetic"] = _bench_dir(tmp / "syn", cfg, max(1, repeats // 2), tmp)
            result["synthetic"]["generate_ms_per_scenario"] = round(1e3 * gen / synthetic, 2)
    return result


def format_bench(res: dict) -> str:
    """A few human-readable lines of a bench_preprocess result."""
    lines = []
    for part in ("real", "synthetic"):
        r = res.get(part)
        if not r or not r.get("scenarios"):
            where = f" under {res['raw']}" if part == "real" else ""
            lines.append(f"{part}: no scenarios{where}")
            continue
        lines.append(f"{part}: {r['scenarios']} scenarios, {r['ms_per_scenario']:.1f} ms/scenario, "
                     f"{r['scenarios_per_s']:.1f} scenarios/s (ingest, 1 process); "
                     f"npz write {r['write_ms_per_scenario']:.1f} ms")
        if part == "real":
            for row in r["rows"]:
                up = (f"  upstream {row['upstream_ms']:.0f} ms  x{row['speedup']:.1f}"
                      if "upstream_ms" in row else "")
                lines.append(f"  {row['id'][:8]}  A={row['actors']:3d} L={row['lanes']:3d}  "
                             f"{row['ingest_ms']:6.1f} ms{up}")
            if "speedup_vs_upstream" in r:
                lines.append(f"  upstream Av2Extractor (ANCHORS.md): "
                             f"{r['upstream_ms_per_scenario']:.1f} ms/scenario -> "
                             f"speed-up x{r['speedup_vs_upstream']:.1f}")
        for f in r.get("failed", []):
            lines.append(f"  skipped {f['id']}: {f['reason']}")
        if part == "synthetic":
            lines.append(f"  generation {r['generate_ms_per_scenario']:.1f} ms/scenario")
    return "\n".join(lines)
