"""`pmjax bench`: training throughput, compile time, latency, the LLM block's achieved rate.

`run_bench(cfg, batch, steps, data, synthetic) -> dict` with pmbench.report.BENCH_KEYS and the
details below. Train batch: `data` a folder of preprocessed scenes (index.json), else
`synthetic` N synthetic scenes, else (both empty, or data == "anchor") the anchor batch of
ANCHORS.md (three labelled real samples repeated [0, 1, 2, 0, 1, 2, 0, 1]).

Method (as ANCHORS.md): 2 warm-up calls, then the median of `steps` calls, each blocked until
ready. compile_s: the first train step's time minus the median step (tracing + XLA compile).
"""

from __future__ import annotations

import os
import time

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from pmbench import batches as bb, goals as gl, loader as bl, report as rp, timing as tm
from pmcore.batching import pack_size
from pmcore.contract import frame, model_arrays

from .model import build_model
from .fast.llm import fast_llm, store_frozen


__all__ = ["run_bench", "matmul_gflops", "matmul_size", "llm_block_bench", "forward_fns",
           "compiled_shapes", "stream_latency"]


def _product(n: int, dtype):
    ka, kb = jax.random.split(jax.random.key(0))
    a = jax.random.normal(ka, (n, n)).astype(dtype)
    b = jax.random.normal(kb, (n, n)).astype(dtype)
    mm = jax.jit(jnp.matmul)
    return lambda: mm(a, b).block_until_ready()


def matmul_size(n: int = 2048, dtype=jnp.float32, repeat: int = 10) -> int:
    """n, or a smaller power-of-two fraction of it where `repeat + 3` products of n would take
    longer than pmbench.timing.MATMUL_BUDGET_S (a slow bfloat16 dot on some CPU)."""
    def seconds(m):
        fn = _product(m, dtype)
        fn()                                    # compile
        return tm.time_calls(fn, 1, warmup=0)["median_s"]

    return tm.fit_matmul_size(n, seconds, repeat + 3)


def matmul_gflops(n: int = 2048, dtype=jnp.float32, repeat: int = 10) -> float:
    """jnp.matmul of (n, n) normal matrices under jit, 3 warm-ups, median: GFLOP/s."""
    t = tm.time_calls(_product(n, dtype), repeat, warmup=3)["median_s"]
    return 2.0 * n ** 3 / t / 1e9


def forward_fns(model):
    """(jitted first-frame forward, jitted forward with memory, jitted last frame of a clip:
    with memory, need_memory=False), eval mode: f(state, frame[, mem])."""
    graphdef, _ = nnx.split(model)

    @jax.jit
    def first(state, f):
        out, mem = nnx.merge(graphdef, state)(f, None)
        return out, mem

    @jax.jit
    def step(state, f, mem):
        out, new = nnx.merge(graphdef, state)(f, mem)
        return out, new

    @jax.jit
    def last(state, f, mem):
        return nnx.merge(graphdef, state)(f, mem, need_memory=False)[0]

    return first, step, last


def _block(tree):
    return jax.tree.map(lambda a: a.block_until_ready(), tree)


def _latency_fns(model, arrays: dict):
    """(three-frame clip, one sub-scene with memory) callables at batch `arrays`, eval, each
    blocking until done (compiled at their first call)."""
    _, state = nnx.split(model)
    first, step, last = forward_fns(model)
    G = arrays["x_key_valid"].shape[0]
    frames = [{k: jnp.asarray(v) for k, v in frame(arrays, g).items()} for g in range(G)]

    def clip():  # as pmtorch's: the last frame's memory is not computed
        out, mem = first(state, frames[0])
        for f in frames[1:-1]:
            out, mem = step(state, f, mem)
        if G > 1:
            out = last(state, frames[-1], mem)
        return _block(out)

    _, mem = first(state, frames[0])
    g = min(1, G - 1)
    return clip, lambda: _block(step(state, frames[g], mem))


def _latency(model, arrays: dict, repeat: int) -> tuple[float, float]:
    """(three-frame clip ms, one sub-scene with memory ms), eval, medians (compiled first)."""
    return tm.latency_ms(_latency_fns(model, arrays), repeat)


def paired_latency(model, base_cfg, arrays: dict, repeat: int) -> dict:
    """pmbench.timing.paired_latency of `model` against a model built from `base_cfg` (seed 0)."""
    return rp.paired_against(model, base_cfg, arrays, repeat, build_model, _latency_fns)


