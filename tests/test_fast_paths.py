"""Each twin's fast paths (pmtorch/fast/, pmjax/fast/) against its reference tree
(`model.fast = false`): the same outputs, gradients and BatchNorm statistics."""

from __future__ import annotations

import dataclasses
import types
import warnings

import numpy as np
import pytest

from pmcore.config import ConfigError, load_config
from pmcore.llm_weights import random_llm_weights

NO_DROP = ["model.dropout=0.0", "model.attn_dropout=0.0", "model.drop_path=0.0",
           "model.agent_drop_path=0.0"]


# --------------------------------------------------------------------------------- pmtorch
def _torch_build(cfg):
    from pmtorch.model import build_model

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")      # random frozen weights
        return build_model(cfg, seed=0)


def _torch_rows(model):
    """Rows each encoder and the frozen block's k projection see, per call (forward hooks)."""
    rows = {"agents": [], "lanes": [], "llm": []}
    model.hist_embed.register_forward_hook(lambda m, i, o: rows["agents"].append(i[0].shape[0]))
    model.lane_embed.register_forward_hook(lambda m, i, o: rows["lanes"].append(i[0].shape[0]))
    k_proj = model.llm.layers[0].self_attn.k_proj
    k_proj.register_forward_hook(lambda m, i, o: rows["llm"].append(tuple(i[0].shape[:-1])))
    return rows


@pytest.mark.parametrize("buckets", ["off", "on"])
def test_torch_fast_train_step_equals_reference(buckets):
    """model.fast (the default: packed encoders, llm.pack_tokens) against model.fast = false:
    a three-frame clip loss (the last frame computes agent queries only), its outputs, every
    trainable gradient and the BatchNorm running statistics (outputs: of the real agents; the
    packed block leaves padded tokens zero, the padded grid computes them), in float64 so that summation
    order cannot hide a wrong count or a wrong row behind float32 rounding.

    The fast model encodes the valid agents (6 + 2 + 4 of 18 slots), the non-zero lanes plus
    one all-zero lane (7 + 3 + 4 + 1 of 21) and the real tokens (12 + 14 = 26 of 39); with
    model.pack_buckets = "on" (an NPU's "auto") those counts padded to pack_sizes (16, 16, 32)."""
    import torch

    from pmcore.batching import pack_size
    from pmtorch.loss import clip_loss
    from torch_fakes import fake_batch

    sets = NO_DROP + ["llm.pack_tokens=true", f"model.pack_buckets={buckets}"]
    cfgs = [load_config("tiny", sets + ["model.fast=false"]), load_config("tiny", sets)]
    b = fake_batch(cfgs[0], B=3, N=6, M=7, n_valid=[6, 2, 4], m_valid=[7, 3, 4], seed=5)
    G = cfgs[0].data.num_frames
    res = []
    for cfg in cfgs:
        model = _torch_build(cfg).double().train()
        rows = _torch_rows(model)
        loss, aux = clip_loss(model, b, cfg)
        out = aux["outputs"]
        loss.backward()
        bn = {k: v.clone() for k, v in model.state_dict().items() if "running" in k}
        grads = {n: p.grad for n, p in model.named_parameters() if p.requires_grad}
        res.append((rows, loss, out, grads, bn))
    (r0, l0, o0, g0, bn0), (r1, l1, o1, g1, bn1) = res
    assert r0 == {"agents": [18] * G, "lanes": [21] * G, "llm": [(3, 13)] * G}   # every slot
    T = 6 + 2 + 4 + 7 + 3 + 4
    if buckets == "on":
        assert r1 == {"agents": [pack_size(12, 18)] * G, "lanes": [pack_size(15, 21)] * G,
                      "llm": [(pack_size(T, 39),)] * G}
    else:
        assert r1 == {"agents": [12] * G, "lanes": [15] * G, "llm": [(T,)] * G}
    assert l0.dtype == torch.float64
    torch.testing.assert_close(l0, l1, atol=1e-12, rtol=1e-12)
    for k in ("y_hat", "pi"):
        torch.testing.assert_close(o0[k], o1[k], atol=1e-10, rtol=1e-10)
    others = torch.from_numpy(b["x_key_valid"][-1, :, 1:])  # padded agents' rows: undefined
    torch.testing.assert_close(o0["y_hat_others"][others], o1["y_hat_others"][others],
                               atol=1e-10, rtol=1e-10)
    assert g1["hist_embed.embed.weight"].abs().sum() > 0
    assert g1["lane_embed.first_conv.fc1.weight"].abs().sum() > 0
    assert g1["llm_in.weight"].abs().sum() > 0
    assert set(g0) == set(g1)
    for k in g0:
        torch.testing.assert_close(g0[k], g1[k], atol=1e-10, rtol=1e-8, msg=k)
    assert len(bn0) == 4
    for k in bn0:
        torch.testing.assert_close(bn0[k], bn1[k], atol=1e-10, rtol=1e-10, msg=k)


