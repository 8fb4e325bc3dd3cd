"""A fast forward of the frozen LLM block: token packing to bucketed sizes, GQA without
repeated K/V, optional bfloat16 weights stored once.

`fast_llm(stack, x, kv_valid, pack_tokens=True)` computes what `LLMStack(x, kv_valid)` computes
on the real tokens (padded positions of the result are zero when packing):
- pack_tokens: the real tokens of the whole batch are gathered into one (T, H) matrix, T the
  smallest of `pack_sizes(B * S)` that holds them, so the projections and the MLP (98 % of the
  FLOPs) run on (nearly) real tokens only; attention stays within each scene through a segment
  mask (T, T). Shapes must be static under jit, so every size is a branch of one `lax.switch`:
  a (B, S) grid compiles once, and only the chosen branch runs.
- GQA: q is viewed as (B, S, Hkv, r, Dh) and scored against k (B, S, Hkv, Dh) by einsum;
  K/V are never repeated.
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

from pmjax.layers import Frozen

__all__ = ["PACK_BUCKETS", "PACK_MULTIPLE", "pack_sizes", "fast_llm", "store_frozen"]

PACK_BUCKETS = 4      # packed sizes per grid: k / PACK_BUCKETS of B * S, k = 1 .. PACK_BUCKETS
                      # (each size is one more compiled copy of the block; 4 keeps compile short)
PACK_MULTIPLE = 16    # each rounded up to a multiple of this


def pack_sizes(total: int, buckets: int = PACK_BUCKETS, multiple: int = PACK_MULTIPLE) -> tuple[int, ...]:
    """Increasing static packed sizes for a grid of `total` tokens; the last is `total`."""
    sizes = {min(total, -(-(total * k // buckets) // multiple) * multiple) for k in range(1, buckets + 1)}
    return tuple(sorted(sizes | {total}))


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


def _tensors(layer) -> dict:
    a, m = layer.self_attn, layer.mlp
    get = lambda lin: (lin.kernel[...], None if lin.bias is None else lin.bias[...])
    w = {"in_norm": layer.input_layernorm.scale[...],
         "post_norm": layer.post_attention_layernorm.scale[...],
         "gate": m.gate_proj.kernel[...], "up": m.up_proj.kernel[...], "down": m.down_proj.kernel[...]}
    for k, lin in (("q", a.q_proj), ("k", a.k_proj), ("v", a.v_proj), ("o", a.out_proj)):
        w[k], w[k + "b"] = get(lin)
    return w


def _dot(x, w, b, dtype):
    y = jnp.einsum("...i,io->...o", x.astype(dtype), w.astype(dtype),
                   preferred_element_type=jnp.float32)
    return y if b is None else y + b.astype(jnp.float32)


def _rms(x, w, eps):
    return w.astype(jnp.float32) * (x * jax.lax.rsqrt(jnp.mean(x * x, -1, keepdims=True) + eps))


def _attention(h, w, heads, allowed, dtype):
    """h (B, S, H) float32 normed; allowed broadcastable to (B, Hkv, r, S, S) bool."""
    Hq, Hkv, Dh = heads
    B, S, _ = h.shape
    q = _dot(h, w["q"], w["qb"], dtype).reshape(B, S, Hkv, Hq // Hkv, Dh)      # (B, S, Hkv, r, Dh)
    k = _dot(h, w["k"], w["kb"], dtype).reshape(B, S, Hkv, Dh)
    v = _dot(h, w["v"], w["vb"], dtype).reshape(B, S, Hkv, Dh)
    s = jnp.einsum("bqgrd,bkgd->bgrqk", q.astype(dtype), k.astype(dtype),
                   preferred_element_type=jnp.float32) * Dh ** -0.5             # (B, Hkv, r, S, S)
    s = jnp.where(allowed, s, -jnp.inf)
    smax = jnp.max(s, -1, keepdims=True)
    e = jnp.where(allowed, jnp.exp(s - jnp.where(jnp.isfinite(smax), smax, 0.0)), 0.0)
    den = jnp.sum(e, -1, keepdims=True)
    p = e / jnp.where(den > 0, den, 1.0)                                        # empty rows -> 0
    o = jnp.einsum("bgrqk,bkgd->bqgrd", p.astype(dtype), v.astype(dtype),
                   preferred_element_type=jnp.float32).reshape(B, S, Hq * Dh)
    return _dot(o, w["o"], w["ob"], dtype)


def _layers(h, weights, eps, heads, allowed, dtype, taps=None, emit=None):
    for j, w in enumerate(weights):
        h = h + _attention(_rms(h, w["in_norm"], eps), w, heads, allowed, dtype)
        g = _rms(h, w["post_norm"], eps)
        h = h + _dot(jax.nn.silu(_dot(g, w["gate"], None, dtype)) * _dot(g, w["up"], None, dtype),
                     w["down"], None, dtype)
        if taps is not None:
            taps[f"llm.layers.{j}"] = emit(h)
    return h


def _plan(kv_valid):
    """kv_valid (B, S) -> index (B*S,): the real tokens' grid positions in order, then B*S
    (a zero row); dest (B*S,): each grid position's packed slot (B*S for padding)."""
    flat = kv_valid.reshape(-1)
    n = flat.shape[0]
    slot = jnp.cumsum(flat.astype(jnp.int32)) - 1
    dest = jnp.where(flat, slot, n)
    index = jnp.full((n,), n, jnp.int32).at[dest].set(jnp.arange(n, dtype=jnp.int32), mode="drop")
    return index, dest


