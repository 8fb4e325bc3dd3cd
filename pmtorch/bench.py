"""`pmtorch bench`: training throughput, latency, the LLM block's achieved rate, memory.

`run_bench(cfg, batch, steps, data, synthetic) -> dict` with pmbench.report.BENCH_KEYS and the
details below. Train batch: `data` a folder of preprocessed scenes (index.json), else
`synthetic` N synthetic scenes, else (both empty, or data == "anchor") the anchor batch of
ANCHORS.md (three labelled real samples repeated [0, 1, 2, 0, 1, 2, 0, 1]).

Method (as ANCHORS.md): 2 warm-up calls, then the median of `steps` calls; the train step is
pmtorch.train.train_step (zero_grad, clip loss over G frames, backward, clip, AdamW step).
torch runs eagerly, so compile_s is 0 (`compile_note` says so).

device (`pmtorch bench --device`, default cpu): where the train step, the latency calls and the
frozen block's timing run (each timed call ends with the device synchronised); the matmul probe
and the loader figures are the host CPU's.
"""

from __future__ import annotations

import os
import time
from typing import Callable

import numpy as np
import torch

from pmbench import batches as bb, goals as gl, loader as bl, report as rp, timing as tm
from pmcore.contract import frame, model_arrays

from .device import synchronize
from .model import build_model, to_tensors
from .optim import make_optimizer
from .fast import fast_llm
from .train import DistInfo, train_step, wrap_model

__all__ = ["run_bench", "set_threads", "matmul_gflops", "matmul_size", "llm_block_bench",
           "ORT_VARIANTS", "ort_session", "stream_latency"]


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
    longer than pmbench.timing.MATMUL_BUDGET_S (bfloat16 on a CPU without native bfloat16)."""
    def seconds(m):
        return tm.time_calls(_product(m, dtype), 1, warmup=0)["median_s"]

    return tm.fit_matmul_size(n, seconds, repeat + 3)


def matmul_gflops(n: int = 2048, dtype=torch.float32, repeat: int = 10) -> float:
    """torch.mm(a, b, out=c) on (n, n) randn matrices, 3 warm-ups, median: GFLOP/s."""
    t = tm.time_calls(_product(n, dtype), repeat, warmup=3)["median_s"]
    return 2.0 * n ** 3 / t / 1e9


def _llm_input(cfg, frame_arrays: dict, seed: int = 0, device="cpu"):
    """A (B, S, H) input with the frame's token validity (B, S) for the LLM block alone."""
    kv = np.concatenate([frame_arrays["x_key_valid"], frame_arrays["lane_key_valid"]], 1)
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(kv.shape + (cfg.llm.hidden_size,), generator=g)
    return x.to(device), torch.from_numpy(kv).to(device)


def _synced(fn, device):
    """fn, then the device synchronised: a timed call ends when its work has."""
    if torch.device(device).type == "cpu":
        return fn

    def call():
        fn()
        synchronize(device)
    return call


def llm_block_bench(model, cfg, frame_arrays: dict, repeat: int, ways=None,
                    device="cpu") -> dict:
    """Times the frozen block alone (no grad) on a frame's token grid, two ways: the reference
    LLMStack on the padded grid and pmtorch.fast's packed forward (bf16 by autocast).

    Each: {"ms_p50", "gflop" (executed, analytic), "gflops_per_s", "useful_gflops_per_s"
    (FLOPs of real tokens with per-scene attention / time)}.
    """
    from .device import llm_autocast

    x, kv = _llm_input(cfg, frame_arrays, device=device)
    B, S = kv.shape
    per_scene = kv.sum(1).long()
    T = int(per_scene.sum())
    useful = gl.llm_flops(cfg.llm, T, int((per_scene ** 2).sum()))
    stack = model.llm

    def base():  # LLMStack's own forward (layers, then the unit norm), whatever pack_tokens says
        with llm_autocast(device, cfg.llm.compute_dtype):
            h = x
            for layer in stack.layers:
                h = layer(h, kv_valid=kv)
            stack.norm(h)

    def packed():
        with llm_autocast(device, cfg.llm.compute_dtype):
            fast_llm(stack, x, kv)

    ways_wanted = ways
    ways = {"model": (base, gl.llm_flops(cfg.llm, B * S, B * S * S)),
            "fast_packed": (packed, gl.llm_flops(cfg.llm, T, B * S * S))}  # attention on the grid
    out = {}
    with torch.no_grad():
        for name, (fn, flops) in ways.items():
            if ways_wanted is not None and name not in ways_wanted:
                continue
            t = tm.time_calls(_synced(fn, device), repeat, warmup=2)["median_s"]
            out[name] = {"ms_p50": t * 1e3, "gflop": flops / 1e9, "gflops_per_s": flops / t / 1e9,
                         "useful_gflops_per_s": useful / t / 1e9}
    return out