def llm_block_bench(model, cfg, frame_arrays: dict, repeat: int, ways=None) -> dict:
    """Times the frozen block alone on a frame's token grid, two ways (each jitted): the
    reference LLMStack on the padded grid ("model") and packed (pmjax.fast.llm). Each: {"ms_p50",
    "compile_s", "gflop" (executed, analytic), "gflops_per_s", "useful_gflops_per_s"}."""
    kv = jnp.asarray(np.concatenate([frame_arrays["x_key_valid"],
                                     frame_arrays["lane_key_valid"]], 1))
    B, S = kv.shape
    x = jax.random.normal(jax.random.key(0), (B, S, cfg.llm.hidden_size))
    per_scene = np.asarray(kv.sum(1), np.int64)
    T = int(per_scene.sum())
    Tb = pack_size(T, B * S)
    useful = gl.llm_flops(cfg.llm, T, int((per_scene ** 2).sum()))
    graphdef, state = nnx.split(model.llm)

    def make(kind):
        @jax.jit
        def f(state, x, kv):
            stack = nnx.merge(graphdef, state)
            if kind == "model":  # the reference LLMStack forward, whatever pack_tokens says
                return _plain_llm(stack, x, kv)
            return fast_llm(stack, x, kv)
        return f

    flops = {"model": gl.llm_flops(cfg.llm, B * S, B * S * S),
             "fast_packed": gl.llm_flops(cfg.llm, Tb, B * S * S)}  # attention on the grid
    out = {}
    for kind, fl in flops.items():
        if ways is not None and kind not in ways:
            continue
        f = make(kind)
        t0 = time.perf_counter()
        f.lower(state, x, kv).compile()
        c = time.perf_counter() - t0
        t = tm.time_calls(lambda: f(state, x, kv).block_until_ready(), repeat, warmup=2)["median_s"]
        out[kind] = {"ms_p50": t * 1e3, "compile_s": c, "gflop": fl / 1e9,
                     "gflops_per_s": fl / t / 1e9, "useful_gflops_per_s": useful / t / 1e9}
    if "fast_packed" in out:
        out["fast_packed"].update(tokens=T, packed_size=Tb)
    return out


def _plain_llm(stack, x, kv):
    from .llm import LLMStack

    return LLMStack.__call__(stack, x, kv)


def compiled_shapes(jitted) -> int | None:
    """Number of compiled variants in a jax.jit function's cache (None if not exposed)."""
    size = getattr(jitted, "_cache_size", None)
    return int(size()) if callable(size) else None


def _train(model, cfg, batch: dict, repeat: int, prng_impl=None) -> dict:
    """Times pmjax.train.Trainer's jitted step on `batch`: {"median_s", "compile_s", "shapes",
    "step" (one more step on a host batch, blocked), "trainer"}. Its state is donated: the
    trained model is `trainer.model` after the last step."""
    from .train import Trainer, shard_batch

    trainer = Trainer(model, cfg, steps_per_epoch=1)
    arrays = shard_batch(batch, None)
    key = jax.random.key(0, impl=prng_impl)
    t0 = time.perf_counter()
    trainer.state, metrics = trainer.train_step(trainer.state, arrays, key)
    _block(metrics)
    first = time.perf_counter() - t0

    def run(arrays=arrays):
        trainer.state, m = trainer.train_step(trainer.state, arrays, key)
        _block(m)

    t = tm.time_calls(run, repeat, warmup=1)
    return {"median_s": t["median_s"], "compile_s": max(0.0, first - t["median_s"]),
            "shapes": compiled_shapes(trainer.train_step), "trainer": trainer,
            "step": lambda host: run(shard_batch(host, None))}


