"""`pmtorch bench`: training throughput, latency, the LLM block's achieved rate, memory.

`run_bench(cfg, batch, steps, data, synthetic) -> dict` with pmcore.bench.BENCH_KEYS and the
details below. Train batch: `data` a folder of preprocessed scenes (index.json), else
`synthetic` N synthetic scenes, else (both empty, or data == "anchor") the anchor batch of
ANCHORS.md (three labelled real samples repeated [0, 1, 2, 0, 1, 2, 0, 1]).

Method (as ANCHORS.md): 2 warm-up calls, then the median of `steps` calls; the train step is
pmtorch.train.train_step (zero_grad, clip loss over G frames, backward, clip, AdamW step).
torch runs eagerly, so compile_s is 0 (`compile_note` says so).
"""

from __future__ import annotations

import os
import time

import numpy as np
import torch

from pmcore import bench as pb
from pmcore.contract import frame, model_arrays

from .model import build_model, to_tensors
from .optim import make_optimizer
from .fast import fast_llm
from .train import DistInfo, train_step, wrap_model

__all__ = ["run_bench", "set_threads", "matmul_gflops", "matmul_size", "llm_block_bench"]


def set_threads(n: int | None = None) -> int:
    """Intra-op threads = every core of this process's CPU set (or n); returns the count."""
    n = n or len(os.sched_getaffinity(0))
    torch.set_num_threads(n)
    return n


def _product(n: int, dtype):
    g = torch.Generator().manual_seed(0)
    a = torch.randn(n, n, generator=g).to(dtype)
    b = torch.randn(n, n, generator=g).to(dtype)
    c = torch.empty(n, n, dtype=dtype)
    return lambda: torch.mm(a, b, out=c)


def matmul_size(n: int = 2048, dtype=torch.float32, repeat: int = 10) -> int:
    """n, or a smaller power-of-two fraction of it where `repeat + 3` products of n would take
    longer than pmcore.bench.MATMUL_BUDGET_S (bfloat16 on a CPU without native bfloat16)."""
    def seconds(m):
        return pb.time_calls(_product(m, dtype), 1, warmup=0)["median_s"]

    return pb.fit_matmul_size(n, seconds, repeat + 3)


def matmul_gflops(n: int = 2048, dtype=torch.float32, repeat: int = 10) -> float:
    """torch.mm(a, b, out=c) on (n, n) randn matrices, 3 warm-ups, median: GFLOP/s."""
    t = pb.time_calls(_product(n, dtype), repeat, warmup=3)["median_s"]
    return 2.0 * n ** 3 / t / 1e9


def _llm_input(cfg, frame_arrays: dict, seed: int = 0):
    """A (B, S, H) input with the frame's token validity (B, S) for the LLM block alone."""
    kv = np.concatenate([frame_arrays["x_key_valid"], frame_arrays["lane_key_valid"]], 1)
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(kv.shape + (cfg.llm.hidden_size,), generator=g)
    return x, torch.from_numpy(kv)


def llm_block_bench(model, cfg, frame_arrays: dict, repeat: int, ways=None) -> dict:
    """Times the frozen block alone (no grad) on a frame's token grid, two ways: the reference
    LLMStack on the padded grid and pmtorch.fast's packed forward (bf16 by autocast).

    Each: {"ms_p50", "gflop" (executed, analytic), "gflops_per_s", "useful_gflops_per_s"
    (FLOPs of real tokens with per-scene attention / time)}.
    """
    from .device import llm_autocast

    x, kv = _llm_input(cfg, frame_arrays)
    B, S = kv.shape
    per_scene = kv.sum(1).long()
    T = int(per_scene.sum())
    useful = pb.llm_flops(cfg.llm, T, int((per_scene ** 2).sum()))
    stack = model.llm

    def base():  # LLMStack's own forward (layers, then the unit norm), whatever pack_tokens says
        with llm_autocast("cpu", cfg.llm.compute_dtype):
            h = x
            for layer in stack.layers:
                h = layer(h, kv_valid=kv)
            stack.norm(h)

    def packed():
        with llm_autocast("cpu", cfg.llm.compute_dtype):
            fast_llm(stack, x, kv)

    ways_wanted = ways
    ways = {"model": (base, pb.llm_flops(cfg.llm, B * S, B * S * S)),
            "fast_packed": (packed, pb.llm_flops(cfg.llm, T, B * S * S))}  # attention on the grid
    out = {}
    with torch.no_grad():
        for name, (fn, flops) in ways.items():
            if ways_wanted is not None and name not in ways_wanted:
                continue
            t = pb.time_calls(fn, repeat, warmup=2)["median_s"]
            out[name] = {"ms_p50": t * 1e3, "gflop": flops / 1e9, "gflops_per_s": flops / t / 1e9,
                         "useful_gflops_per_s": useful / t / 1e9}
    return out