def _latency_fns(model, arrays: dict):
    """(three-frame clip, one sub-scene with memory) callables at batch `arrays`, eval, no grad,
    on the model's device (each call ends with the device synchronised)."""
    G = arrays["x_key_valid"].shape[0]
    device = next(model.parameters()).device
    frames = [{k: v.to(device) for k, v in to_tensors(frame(arrays, g)).items()}
              for g in range(G)]
    model.eval()

    @torch.no_grad()
    def clip():
        memory = None
        for i, f in enumerate(frames):
            _, memory = model(f, memory, need_memory=i < len(frames) - 1)
        synchronize(device)

    with torch.no_grad():
        _, memory = model(frames[0], None)
    g = min(1, G - 1)

    @torch.no_grad()
    def step():
        model(frames[g], memory)
        synchronize(device)

    return clip, step


def _latency(model, arrays: dict, repeat: int) -> tuple[float, float]:
    """(three-frame clip ms, one sub-scene with memory ms), eval, no grad, medians."""
    return tm.latency_ms(_latency_fns(model, arrays), repeat)


def paired_latency(model, base_cfg, arrays: dict, repeat: int) -> dict:
    """pmbench.timing.paired_latency of `model` against a model built from `base_cfg` (seed 0),
    on `model`'s device."""
    device = next(model.parameters()).device
    return rp.paired_against(model, base_cfg, arrays, repeat,
                             lambda c, seed: build_model(c, seed=seed).to(device), _latency_fns)


# ONNX Runtime SessionOptions tried by `stream_latency` (name: (export shapes, graph
# optimization level, intra-op threads (0: every core), execution mode, allow spinning,
# onnxruntime.transformers fusions)); "" is the chosen one, reported as "onnxruntime".
ORT_VARIANTS = {
    "": ("dynamic", "all", 0, "sequential", False, False),
    "spinning": ("dynamic", "all", 0, "sequential", True, False),
    "extended": ("dynamic", "extended", 0, "sequential", False, False),
    "basic": ("dynamic", "basic", 0, "sequential", False, False),
    "disabled": ("dynamic", "disabled", 0, "sequential", False, False),
    "intra1": ("dynamic", "all", 1, "sequential", False, False),
    "parallel": ("dynamic", "all", 0, "parallel", False, False),
    "static": ("static", "all", 0, "sequential", False, False),
    "fused": ("dynamic", "all", 0, "sequential", False, True),
}


