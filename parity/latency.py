"""`parity bench --latency`: both twins' deployment latency (pmbench.latency) in one command.

Each twin runs as a child process, `python -m pmjax.cli bench --latency ...` then
`python -m pmtorch.cli bench --latency ...`, never both at once; each times the batch-1 stream
step of --config and of its RealMotion counterpart (--latency-baseline, default
parity.bench.counterpart) on every runtime it has, interleaved. The merged report:
{"twins": {twin: its report}, "table": {preset: {runtime: {"p50_ms", "p99_ms"}}},
"ort_speedup_p50": {preset: torch_eager / onnxruntime}, "online_overhead": {preset: {twin:
fraction}}, "errors": {twin: message}}.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

from parity.bench import BenchError, child_argv, counterpart, run_twin

__all__ = ["run_latency", "format_latency_table"]


def run_latency(config: str, sets=(), steps: int = 20, twins=("jax", "torch"),
                baseline: str | None = None, baseline_sets=(), quick: bool = False,
                timeout: float | None = None) -> dict:
    """Runs each twin's `bench --latency` child and merges the reports (module doc)."""
    from pmcore.config import load_config

    if baseline is None:
        baseline, baseline_sets = counterpart(load_config(config, list(sets)))
        baseline = baseline or config
    merged = {"config": config, "baseline": baseline, "twins": {}, "errors": {}}
    with tempfile.TemporaryDirectory(prefix="pm_latency_") as tmp:
        for twin in twins:
            path = Path(tmp) / f"{twin}.json"
            argv = child_argv(twin, config, sets, 1, steps, None, quick, path,
                              (baseline, list(baseline_sets))) + ["--latency"]
            try:
                merged["twins"][twin] = run_twin(argv, path, timeout)
            except BenchError as e:
                merged["errors"][twin] = str(e)
    table, speed, online = {}, {}, {}
    for twin, rep in merged["twins"].items():
        for preset, r in rep["stream_latency"].items():
            for name, v in r.items():
                if isinstance(v, dict) and "p50_ms" in v:
                    table.setdefault(preset, {})[name] = {"p50_ms": v["p50_ms"],
                                                          "p99_ms": v["p99_ms"]}
            if "ort_speedup_p50" in r:
                speed[preset] = r["ort_speedup_p50"]
            if "online" in r:
                online.setdefault(preset, {})[twin] = r["online"]["overhead_fraction"]
            if "error" in r:
                merged["errors"][f"{twin}/{preset}"] = r["error"]
    merged.update(table=table, ort_speedup_p50=speed, online_overhead=online)
    return merged


def format_latency_table(m: dict) -> str:
    """The merged report as a table: preset, runtime, p50 and p99 ms."""
    lines = [f"{'preset':16s}{'runtime':32s}{'p50 ms':>10s}{'p99 ms':>10s}"]
    for preset, rows in m["table"].items():
        for name, v in rows.items():
            lines.append(f"{preset:16s}{name:32s}{v['p50_ms']:10.2f}{v['p99_ms']:10.2f}")
        if preset in m["ort_speedup_p50"]:
            lines.append(f"{preset:16s}{'ORT over eager (p50)':32s}"
                         f"{m['ort_speedup_p50'][preset]:9.3g}x")
        for twin, f in m["online_overhead"].get(preset, {}).items():
            lines.append(f"{preset:16s}{'online overhead, ' + twin:32s}{100 * f:9.1f}%")
    for twin, err in m["errors"].items():
        lines.append(f"ERROR {twin}: {err.splitlines()[0]}")
    return "\n".join(lines)
