"""What `pmjax bench` and `pmtorch bench` share: the report's keys, the CLI runner, the run's
metadata (which CPU, what load), the paired PanguMotion / RealMotion latency.

Report keys (BENCH_KEYS, both twins): train_samples_per_s (B / median train step),
infer_ms_p50 (batch-1 three-frame clip), stream_step_ms_p50 (batch-1 one sub-scene with
memory), compile_s (pmjax: first train step minus the median; pmtorch: 0), peak_rss_mb,
llm_gflops_per_s (the frozen block's analytic FLOPs / time), matmul_gflops_per_s (the
framework's fp32 2048^3 matmul), tokens_padded_fraction, loader_samples_per_s.
With --latency the report is the deployment latency instead (pmbench.latency.LATENCY_KEYS).
"""

from __future__ import annotations

import os
import time
from pathlib import Path

from pmcore.config import Config

from .batches import tokens_padded_fraction
from .cpu import cpu_info
from .timing import paired_latency, peak_rss_mb

__all__ = ["BENCH_KEYS", "bench_config", "paired_against", "uses_fast_llm", "run_metadata",
           "latency_metadata", "twin_report", "each_config", "format_latency", "bench_cli",
           "write_json_report"]

# Every key a bench report holds (pmjax and pmtorch alike).
BENCH_KEYS = ("train_samples_per_s", "infer_ms_p50", "stream_step_ms_p50", "compile_s",
              "peak_rss_mb", "llm_gflops_per_s", "matmul_gflops_per_s", "tokens_padded_fraction",
              "loader_samples_per_s")

def bench_config(cfg: Config) -> Config:
    """cfg with random frozen weights allowed when no weights file is named (benchmarks only)."""
    import dataclasses

    if cfg.llm.enabled and not cfg.llm.weights:
        cfg = cfg.replace(llm=dataclasses.replace(cfg.llm, weights="random", allow_random=True))
    return cfg

def paired_against(model, base_cfg: Config, arrays: dict, repeat: int, build_model,
                   latency_fns) -> dict:
    """`paired_latency` of `model` against a model that a twin's `build_model` makes from
    `base_cfg` (seed 0), both through the twin's `latency_fns(model, arrays)`."""
    base = build_model(bench_config(base_cfg), seed=0)
    out = paired_latency(latency_fns(model, arrays), latency_fns(base, arrays), repeat)
    return {"config": base_cfg.name, **out}


def uses_fast_llm(cfg: Config) -> bool:
    """Whether a twin model built from `cfg` runs its frozen block packed (the fast LLM path:
    llm.pack_tokens under model.fast), so that the bench times that path."""
    return bool(cfg.llm.enabled and cfg.llm.pack_tokens and getattr(cfg.model, "fast", True))


def run_metadata(cfg: Config, batch: int, steps: int, source: str, arrays: dict,
                 load_start: float, t_start: float) -> dict:
    """The report keys both twins' benches share: what ran, on which padded shape, on which CPU
    (pmbench.cpu.cpu_info: its figures compare with another run's only on the same kind of CPU),
    under which machine load, and for how long (wall clock since `t_start`)."""
    meta = {
        "config": cfg.name, "llm_kind": cfg.llm.kind, "compute_dtype": cfg.llm.compute_dtype,
        "pack_tokens": cfg.llm.pack_tokens, "pack_encoders": cfg.model.pack_encoders,
        "batch": batch, "steps": steps, "source": source,
        "shape_GBNM": list(arrays["x_key_valid"].shape) + [arrays["lane_key_valid"].shape[-1]],
        "loadavg_1m_start": load_start, "loadavg_1m_end": os.getloadavg()[0],
        "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(t_start)),
        "wall_s": time.time() - t_start,
        "cpu": cpu_info(),
    }
    if not cfg.llm.enabled:
        meta["llm_note"] = "llm.kind = none: no LLM block"
    return meta

def twin_report(cfg: Config, *, batch: int, steps: int, source: str, batch_np: dict,
                load_start: float, t_start: float, train: dict, infer_ms: float,
                stream_ms: float, llm: dict, llm_way: str, loader: dict, matmul: dict,
                framework: str, paired: dict | None = None, extra: dict | None = None,
                own_loader: dict | None = None) -> dict:
    """The bench report of either twin (BENCH_KEYS first), from the parts the twin measured.

    train: {"median_s", "compile_s"} of the train step; infer_ms / stream_ms: the batch-1
    latencies; llm: the LLM block bench ({way: {"gflops_per_s", "useful_gflops_per_s"}}),
    `llm_way` the path the model uses; loader: pmbench.batches.loader_throughput's result;
    own_loader: the report's "loader", pmbench.loader.twin_loader's (the twin's own loader);
    matmul: {"n", "gflops_per_s", "bf16_n", "bf16_gflops_per_s"}; framework: "jax x.y" /
    "torch x.y"; extra: the twin's own keys (after the shared ones, before the run metadata
    of `run_metadata`); paired: the report's "paired_latency" when a baseline was timed.
    """
    chosen = llm.get(llm_way, {})
    report = {
        "train_samples_per_s": batch / train["median_s"],
        "train_step_ms_p50": train["median_s"] * 1e3,
        "infer_ms_p50": infer_ms,
        "stream_step_ms_p50": stream_ms,
        "compile_s": train["compile_s"],
        "peak_rss_mb": peak_rss_mb(),
        "llm_gflops_per_s": chosen.get("gflops_per_s"),
        "llm_useful_gflops_per_s": chosen.get("useful_gflops_per_s"),
        "llm_block": llm,
        "matmul_gflops_per_s": matmul["gflops_per_s"],
        "matmul_bf16_gflops_per_s": matmul["bf16_gflops_per_s"],
        "matmul_n": matmul["n"], "matmul_bf16_n": matmul["bf16_n"],
        "tokens_padded_fraction": tokens_padded_fraction(batch_np),
        "loader_samples_per_s": loader["samples_per_s"],
        "loader_shapes": loader["shapes"],
        **({"loader": own_loader} if own_loader is not None else {}),
        "framework": framework,
        **(extra or {}),
        **run_metadata(cfg, batch, steps, source, batch_np, load_start, t_start),
    }
    if paired is not None:
        report["paired_latency"] = paired
    return report


