"""A fast forward of the frozen LLM block: token packing to bucketed sizes, GQA without
repeated K/V, optional bfloat16 weights stored once.

`fast_llm(stack, x, kv_valid, pack_tokens=True)` computes what `LLMStack(x, kv_valid)` computes
on the real tokens (padded positions of the result are zero when packing):
- pack_tokens: the real tokens of the whole batch are gathered into one (T, H) matrix, T the
  smallest of `pack_sizes(B * S)` that holds them, so the projections and the MLP (98 % of the
  FLOPs) run on (nearly) real tokens only; attention runs within each scene on the (B, S)
  grid (q, k, v put back on it: B S^2 score pairs, not the T^2 of a segment mask). Shapes
  must be static under jit, so every size is a branch of one `lax.switch`: a (B, S) grid
  compiles once, and only the chosen branch runs.
- its own VJP (`_switch`): autodiff of a `lax.switch` makes every branch return the residuals
  of all branches (the others zero-filled), 4 sets for 4 sizes; the forward here returns one
  set in shapes all branches share, and the input gradient is a second switch over a
  hand-written backward (`_packed_grad`; the frozen weights get none). On the anchor batch's
  frame (B = 8, S = 112, 664 real tokens, Pangu layer) fwd + input gradient needs 169 MB of
  XLA temporary buffer instead of 432 MB, at the same speed (pmjax bench: peak RSS about
  550 MB lower).
- GQA: q is viewed as (B, S, Hkv, r, Dh) and scored against k (B, S, Hkv, Dh) by einsum;
  K/V are never repeated.
- the frozen kernels (in, out) are also kept transposed, (out, in), as `kernel_t`
  (`store_transposed`, which an LLMStack with llm.pack_tokens runs when built; whoever assigns
  the kernels, `load_llm_tensors` or parity.naming, then runs `refresh_transposed`): forward products
  x (T, in) . kernel_t (out, in) contract the minor axis of both operands, the input gradients
  dy . kernel the same, and XLA:CPU's dots run 1.5-1.7x faster that way at the 27-32 rows of a
  batch-1 clip's last frame, 1.15-1.2x at its ~90, 3-6 % at a training batch's ~670 rows than
  x . kernel (docs/PERFORMANCE.md, item 21). One more copy of the block in memory.
- compute_dtype "bfloat16": matmul inputs in bfloat16 with float32 accumulation, the residual
  stream, norms and softmax in float32. `store_frozen(stack, jnp.bfloat16)` keeps the frozen
  matrices in bfloat16 so that no step casts them again.

Shape letters: B batch, S tokens per scene, T packed tokens, H hidden, Hq / Hkv query / key-value
heads, r = Hq / Hkv, Dh head dim.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from flax import nnx

from pmcore.batching import PACK_BUCKETS, PACK_MULTIPLE, pack_sizes  # the shared sizes
from pmjax.layers import Frozen, FrozenCopy

__all__ = ["PACK_BUCKETS", "PACK_MULTIPLE", "pack_sizes", "fast_llm", "store_frozen",
           "store_transposed", "refresh_transposed"]


def store_frozen(stack: nnx.Module, dtype) -> int:
    """Casts the stack's Frozen matrices (ndim 2; norm vectors stay float32) to dtype, in place,
    once. Returns how many arrays were cast. Only for compute_dtype bfloat16 runs."""
    n = 0
    for _, sub in nnx.iter_modules(stack):
        for name, val in list(vars(sub).items()):
            if isinstance(val, Frozen) and val[...].ndim == 2 and val[...].dtype != dtype:
                val[...] = val[...].astype(dtype)
                n += 1
    return n


def _linears(layer) -> dict:
    a, m = layer.self_attn, layer.mlp
    return {"q": a.q_proj, "k": a.k_proj, "v": a.v_proj, "o": a.out_proj,
            "gate": m.gate_proj, "up": m.up_proj, "down": m.down_proj}


def store_transposed(stack: nnx.Module) -> int:
    """Keeps each frozen layer kernel (in, out) of the stack also as `kernel_t` (out, in), a
    FrozenCopy that `fast_llm`'s forward products use (the same sums, faster on XLA:CPU).
    (Re)computes every copy from its kernel; returns how many. Run it again whenever the
    kernels are assigned (`refresh_transposed` does that for the copies a model already has)."""
    n = 0
    for layer in stack.layers:
        for lin in _linears(layer).values():
            _copy_transposed(lin)
            n += 1
    return n


def _copy_transposed(lin) -> None:
    lin.kernel_t = FrozenCopy(jnp.array(lin.kernel[...].T))


def refresh_transposed(module: nnx.Module) -> int:
    """Recomputes every existing `kernel_t` under `module` from its kernel (after the kernels
    were assigned, e.g. by parity.naming.torch_to_jax); returns how many."""
    n = 0
    for _, sub in nnx.iter_modules(module):
        if isinstance(getattr(sub, "kernel_t", None), FrozenCopy):
            _copy_transposed(sub)
            n += 1
    return n


def _tensors(layer) -> dict:
    """The layer's frozen arrays by short name: "q" (in, out), "qb" its bias, "q_t" (out, in)
    where `store_transposed` kept one, ... and the two norm scales."""
    w = {"in_norm": layer.input_layernorm.scale[...],
         "post_norm": layer.post_attention_layernorm.scale[...]}
    for k, lin in _linears(layer).items():
        w[k] = lin.kernel[...]
        w[k + "b"] = None if getattr(lin, "bias", None) is None else lin.bias[...]
        kt = getattr(lin, "kernel_t", None)
        if isinstance(kt, FrozenCopy):
            w[k + "_t"] = kt[...]
    return w


def _acc(dtype):
    """The accumulation and residual dtype of compute dtype `dtype`: float32 for bfloat16 and
    float32, float64 for float64 (parity check --precision float64)."""
    return jnp.promote_types(dtype, jnp.float32)


def _dot(x, w, name, dtype):
    """The forward product of x (..., in) with w[name] plus its bias, float32: by the (out, in)
    copy w[name + "_t"] where there is one (both operands contracted on their minor axis)."""
    xt, b = x.astype(dtype), w.get(name + "b")
    if name + "_t" in w:
        y = jnp.einsum("...i,oi->...o", xt, w[name + "_t"].astype(dtype),
                       preferred_element_type=_acc(dtype))
    else:
        y = jnp.einsum("...i,io->...o", xt, w[name].astype(dtype),
                       preferred_element_type=_acc(dtype))
    return y if b is None else y + b.astype(_acc(dtype))


def _rms(x, w, eps):
    return w.astype(x.dtype) * (x * jax.lax.rsqrt(jnp.mean(x * x, -1, keepdims=True) + eps))


def _scene_attention(q, k, v, allowed, dtype):
    """q (B, Lq, Hkv, r, Dh), k, v (B, S, Hkv, Dh) float32, allowed broadcastable to
    (B, Hkv, r, Lq, S) bool -> (B, Lq, Hq*Dh) float32. Rows with no allowed key give zero."""
    B, Lq, Hkv, r, Dh = q.shape
    s = jnp.einsum("bqgrd,bkgd->bgrqk", q.astype(dtype), k.astype(dtype),
                   preferred_element_type=_acc(dtype)) * Dh ** -0.5             # (B, Hkv, r, Lq, S)
    s = jnp.where(allowed, s, -jnp.inf)
    smax = jnp.max(s, -1, keepdims=True)
    e = jnp.where(allowed, jnp.exp(s - jnp.where(jnp.isfinite(smax), smax, 0.0)), 0.0)
    den = jnp.sum(e, -1, keepdims=True)
    p = e / jnp.where(den > 0, den, 1.0)                                        # empty rows -> 0
    return jnp.einsum("bgrqk,bkgd->bqgrd", p.astype(dtype), v.astype(dtype),
                      preferred_element_type=_acc(dtype)).reshape(B, Lq, Hkv * r * Dh)


def _mlp_res(h, w, eps, dtype):
    """The MLP (without the residual) of h, and its gate and up projections (what its input
    gradient, `_mlp_t`, needs)."""
    g = _rms(h, w["post_norm"], eps)
    gate, up = _dot(g, w, "gate", dtype), _dot(g, w, "up", dtype)
    return _dot(jax.nn.silu(gate) * up, w, "down", dtype), gate, up


def _mlp(h, w, eps, dtype):
    return _mlp_res(h, w, eps, dtype)[0]


def _layer(h, w, eps, heads, allowed, dtype, n_query=None):
    """One layer on the padded grid h (B, S, H) float32; n_query: only the first n_query tokens
    are queries (every token a key) and (B, n_query, H) comes back."""
    Hq, Hkv, Dh = heads
    B, S, _ = h.shape
    hn = _rms(h, w["in_norm"], eps)
    hq = hn if n_query is None else hn[:, :n_query]
    q = _dot(hq, w, "q", dtype).reshape(B, hq.shape[1], Hkv, Hq // Hkv, Dh)
    k = _dot(hn, w, "k", dtype).reshape(B, S, Hkv, Dh)
    v = _dot(hn, w, "v", dtype).reshape(B, S, Hkv, Dh)
    h = (h if n_query is None else h[:, :n_query]) + _dot(
        _scene_attention(q, k, v, allowed, dtype), w, "o", dtype)
    return h + _mlp(h, w, eps, dtype)


def _layers(h, weights, eps, heads, allowed, dtype, taps=None, emit=None, n_query=None):
    last = len(weights) - 1
    for j, w in enumerate(weights):
        h = _layer(h, w, eps, heads, allowed, dtype, n_query if j == last else None)
        if taps is not None:
            taps[f"llm.layers.{j}"] = emit(_pad_queries(h, allowed.shape[-1]))
    return h


def _pad_queries(h, S):
    """(B, n, H) -> (B, S, H) with zero rows n..S-1."""
    B, n, H = h.shape
    return h if n == S else jnp.concatenate([h, jnp.zeros((B, S - n, H), h.dtype)], 1)


def _plan(kv_valid):
    """kv_valid (B, S) -> index (B*S,): the real tokens' grid positions in order, then B*S
    (a zero row); dest (B*S,): each grid position's packed slot (B*S for padding)."""
    flat = kv_valid.reshape(-1)
    n = flat.shape[0]
    slot = jnp.cumsum(flat.astype(jnp.int32)) - 1
    dest = jnp.where(flat, slot, n)
    index = jnp.full((n,), n, jnp.int32).at[dest].set(jnp.arange(n, dtype=jnp.int32), mode="drop")
    return index, dest