def test_torch_fast_frame_without_valid_agents_and_memory_taps():
    """A frame with no valid agent (nothing to gather) gives the reference's encoder values
    (zero agent features) and finite outputs; the packed block's per-layer taps and the new memory equal the
    reference's on the real tokens and are zero on padded ones."""
    import torch

    from pmcore.contract import frame
    from torch_fakes import fake_batch

    sets = NO_DROP + ["llm.pack_tokens=true"]
    ref_m = _torch_build(load_config("tiny", sets + ["model.fast=false"])).eval()
    fast_m = _torch_build(load_config("tiny", sets)).eval()
    b = fake_batch(ref_m.cfg, B=2, N=4, M=5, m_valid=[5, 2], seed=6)
    f = frame(b, 0)
    with torch.no_grad():
        ref, ref_mem = ref_m(f, None, taps=True)
        out, mem = fast_m(f, None, taps=True)
    kv = mem["x_valid"]
    assert not kv.all()
    for k in ("llm.layers.0", "llm"):
        torch.testing.assert_close(out["taps"][k][kv], ref["taps"][k][kv], atol=1e-5, rtol=1e-5)
        assert out["taps"][k][~kv].abs().max() == 0
    torch.testing.assert_close(mem["x_encoder"][kv], ref_mem["x_encoder"][kv], atol=1e-5, rtol=1e-5)
    f["x_key_valid"] = np.zeros_like(f["x_key_valid"])
    with torch.no_grad():
        out, _ = fast_m(f, None, taps=True)
        ref, _ = ref_m(f, None, taps=True)
    assert torch.count_nonzero(out["taps"]["hist_embed"]) == 0
    assert torch.isfinite(out["y_hat"]).all()
    for k in ("hist_embed", "lane_embed", "tokens"):   # the block's tokens: all padded now
        torch.testing.assert_close(out["taps"][k], ref["taps"][k], atol=1e-5, rtol=1e-5)


def test_torch_pack_buckets_setting():
    """model.pack_buckets: "auto" pads on an Ascend NPU only; "on" / "off" anywhere; anything
    else is refused, naming the key."""
    import torch

    from pmtorch.fast import bucketed

    npu, cpu = types.SimpleNamespace(type="npu"), torch.device("cpu")
    assert bucketed("auto", npu) and not bucketed("auto", cpu)
    assert bucketed("on", cpu) and not bucketed("off", npu)
    assert load_config("pangumotion").model.pack_buckets == "auto"
    with pytest.raises(ConfigError, match="model.pack_buckets"):
        load_config("tiny", ["model.pack_buckets=yes"])

