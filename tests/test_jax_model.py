"""pmjax model: parameter counts vs upstream, shapes at full size, attention/FPN/BN/LLM
against independent references, and padding invariance."""

import json
from pathlib import Path


import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from pmcore.config import load_config
from pmcore.contract import frame
from pmcore.llm_weights import random_llm_weights
from pmcore.masks import neighborhood_mask
from pmjax.agent_encoder import interpolate_linear
from pmjax.info import param_counts
from pmjax.layers import Attention, BatchNorm, Frozen
from pmjax.llm import LLMStack, load_llm_tensors
from pmjax.model import PanguMotion, build_model
from pmjax.testing import backend_compiles, random_batch

UPSTREAM = Path(__file__).resolve().parents[2] / "shared" / "data" / "upstream"

COUNTS = {  # docs/ARCHITECTURE.md "Parameter counts"
    "realmotion_i": (1_923_153, 0),
    "realmotion": (2_908_233, 0),
    "pangumotion_i": (2_314_577, 35_398_656),
    "pangumotion": (2_749_393, 35_398_656),
    "llamamotion": (3_404_753, 202_387_456),
}
UPSTREAM_FILE = {"realmotion_i": "RealMotion_I", "realmotion": "RealMotion",
                 "pangumotion_i": "RealMotion_pangu_I", "pangumotion": "RealMotion_pangu",
                 "llamamotion": "RealMotion_llama"}
RENAME = {"pangu_dim_mapper1": "llm_in", "pangu": "llm", "pangu_dim_mapper2": "llm_out",
          "llama_dim_mapper1": "llm_in", "llama": "llm", "llama_dim_mapper2": "llm_out"}


def abstract_model(cfg):
    return nnx.eval_shape(lambda: PanguMotion(cfg, rngs=nnx.Rngs(0)))


@pytest.mark.parametrize("preset", sorted(COUNTS))
def test_parameter_counts_match_upstream(preset):
    counts = param_counts(abstract_model(load_config(preset)))
    assert (counts["trainable"], counts["frozen"]) == COUNTS[preset]
    path = UPSTREAM / f"{UPSTREAM_FILE[preset]}_state_dict.json"
    if not path.exists():
        pytest.skip(f"{path} absent (../shared not mounted)")
    up = json.loads(path.read_text())["params_by_top_module"]
    assert counts["modules"] == {RENAME.get(k, k): v["total"] for k, v in up.items()}


def test_llm_arrays_are_frozen_not_params():
    model = abstract_model(load_config("tiny"))
    for path, var in nnx.to_flat_state(nnx.state(model.llm)):
        assert isinstance(var, Frozen) and not isinstance(var, nnx.Param), path
    paths = {"/".join(map(str, p)) for p, _ in nnx.to_flat_state(nnx.state(model))}
    assert "blocks/0/attn/q_proj/kernel" in paths
    assert "llm/layers/0/self_attn/out_proj/bias" in paths
    assert "lane_embed/first_conv/norm/var" in paths
    assert "hist_embed/levels/0/downsample/reduction/kernel" in paths


def test_full_size_forward_shapes_three_frames():
    cfg = load_config("pangumotion")
    B, N, M = 2, 24, 64
    model = abstract_model(cfg)
    graphdef, state = nnx.split(model)
    batch = random_batch(cfg, B=B, N=N, M=M)

    def run(state, batch):
        m = nnx.merge(graphdef, state)
        mem, outs = None, []
        for g in range(3):
            out, mem = m(frame(batch, g), mem, taps=True)
            outs.append(out)
        return outs, mem

    outs, mem = jax.eval_shape(run, state, batch)
    K, F, D, H = 6, 60, 128, 1536
    out = outs[-1]
    assert out["y_hat"].shape == (B, K, F, 2)
    assert out["pi"].shape == (B, K)
    assert out["y_hat_others"].shape == (B, N - 1, F, 2)
    assert out["taps"]["llm_in"].shape == (B, N + M, H)
    assert out["taps"]["post_norm"].shape == (B, N + M, D)
    assert mem["x_encoder"].shape == (B, N + M, D)
    assert mem["glo_y_hat"].shape == (B, K, F, 2)


