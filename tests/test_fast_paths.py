"""Each fast implementation (pmjax/fast/, pmtorch/fast/) against the reference module it stands
in for: the same outputs and gradients to float32 rounding on tiny inputs, and the same state
(checkpoints and parity.naming see the reference tree)."""

import dataclasses

import numpy as np
import pytest

from pmcore.config import load_config
from pmcore.llm_weights import random_llm_weights

TOL = {"rtol": 1e-5, "atol": 1e-5}


# ============================================================== pmjax (pmjax/fast)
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
