"""Timing: warm-up calls then the median (and the 99th percentile), A/B pairs interleaved in one
process, peak RSS, a budgeted matmul size and NumPy's matmul rate."""

from __future__ import annotations

import resource
import statistics
import time
from typing import Callable

import numpy as np

__all__ = ["time_calls", "percentile", "paired_latency", "latency_ms", "peak_rss_mb",
           "MATMUL_BUDGET_S", "fit_matmul_size", "numpy_matmul_gflops"]


def time_calls(fn: Callable[[], object], repeat: int, warmup: int = 2) -> dict:
    """Calls fn `warmup` times untimed, then `repeat` times; fn must block until done.

    Returns {"median_s", "min_s", "times_s"} (wall clock, time.perf_counter).
    """
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(max(1, repeat)):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return {"median_s": statistics.median(times), "min_s": min(times), "times_s": times}


def percentile(times, q: float) -> float:
    """The q-th percentile (0-100) of `times`, nearest rank (no interpolation: with 50 calls the
    99th percentile is the largest but none)."""
    s = sorted(times)
    return s[min(len(s) - 1, max(0, int(round(q / 100 * (len(s) - 1)))))]


def paired_latency(a: tuple[Callable, Callable], b: tuple[Callable, Callable], repeat: int,
                   warmup: int = 2, clock: Callable[[], float] = time.perf_counter) -> dict:
    """A model's (clip, stream step) and its counterpart's, timed interleaved in one process.

    Every call blocks until done. For each of the clip and the stream step: `warmup` untimed
    calls of each, then `repeat` pairs in the order A B, B A, A B, ... (no side always first),
    so that both see the same phase of a noisy machine. Returns the medians of each side and the
    median of the per-pair ratios A / B: {"infer_ms_p50", "baseline_infer_ms_p50",
    "latency_ratio_p50", "stream_step_ms_p50", "baseline_stream_step_ms_p50",
    "stream_latency_ratio_p50", "pairs"}.
    """
    pairs = max(1, repeat)
    out = {"pairs": pairs}
    for i, (name, ratio) in enumerate((("infer_ms_p50", "latency_ratio_p50"),
                                       ("stream_step_ms_p50", "stream_latency_ratio_p50"))):
        fa, fb = a[i], b[i]
        for _ in range(warmup):
            fa()
            fb()
        ta, tb = [], []
        for k in range(pairs):
            for f, acc in (((fa, ta), (fb, tb)) if k % 2 == 0 else ((fb, tb), (fa, ta))):
                t0 = clock()
                f()
                acc.append(clock() - t0)
        out[name] = statistics.median(ta) * 1e3
        out[f"baseline_{name}"] = statistics.median(tb) * 1e3
        out[ratio] = statistics.median(x / y for x, y in zip(ta, tb))
    return out

def latency_ms(fns: tuple[Callable, Callable], repeat: int) -> tuple[float, float]:
    """(clip ms, stream step ms): the medians of a twin's `_latency_fns` pair, timed apart."""
    return (time_calls(fns[0], repeat)["median_s"] * 1e3,
            time_calls(fns[1], repeat)["median_s"] * 1e3)

def peak_rss_mb() -> float:
    """Peak resident set size of this process so far (MiB; Linux reports ru_maxrss in KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0

# Seconds the timed calls of one matmul reading may take: on a CPU without native bfloat16
# torch.mm in bfloat16 runs at ~1 GFLOP/s (AMD EPYC Zen 3, AVX2 only), and
# 13 calls of 2048^3 would have taken minutes.
MATMUL_BUDGET_S = 20.0

def fit_matmul_size(n: int, seconds: Callable[[int], float], calls: int,
                    budget_s: float = MATMUL_BUDGET_S, smallest: int = 256) -> int:
    """The largest of n, n/2, n/4, ... (not below `smallest`) whose `calls` (n, n) products are
    expected to fit in `budget_s`, judged from `seconds(smallest)` (one product, after one
    untimed call) and cubic growth. On any machine with fast kernels this is n itself."""
    seconds(smallest)
    per = seconds(smallest)
    while n > smallest and calls * per * (n / smallest) ** 3 > budget_s:
        n //= 2
    return max(n, smallest)

def numpy_matmul_gflops(n: int = 2048, repeat: int = 5) -> float:
    """fp32 (n, n) @ (n, n) with NumPy's BLAS: GFLOP/s of the median call."""
    rng = np.random.default_rng(0)
    a = rng.random((n, n), dtype=np.float32)
    b = rng.random((n, n), dtype=np.float32)
    t = time_calls(lambda: a @ b, repeat, warmup=2)["median_s"]
    return 2.0 * n ** 3 / t / 1e9