def test_neighborhood_attention_matches_brute_force_loop():
    L, D, heads, k = 9, 8, 2, 5
    attn = Attention(D, heads, bias=True, rngs=nnx.Rngs(3))
    x = np.random.default_rng(0).normal(size=(2, L, D)).astype(np.float32)
    got = np.asarray(attn(jnp.asarray(x), mask=neighborhood_mask(L, k)))
    W = {n: (np.asarray(getattr(attn, n).kernel[...]), np.asarray(getattr(attn, n).bias[...]))
         for n in ("q_proj", "k_proj", "v_proj", "out_proj")}
    hd = D // heads
    want = np.zeros_like(got)
    for b in range(2):
        q, kk, v = (x[b] @ W[n][0] + W[n][1] for n in ("q_proj", "k_proj", "v_proj"))
        o = np.zeros((L, D))
        for i in range(L):
            s = min(max(i - k // 2, 0), L - k)           # NATTEN window start
            for h in range(heads):
                sl = slice(h * hd, (h + 1) * hd)
                logits = np.array([q[i, sl] @ kk[j, sl] for j in range(s, s + k)]) * hd ** -0.5
                p = np.exp(logits - logits.max())
                p /= p.sum()
                o[i, sl] = sum(p[j - s] * v[j, sl] for j in range(s, s + k))
        want[b] = o @ W["out_proj"][0] + W["out_proj"][1]
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_attention_row_without_keys_is_zero_not_nan():
    attn = Attention(8, 2, bias=False, rngs=nnx.Rngs(0))
    x = jnp.ones((1, 3, 8))
    out = attn(x, kv_valid=jnp.zeros((1, 3), bool))
    assert np.all(np.asarray(out) == 0.0)


@pytest.mark.parametrize("l_in,l_out", [(8, 15), (15, 30), (13, 25), (25, 50)])
def test_fpn_interpolation_matches_formula(l_in, l_out):
    x = np.random.default_rng(1).normal(size=(2, l_in, 3)).astype(np.float32)
    got = np.asarray(interpolate_linear(jnp.asarray(x), l_out))
    want = np.zeros((2, l_out, 3))
    for d in range(l_out):
        src = max((d + 0.5) * l_in / l_out - 0.5, 0.0)
        i0 = int(np.floor(src))
        i1 = min(i0 + 1, l_in - 1)
        w = src - i0
        want[:, d] = (1 - w) * x[:, i0] + w * x[:, i1]
    # float64 formula vs the float32 index arithmetic (torch's): source positions differ in ulps
    np.testing.assert_allclose(got, want, atol=1e-5)
    torch = pytest.importorskip("torch")
    ref = torch.nn.functional.interpolate(torch.from_numpy(x).transpose(1, 2), size=l_out,
                                          mode="linear", align_corners=False)
    np.testing.assert_allclose(got, ref.transpose(1, 2).numpy(), atol=1e-6)


def test_batchnorm_has_torch_semantics():
    torch = pytest.importorskip("torch")
    x = np.random.default_rng(2).normal(2.0, 3.0, size=(5, 7, 4)).astype(np.float32)
    bn = BatchNorm(4, momentum=0.1, eps=1e-5)
    ref = torch.nn.BatchNorm1d(4, momentum=0.1, eps=1e-5)
    tx = torch.from_numpy(x).reshape(-1, 4)
    for _ in range(2):
        got = np.asarray(bn(jnp.asarray(x), train=True))
        want = ref.train()(tx).detach().numpy().reshape(x.shape)
        np.testing.assert_allclose(got, want, atol=1e-5)
    np.testing.assert_allclose(np.asarray(bn.mean[...]), ref.running_mean.numpy(), atol=1e-6)
    np.testing.assert_allclose(np.asarray(bn.var[...]), ref.running_var.numpy(), atol=1e-5)
    got = np.asarray(bn(jnp.asarray(x), train=False))
    np.testing.assert_allclose(got, ref.eval()(tx).detach().numpy().reshape(x.shape), atol=1e-5)


def test_llm_layer_matches_numpy_reference():
    cfg = load_config("tiny").llm
    tensors = random_llm_weights(cfg, seed=4)
    stack = LLMStack(cfg, rngs=nnx.Rngs(0))
    load_llm_tensors(stack, tensors, cfg)
    rng = np.random.default_rng(5)
    B, S, H = 2, 6, cfg.hidden_size
    x = rng.normal(size=(B, S, H)).astype(np.float64)
    valid = np.ones((B, S), bool)
    valid[1, 4:] = False
    got = np.asarray(stack(jnp.asarray(x, jnp.float32), kv_valid=jnp.asarray(valid)))

    t = {k: v.astype(np.float64) for k, v in tensors.items()}
    p = "layers.0."

    def rms(v, w):
        return w * v / np.sqrt(np.mean(v ** 2, -1, keepdims=True) + cfg.rms_eps)

    def lin(v, name):
        y = v @ t[p + name + ".weight"].T
        return y + t[p + name + ".bias"] if (p + name + ".bias") in t else y

    h = rms(x, t[p + "input_layernorm.weight"])
    Hq, Hkv, Dh = cfg.num_heads, cfg.num_kv_heads, cfg.head_dim
    q = lin(h, "self_attn.q_proj").reshape(B, S, Hq, Dh)
    k = lin(h, "self_attn.k_proj").reshape(B, S, Hkv, Dh)
    v = lin(h, "self_attn.v_proj").reshape(B, S, Hkv, Dh)
    o = np.zeros((B, S, Hq, Dh))
    for hq in range(Hq):
        g = hq // (Hq // Hkv)                       # KV head g serves query heads g*r .. g*r+r-1
        s = np.einsum("bqd,bkd->bqk", q[:, :, hq], k[:, :, g]) / np.sqrt(Dh)
        s = np.where(valid[:, None, :], s, -np.inf)
        pr = np.exp(s - s.max(-1, keepdims=True))
        pr /= pr.sum(-1, keepdims=True)
        o[:, :, hq] = np.einsum("bqk,bkd->bqd", pr, v[:, :, g])
    h1 = x + lin(o.reshape(B, S, -1), "self_attn.out_proj")
    h2 = rms(h1, t[p + "post_attention_layernorm.weight"])
    gate = lin(h2, "mlp.gate_proj")
    out = h1 + lin(gate / (1 + np.exp(-gate)) * lin(h2, "mlp.up_proj"), "mlp.down_proj")
    want = rms(out, 1.0)
    np.testing.assert_allclose(got, want, atol=2e-5)


@nnx.jit
def _run_clip(m, b):
    mem, outs = None, []
    for g in range(b["x_valid"].shape[0]):
        out, mem = m(frame(b, g), mem)
        outs.append(out)
    return outs


def test_padding_values_do_not_change_real_outputs():
    cfg = load_config("tiny", ["model.trajectory_stream=true"])
    model = build_model(cfg, llm_tensors=random_llm_weights(cfg.llm, 0))
    batch = random_batch(cfg, B=2, N=8, M=16, seed=7, G=2)  # frame 2 runs both streams
    noisy = {k: v.copy() for k, v in batch.items()}
    rng = np.random.default_rng(8)
    pad_a = ~batch["x_key_valid"]                     # (G, B, N)
    pad_l = ~batch["lane_key_valid"]
    assert pad_a.any() and pad_l.any()
    for name in ("x_positions_diff", "x_velocity_diff", "x_angles", "x_centers"):
        v = noisy[name]
        noise = rng.normal(0, 5, v.shape).astype(v.dtype)
        mask = pad_a.reshape(pad_a.shape + (1,) * (v.ndim - 3))
        noisy[name] = np.where(mask, noise, v)
    noisy["x_type"] = np.where(pad_a, 3, batch["x_type"]).astype(np.int32)
    noisy["x_valid"] = np.where(pad_a[..., None], True, batch["x_valid"])
    for name in ("lane_positions", "lane_centers", "lane_angles"):
        v = noisy[name]
        noise = rng.normal(0, 5, v.shape).astype(v.dtype)
        mask = pad_l.reshape(pad_l.shape + (1,) * (v.ndim - 3))
        noisy[name] = np.where(mask, noise, v)
    noisy["lane_valid"] = np.where(pad_l[..., None], True, batch["lane_valid"])
    a = _run_clip(model, batch)
    b = _run_clip(model, noisy)
    changed = 0.0
    for oa, ob in zip(a, b):
        np.testing.assert_allclose(oa["y_hat"], ob["y_hat"], atol=1e-5)
        np.testing.assert_allclose(oa["pi"], ob["pi"], atol=1e-5)
        real = batch["x_key_valid"][0, :, 1:]
        np.testing.assert_allclose(np.asarray(oa["y_hat_others"])[real],
                                   np.asarray(ob["y_hat_others"])[real], atol=1e-5)
        changed = max(changed, float(np.abs(np.asarray(oa["y_hat_others"])[~real]
                                            - np.asarray(ob["y_hat_others"])[~real]).max()))
    assert changed > 1e-4  # the perturbation did reach the padded slots


def test_dropout_follows_the_key():
    cfg = load_config("tiny")
    model = build_model(cfg, llm_tensors=random_llm_weights(cfg.llm, 0))
    f = frame(random_batch(cfg, B=2, G=1), 0)
    graphdef, state = nnx.split(model)
    run = jax.jit(lambda s, f, k: nnx.merge(graphdef, s)(f, train=True, key=k)[0]["y_hat"])
    d1, d1b, d2 = (run(state, f, jax.random.key(i)) for i in (1, 1, 2))
    np.testing.assert_array_equal(d1, d1b)
    assert np.abs(np.asarray(d1) - np.asarray(d2)).max() > 1e-4


def test_forecaster_keeps_memory_like_the_clip_loop():
    from pmjax.model import Forecaster

    cfg = load_config("tiny")
    model = build_model(cfg, llm_tensors=random_llm_weights(cfg.llm, 0))
    batch = random_batch(cfg, B=1, N=8, M=16, seed=9, G=2)
    want = _run_clip(model, batch)
    fc = Forecaster(model)
    got = [fc.step(frame(batch, g)) for g in range(2)]
    for w, g in zip(want, got):
        np.testing.assert_allclose(np.asarray(w["y_hat"]), np.asarray(g["y_hat"]), atol=1e-5)
    fc.reset()
    again = fc.step(frame(batch, 1))  # without memory: a different answer
    assert np.abs(np.asarray(again["y_hat"]) - np.asarray(got[1]["y_hat"])).max() > 1e-6
    # a second stream (another Forecaster of the same graph, other weights) compiles nothing
    other = Forecaster(build_model(cfg, llm_tensors=random_llm_weights(cfg.llm, 1), seed=1))
    frames = [frame(batch, g) for g in range(2)]
    n0 = backend_compiles()
    out = [other.step(f) for f in frames]
    assert backend_compiles() == n0, "a second Forecaster recompiled its steps"
    assert np.abs(np.asarray(out[1]["y_hat"]) - np.asarray(got[1]["y_hat"])).max() > 1e-6