def ort_session(path, level: str = "all", intra: int = 0, mode: str = "sequential",
                spinning: bool = False):
    """An onnxruntime CPU InferenceSession of `path` with the given SessionOptions."""
    import onnxruntime as ort

    o = ort.SessionOptions()
    o.graph_optimization_level = {
        "disabled": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
        "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
        "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
        "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL}[level]
    o.intra_op_num_threads = intra or len(os.sched_getaffinity(0))
    if mode == "parallel":
        o.execution_mode = ort.ExecutionMode.ORT_PARALLEL
        o.inter_op_num_threads = 2
    o.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")
    return ort.InferenceSession(str(path), o, providers=["CPUExecutionProvider"])


def _fuse(path, cfg, out):
    """onnxruntime.transformers' graph fusions of `path` written to `out`; returns the fused
    operator counts (the fusions that found their pattern)."""
    from onnxruntime.transformers.optimizer import optimize_model

    m = optimize_model(str(path), model_type="bert", num_heads=cfg.llm.num_heads or 0,
                       hidden_size=cfg.llm.hidden_size or 0, opt_level=0)
    m.save_model_to_file(str(out))
    return {k: v for k, v in m.get_fused_operator_statistics().items() if v}


def _ort_step(sessions, frames) -> Callable[[], object]:
    """The ONNX stream step on frames[1] with the memory of the first graph on frames[0]."""
    from .export import MEMORY_KEYS
    from .model import INPUT_FIELDS

    first, step = sessions

    def inputs(sess, feed):  # a graph without an input its outputs do not read (pruned)
        return {i.name: feed[i.name] for i in sess.get_inputs()}

    res = dict(zip([o.name for o in first.get_outputs()],
                   first.run(None, inputs(first, frames[0]))))
    feed = inputs(step, {k: frames[1][k] for k in INPUT_FIELDS} |
                  {f"mem_{k}": res[f"new_{k}"] for k in MEMORY_KEYS})
    return lambda: step.run(None, feed)


def stream_latency(cfgs, repeat: int, variants=None) -> dict:
    """pmbench.latency's report for each config of `cfgs` (its name the key): pmtorch eager
    (the preset as configured, and "torch_eager_graph": the exported form, packing off) and
    ONNX Runtime (for the first config every ORT_VARIANTS entry, or those named in
    `variants`; for the others the chosen options), interleaved; the online path's overhead
    around pmtorch's Forecaster; the frozen block alone."""
    import tempfile
    from pathlib import Path

    from pmbench import latency as lt

    from .export import export_onnx, graph_model, onnx_paths
    from .model import Forecaster

    out = {}
    for i, cfg in enumerate(cfgs):
        wanted = variants if i == 0 else [""]     # the options are tried on the first config
        cfg = rp.bench_config(cfg)
        model = build_model(cfg, seed=0).eval()
        frames = lt.stream_frames(cfg)
        tensors = [to_tensors(f) for f in frames]
        with torch.no_grad():
            _, memory = model(tensors[0], None)
            g = graph_model(model)
            _, gmem = g(tensors[0], None)

        @torch.no_grad()
        def eager(m=model, mem=memory):
            m(tensors[1], mem)

        @torch.no_grad()
        def eager_graph(m=g, mem=gmem):
            m(tensors[1], mem)

        fns = {"torch_eager": eager, "torch_eager_graph": eager_graph}
        fused = None
        with tempfile.TemporaryDirectory(prefix="pm_ort_") as tmp:
            tmp = Path(tmp)
            n, m_ = frames[1]["x_key_valid"].shape[1], frames[1]["lane_key_valid"].shape[1]
            exported = {}
            for name, (shapes, level, intra, mode, spin, fuse) in ORT_VARIANTS.items():
                if wanted is not None and name not in wanted:
                    continue
                if shapes not in exported:
                    exported[shapes] = onnx_paths(tmp / f"{shapes}.onnx")
                    export_onnx(model, exported[shapes]["step"],
                                static=(n, m_) if shapes == "static" else None)
                paths = exported[shapes]
                if fuse:
                    fp = {k: tmp / f"fused_{k}.onnx" for k in ("first", "step")}
                    try:
                        fused = {k: _fuse(paths[k], cfg, fp[k]) for k in fp}
                    except Exception as e:   # a fusion pass that cannot read the graph
                        fused = {"error": f"{type(e).__name__}: {e}"[:300]}
                        continue
                    paths = fp
                sess = tuple(ort_session(paths[k], level, intra, mode, spin)
                             for k in ("first", "step"))
                fns["onnxruntime" + (f"_{name}" if name else "")] = _ort_step(sess, frames)
            rep = lt.interleaved(fns, repeat)
        if "onnxruntime" in rep:
            rep["ort_speedup_p50"] = rep["torch_eager"]["p50_ms"] / rep["onnxruntime"]["p50_ms"]
        if fused is not None:
            rep["ort_fused_operators"] = fused
        rep["online"] = lt.online_overhead(cfg, lambda: Forecaster(model), max(5, repeat // 2))
        if cfg.llm.enabled:
            rep["llm_block_ms_p50"] = llm_block_bench(model, cfg, frames[1], max(5, repeat // 2),
                                                      ["model"])["model"]["ms_p50"]
        rep["frame_NM"] = [int(n), int(m_)]
        out[cfg.name] = rep
    return out


def latency_report(cfg, steps: int, threads=None, latency_baseline=None, quick=False) -> dict:
    """`pmtorch bench --latency`: stream_latency of the config (and --latency-baseline)."""
    from pmbench.malloc import malloc_status

    malloc = malloc_status()   # glibc's defaults unless the caller tuned it
    threads = set_threads(threads)
    load0, t_start = os.getloadavg()[0], time.time()
    cfgs = [cfg] + ([latency_baseline] if latency_baseline is not None else [])
    lat = rp.each_config(cfgs, lambda c, first: stream_latency(
        [c], 3 if quick else max(steps, 20), None if first and not quick else [""]))
    return {"stream_latency": lat, "framework": f"torch {torch.__version__}",
            "threads": threads, "malloc": malloc,
            **rp.latency_metadata(cfg, load0, t_start)}


def run_bench(cfg, batch: int = 8, steps: int = 8, data=None, synthetic=None,
              loader_batches: int = 20, quick: bool = False, threads: int | None = None,
              latency_baseline=None, latency: bool = False, device: str = "cpu") -> dict:
    """The bench report (see module doc); every timing in one process. latency: the
    deployment latency report instead (latency_report).

    threads: torch intra-op threads (default: every core of this process's CPU set).
    latency_baseline: a Config (e.g. realmotion) whose batch-1 latency is timed interleaved
    with the model's (report key "paired_latency").
    quick (tests): times only the LLM path the model uses, a 512^3 matmul and 2 loader batches.
    device: "cpu", "cuda", "npu" or "auto" (pmtorch.device.select_device).
    """
    from pmbench.malloc import malloc_status

    from .device import select_device

    if latency:
        return latency_report(cfg, steps, threads, latency_baseline, quick)
    dev, _ = select_device(device)       # an absent device is refused before any work
    cfg = rp.bench_config(cfg)
    malloc = malloc_status()   # glibc's defaults unless the caller tuned it
    threads = set_threads(threads)
    load0 = os.getloadavg()[0]
    t_start = time.time()
    arrays_batch, dataset, source = bb.select_batch(cfg, batch, data, synthetic)
    arrays = model_arrays(arrays_batch)
    info = DistInfo(device=dev)
    model = build_model(cfg, seed=0).to(dev)
    fast = rp.uses_fast_llm(cfg)
    runner = wrap_model(model, info)
    opt = make_optimizer(model, cfg.train)
    repeat = max(1, steps)

    # train_step returns host floats: each call ends when the device's work has
    train_t = tm.time_calls(lambda: train_step(runner, opt, arrays_batch, cfg, info), repeat)
    # TorchLoader at data.num_workers (in this process under quick), and the train step fed by
    # it against the resident batch (pmbench.loader.twin_loader)
    own_loader = bl.twin_loader("torch", dataset, cfg, batch, 0 if quick else None,
                                1 if quick else 2, lambda b: train_step(runner, opt, b, cfg, info),
                                arrays_batch, 1 if quick else max(1, repeat // 8),
                                1 if quick else 2)
    one = {k: v[:, :1] for k, v in arrays.items()}                       # batch 1, first scene
    infer_ms, stream_ms = _latency(model, one, 1 if quick else max(repeat, 5))
    paired = None if latency_baseline is None else \
        paired_latency(model, latency_baseline, one, 1 if quick else max(2 * repeat, 10))
    way = "fast_packed" if fast else "model"
    llm = llm_block_bench(model, cfg, frame(arrays, arrays["x_key_valid"].shape[0] - 1),
                          max(2, repeat // 2), [way] if quick else None,
                          dev) if cfg.llm.enabled else {}
    loader = bb.loader_throughput(dataset, cfg, batch, 2 if quick else loader_batches)
    mm = 512 if quick else 2048
    mm_bf16 = matmul_size(mm, torch.bfloat16)
    matmul = {"n": mm, "gflops_per_s": matmul_gflops(mm), "bf16_n": mm_bf16,
              "bf16_gflops_per_s": matmul_gflops(mm_bf16, dtype=torch.bfloat16)}
    return rp.twin_report(cfg, batch=batch, steps=repeat, source=source,
                          batch_np=arrays_batch, load_start=load0, t_start=t_start,
                          train={"median_s": train_t["median_s"], "compile_s": 0.0},
                          infer_ms=infer_ms, stream_ms=stream_ms, llm=llm, llm_way=way,
                          loader=loader, own_loader=own_loader, matmul=matmul,
                          framework=f"torch {torch.__version__}",
                          paired=paired, extra={"compile_note": "torch eager: nothing is compiled",
                                                "threads": threads, "malloc": malloc,
                                                "device": str(dev)})