def latency_metadata(cfg: Config, load_start: float, t_start: float) -> dict:
    """The metadata of a `--latency` report: the config, CPU, machine load, wall clock."""
    return {"config": cfg.name, "latency_sample": "00a0ec58 (B = 1, second sub-scene, memory "
            "of the first)", "loadavg_1m_start": load_start, "loadavg_1m_end": os.getloadavg()[0],
            "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(t_start)),
            "wall_s": time.time() - t_start, "cpu": cpu_info()}


def each_config(cfgs, run) -> dict:
    """{config name: report} of `run(cfg, first)` for each config, merged; a config whose run
    raises gets {"error": "..."} and the others' figures are kept."""
    out = {}
    for i, c in enumerate(cfgs):
        try:
            out.update(run(c, i == 0))
        except Exception as e:   # noqa: BLE001 (a bench reports what failed and goes on)
            out[c.name] = {"error": f"{type(e).__name__}: {e}"[:500]}
    return out


def format_latency(report: dict) -> list[str]:
    """One line per preset and runtime of a `--latency` report (p50, p99 ms)."""
    lines = []
    for preset, rep in report["stream_latency"].items():
        for name, v in rep.items():
            if isinstance(v, dict) and "p50_ms" in v:
                lines.append(f"{preset:14s} {name:30s} p50 {v['p50_ms']:8.2f} ms  "
                             f"p99 {v['p99_ms']:8.2f} ms")
        if "ort_speedup_p50" in rep:
            lines.append(f"{preset:14s} {'ORT speed-up over eager (p50)':30s} "
                         f"{rep['ort_speedup_p50']:.3g}x")
        if "error" in rep:
            lines.append(f"{preset:14s} error: {rep['error']}")
        o = rep.get("online")
        if o is None:
            continue
        lines.append(f"{preset:14s} {'online overhead':30s} build {o['build_ms_p50']:.2f} ms, "
                     f"forecast {o['forecast_ms_p50']:.2f} ms around a {o['model_ms_p50']:.2f} "
                     f"ms model step: {100 * o['overhead_fraction']:.1f} %")
    return lines


def bench_cli(args, run_bench) -> int:
    """Runs a twin's run_bench from parsed add_bench_arguments flags; prints a summary, writes
    --json. Returns the exit status (2 with the reason on stderr for a missing input)."""
    import dataclasses
    import sys

    from pmcore.config import load_config

    cfg = load_config(args.config, args.set)
    extra = {"quick": True} if getattr(args, "quick", False) else {}
    if getattr(args, "threads", 0):
        extra["threads"] = args.threads
    if getattr(args, "latency", False):
        extra["latency"] = True
    elif getattr(args, "device", None):
        extra["device"] = args.device      # pmtorch: where the model's timings run
    if getattr(args, "latency_baseline", None):
        base = load_config(args.latency_baseline, args.latency_baseline_set)
        if base.data != cfg.data:
            diff = [f.name for f in dataclasses.fields(cfg.data)
                    if getattr(cfg.data, f.name) != getattr(base.data, f.name)]
            print(f"bench: error: --latency-baseline {args.latency_baseline}: data.{', data.'.join(diff)} "
                  f"differ from --config {args.config}'s; both clips must read the same scenes",
                  file=sys.stderr)
            return 2
        extra["latency_baseline"] = base
    try:
        report = run_bench(cfg, batch=args.batch, steps=args.steps, data=args.data,
                           synthetic=args.synthetic, **extra)
    except FileNotFoundError as e:
        print(f"bench: error: {e} (pass --data DIR or --synthetic N)", file=sys.stderr)
        return 2
    if "stream_latency" in report:
        print("\n".join(format_latency(report)))
        write_json_report(report, args.json)
        return 0
    for k in BENCH_KEYS:
        v = report.get(k)
        print(f"{k:24s} {v:.4g}" if isinstance(v, float) else f"{k:24s} {v}")
    paired = report.get("paired_latency")
    if paired:
        print(f"paired with {paired['config']}: clip {paired['infer_ms_p50']:.1f} vs "
              f"{paired['baseline_infer_ms_p50']:.1f} ms (ratio {paired['latency_ratio_p50']:.3g}), "
              f"stream step {paired['stream_step_ms_p50']:.1f} vs "
              f"{paired['baseline_stream_step_ms_p50']:.1f} ms "
              f"(ratio {paired['stream_latency_ratio_p50']:.3g}), {paired['pairs']} pairs")
    write_json_report(report, args.json)
    return 0

def write_json_report(report: dict, where) -> None:
    """--json: None (nothing), "-" (stdout) or a file path (parents created)."""
    import json

    if where is None:
        return
    text = json.dumps(report, indent=1, default=str)
    if where == "-":
        print(text)
    else:
        Path(where).parent.mkdir(parents=True, exist_ok=True)
        Path(where).write_text(text + "\n")
