"""Benchmarks: report keys of both twins' run_bench, the packed LLM block against the padded one,
bfloat16 against float32, and pmbench's framework-free functions against hand counts."""

from __future__ import annotations

import dataclasses
import importlib.util
from pathlib import Path

import numpy as np
import pytest

from pmbench import batches as bb, goals as gl, report as rp, timing as tm
from pmbench.args import add_bench_arguments
from pmbench.cpu import cpu_info
from pmcore.config import load_config

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "av2_samples"
# bfloat16 has an 8-bit mantissa (relative rounding 2^-9 per op); through one layer and the
# unit RMSNorm the outputs (unit scale) stay within these bounds of float32.
BF16_MAX_ABS = 0.1
BF16_REL = 3e-2


# XLA compiles the tiny train step for minutes on 2 busy cores; the run_bench tests use one
# sub-scene, one agent level and one block per stage (every module kind is still there).
from small_trees import ONE_FRAME as SMALL  # noqa: E402


def _tiny(overrides=(), **llm):
    cfg = rp.bench_config(load_config("tiny", list(overrides)))
    return cfg.replace(llm=dataclasses.replace(cfg.llm, **llm)) if llm else cfg


def _check_report(r: dict, compiled: bool):
    for k in rp.BENCH_KEYS:
        assert k in r, k
        if k == "compile_s" and not compiled:
            assert r[k] == 0.0
        else:
            assert r[k] is not None and r[k] > 0, (k, r[k])
    assert 0 < r["tokens_padded_fraction"] < 1
    # the bf16 matmul reading shrinks only where bfloat16 is slow: n / 2^k, never above n
    n, n16 = r["matmul_n"], r["matmul_bf16_n"]
    assert 256 <= n16 <= n and n % n16 == 0 and (n // n16) & (n // n16 - 1) == 0
    assert r["cpu"] == cpu_info()           # the CPU the figures were taken on
    assert r["pack_encoders"] is load_config(r["config"]).model.pack_encoders   # what ran


def _check_loader(r: dict, kind: str, samples: int):
    """The bench's `loader` block (pmbench.loader.twin_loader): the twin's own loader's rate,
    the per-stage times of a sample and the fed-vs-resident train step, all measured."""
    from pmbench.loader import sample_stages

    lo = r["loader"]
    assert (lo["kind"], lo["workers"], lo["batch"]) == (kind, 0, r["batch"])
    assert lo["samples"] == samples and lo["samples_per_s"] > 0 and lo["first_epoch_s"] > 0
    st = lo["stage_ms_per_sample"]
    assert lo["source"] == "samples" and set(st) == {"npz", "subscenes", "read", "collate"}
    assert all(v > 0 for v in st.values()), st
    assert sample_stages("samples") == ("read", "collate")
    assert abs(lo["sample_ms"] - (st["read"] + st["collate"])) < 1e-9
    t = lo["train_step"]
    assert t["steps_each"] == 1 and t["resident_step_s"] > 0 and t["loader_step_s"] > 0
    assert abs(t["loader_over_resident"] - t["loader_step_s"] / t["resident_step_s"]) < 1e-9


# ------------------------------------------------------------------ pmbench (framework-free)
def test_llm_flops_matches_hand_count():
    llm = load_config("pangumotion").llm
    # ANCHORS.md: about 70.8 MFLOP per token and frame in the Pangu layer. By hand:
    # q 1536x1536, k and v 1536x768, o 1536x1536, gate/up/down 1536x6144, 2 FLOPs per MAC.
    per_token = 2 * (1536 * 1536 + 2 * 1536 * 768 + 1536 * 1536 + 3 * 1536 * 6144)
    assert gl.llm_flops(llm, 1, 0) == per_token
    assert abs(per_token / 1e6 - 70.8) < 0.05
    # attention: (q k^T and p v) 2 * 2 * Hq * Dh per (query, key) pair
    assert gl.llm_flops(llm, 0, 10) == 10 * 4 * 12 * 128


def test_paired_latency_interleaves_and_takes_per_pair_ratios():
    """pmbench.timing.paired_latency on a fake clock: calls alternate A B, B A, ... after the
    warm-ups; on a machine whose speed drifts from one pair of calls to the next (x1.5 per
    pair here) each pair sees one speed, so the per-pair ratios are exact (timing all A calls,
    then all B calls, would read a ratio of 1.5 * 1.5^4 for the clip)."""
    now, calls = [0.0], []

    def make(name, cost):
        def f():
            now[0] += cost * 1.5 ** (len(calls) // 2)    # the speed of this pair of calls
            calls.append(name)
        return f

    out = tm.paired_latency((make("a_clip", 3.0), make("a_step", 1.2)),
                            (make("b_clip", 2.0), make("b_step", 1.0)), repeat=4, warmup=1,
                            clock=lambda: now[0])
    assert calls[:2] == ["a_clip", "b_clip"]                              # warm-up
    assert calls[2:10] == ["a_clip", "b_clip", "b_clip", "a_clip"] * 2    # A B, B A, ...
    assert calls[10:] == ["a_step", "b_step"] + ["a_step", "b_step", "b_step", "a_step"] * 2
    assert out["pairs"] == 4
    assert abs(out["latency_ratio_p50"] - 1.5) < 1e-12
    assert abs(out["stream_latency_ratio_p50"] - 1.2) < 1e-12
    # medians of each side: clip pairs ran at speeds 1.5^1..1.5^4 (1.5^0 was the warm-up)
    assert abs(out["infer_ms_p50"] - 1e3 * 3.0 * (1.5 ** 2 + 1.5 ** 3) / 2) < 1e-6
    assert abs(out["baseline_infer_ms_p50"] - 1e3 * 2.0 * (1.5 ** 2 + 1.5 ** 3) / 2) < 1e-6


def test_interleaved_rotates_the_order_and_reads_percentiles():
    """pmbench.latency.interleaved on a fake clock: after the warm-up round every round calls
    each runtime once, starting one further along (a, b, c; b, c, a; c, a, b; ...), and each
    runtime's p50 / p99 are those of its own calls (nearest rank)."""
    from pmbench import latency as lt

    now, calls = [0.0], []

    def make(name, costs):
        def f():
            now[0] += costs[sum(c == name for c in calls) % len(costs)]
            calls.append(name)
        return f

    fns = {"a": make("a", [1.0]), "b": make("b", [2.0, 4.0]), "c": make("c", [3.0])}
    out = lt.interleaved(fns, repeat=4, warmup=1, clock=lambda: now[0])
    assert calls == list("abc") + list("abc") + list("bca") + list("cab") + list("abc")
    assert out["a"] == {"p50_ms": 1e3, "p99_ms": 1e3, "mean_ms": 1e3, "calls": 4}
    # b's timed calls cost 4, 2, 4, 2 s (the warm-up took the first 2)
    assert out["b"]["p50_ms"] == 3e3 and out["b"]["p99_ms"] == 4e3 and out["b"]["calls"] == 4
    assert tm.percentile(list(range(101)), 99) == 99 and tm.percentile([5.0], 99) == 5.0


def test_each_config_keeps_the_others_when_one_fails():
    tiny, demo = load_config("tiny"), load_config("demo")

    def run(c, first):
        if c.name == "demo":
            raise ValueError("no such graph")
        return {c.name: {"first": first}}

    out = rp.each_config([tiny, demo], run)
    assert out == {"tiny": {"first": True}, "demo": {"error": "ValueError: no such graph"}}
    lines = rp.format_latency({"stream_latency": {"demo": out["demo"], "tiny": {
        "jax_jit": {"p50_ms": 1.0, "p99_ms": 2.0}, "online": {
            "build_ms_p50": 0.1, "forecast_ms_p50": 1.2, "model_ms_p50": 1.0,
            "overhead_fraction": 0.3}}}})
    assert "error: ValueError" in lines[0] and "p99     2.00" in lines[1] and "30.0 %" in lines[2]


def test_bench_cli_rejects_a_latency_baseline_on_other_scenes(capsys):
    import argparse

    p = argparse.ArgumentParser()
    add_bench_arguments(p)
    args = p.parse_args(["--config", "pangumotion", "--latency-baseline", "realmotion",
                         "--latency-baseline-set", "data.agent_radius=100"])
    called = []
    assert rp.bench_cli(args, lambda *a, **k: called.append(k)) == 2 and not called
    assert "data.agent_radius" in capsys.readouterr().err
    args = p.parse_args(["--config", "tiny", "--latency-baseline", "tiny",
                         "--latency-baseline-set", "llm.kind=none"])
    seen = {}

    def fake(cfg, **kw):
        seen.update(kw)
        return {k: 1.0 for k in rp.BENCH_KEYS}

    assert rp.bench_cli(args, fake) == 0
    assert seen["latency_baseline"].llm.kind == "none"


def test_tokens_padded_fraction_and_wide_batch():
    cfg = load_config("tiny")
    w = bb.wide_batch(cfg, 8)
    n = w["x_key_valid"][0].sum(-1)
    m = w["lane_key_valid"][0].sum(-1)
    assert n.min() == 10 and n.max() == 80 and m.min() == 40 and m.max() == 200
    G, B, N = w["x_key_valid"].shape
    M = w["lane_key_valid"].shape[-1]
    assert (N, M) == (80, 208)                      # buckets of 8 and 16
    real = G * (n.sum() + m.sum())
    assert bb.tokens_padded_fraction(w) == pytest.approx(1 - real / (G * B * (N + M)))


def test_time_calls_counts_calls():
    calls = []
    t = tm.time_calls(lambda: calls.append(1), repeat=5, warmup=2)
    assert len(calls) == 7 and len(t["times_s"]) == 5 and t["median_s"] >= 0


@pytest.mark.skipif(not SHARED.is_dir(), reason=f"real AV2 samples not found at {SHARED}")
def test_anchor_batch_matches_anchors_md():
    b = bb.anchor_batch(load_config("tiny"), 8)
    # ANCHORS.md "Inputs": agents 25/23/27, 13/12/13, 18/17/20; lanes 63, 53, 71.
    agents = np.array([[25, 13, 18], [23, 12, 17], [27, 13, 20]])
    lanes = np.array([63, 53, 71])
    order = list(bb.ANCHOR_ORDER)
    np.testing.assert_array_equal(b["x_key_valid"].sum(-1), agents[:, order])
    np.testing.assert_array_equal(b["lane_key_valid"].sum(-1)[0], lanes[order])
    assert b["x_key_valid"].shape == (3, 8, 32) and b["lane_key_valid"].shape == (3, 8, 80)


# ------------------------------------------------------------------ packed block utilities
def _valid(cfg):
    w = bb.wide_batch(cfg, 4)                        # widely different sizes: much padding
    return np.concatenate([w["x_key_valid"][1], w["lane_key_valid"][1]], 1)


def test_pack_size_is_the_smallest_bucket_that_holds():
    from pmcore.batching import pack_size, pack_sizes

    assert pack_sizes(896) == (224, 448, 672, 896)
    assert pack_sizes(88) == (32, 48, 80, 88)          # 22 -> 32, 44 -> 48, 66 -> 80
    assert [pack_size(n, 896) for n in (0, 224, 225, 664, 673, 896)] == [224, 224, 448, 672, 896, 896]
    with pytest.raises(ValueError, match="897 rows do not fit a grid of 896"):
        pack_size(897, 896)


@pytest.mark.parametrize("pack", [True, False])
@pytest.mark.parametrize("layers", [[0], [0, 1]])
def test_torch_model_need_memory_false_same_heads(pack, layers):
    """need_memory=False (last frame of a clip: the last LLM layer computes agent tokens
    only), packed or padded, one or two layers: same heads, no memory."""
    import torch

    from pmcore.contract import frame, model_arrays
    from pmtorch.model import build_model

    cfg = _tiny(["model.dropout=0.0", "model.attn_dropout=0.0", "model.drop_path=0.0",
                 "model.agent_drop_path=0.0"], pack_tokens=pack, layers=layers)
    model = build_model(cfg, seed=0).eval()
    arrays = model_arrays(bb.wide_batch(cfg, 3))
    with torch.no_grad():
        full, mem = model(frame(arrays, 0), None)
        last, none = model(frame(arrays, 0), None, need_memory=False)
    assert none is None and mem is not None
    for k in ("y_hat", "pi", "y_hat_others"):
        torch.testing.assert_close(full[k], last[k], atol=1e-5, rtol=1e-5)
    # the LLM's lane rows were not computed (zero), its agent rows were
    with torch.no_grad():
        _, _ = model(frame(arrays, 0), None)
        out, _ = model(frame(arrays, 0), None, need_memory=False, taps=True)
    N = arrays["x_key_valid"].shape[-1]
    llm = out["taps"]["llm"]
    assert llm[:, N:].abs().max() == 0 and llm[:, :N].abs().max() > 0


# ------------------------------------------------------------------ need_memory, jax
# (the packed block against the padded one: tests/test_fast_paths.py)
@pytest.mark.slow  # XLA compiles
# packed: eager and slow (14 s); the packed n_query path is test_fast_paths.py's
@pytest.mark.parametrize("pack", [pytest.param(True, marks=pytest.mark.heavy), False])
def test_jax_model_need_memory_false_same_heads(pack):
    """The pmjax twin of test_torch_model_need_memory_false_same_heads: need_memory=False
    gives the same heads, no memory, and the LLM's lane rows are not computed."""
    import jax.numpy as jnp

    from pmcore.contract import frame, model_arrays
    from pmjax.model import build_model

    cfg = _tiny([*SMALL, "model.dropout=0.0", "model.attn_dropout=0.0", "model.drop_path=0.0",
                 "model.agent_drop_path=0.0"], pack_tokens=pack, layers=[0, 1])
    model = build_model(cfg, seed=0)
    f = {k: jnp.asarray(v) for k, v in frame(model_arrays(bb.wide_batch(cfg, 3)), 0).items()}
    full, mem = model(f, None)
    last, none = model(f, None, need_memory=False, taps=True)
    assert none is None and mem is not None
    for k in ("y_hat", "pi", "y_hat_others"):
        assert np.abs(np.asarray(full[k] - last[k])).max() < 1e-5, k
    N = f["x_key_valid"].shape[-1]
    llm = np.asarray(last["taps"]["llm"])
    assert np.abs(llm[:, N:]).max() == 0 and np.abs(llm[:, :N]).max() > 0


@pytest.mark.heavy  # 20 s eager; in CI the parity check's training part compares pmjax's
# trimmed clip (losses, gradients) with pmtorch's, which trims too
def test_jax_clip_loss_trim_last_same_losses():
    """clip_loss's trim_last (the last frame with need_memory=False, as pmtorch's clip_loss)
    gives the frame losses of the untrimmed clip (eager, tiny preset, dropout off; the
    gradients through the trimmed layer are tests/test_fast_paths.py's, and
    the parity check's training part compares the trimmed clip's gradients with pmtorch's)."""
    from pmjax.loss import clip_loss
    from pmjax.model import build_model
    from pmjax.testing import random_batch

    cfg = _tiny(["model.dropout=0.0", "model.attn_dropout=0.0", "model.drop_path=0.0",
                 "model.agent_drop_path=0.0"], pack_tokens=True)
    batch = random_batch(cfg, B=2, N=8, M=16, seed=3, G=3)
    model = build_model(cfg, seed=0)
    res = {trim: clip_loss(model, batch, cfg, train=False, trim_last=trim) for trim in (False, True)}
    (l0, a0), (l1, a1) = res[False], res[True]
    assert a1["memory"] is None and a0["memory"] is not None and len(a1["frames"]) == 3
    np.testing.assert_allclose([float(v["loss"]) for v in a1["frames"]], [float(v["loss"]) for v in a0["frames"]],
                               rtol=1e-5)
    np.testing.assert_allclose(float(l1), float(l0), rtol=1e-5)
    for k in ("y_hat", "pi"):
        np.testing.assert_allclose(np.asarray(a1["outputs"][k]), np.asarray(a0["outputs"][k]),
                                   rtol=1e-5, atol=1e-5)


# ------------------------------------------------------------------ run_bench, both twins
def test_torch_run_bench_tiny():
    from pmtorch.bench import run_bench

    base = load_config("tiny", list(SMALL) + ["llm.kind=none"])
    r = run_bench(_tiny(SMALL, pack_tokens=True), batch=2, steps=1, synthetic=2, quick=True,
                  latency_baseline=base)
    _check_report(r, compiled=False)
    _check_loader(r, "torch", samples=2)
    assert r["device"] == "cpu"              # run_bench's default: the timings ran on the CPU
    assert r["pack_tokens"] and "fast_packed" in r["llm_block"]
    p = r["paired_latency"]
    assert p["config"] == "tiny" and p["pairs"] == 1
    for k in ("infer_ms_p50", "baseline_infer_ms_p50", "latency_ratio_p50", "stream_step_ms_p50",
              "baseline_stream_step_ms_p50", "stream_latency_ratio_p50"):
        assert p[k] > 0, k


@pytest.mark.slow  # XLA compiles the train step
@pytest.mark.skipif(importlib.util.find_spec("pmjax.train") is None,
                    reason="pmjax.train is not installed")
def test_jax_run_bench_tiny():
    from pmjax.bench import run_bench

    # rbg dropout keys: the train step compiles ~3x faster than with threefry (same shapes)
    from pmjax.host import host_status

    base = load_config("tiny", list(SMALL) + ["llm.kind=none"])
    before = host_status()
    r = run_bench(_tiny(SMALL), batch=2, steps=1, synthetic=2, quick=True, prng_impl="rbg",
                  latency_baseline=base)
    _check_report(r, compiled=True)
    _check_loader(r, "grain", samples=2)
    p = r["paired_latency"]
    assert p["config"] == "tiny" and p["pairs"] == 1
    assert all(p[k] > 0 for k in ("infer_ms_p50", "baseline_infer_ms_p50", "latency_ratio_p50",
                                  "stream_latency_ratio_p50"))
    # a library call leaves the process as it was (only the pmjax CLI tunes the host)
    from pmjax.host import host_status

    assert before == host_status() and r["cpu_async_dispatch"] == before["cpu_async_dispatch"]