@pytest.mark.parametrize("n_query", [None, 9])
def test_torch_fast_llm_equals_llm_stack(n_query):
    """pmtorch.fast.fast_llm against LLMStack.forward, two layers, on a batch of widely
    different sizes (much padding): the real tokens' outputs (with n_query: the wanted ones;
    the others come out zero) and the input gradients (every real token is a key, so unwanted
    ones get gradient too), exact and bucketed rows; in bfloat16 (autocast, as the model runs
    it) as close to float32 as the reference is."""
    import torch

    from pmbench import batches as pb
    from pmcore.llm_weights import random_llm_weights
    from pmtorch.device import llm_autocast
    from pmtorch.fast import fast_llm
    from pmtorch.llm import LLMStack

    cfg = load_config("tiny", ["llm.layers=[0, 1]"])
    stack = LLMStack(cfg.llm)
    stack.load_tensors(random_llm_weights(cfg.llm, 0))
    w = pb.wide_batch(cfg, 4)
    kv = torch.from_numpy(np.concatenate([w["x_key_valid"][1], w["lane_key_valid"][1]], 1))
    gen = torch.Generator().manual_seed(2)
    x = torch.randn(kv.shape + (cfg.llm.hidden_size,), generator=gen, requires_grad=True)
    wanted = kv.clone()
    if n_query is not None:
        wanted[:, n_query:] = False
    r = torch.randn(x.shape, generator=gen) * wanted[..., None]
    ref = stack(x, kv_valid=kv, n_query=n_query)
    g_ref, = torch.autograd.grad((ref * r).sum(), x)
    for bucketed in (False, True):
        y = fast_llm(stack, x, kv, n_query=n_query, bucketed=bucketed)
        g, = torch.autograd.grad((y * r).sum(), x)
        assert (y - ref)[wanted].abs().max().item() < 1e-5
        assert y[~wanted].abs().max().item() == 0.0
        assert (g - g_ref)[kv].abs().max().item() < 1e-5
        assert g[~kv].abs().max().item() == 0.0
        if n_query is not None:
            assert g[kv & ~wanted].abs().max().item() > 0
    with torch.no_grad(), warnings.catch_warnings(), llm_autocast("cpu", "bfloat16"):
        warnings.simplefilter("ignore")      # bfloat16 is emulated on an AVX2-only CPU
        y16 = fast_llm(stack, x, kv, n_query=n_query).float()
        ref16 = stack(x, kv_valid=kv, n_query=n_query).float()
    err = [float((a - ref.detach())[wanted].norm() / ref.detach()[wanted].norm()) for a in (y16, ref16)]
    assert 0 < err[0] < 3e-2 and err[0] < 2 * err[1] + 1e-3, err     # really bf16, as close