def _packed(T, eps, heads, dtype, x, index, dest, weights, norm):
    """One branch: the first T slots of the plan (all real tokens fit); returns (B, S, H)."""
    B, S, H = x.shape
    idx = index[:T]                                                            # (T,)
    slot = idx < B * S
    segment = jnp.where(slot, idx // S, -1)
    allowed = (segment[:, None] == segment[None, :]) & slot[None, :]           # (T, T)
    rows = jnp.concatenate([x.reshape(B * S, H), jnp.zeros((1, H), x.dtype)])
    h = rows[idx][None].astype(jnp.float32)                                    # (1, T, H)
    h = _layers(h, weights, eps, heads, allowed[None, None, None], dtype)
    h = jnp.concatenate([_rms(h, norm, eps)[0], jnp.zeros((1, H), jnp.float32)])  # (T+1, H)
    return h[jnp.minimum(dest, T)].reshape(B, S, H)


def fast_llm(stack, x, kv_valid=None, pack_tokens: bool = True, taps: dict | None = None):
    """The LLMStack forward on x (B, S, H), kv_valid (B, S) bool -> (B, S, H) float32.

    Equal to `stack(x, kv_valid)` on real tokens in float32 (to rounding). Taps of the layers
    are only recorded without packing.
    """
    B, S, _ = x.shape
    if kv_valid is None:
        kv_valid = jnp.ones((B, S), bool)
    dtype = jnp.bfloat16 if stack.compute_dtype == "bfloat16" else jnp.float32
    weights = [_tensors(layer) for layer in stack.layers]
    a = stack.layers[0].self_attn
    heads = (a.num_heads, a.num_kv_heads, a.head_dim)
    eps = stack.norm.eps
    norm = stack.norm.scale[...]
    if not pack_tokens:
        allowed = kv_valid[:, None, None, None, :]
        h = _layers(x.astype(jnp.float32), weights, eps, heads, allowed, dtype, taps, lambda v: v)
        return _rms(h, norm, eps)
    sizes = pack_sizes(B * S)
    count = jnp.sum(kv_valid)
    branch = jnp.searchsorted(jnp.asarray(sizes), count)                       # first size >= count
    index, dest = _plan(kv_valid)
    fns = [functools.partial(_packed, T, eps, heads, dtype) for T in sizes]
    return jax.lax.switch(branch, fns, x, index, dest, weights, norm)