def _use_fast_llm(model, cfg) -> bool:
    """Whether the model runs pmtorch.fast's packed block (model.fast and llm.pack_tokens)."""
    return bool(cfg.llm.enabled and cfg.model.fast and cfg.llm.pack_tokens)


def _latency_fns(model, arrays: dict):
    """(three-frame clip, one sub-scene with memory) callables at batch `arrays`, eval, no grad."""
    G = arrays["x_key_valid"].shape[0]
    frames = [to_tensors(frame(arrays, g)) for g in range(G)]
    model.eval()

    @torch.no_grad()
    def clip():
        memory = None
        for i, f in enumerate(frames):
            _, memory = model(f, memory, need_memory=i < len(frames) - 1)

    with torch.no_grad():
        _, memory = model(frames[0], None)
    g = min(1, G - 1)

    @torch.no_grad()
    def step():
        model(frames[g], memory)

    return clip, step


def _latency(model, arrays: dict, repeat: int) -> tuple[float, float]:
    """(three-frame clip ms, one sub-scene with memory ms), eval, no grad, medians."""
    return pb.latency_ms(_latency_fns(model, arrays), repeat)


def paired_latency(model, base_cfg, arrays: dict, repeat: int) -> dict:
    """pmcore.bench.paired_latency of `model` against a model built from `base_cfg` (seed 0)."""
    return pb.paired_against(model, base_cfg, arrays, repeat, build_model, _latency_fns)


def run_bench(cfg, batch: int = 8, steps: int = 8, data=None, synthetic=None,
              loader_batches: int = 20, quick: bool = False, threads: int | None = None,
              latency_baseline=None) -> dict:
    """The bench report (see module doc); every timing in one process.

    threads: torch intra-op threads (default: every core of this process's CPU set).
    latency_baseline: a Config (e.g. realmotion) whose batch-1 latency is timed interleaved
    with the model's (report key "paired_latency").
    quick (tests): times only the LLM path the model uses, a 512^3 matmul and 2 loader batches.
    """
    from pmcore.malloc import tune_malloc

    cfg = pb.bench_config(cfg)
    malloc = tune_malloc()
    threads = set_threads(threads)
    load0 = os.getloadavg()[0]
    t_start = time.time()
    arrays_batch, dataset, source = pb.select_batch(cfg, batch, data, synthetic)
    arrays = model_arrays(arrays_batch)
    model = build_model(cfg, seed=0)
    fast = _use_fast_llm(model, cfg)
    runner = wrap_model(model, DistInfo())
    opt = make_optimizer(model, cfg.train)
    repeat = max(1, steps)

    train_t = pb.time_calls(lambda: train_step(runner, opt, arrays_batch, cfg), repeat)
    one = {k: v[:, :1] for k, v in arrays.items()}                       # batch 1, first scene
    infer_ms, stream_ms = _latency(model, one, 1 if quick else max(repeat, 5))
    paired = None if latency_baseline is None else \
        paired_latency(model, latency_baseline, one, 1 if quick else max(2 * repeat, 10))
    way = "fast_packed" if fast else "model"
    llm = llm_block_bench(model, cfg, frame(arrays, arrays["x_key_valid"].shape[0] - 1),
                          max(2, repeat // 2), [way] if quick else None) if cfg.llm.enabled else {}
    chosen = llm.get(way, {})
    loader = pb.loader_throughput(dataset, cfg, batch, 2 if quick else loader_batches)
    mm = 512 if quick else 2048
    mm_bf16 = matmul_size(mm, torch.bfloat16)
    report = {
        "train_samples_per_s": batch / train_t["median_s"],
        "train_step_ms_p50": train_t["median_s"] * 1e3,
        "infer_ms_p50": infer_ms,
        "stream_step_ms_p50": stream_ms,
        "compile_s": 0.0,
        "compile_note": "torch eager: nothing is compiled",
        "peak_rss_mb": pb.peak_rss_mb(),
        "llm_gflops_per_s": chosen.get("gflops_per_s"),
        "llm_useful_gflops_per_s": chosen.get("useful_gflops_per_s"),
        "llm_block": llm,
        "matmul_gflops_per_s": matmul_gflops(mm),
        "matmul_bf16_gflops_per_s": matmul_gflops(mm_bf16, dtype=torch.bfloat16),
        "matmul_n": mm, "matmul_bf16_n": mm_bf16,
        "tokens_padded_fraction": pb.tokens_padded_fraction(arrays_batch),
        "loader_samples_per_s": loader["samples_per_s"],
        "loader_shapes": loader["shapes"],
        "framework": f"torch {torch.__version__}", "threads": threads,
        "malloc": malloc,
        **pb.run_metadata(cfg, batch, repeat, source, arrays, load0, t_start),
    }
    if paired is not None:
        report["paired_latency"] = paired
    return report
