"""pmtorch model: upstream parameter counts, attention masks, FPN interpolation, init, padding."""

import json
import math
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from pmcore.config import load_config
from pmcore.contract import frame
from pmcore.masks import neighborhood_mask
from pmtorch.agent_encoder import interpolate_linear
from pmtorch.info import param_counts
from pmtorch.layers import Attention
from pmtorch.model import PanguMotion, build_model
from torch_fakes import fake_batch, pad_batch

UPSTREAM = Path(__file__).resolve().parents[2] / "shared" / "data" / "upstream"
PRESETS = {  # preset -> (upstream state-dict file, trainable, frozen) per ARCHITECTURE.md
    "realmotion_i": ("RealMotion_I", 1_923_153, 0),
    "realmotion": ("RealMotion", 2_908_233, 0),
    "pangumotion_i": ("RealMotion_pangu_I", 2_314_577, 35_398_656),
    "pangumotion": ("RealMotion_pangu", 2_749_393, 35_398_656),
    "llamamotion": ("RealMotion_llama", 3_404_753, 202_387_456),
}
RENAME = {"pangu_dim_mapper1": "llm_in", "pangu": "llm", "pangu_dim_mapper2": "llm_out",
          "llama_dim_mapper1": "llm_in", "llama": "llm", "llama_dim_mapper2": "llm_out"}


NO_DROP = ("model.dropout=0.0", "model.attn_dropout=0.0", "model.drop_path=0.0",
           "model.agent_drop_path=0.0")


def tiny(*overrides):
    return load_config("tiny", list(overrides))