def test_torch_prepacked_linear_equals_module():
    """pmtorch.fast.llm.linear on a frozen float32 nn.Linear: without gradient at <=
    PREPACK_MAX_ROWS rows (oneDNN's pre-packed product) the module's values to float32
    rounding, again after the weight changes (packed again); with gradient, above the row
    limit and under autocast, the module itself."""
    import torch

    from pmtorch.fast.llm import PREPACK_MAX_ROWS, linear

    g = torch.Generator().manual_seed(4)
    mod = torch.nn.Linear(64, 96).requires_grad_(False)
    few = torch.randn(2, PREPACK_MAX_ROWS // 2, 64, generator=g)           # 128 rows, 3-D
    for _ in range(2):
        with torch.no_grad():
            y = linear(mod, few)
            ref = torch.nn.functional.linear(few.double(), mod.weight.double(), mod.bias.double())
            assert y.shape == (2, PREPACK_MAX_ROWS // 2, 96) and y.dtype == torch.float32
            assert (y.double() - ref).abs().max().item() < 1e-5 * ref.abs().max().item()
            mod.weight.mul_(-2.0)                                           # a new weight
    big = torch.randn(PREPACK_MAX_ROWS + 1, 64, generator=g, requires_grad=True)
    assert torch.equal(linear(mod, big), mod(big))
    (gx,) = torch.autograd.grad(linear(mod, big).sum(), big)
    assert torch.equal(gx, torch.ones(len(big), 96) @ mod.weight)
# ----------------------------------------------------------------------------- end pmtorch


# ----------------------------------------------------------------------------------- pmjax
# Each pmjax/fast module against the reference module it stands in for, on tiny inputs.
TOL = {"rtol": 1e-5, "atol": 1e-5}


def _jax_grads(module, x, r, call=None):
    """(output, d sum(out * r) / d params, d / d x) of an nnx module, one jitted call."""
    import jax
    import jax.numpy as jnp
    from flax import nnx

    graphdef, params, rest = nnx.split(module, nnx.Param, ...)
    call = call or (lambda m, x: m(x))

    def f(p, x):
        y = call(nnx.merge(graphdef, p, rest, copy=True), x)
        return jnp.sum(y * r), y

    (_, y), (gp, gx) = jax.jit(jax.value_and_grad(f, argnums=(0, 1), has_aux=True))(params, x)
    return np.asarray(y), {"/".join(map(str, k)): np.asarray(v.get_value())
                           for k, v in nnx.to_flat_state(gp)}, np.asarray(gx)


def _jax_same(ref, fast, x, r, call=None, tol=TOL):
    y0, p0, x0 = _jax_grads(ref, x, r, call)
    y1, p1, x1 = _jax_grads(fast, x, r, call)
    np.testing.assert_allclose(y1, y0, **tol)
    np.testing.assert_allclose(x1, x0, **tol)
    assert set(p0) == set(p1) and p0
    for k in p0:
        np.testing.assert_allclose(p1[k], p0[k], err_msg=k, **tol)


def _swapped(module, cls):
    import copy

    m = copy.deepcopy(module)
    m.__class__ = cls
    return m


@pytest.mark.parametrize("shape", [(7, 5), (3, 4, 5), (2, 3, 4, 5)])
def test_jax_rows_linear(shape):
    import jax.numpy as jnp
    from flax import nnx

    from pmjax.fast.layers import RowsLinear
    from pmjax.layers import linear

    rng = np.random.default_rng(0)
    ref = linear(5, 6, init="torch", rngs=nnx.Rngs(0))
    x = jnp.asarray(rng.normal(size=shape), jnp.float32)
    r = jnp.asarray(rng.normal(size=shape[:-1] + (6,)), jnp.float32)
    _jax_same(ref, _swapped(ref, RowsLinear), x, r)


@pytest.mark.parametrize("c_in,c_out,stride,bias,L", [(4, 8, 1, True, 30), (8, 16, 2, False, 15)])
def test_jax_im2col_conv1d(c_in, c_out, stride, bias, L):
    import jax.numpy as jnp
    from flax import nnx

    from pmjax.fast.layers import Im2colConv1d
    from pmjax.layers import Conv1d

    rng = np.random.default_rng(1)
    ref = Conv1d(c_in, c_out, 3, stride=stride, padding=1, bias=bias, rngs=nnx.Rngs(0))
    x = jnp.asarray(rng.normal(size=(3, L, c_in)), jnp.float32)
    r = jnp.asarray(rng.normal(size=(3, (L - 1) // stride + 1, c_out)), jnp.float32)
    _jax_same(ref, _swapped(ref, Im2colConv1d), x, r)


@pytest.mark.parametrize("train", [True, False])
def test_jax_channel_major_lane_encoder(train):
    import jax.numpy as jnp
    from flax import nnx

    from pmjax.fast.lane_encoder import ChannelMajorLaneEncoder
    from pmjax.lane_encoder import LaneEncoder

    cfg = load_config("tiny").model
    rng = np.random.default_rng(2)
    ref = LaneEncoder(cfg, rngs=nnx.Rngs(3))
    x = jnp.asarray(rng.normal(size=(10, 20, cfg.lane_in_chans)), jnp.float32)
    r = jnp.asarray(rng.normal(size=(10, cfg.embed_dim)), jnp.float32)
    weight = jnp.asarray([2, 1, 0, 1, 1, 3, 1, 0, 1, 1], jnp.float32)
    call = lambda m, x: m(x, weight=weight, train=train)
    fast = _swapped(ref, ChannelMajorLaneEncoder)
    _jax_same(ref, fast, x, r, call, tol={"rtol": 1e-4, "atol": 1e-5})
    if train:   # the running statistics move the same way
        ref(x, weight=weight, train=True)
        fast(x, weight=weight, train=True)
        for a, b in ((ref.first_conv.norm, fast.first_conv.norm),
                     (ref.second_conv.norm, fast.second_conv.norm)):
            np.testing.assert_allclose(b.mean[...], a.mean[...], rtol=1e-5, atol=1e-6)
            np.testing.assert_allclose(b.var[...], a.var[...], rtol=1e-5, atol=1e-6)


def _jax_stack(layers=(0,)):
    from flax import nnx

    from pmjax.llm import LLMStack

    cfg = load_config("tiny").llm
    cfg = dataclasses.replace(cfg, layers=list(layers))
    stack = LLMStack(cfg, rngs=nnx.Rngs(0))
    stack.load_tensors(random_llm_weights(cfg, 0))
    return stack


def _jax_packed(stack):
    """A copy of `stack` with the "llm" fast path installed (PackedLLMStack, TransposedLinear)."""
    import copy
    import types

    from pmjax import fast

    cfg = types.SimpleNamespace(llm=dataclasses.replace(stack.cfg, pack_tokens=True))
    return fast.install(copy.deepcopy(stack), cfg, ("llm",))


def test_jax_packed_llm_every_branch():
    """pmjax.fast.llm (PackedLLMStack on TransposedLinears) against LLMStack: values and input
    gradients for a token count in
    every packed size (the first size up to T = B * S), full and with agent queries only
    (n_query); padding gets no gradient; the taps (parity check) are the reference's."""
    import jax
    import jax.numpy as jnp
    from flax import nnx

    from pmcore.batching import pack_sizes
    from pmjax.fast.llm import fast_llm
    from pmjax.llm import LLMStack

    stack = _jax_stack((0, 1))
    packed = _jax_packed(stack)
    B, S, n = 3, 12, 4
    graphs = {"ref": nnx.split(stack), "pack": nnx.split(packed)}
    x = jax.random.normal(jax.random.key(0), (B, S, stack.cfg.hidden_size))
    r = jax.random.normal(jax.random.key(1), x.shape)

    def value_and_grad(kind, nq, x, kv, read):   # read: the output rows the loss reads
        def run(x):
            s = nnx.merge(*graphs[kind])
            return LLMStack.__call__(s, x, kv, None, nq) if kind == "ref" else s(x, kv, None, nq)
        y, vjp = jax.vjp(run, x)
        return y, vjp(r * read[..., None])[0]

    f = jax.jit(value_and_grad, static_argnums=(0, 1))
    sizes = pack_sizes(B * S)
    assert len(sizes) > 2 and sizes[-1] == B * S
    rng = np.random.default_rng(0)
    for count in [1, *sizes]:                 # count real tokens: branch = first size >= count
        kv = np.zeros(B * S, bool)
        kv[rng.choice(B * S, count, replace=False)] = True
        kv = kv.reshape(B, S)
        kv[:, 0] = True                       # every scene has a token (an agent)
        for nq in (None, n):
            read = kv if nq is None else kv & (np.arange(S) < n)
            args = (x, jnp.asarray(kv), jnp.asarray(read, jnp.float32))
            ref, g_ref = f("ref", nq, *args)
            y, g = f("pack", nq, *args)
            assert np.abs(np.asarray(ref - y))[read].max() < 1e-5, (count, nq)
            assert not np.asarray(y)[~read].any(), (count, nq)      # padded rows: zero
            assert np.abs(np.asarray(g_ref - g))[kv].max() < 1e-5, (count, nq)
            assert not np.asarray(g)[~kv].any(), (count, nq)         # padding: no gradient
            if (kv & ~read).any():                                   # keys only: gradient
                assert np.abs(np.asarray(g))[kv & ~read].max() > 0.0, (count, nq)
    taps_ref, taps_fast = {}, {}
    ref = stack(x, jnp.asarray(kv), taps_ref)
    y = fast_llm(packed, x, jnp.asarray(kv), taps_fast)
    assert set(taps_ref) == set(taps_fast) == {"llm.layers.0", "llm.layers.1"}
    for k in taps_ref:
        np.testing.assert_allclose(np.asarray(taps_fast[k])[kv], np.asarray(taps_ref[k])[kv], **TOL)
    np.testing.assert_allclose(np.asarray(y)[kv], np.asarray(ref)[kv], **TOL)


def test_jax_install_keeps_the_reference_state():
    """model.fast swaps module classes, and keeps the packed block's kernels transposed as well
    (FrozenCopy, recomputed when the kernels are loaded): the rest of the state (paths, kinds,
    values) of a built model is the reference tree's, and model.fast = false leaves every
    module a reference one."""
    from flax import nnx

    from pmjax import fast
    from pmjax.model import build_model

    sets = ["llm.pack_tokens=true"]
    on = build_model(load_config("tiny", sets + ["model.fast=true"]), seed=0)
    off = build_model(load_config("tiny", sets + ["model.fast=false"]), seed=0)
    flat = lambda m: {p: (type(v).__name__, np.asarray(v.get_value()))
                      for p, v in nnx.to_flat_state(nnx.state(m))}
    a, b = flat(on), flat(off)
    copies = {p for p, (kind, _) in a.items() if kind == "FrozenCopy"}   # kernel_t (out, in)
    assert len(copies) == 7 * len(on.llm.layers)
    for p in copies:
        np.testing.assert_array_equal(a[p][1], a[p[:-1] + ("kernel",)][1].T)
    a = {p: v for p, v in a.items() if p not in copies}
    assert set(a) == set(b)
    for p in a:
        assert a[p][0] == b[p][0] and np.array_equal(a[p][1], b[p][1]), p
    modules = lambda m: {type(s).__module__ for _, s in nnx.iter_modules(m)}
    assert "pmjax.fast.llm" in modules(on) and "pmjax.fast.layers" in modules(on)
    assert not any(name.startswith("pmjax.fast") for name in modules(off))
    assert set(fast.KEPT) <= set(fast.PATHS)


def test_jax_packed_llm_bfloat16():
    """compute_dtype bfloat16 with the frozen matrices stored in bfloat16 once (store_frozen):
    the packed block is the reference's bfloat16 block on the real tokens, and both are close
    to float32."""
    import jax
    import jax.numpy as jnp
    from flax import nnx

    from pmjax.fast.llm import fast_llm, store_frozen
    from pmjax.llm import LLMStack

    stack = _jax_stack()
    kv = jnp.asarray(np.arange(8)[None] < np.array([[5], [8], [2]]))
    x = jax.random.normal(jax.random.key(0), kv.shape + (stack.cfg.hidden_size,))
    y32 = np.asarray(stack(x, kv))
    stack.compute_dtype = "bfloat16"
    packed = _jax_packed(stack)
    assert store_frozen(stack, jnp.bfloat16) == 7
    assert store_frozen(packed, jnp.bfloat16) == 14           # and the kernel_t copies
    g, s = nnx.split(stack)
    ref = np.asarray(jax.jit(lambda s: LLMStack.__call__(nnx.merge(g, s), x, kv))(s))
    g, s = nnx.split(packed)
    y = np.asarray(jax.jit(lambda s: fast_llm(nnx.merge(g, s), x, kv))(s))
    real = np.asarray(kv)
    assert np.abs(y - ref)[real].max() < 0.05
    d = (y - y32)[real]
    assert 0 < np.abs(d).max() < 0.1 and np.linalg.norm(d) / np.linalg.norm(y32[real]) < 3e-2