def stream_latency(cfgs, repeat: int, variants=None) -> dict:
    """pmbench.latency's report for each config of `cfgs` (its name the key): the jitted
    stream step ("jax_jit"; compiled first) and the online path's overhead around pmjax's
    Forecaster. `variants` is pmtorch's (ONNX Runtime options) and unused here."""
    from pmbench import latency as lt

    from .model import Forecaster

    out = {}
    for cfg in cfgs:
        cfg = rp.bench_config(cfg)
        model = build_model(cfg, seed=0)
        model.eval()
        frames = [{k: jnp.asarray(v) for k, v in f.items()} for f in lt.stream_frames(cfg)]
        _, state = nnx.split(model)
        first, step, _ = forward_fns(model)
        _, mem = first(state, frames[0])
        rep = lt.interleaved({"jax_jit": lambda: _block(step(state, frames[1], mem))}, repeat)
        rep["online"] = lt.online_overhead(cfg, lambda: Forecaster(model), max(5, repeat // 2))
        rep["frame_NM"] = [int(frames[1]["x_key_valid"].shape[1]),
                           int(frames[1]["lane_key_valid"].shape[1])]
        out[cfg.name] = rep
    return out


def latency_report(cfg, steps: int, latency_baseline=None, quick=False) -> dict:
    """`pmjax bench --latency`: stream_latency of the config (and --latency-baseline)."""
    load0, t_start = os.getloadavg()[0], time.time()
    cfgs = [cfg] + ([latency_baseline] if latency_baseline is not None else [])
    lat = rp.each_config(cfgs, lambda c, first: stream_latency([c], 3 if quick else max(steps, 20)))
    return {"stream_latency": lat,
            "framework": f"jax {jax.__version__}", "devices": [str(d) for d in jax.devices()],
            **rp.latency_metadata(cfg, load0, t_start)}


def run_bench(cfg, batch: int = 8, steps: int = 8, data=None, synthetic=None,
              loader_batches: int = 20, quick: bool = False, prng_impl: str | None = None,
              latency_baseline=None, latency: bool = False) -> dict:
    """The bench report (see module doc); every timing in one process. latency: the
    deployment latency report instead (latency_report).

    latency_baseline: a Config (e.g. realmotion) whose batch-1 latency is timed interleaved
    with the model's (report key "paired_latency"; its programs compile first).
    prng_impl: the dropout key's PRNG ("rbg" compiles the train step about 3x faster on CPU than
    the default threefry; None: JAX's default, as `pmjax train` uses).
    quick (tests): times only the LLM path the model uses, a 512^3 matmul and 2 loader batches.
    """
    from .host import host_status

    host = host_status()   # what the CLI's tune_host applied (a library caller: the defaults)
    if latency:
        return latency_report(cfg, steps, latency_baseline, quick)
    cfg = rp.bench_config(cfg)
    load0 = os.getloadavg()[0]
    t_start = time.time()
    batch_np, dataset, source = bb.select_batch(cfg, batch, data, synthetic)
    arrays = model_arrays(batch_np)
    model = build_model(cfg, seed=0)
    if rp.uses_fast_llm(cfg) and cfg.llm.compute_dtype == "bfloat16":
        store_frozen(model.llm, jnp.bfloat16)
    repeat = max(1, steps)
    train = _train(model, cfg, batch_np, repeat, prng_impl)
    # GrainLoader at data.num_workers (in this process under quick), and the train step fed by
    # it against the resident batch (pmbench.loader.twin_loader)
    own_loader = bl.twin_loader("grain", dataset, cfg, batch, 0 if quick else None,
                                1 if quick else 2, train["step"], batch_np,
                                1 if quick else max(1, repeat // 8), 1 if quick else 2)
    model = train["trainer"].model
    one = {k: v[:, :1] for k, v in arrays.items()}
    infer_ms, stream_ms = _latency(model, one, 1 if quick else max(repeat, 5))
    paired = None if latency_baseline is None else \
        paired_latency(model, latency_baseline, one, 1 if quick else max(2 * repeat, 10))
    G = arrays["x_key_valid"].shape[0]
    way = "fast_packed" if cfg.llm.pack_tokens else "model"
    llm = llm_block_bench(model, cfg, frame(arrays, G - 1), max(2, repeat // 2),
                          [way] if quick else None) if cfg.llm.enabled else {}
    loader = bb.loader_throughput(dataset, cfg, batch, 2 if quick else loader_batches)
    mm = 512 if quick else 2048
    mm_bf16 = matmul_size(mm, jnp.bfloat16)
    matmul = {"n": mm, "gflops_per_s": matmul_gflops(mm), "bf16_n": mm_bf16,
              "bf16_gflops_per_s": matmul_gflops(mm_bf16, dtype=jnp.bfloat16)}
    extra = {"compiled_shapes": train["shapes"],
             "numpy_matmul_gflops_per_s": tm.numpy_matmul_gflops(mm),
             "prng_impl": prng_impl or str(jax.config.jax_default_prng_impl),
             "devices": [str(d) for d in jax.devices()], **host}
    return rp.twin_report(cfg, batch=batch, steps=repeat, source=source, batch_np=batch_np,
                          load_start=load0, t_start=t_start, train=train, infer_ms=infer_ms,
                          stream_ms=stream_ms, llm=llm, llm_way=way, loader=loader,
                          own_loader=own_loader, matmul=matmul,
                          framework=f"jax {jax.__version__}", paired=paired, extra=extra)