def quiet_build(cfg, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return build_model(cfg, **kw)


@pytest.mark.parametrize("preset", list(PRESETS))
def test_parameter_counts_equal_upstream(preset):
    up, trainable, frozen = PRESETS[preset]
    with torch.device("meta"):  # llamamotion's 200M frozen parameters cost no memory
        model = PanguMotion(load_config(preset))
    c = param_counts(model)
    assert (c["trainable"], c["frozen"]) == (trainable, frozen)
    path = UPSTREAM / f"{up}_state_dict.json"
    if not path.exists():
        pytest.skip(f"{path} absent (needs ../shared)")
    ref = json.loads(path.read_text())
    assert ref["trainable_params"] == trainable and ref["frozen_params"] == frozen
    want = {RENAME.get(k, k): v["total"] for k, v in ref["params_by_top_module"].items()}
    assert c["modules"] == want
    buffers = {k for k, _ in model.named_buffers()}
    assert len(buffers) == len(ref["buffers"]) == 6


def _brute_attention(attn: Attention, x, allowed):
    """Per-query loop over the allowed keys, straight from the formula."""
    B, S, _ = x.shape
    H, dh = attn.num_heads, attn.head_dim
    q = attn.q_proj(x).view(B, S, H, dh)
    k = attn.k_proj(x).view(B, S, attn.num_kv_heads, dh)
    v = attn.v_proj(x).view(B, S, attn.num_kv_heads, dh)
    r = H // attn.num_kv_heads
    out = torch.zeros(B, S, H, dh, dtype=x.dtype)
    for b in range(B):
        for h in range(H):
            g = h // r
            for i in range(S):
                keys = [j for j in range(S) if allowed[b, i, j]]
                if not keys:
                    continue
                s = torch.stack([q[b, i, h] @ k[b, j, g] for j in keys]) / math.sqrt(dh)
                p = torch.softmax(s, 0)
                out[b, i, h] = sum(p[n] * v[b, j, g] for n, j in enumerate(keys))
    return attn.out_proj(out.reshape(B, S, H * dh))


@pytest.mark.parametrize("L,k", [(30, 3), (15, 3), (8, 5), (5, 5), (4, 5)])
def test_neighborhood_attention_vs_brute_force(L, k):
    torch.manual_seed(0)
    attn = Attention(8, 2, bias=True).double().eval()
    x = torch.randn(2, L, 8, dtype=torch.float64)
    mask = torch.from_numpy(neighborhood_mask(L, k))
    allowed = np.zeros((2, L, L), bool)
    for i in range(L):  # the NATTEN window rule, written out
        s = min(max(i - k // 2, 0), max(L - k, 0))
        allowed[:, i, s:s + k] = True
    assert np.array_equal(mask.numpy(), allowed[0])
    got = attn(x, mask=mask)
    torch.testing.assert_close(got, _brute_attention(attn, x, allowed), rtol=0, atol=1e-12)


def test_gqa_key_padding_and_empty_rows():
    torch.manual_seed(1)
    attn = Attention(16, 4, num_kv_heads=2, bias=True, head_dim=8).double().eval()
    x = torch.randn(2, 6, 16, dtype=torch.float64, requires_grad=True)
    kv_valid = torch.tensor([[1, 1, 1, 0, 0, 0], [1, 0, 1, 0, 1, 1]], dtype=torch.bool)
    mask = torch.ones(6, 6, dtype=torch.bool)
    mask[2] = False  # query 2 may attend nothing
    allowed = (kv_valid[:, None, :] & mask[None]).numpy()
    got = attn(x, kv_valid=kv_valid, mask=mask)
    torch.testing.assert_close(got, _brute_attention(attn, x, allowed), rtol=0, atol=1e-12)
    torch.testing.assert_close(got[:, 2], attn.out_proj.bias.expand(2, -1))
    got.sum().backward()
    assert torch.isfinite(x.grad).all()


@pytest.mark.parametrize("l_in,l_out", [(15, 30), (8, 15), (13, 25), (25, 50), (4, 9)])
def test_interpolate_linear_formula_and_torch(l_in, l_out):
    x = torch.randn(3, 5, l_in)
    got = interpolate_linear(x, l_out)
    ref = F.interpolate(x, size=l_out, mode="linear", align_corners=False)
    torch.testing.assert_close(got, ref, rtol=0, atol=1e-6)
    # the B.2 formula by hand (numpy, float64) at every output index
    xn = x.double().numpy()
    for j in range(l_out):
        src = max((j + 0.5) * l_in / l_out - 0.5, 0.0)
        i0 = min(int(math.floor(src)), l_in - 1)
        i1 = min(i0 + 1, l_in - 1)
        w = src - i0
        np.testing.assert_allclose(got[..., j].numpy(), xn[..., i0] * (1 - w) + xn[..., i1] * w,
                                   atol=1e-5, rtol=0)
    # gradients flow to the two source samples with weights (1 - w, w)
    xg = x.clone().requires_grad_(True)
    interpolate_linear(xg, l_out).sum().backward()
    ref_g = torch.zeros(l_in, dtype=torch.float64)
    for j in range(l_out):
        src = max((j + 0.5) * l_in / l_out - 0.5, 0.0)
        i0 = min(int(math.floor(src)), l_in - 1)
        ref_g[i0] += 1 - (src - i0)
        ref_g[min(i0 + 1, l_in - 1)] += src - i0
    torch.testing.assert_close(xg.grad[0, 0].double(), ref_g, atol=1e-5, rtol=0)


def test_initialisation_follows_upstream():
    cfg = load_config("pangumotion", ["llm.weights=random", "llm.allow_random=true",
                                      "llm.hidden_size=64", "llm.intermediate_size=128",
                                      "llm.num_heads=4", "llm.num_kv_heads=2", "llm.head_dim=16"])
    m = quiet_build(cfg, seed=3)
    mln = m.scene_interact.mln
    assert torch.all(mln.gamma.weight == 0) and torch.all(mln.gamma.bias == 1)
    assert torch.all(mln.beta.weight == 0) and torch.all(mln.beta.bias == 0)
    assert abs(m.actor_type_embed.std().item() - 0.02) < 0.003
    w = m.blocks[0].mlp.fc1.weight  # xavier: U(+-sqrt(6 / (in + out)))
    bound = math.sqrt(6 / sum(w.shape))
    assert w.abs().max() <= bound and w.abs().max() > 0.9 * bound
    assert torch.all(m.blocks[0].mlp.fc1.bias == 0)
    qkv = m.hist_embed.levels[0].blocks[0].attn.q_proj.weight  # fused (3d, d) xavier
    d = qkv.shape[1]
    assert qkv.abs().max() <= math.sqrt(6 / (4 * d))
    w = m.llm_in.weight  # torch default U(+-1/sqrt(fan_in)), not xavier
    assert w.abs().max() <= 1 / math.sqrt(w.shape[1]) and w.abs().max() > 0.9 / math.sqrt(w.shape[1])
    w = m.scene_interact.inter_blocks[0].mlp.fc1.weight
    assert w.abs().max() <= 1 / math.sqrt(w.shape[1])
    assert not any(p.requires_grad for p in m.llm.parameters())
    assert torch.all(m.llm.norm.weight == 1)
    m.train()
    assert m.training and not m.llm.training
    m2 = quiet_build(cfg, seed=3)
    assert all(torch.equal(a, b) for a, b in zip(m.state_dict().values(), m2.state_dict().values()))


@pytest.mark.parametrize("overrides", [(), ("model.trajectory_stream=true",
                                            "model.agent_attention=neighborhood",
                                            "model.attention_bias=true")])
def test_padding_invariance_eval(overrides):
    cfg = tiny(*overrides)
    model = quiet_build(cfg).eval()
    base = fake_batch(cfg, B=2, N=5, M=7, n_valid=[5, 3], m_valid=[7, 4], seed=2)
    padded = pad_batch(base, N=9, M=12)
    mem_a = mem_b = None
    with torch.no_grad():
        for g in range(cfg.data.num_frames):
            a, mem_a = model(frame(base, g), mem_a)
            b, mem_b = model(frame(padded, g), mem_b)
            torch.testing.assert_close(a["y_hat"], b["y_hat"], atol=2e-5, rtol=1e-5)
            torch.testing.assert_close(a["pi"], b["pi"], atol=2e-5, rtol=1e-5)
            torch.testing.assert_close(a["y_hat_others"], b["y_hat_others"][:, :4],
                                       atol=2e-5, rtol=1e-5)
    assert torch.isfinite(a["y_hat"]).all()


def test_taps_and_memory_shapes():
    cfg = tiny("model.trajectory_stream=true")
    model = quiet_build(cfg).eval()
    b = fake_batch(cfg, B=2, N=5, M=7)
    out, mem = model(frame(b, 0), None, taps=True)
    out, mem = model(frame(b, 1), mem, taps=True)
    t = out["taps"]
    D, H = cfg.model.embed_dim, cfg.llm.hidden_size
    assert t["tokens"].shape == (2, 12, D) and t["llm.layers.0"].shape == (2, 12, H)
    assert t["traj_interact"].shape == (2, 6, D)
    assert not torch.equal(t["y_hat_refined"], t["y_hat"])
    assert mem["glo_y_hat"].shape == (2, 6, 60, 2) and not mem["glo_y_hat"].requires_grad
    assert mem["x_encoder"].requires_grad  # the memory is not detached
    # glo_y_hat rotates back: glo @ R(theta) == y_hat (local = global @ R)
    th = torch.from_numpy(b["theta"][1])
    R = torch.stack([torch.stack([th.cos(), -th.sin()], -1), torch.stack([th.sin(), th.cos()], -1)], -2)
    back = torch.einsum("bkfi,bij->bkfj", mem["glo_y_hat"], R)
    torch.testing.assert_close(back, out["y_hat"].detach(), atol=1e-5, rtol=1e-5)


SAMPLES = Path(__file__).resolve().parents[2] / "shared" / "data" / "av2_samples"


def test_real_samples_batched_equals_alone(tmp_path):
    """The three real AV2 samples with targets: each scene's outputs (3 frames, eval mode) are
    the same batched together (padded to the largest) as alone."""
    if not SAMPLES.is_dir():
        pytest.skip(f"{SAMPLES} absent (needs ../shared)")
    from pmcore.batching import collate
    from pmcore.contract import model_arrays
    from pmcore.dataset import SceneDataset
    from pmcore.preprocess import preprocess

    cfg = tiny("model.trajectory_stream=true")
    preprocess(SAMPLES, tmp_path, cfg=cfg.data, progress=False, split="train")
    ids = ["00a0ec58-1fb9-4a2b-bfd7-f4e5da7a9eff", "0a0a2bb7-c4f4-44cd-958a-9ee15cb34aca",
           "0a1e6f0a-1817-4a98-b02e-db8c9327d151"]
    files = [next(tmp_path.rglob(f"{i}.npz")) for i in ids]
    ds = SceneDataset(files, cfg.data)
    samples = [ds[i] for i in range(3)]
    model = quiet_build(cfg).eval()

    def run(batch):
        arrays, mem = model_arrays(batch), None
        with torch.no_grad():
            for g in range(cfg.data.num_frames):
                out, mem = model(frame(arrays, g), mem)
        return out

    together = run(collate(samples, cfg))
    assert together["y_hat"].shape == (3, 6, 60, 2) and torch.isfinite(together["y_hat"]).all()
    for b, s in enumerate(samples):
        alone = run(collate([s], cfg))
        torch.testing.assert_close(together["y_hat"][b], alone["y_hat"][0], atol=5e-5, rtol=1e-4)
        torch.testing.assert_close(together["pi"][b], alone["pi"][0], atol=5e-5, rtol=1e-4)


def test_bfloat16_llm_block_close_to_float32():
    cfg32 = tiny()
    cfg16 = tiny("llm.compute_dtype=bfloat16")
    b = fake_batch(cfg32, B=2, N=5, M=7)
    outs = []
    for cfg in (cfg32, cfg16):
        model = quiet_build(cfg).eval()
        with torch.no_grad():
            out, _ = model(frame(b, 0), None, taps=True)
        outs.append(out)
    assert outs[1]["taps"]["llm"].dtype == torch.float32  # back to float32 after the block
    a, c = outs[0]["taps"]["llm"], outs[1]["taps"]["llm"]
    rel = float((a - c).norm() / a.norm())
    assert 0 < rel < 2e-2, rel


def test_batchnorm_row_weight_equals_repeated_rows():
    """BatchNorm(x, weight): row i counts weight[i] times. In training the outputs, the input
    gradient (each copy's cotangent summed onto its row) and the running statistics equal
    those of the rows repeated; in eval the weight changes nothing."""
    from pmtorch.layers import BatchNorm
    torch.manual_seed(0)
    x = torch.randn(6, 5, dtype=torch.float64)
    mult = torch.tensor([1, 1, 4, 1, 2, 1])
    src = torch.arange(6).repeat_interleave(mult)                   # each copy's row
    ct = torch.randn(len(src), 5, dtype=torch.float64)              # cotangent per copy

    def norm():
        bn = BatchNorm(5, momentum=0.1).double().train()
        with torch.no_grad():
            bn.weight.copy_(torch.linspace(0.5, 1.5, 5))
            bn.bias.copy_(torch.linspace(-0.5, 0.5, 5))
        return bn

    bn_r, x_r = norm(), x.clone().requires_grad_()
    y_r = bn_r(x_r[src])                                            # the repeated rows
    (y_r * ct).sum().backward()
    bn_m, x_m = norm(), x.clone().requires_grad_()
    y_m = bn_m(x_m, weight=mult.double())
    ct_m = torch.zeros_like(x).index_add_(0, src, ct)
    (y_m * ct_m).sum().backward()
    torch.testing.assert_close(y_m[src], y_r)
    torch.testing.assert_close(x_m.grad, x_r.grad)
    torch.testing.assert_close(bn_m.running_mean, bn_r.running_mean)
    torch.testing.assert_close(bn_m.running_var, bn_r.running_var)
    assert not torch.allclose(bn_m.running_var, torch.ones(5, dtype=torch.float64))  # updated
    bn_m.eval()
    torch.testing.assert_close(bn_m(x, weight=mult.double()), bn_m(x))


@pytest.mark.parametrize("l_in,l_out", [(15, 30), (8, 15), (13, 25), (25, 50), (4, 9)])
def test_interpolation_matrix_equals_interpolate(l_in, l_out):
    from pmcore.fpn import interpolation_matrix

    x = torch.randn(3, 5, l_in)
    mat = torch.from_numpy(interpolation_matrix(l_in, l_out).copy())
    torch.testing.assert_close(x @ mat.T, interpolate_linear(x, l_out), atol=1e-6, rtol=0)


def test_fpn_suffix_starts_by_hand():
    from pmcore.fpn import fpn_suffix_starts

    # 30 -> 15 -> 8: fpn_conv's last step reads 28, 29; rows 28, 29 of 15->30 read 13, 14;
    # rows 13, 14 of 8->15 read 6, 7 (src 6.7 and 7.23)
    assert fpn_suffix_starts([30, 15, 8]) == [28, 13, 6]
    assert fpn_suffix_starts([50, 25, 13]) == [48, 23, 11]


def _full_fpn(enc, x):
    """Upstream's whole top-down FPN over full maps, last step kept (the reference)."""
    x = enc.embed(x).transpose(1, 2)
    outs = []
    for level, norm in zip(enc.levels, enc.norms):
        nxt, xo = level(x)
        outs.append(norm(xo).transpose(1, 2))
        x = nxt
    lat = [conv(o) for conv, o in zip(enc.lateral_convs, outs)]
    for i in range(len(lat) - 1, 0, -1):
        lat[i - 1] = lat[i - 1] + interpolate_linear(lat[i], lat[i - 1].shape[-1])
    return enc.fpn_conv(lat[0])[:, :, -1]


@pytest.mark.parametrize("T", [30, 50])
def test_agent_encoder_suffix_fpn_equals_full(T):
    from pmtorch.agent_encoder import AgentEncoder

    cfg = load_config("tiny").model
    torch.manual_seed(0)
    enc = AgentEncoder(cfg).eval()
    x = torch.randn(6, cfg.agent_in_chans, T, requires_grad=True)
    got = enc(x)
    ref = _full_fpn(enc, x)
    torch.testing.assert_close(got, ref, atol=1e-5, rtol=1e-5)
    g1, = torch.autograd.grad(got.sum(), x)
    g2, = torch.autograd.grad(_full_fpn(enc, x).sum(), x)
    torch.testing.assert_close(g1, g2, atol=1e-5, rtol=1e-5)


def test_lane_encoder_shared_rows_equal_concat():
    from pmtorch.lane_encoder import LaneEncoder

    cfg = load_config("tiny").model
    torch.manual_seed(1)
    enc = LaneEncoder(cfg).train()
    x = torch.randn(7, 20, cfg.lane_in_chans)
    h = enc.first_conv(x)
    g = h.max(dim=1, keepdim=True).values.expand_as(h)
    ref = enc.second_conv(torch.cat([g, h], dim=-1)).max(dim=1).values
    torch.manual_seed(1)
    enc2 = LaneEncoder(cfg).train()
    torch.testing.assert_close(enc2(x), ref, atol=1e-5, rtol=1e-5)


def _numpy_pangu_layer(t: dict, cfg, x, valid):
    """One decoder layer and the unit RMSNorm in float64 numpy, from the weight file layout."""
    p = "layers.0."

    def rms(v, w):
        return w * v / np.sqrt(np.mean(v ** 2, -1, keepdims=True) + cfg.rms_eps)

    def lin(v, name):
        y = v @ t[p + name + ".weight"].T
        return y + t[p + name + ".bias"] if (p + name + ".bias") in t else y

    B, S, _ = x.shape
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
    return rms(out, 1.0)


def test_llm_layer_matches_numpy_reference():
    """LLMStack (the reference) and pmtorch.fast's packed block against a float64 numpy layer
    (pmjax's test of the same name): real tokens equal; the packed block leaves padded ones 0."""
    from pmcore.llm_weights import random_llm_weights
    from pmtorch.fast import fast_llm
    from pmtorch.llm import LLMStack

    cfg = load_config("tiny").llm
    tensors = random_llm_weights(cfg, seed=4)
    stack = LLMStack(cfg)
    stack.load_tensors(tensors)
    rng = np.random.default_rng(5)
    x = rng.normal(size=(2, 6, cfg.hidden_size))
    valid = np.ones((2, 6), bool)
    valid[1, 4:] = False
    want = _numpy_pangu_layer({k: v.astype(np.float64) for k, v in tensors.items()}, cfg, x, valid)
    xt, vt = torch.from_numpy(x).float(), torch.from_numpy(valid)
    with torch.no_grad():
        got = stack(xt, kv_valid=vt).double().numpy()
        packed = fast_llm(stack, xt, vt).double().numpy()
    np.testing.assert_allclose(got, want, atol=2e-5)
    np.testing.assert_allclose(packed[valid], want[valid], atol=2e-5)
    assert not packed[~valid].any()