def _to_grid(a, slots, T):
    """Packed rows a (T, C) at `slots` (any int shape; >= T: padding) -> slots.shape + (C,),
    zero at padded positions. slots = dest.reshape(B, S) gives the (B, S, C) grid."""
    rows = jnp.concatenate([a, jnp.zeros((1, a.shape[-1]), a.dtype)])
    return rows[jnp.minimum(slots, T)]


def _to_rows(g, idx):
    """The (B, S, C) grid -> its rows idx (T,), index B*S giving a zero row."""
    B, S, C = g.shape
    return jnp.concatenate([g.reshape(B * S, C), jnp.zeros((1, C), g.dtype)])[idx]


def _pad_rows(a, rows):
    """(T, ...) -> (rows, ...) with zero rows T.. (a residual in the shape every branch shares)."""
    T = a.shape[0]
    return a if T == rows else jnp.concatenate([a, jnp.zeros((rows - T,) + a.shape[1:], a.dtype)])


def _packed(T, static, x, index, dest, kv_valid, weights, norm):
    """One branch: the first T slots of the plan (all real tokens fit). Returns ((B, S, H), res):
    res the residuals of the input gradient (`_packed_grad`), row arrays padded to B * S rows
    so that every branch returns the same shapes (the primal call drops them unused).

    Projections and the MLP run on the T packed rows; attention runs per scene on the (B, S)
    grid (q, k, v put back on the grid: B S^2 score pairs, not the T^2 of a segment mask).
    n_query: the last layer computes only the first n_query tokens of each scene as queries
    (the agents; every real token stays a key), on the (B, n_query) grid; other rows are zero.
    """
    eps, (Hq, Hkv, Dh), dtype, n_query = static
    B, S, H = x.shape
    idx = index[:T]                                                            # (T,)
    allowed = kv_valid[:, None, None, None, :]                                 # (B, 1, 1, 1, S)
    slots = dest.reshape(B, S)
    grid = lambda a: _to_grid(a, slots, T)
    rows = lambda a: _pad_rows(a, B * S)
    h = _to_rows(x.astype(_acc(dtype)), idx)                                   # (T, H)
    res = []
    last = len(weights) - 1
    for j, w in enumerate(weights):
        hn = _rms(h, w["in_norm"], eps)
        k = grid(_dot(hn, w, "k", dtype)).reshape(B, S, Hkv, Dh)
        v = grid(_dot(hn, w, "v", dtype)).reshape(B, S, Hkv, Dh)
        if n_query is not None and j == last:
            n, agents = n_query, slots[:, :n_query]                              # (B, n)
            q = _dot(_to_grid(hn, agents, T), w, "q", dtype)
            q = q.reshape(B, n, Hkv, Hq // Hkv, Dh)
            a = _to_grid(h, agents, T) + _dot(_scene_attention(q, k, v, allowed, dtype),
                                              w, "o", dtype)
            m, gate, up = _mlp_res(a, w, eps, dtype)
            a2 = a + m                                                          # (B, n, H)
            out = _rms(a2, norm, eps) * kv_valid[:, :n, None]
            res.append(dict(h=rows(h), q=q, k=k, v=v, h1=a, gate=gate, up=up, h2=a2))
            return _pad_queries(out, S), res
        q = grid(_dot(hn, w, "q", dtype)).reshape(B, S, Hkv, Hq // Hkv, Dh)
        o = _to_rows(_scene_attention(q, k, v, allowed, dtype), idx)            # (T, Hq*Dh)
        h1 = h + _dot(o, w, "o", dtype)
        m, gate, up = _mlp_res(h1, w, eps, dtype)
        res.append(dict(h=rows(h), q=q, k=k, v=v, h1=rows(h1), gate=rows(gate), up=rows(up)))
        h = h1 + m
    res.append(dict(h=rows(h)))
    return grid(_rms(h, norm, eps)), res


def _dot_t(dy, w, dtype):
    """The input gradient of `_dot(x, w, ...)`: dy (..., out) w^T -> (..., in), float32."""
    return jnp.einsum("...o,io->...i", dy.astype(dtype), w.astype(dtype),
                      preferred_element_type=_acc(dtype))


def _rms_t(x, w, eps, dy):
    return jax.vjp(lambda x: _rms(x, w, eps), x)[1](dy)[0]


def _mlp_t(h1, gate, up, w, eps, dtype, dy):
    """d/d h1 of _mlp(h1) (without the residual), from the saved gate and up projections."""
    dm = _dot_t(dy, w["down"], dtype)
    sig = jax.nn.sigmoid(gate)
    d_gate = dm * up * sig * (1.0 + gate * (1.0 - sig))                         # silu'
    d_up = dm * gate * sig                                                      # silu(gate)
    dg = _dot_t(d_gate, w["gate"], dtype) + _dot_t(d_up, w["up"], dtype)
    return _rms_t(h1, w["post_norm"], eps, dg)


def _packed_grad(T, static, res, index, dest, kv_valid, weights, norm, d_out):
    """The input gradient of one `_packed` branch: d_out (B, S, H) -> dx (B, S, H), from the
    residuals, by hand (the frozen weights get none). to_rows and to_grid are each other's
    transpose on the real tokens (a bijection between grid slots and packed rows)."""
    eps, (Hq, Hkv, Dh), dtype, n_query = static
    B, S, H = d_out.shape
    idx = index[:T]
    allowed = kv_valid[:, None, None, None, :]
    slots = dest.reshape(B, S)
    grid = lambda a: _to_grid(a, slots, T)
    cut = lambda a: a[:T]
    att = lambda q, k, v: _scene_attention(q, k, v, allowed, dtype)
    kv_t = lambda dk, dv, w: (_dot_t(_to_rows(dk.reshape(B, S, Hkv * Dh), idx), w["k"], dtype)
                              + _dot_t(_to_rows(dv.reshape(B, S, Hkv * Dh), idx), w["v"], dtype))
    last = len(weights) - 1
    if n_query is not None:
        n, agents = n_query, slots[:, :n_query]
        r, w = res[last], weights[last]
        h = cut(r["h"])
        d_a2 = _rms_t(r["h2"], norm, eps, d_out[:, :n] * kv_valid[:, :n, None])
        d_a = d_a2 + _mlp_t(r["h1"], r["gate"], r["up"], w, eps, dtype, d_a2)   # (B, n, H)
        dq, dk, dv = jax.vjp(att, r["q"], r["k"], r["v"])[1](_dot_t(d_a, w["o"], dtype))
        gather = lambda a: jax.vjp(lambda t: _to_grid(t, agents, T), a)[1]     # (B, n) <- rows
        d_hn = gather(h)(_dot_t(dq.reshape(B, n, Hq * Dh), w["q"], dtype))[0]
        d_hn = d_hn + kv_t(dk, dv, w)                                          # (T, H)
        d_h = gather(h)(d_a)[0] + _rms_t(h, w["in_norm"], eps, d_hn)
        layers = range(last - 1, -1, -1)
    else:
        d_h = _rms_t(cut(res[-1]["h"]), norm, eps, _to_rows(d_out, idx))
        layers = range(last, -1, -1)
    for j in layers:
        r, w = res[j], weights[j]
        h, h1 = cut(r["h"]), cut(r["h1"])
        d_h1 = d_h + _mlp_t(h1, cut(r["gate"]), cut(r["up"]), w, eps, dtype, d_h)
        d_o = grid(_dot_t(d_h1, w["o"], dtype))                                 # (B, S, Hq*Dh)
        dq, dk, dv = jax.vjp(att, r["q"], r["k"], r["v"])[1](d_o)
        d_hn = (_dot_t(_to_rows(dq.reshape(B, S, Hq * Dh), idx), w["q"], dtype)       # (T, H)
                + kv_t(dk, dv, w))
        d_h = d_h1 + _rms_t(h, w["in_norm"], eps, d_hn)
    return grid(d_h)


@functools.partial(jax.custom_vjp, nondiff_argnums=(0, 1))
def _switch(sizes, static, branch, x, index, dest, kv_valid, weights, norm):
    """The packed forward, one `lax.switch` branch per size. Its own VJP: autodiff of a switch
    returns every branch's residuals from whichever branch runs (the others zero-filled: 4x the
    memory and a zero fill per call), so the forward returns one shared set (`_packed`) and the
    backward is a second switch over `_packed_grad`."""
    fns = [lambda *a, T=T: _packed(T, static, *a)[0] for T in sizes]
    return jax.lax.switch(branch, fns, x, index, dest, kv_valid, weights, norm)


def _switch_fwd(sizes, static, branch, x, index, dest, kv_valid, weights, norm):
    fns = [functools.partial(_packed, T, static) for T in sizes]
    out, res = jax.lax.switch(branch, fns, x, index, dest, kv_valid, weights, norm)
    return out, (branch, res, index, dest, kv_valid, weights, norm)


def _switch_bwd(sizes, static, saved, d_out):
    branch, res, index, dest, kv_valid, weights, norm = saved
    fns = [functools.partial(_packed_grad, T, static) for T in sizes]
    dx = jax.lax.switch(branch, fns, res, index, dest, kv_valid, weights, norm, d_out)
    return None, dx, None, None, None, None, None


_switch.defvjp(_switch_fwd, _switch_bwd)


def fast_llm(stack, x, kv_valid=None, pack_tokens: bool = True, taps: dict | None = None,
             n_query: int | None = None):
    """The LLMStack forward on x (B, S, H), kv_valid (B, S) bool -> (B, S, H) float32.

    Equal to `stack(x, kv_valid)` on real tokens in float32 (to rounding). With `taps` (parity
    check) and packing, every layer's output goes on the grid as pmtorch's packed taps do (zero
    at padded positions; with n_query, the last layer's at its real queries only), from one
    static branch of all B * S slots instead of the switch. n_query (the last frame of a clip, whose memory is
    unused): the last layer computes only the first n_query tokens of each scene as queries
    (every real token stays a key); rows n_query.. come out zero (with packing, also the
    padded rows).
    """
    B, S, _ = x.shape
    if kv_valid is None:
        kv_valid = jnp.ones((B, S), bool)
    dtype = (jnp.bfloat16 if stack.compute_dtype == "bfloat16"
             else jnp.promote_types(x.dtype, jnp.float32))            # float64 in a float64 check
    weights = [_tensors(layer) for layer in stack.layers]
    a = stack.layers[0].self_attn
    heads = (a.num_heads, a.num_kv_heads, a.head_dim)
    eps = stack.norm.eps
    norm = stack.norm.scale[...]
    if not pack_tokens:
        allowed = kv_valid[:, None, None, None, :]
        h = _layers(x.astype(_acc(dtype)), weights, eps, heads, allowed, dtype, taps, lambda v: v,
                    n_query=n_query)
        return _pad_queries(_rms(h, norm, eps), S)
    index, dest = _plan(kv_valid)
    static = (eps, heads, dtype, n_query)
    if taps is not None:
        out, res = _packed(B * S, static, x.astype(_acc(dtype)), index, dest, kv_valid, weights,
                           norm)
        taps.update(_packed_taps(res, dest.reshape(B, S), kv_valid, n_query, len(weights)))
        return out
    sizes = pack_sizes(B * S)
    branch = jnp.searchsorted(jnp.asarray(sizes), jnp.sum(kv_valid))           # first size >= count
    return _switch(sizes, static, branch, x.astype(_acc(dtype)), index, dest, kv_valid, weights,
                   norm)


def _packed_taps(res, slots, kv_valid, n_query, layers: int) -> dict:
    """Each layer's output on the (B, S) grid from the residuals of `_packed` at all B * S slots:
    res[j]["h"] is layer j's input (res[layers]["h"] the last output), or with n_query the last
    layer's output is res[-1]["h2"] on the (B, n_query) grid."""
    B, S = slots.shape
    out = {}
    for j in range(layers):
        if n_query is not None and j == layers - 1:
            out[f"llm.layers.{j}"] = _pad_queries(res[j]["h2"] * kv_valid[:, :n_query, None], S)
        else:
            out[f"llm.layers.{j}"] = _to_grid(res[j + 1]["h"], slots, B * S)
    return out
