"""Deployment latency (`pmjax bench --latency`, `pmtorch bench --latency`): the batch-1 stream
step of each preset, every runtime of a twin timed interleaved in one process, p50 and p99, and
the online path's own cost (OnlineScene.frame + Forecaster.forecast) against the model's step.

The input is the anchor sample 00a0ec58 (ANCHORS.md's B = 1 latency sample) at B = 1: the
step is its second sub-scene with the memory of its first (what a vehicle runs every 1 s once
a stream has started). Method: `warmup` untimed calls of each runtime, then `repeat` rounds in
which every runtime is called once, the order rotating from round to round (no runtime always
first), so that all see the same phases of a noisy machine.

Report keys (`LATENCY_KEYS`), per preset under "stream_latency"[preset]:
    <runtime>: {"p50_ms", "p99_ms", "mean_ms", "calls"}; runtime torch_eager, onnxruntime
        (the chosen SessionOptions), onnxruntime_<variant> (the options tried, see
        pmtorch.bench.ORT_VARIANTS), jax_jit;
    ort_speedup_p50: torch_eager p50 / onnxruntime p50 (pmtorch; goal GOAL_ORT_OVER_EAGER for
        pangumotion);
    online: {"build_ms_p50" (OnlineScene.frame), "forecast_ms_p50" (Forecaster.forecast: the
        model step, its outputs to the host, to global coordinates), "model_ms_p50" (the
        model step inside it), "overhead_fraction" ((build + forecast - model) / model; goal
        under GOAL_ONLINE_OVERHEAD)}.
"""

from __future__ import annotations

import statistics
import time
from typing import Callable

import numpy as np

from .batches import ANCHOR_IDS, SHARED_SAMPLES, anchor_samples
from .timing import percentile

__all__ = ["LATENCY_KEYS", "LATENCY_SAMPLE", "stream_frames", "interleaved", "summarize",
           "online_overhead"]

LATENCY_KEYS = ("p50_ms", "p99_ms", "mean_ms", "calls")
LATENCY_SAMPLE = ANCHOR_IDS[0][0]   # 00a0ec58 (val), ANCHORS.md's batch-1 sample


def stream_frames(cfg, root=None) -> list[dict]:
    """The latency sample's sub-scenes at B = 1 as NumPy frames (pmcore.contract.frame of the
    collated batch: every frame padded to the clip's N and M buckets)."""
    from pmcore.batching import collate
    from pmcore.contract import frame, model_arrays

    data = getattr(cfg, "data", cfg)
    arrays = model_arrays(collate([anchor_samples(data, root)[0]], data))
    return [frame(arrays, g) for g in range(arrays["x_key_valid"].shape[0])]


def summarize(times_s) -> dict:
    """{"p50_ms", "p99_ms", "mean_ms", "calls"} of call times in seconds."""
    ms = [t * 1e3 for t in times_s]
    return {"p50_ms": statistics.median(ms), "p99_ms": percentile(ms, 99),
            "mean_ms": statistics.fmean(ms), "calls": len(ms)}


def interleaved(fns: dict[str, Callable[[], object]], repeat: int, warmup: int = 3,
                clock: Callable[[], float] = time.perf_counter) -> dict:
    """Times every blocking callable of `fns` in rotating order (module doc): {name:
    summarize(its times)}."""
    names = list(fns)
    for _ in range(warmup):
        for n in names:
            fns[n]()
    times = {n: [] for n in names}
    for r in range(max(1, repeat)):
        k = r % len(names)
        for n in names[k:] + names[:k]:
            t0 = clock()
            fns[n]()
            times[n].append(clock() - t0)
    return {n: summarize(t) for n, t in times.items()}


def online_overhead(cfg, make_forecaster: Callable[[], object], repeat: int,
                    root=None) -> dict:
    """The online path's cost around the model: the latency sample replayed through
    pmcore.online.OnlineScene (padded to its largest frame) and a twin's Forecaster; each round
    resets the forecaster, forecasts the first sub-scene untimed and times the frame building
    and the forecast of the second (a stream step with memory). Keys: module doc, "online"."""
    from pmcore.online import OnlineScene
    from pmcore.replay import read_observations

    data = getattr(cfg, "data", cfg)
    folder = (SHARED_SAMPLES if root is None else root) / LATENCY_SAMPLE
    obs, step, meta = read_observations(folder, data.step_seconds)
    scene = OnlineScene(data, meta["map"])
    ends = [s - 1 for s in data.split_points[:2]]
    rows = {e: obs.select(np.flatnonzero(step <= e)) for e in ends}
    focal = meta["focal_track_id"]
    for e in ends:   # one padded shape for both frames (a jitted twin compiles it once)
        a = scene.frame(rows[e], e * data.step_seconds, focal).arrays
        scene.min_agents = max(scene.min_agents, a["x_valid"].shape[1])
        scene.min_lanes = max(scene.min_lanes, a["lane_valid"].shape[1])
    fc = make_forecaster()
    build, total, model = [], [], []
    for r in range(max(1, repeat) + 2):        # the first two rounds warm up
        fc.reset()
        fc.forecast(scene.frame(rows[ends[0]], ends[0] * data.step_seconds, focal))
        t0 = time.perf_counter()
        f = scene.frame(rows[ends[1]], ends[1] * data.step_seconds, focal)
        t1 = time.perf_counter()
        fc.forecast(f)
        t2 = time.perf_counter()
        if r >= 2:
            build.append(t1 - t0)
            total.append(t2 - t1)
            model.append(fc.last_timing["model"] / 1e3)
    b, t, m = (statistics.median(x) * 1e3 for x in (build, total, model))
    return {"build_ms_p50": b, "forecast_ms_p50": t, "model_ms_p50": m,
            "overhead_fraction": (b + t - m) / m, "rounds": len(build),
            "frame_NM": [scene.min_agents, scene.min_lanes]}
