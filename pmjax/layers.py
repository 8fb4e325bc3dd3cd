"""Shared building blocks (docs/ARCHITECTURE.md "Shared building blocks").

Shape letters: B batch, L sequence, D width, H heads. Dropout and drop-path are active only when
a PRNG key is passed (the model passes one only with `train=True`); without a key they are the
identity, so `train=True, key=None` means "batch statistics, no dropout".
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from pmjax.prng import (GOLDEN, const_init, fmix32, key_words, split_key, uniform_init,
                        xavier_init)

__all__ = [
    "Frozen", "FrozenCopy", "keep_mask", "dropout", "drop_path", "gelu", "linear",
    "Conv1d", "layer_norm", "LayerNorm", "BatchNorm", "Mlp", "attention_probs",
    "attention_values", "Attention", "Block",
]


class Frozen(nnx.Variable):
    """An array that is part of the model but never trained (the LLM block)."""


class FrozenCopy(Frozen):
    """A Frozen array derived from another one of the model (pmjax.fast.llm.TransposedLinear's
    kernel stored transposed). Not a weight of its own: never saved (checkpoints leave out
    every Frozen), converted (parity.naming skips it) or counted (pmjax.info);
    `pmjax.fast.refresh` recomputes it after the kernels are assigned."""


def keep_mask(shape, p: float, key):
    """Bool mask of `shape`, each entry False with probability p, a pure function of `key`.

    Counter-based: entry i is kept when fmix32(fmix32(i * golden + a) ^ b) >= round(p 2^32),
    (a, b) the key's seed words. About 20x cheaper at run time than jax.random.bernoulli on
    XLA:CPU (whose rng_bit_generator expands to slow serial code: it was a third of a
    RealMotion train step) and it fuses into its consumer; not a cryptographic stream, but
    the masks of different keys and of neighbouring entries are independent to the
    statistics dropout needs (tests/test_jax_dropout.py). This generator defines which units
    drop in every pmjax run (the README main job's metrics depend on it), so it is the
    reference's, not a fast path.
    """
    a, b = key_words(key)
    n = math.prod(shape)
    if n >= 2 ** 32:
        raise ValueError(f"keep_mask: {n} entries do not fit the 32-bit counter (shape {shape})")
    i = jax.lax.iota(jnp.uint32, n).reshape(shape)
    h = fmix32(fmix32(i * jnp.uint32(GOLDEN) + a) ^ b)
    threshold = min(int(round(p * 2.0 ** 32)), 2 ** 32 - 1)
    return h >= jnp.uint32(threshold)


def dropout(x, p: float, key):
    """Inverted dropout (zero with probability p, scale 1 / (1 - p)) with `keep_mask`;
    identity when key is None or p == 0 (pmtorch: unless training)."""
    if key is None or p <= 0.0:
        return x
    if p >= 1.0:
        return jnp.zeros_like(x)
    keep = keep_mask(x.shape, p, key)
    return jnp.where(keep, x / (1.0 - p), 0.0).astype(x.dtype)


def drop_path(x, p: float, key):
    """Per-sample stochastic depth on axis 0, scaled by 1 / keep; identity without a key."""
    if key is None or p <= 0.0:
        return x
    if p >= 1.0:
        return jnp.zeros_like(x)
    keep = keep_mask((x.shape[0],) + (1,) * (x.ndim - 1), p, key)
    return jnp.where(keep, x / (1.0 - p), 0.0).astype(x.dtype)


def gelu(x):
    """Exact (erf) GELU, as torch.nn.GELU()."""
    return jax.nn.gelu(x, approximate=False)


def linear(d_in: int, d_out: int, *, bias: bool = True, init: str = "xavier",
           rngs: nnx.Rngs) -> nnx.Linear:
    """An nnx.Linear (kernel (in, out), bias) with an upstream initialisation (UPSTREAM_SPEC
    B.9, C.4), drawn when it is built (pmtorch: a post-pass, pmtorch/init.py; docs/ARCHITECTURE.md,
    twin-specific files).

    init: "xavier" (xavier-uniform kernel, zero bias), "xavier_fused3" (xavier on a fused
    (3*d_out, d_in) qkv matrix, zero bias), "torch" (torch default: kernel and bias
    U(+-1/sqrt(d_in))), "torch_zero_bias" (torch-default kernel, zero bias), "zeros".
    """
    zeros = const_init(0.0)
    if init == "xavier":
        k, b = xavier_init(), zeros
    elif init == "xavier_fused3":
        k, b = uniform_init(math.sqrt(6.0 / (d_in + 3 * d_out))), zeros
    elif init == "torch":
        k = b = uniform_init(1.0 / math.sqrt(d_in))
    elif init == "torch_zero_bias":
        k, b = uniform_init(1.0 / math.sqrt(d_in)), zeros
    elif init == "zeros":
        k = b = zeros
    else:
        raise ValueError(f"unknown linear init {init!r}")
    return nnx.Linear(d_in, d_out, use_bias=bias, kernel_init=k, bias_init=b, rngs=rngs)


class Conv1d(nnx.Conv):
    """torch.nn.Conv1d's arguments on (B, L, C) inputs: nnx.Conv's leaves kernel (K, I, O),
    bias (O,), torch's default init U(+-1/sqrt(I * K)) for both."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, stride: int = 1,
                 padding: int = 0, bias: bool = True, *, rngs: nnx.Rngs):
        init = uniform_init(1.0 / math.sqrt(in_channels * kernel_size))
        super().__init__(in_channels, out_channels, (kernel_size,), (stride,),
                         padding=((padding, padding),), use_bias=bias, kernel_init=init,
                         bias_init=init, rngs=rngs)


def layer_norm(x, eps: float):
    """LayerNorm without affine parameters, two-pass variance."""
    mean = jnp.mean(x, axis=-1, keepdims=True)
    var = jnp.mean(jnp.square(x - mean), axis=-1, keepdims=True)
    return (x - mean) * jax.lax.rsqrt(var + eps)


def LayerNorm(dim: int, eps: float, *, rngs: nnx.Rngs) -> nnx.LayerNorm:
    """nnx.LayerNorm with torch numerics (leaves `scale`, `bias`)."""
    return nnx.LayerNorm(dim, epsilon=eps, use_fast_variance=False, scale_init=const_init(1.0),
                         bias_init=const_init(0.0), rngs=rngs)


class BatchNorm(nnx.Module):
    """torch BatchNorm1d over (n, C) rows (any leading axes; channels last).

    Training: normalise with the biased batch variance, update running stats as
    `new = (1 - momentum) * old + momentum * batch`, with the unbiased variance for `var`.
    Eval: normalise with the running stats. Leaves: scale, bias (Param), mean, var (BatchStat).
    """

    def __init__(self, num_features: int, eps: float = 1e-5, momentum: float = 0.1):
        one, zero = np.ones((num_features,), np.float32), np.zeros((num_features,), np.float32)
        self.scale = nnx.Param(jnp.asarray(one))
        self.bias = nnx.Param(jnp.asarray(zero))
        self.mean = nnx.BatchStat(jnp.asarray(zero))
        self.var = nnx.BatchStat(jnp.asarray(one))
        self.momentum = momentum
        self.eps = eps

    def __call__(self, x, weight=None, train: bool = False):
        """x (..., C) -> (..., C). weight (training only): x's shape without the channel axis;
        row i counts weight[i] times in the batch statistics (0 leaves it out). Without it
        every row counts once."""
        return self.over_axis(x, -1, weight, train)

    def over_axis(self, x, axis: int, weight=None, train: bool = False):
        """`__call__` with the channels on `axis` (pmjax.fast's channel-major lane encoder)."""
        axis = axis % x.ndim
        axes = tuple(a for a in range(x.ndim) if a != axis)
        shape = tuple(-1 if a == axis else 1 for a in range(x.ndim))     # per-channel broadcast
        if train:
            if weight is None:
                n = math.prod(x.shape[a] for a in axes)
                mean = jnp.mean(x, axis=axes)
                var = jnp.mean(jnp.square(x - mean.reshape(shape)), axis=axes)
                unbiased = var * (n / max(n - 1, 1))
            else:
                w = jnp.expand_dims(jnp.asarray(weight, x.dtype), axis)       # channel axis of 1
                w = jnp.broadcast_to(w, tuple(1 if a == axis else x.shape[a] for a in range(x.ndim)))
                n = jnp.sum(w)
                safe = jnp.maximum(n, 1)                                     # no counted row: 0, not NaN
                mean = jnp.sum(x * w, axis=axes) / safe
                var = jnp.sum(jnp.square(x - mean.reshape(shape)) * w, axis=axes) / safe
                unbiased = var * (n / jnp.maximum(n - 1, 1))
            m = self.momentum
            self.mean[...] = (1 - m) * self.mean[...] + m * jax.lax.stop_gradient(mean)
            self.var[...] = (1 - m) * self.var[...] + m * jax.lax.stop_gradient(unbiased)
        else:
            mean, var = self.mean[...], self.var[...]
        c = lambda v: v.reshape(shape)
        return (x - c(mean)) * c(jax.lax.rsqrt(var + self.eps)) * c(self.scale[...]) + c(self.bias[...])


class Mlp(nnx.Module):
    """fc1 -> act -> dropout -> fc2 -> dropout; exact (erf) GELU. (..., in) -> (..., out).
    init: the `linear` init of both layers (pmjax only, see `linear`)."""

    def __init__(self, in_features: int, hidden: int, out_features: int | None = None,
                 act: str = "gelu", drop: float = 0.0, *, init: str = "xavier", rngs: nnx.Rngs):
        self.fc1 = linear(in_features, hidden, init=init, rngs=rngs)
        self.fc2 = linear(hidden, out_features or in_features, init=init, rngs=rngs)
        if act not in ("gelu", "relu"):
            raise ValueError(f"Mlp act must be gelu or relu, got {act!r}")
        self.act = act
        self.drop = drop

    def __call__(self, x, key=None):
        k1, k2 = split_key(key, 2)
        x = self.fc1(x)
        x = gelu(x) if self.act == "gelu" else jax.nn.relu(x)
        x = dropout(x, self.drop, k1)
        x = self.fc2(x)
        return dropout(x, self.drop, k2)


def attention_probs(q, k, allowed):
    """Softmax attention probabilities of q (B, Lq, H, Dh) against k (B, Lk, Hkv, Dh): KV
    head g serves query heads g*r .. g*r+r-1 (r = H / Hkv). allowed: bool, broadcastable to
    (B, H, Lq, Lk), True = may attend; a query row with no allowed key gets zeros. Scores
    scaled by Dh^-0.5, accumulated and soft-maxed in float32 (float64 inputs: float64)
    -> (B, H, Lq, Lk)."""
    rep = q.shape[2] // k.shape[2]
    if rep > 1:
        k = jnp.repeat(k, rep, axis=2)                                     # (B, Lk, H, Dh)
    acc = jnp.promote_types(q.dtype, jnp.float32)                       # float32 or wider
    s = jnp.einsum("bqhd,bkhd->bhqk", q, k, preferred_element_type=acc) * q.shape[-1] ** -0.5
    s = jnp.where(allowed, s, -jnp.inf)
    smax = jnp.max(s, axis=-1, keepdims=True)
    smax = jnp.where(jnp.isfinite(smax), smax, 0.0)
    e = jnp.where(allowed, jnp.exp(s - smax), 0.0)
    denom = jnp.sum(e, axis=-1, keepdims=True)
    return e / jnp.where(denom > 0, denom, 1.0)


def attention_values(p, v):
    """p (B, H, Lq, Lk) (`attention_probs`, in v's dtype), v (B, Lk, Hkv, Dh) -> (B, Lq, H*Dh),
    accumulated in float32 (float64 inputs: float64)."""
    rep = p.shape[1] // v.shape[2]
    if rep > 1:
        v = jnp.repeat(v, rep, axis=2)
    acc = jnp.promote_types(v.dtype, jnp.float32)
    o = jnp.einsum("bhqk,bkhd->bqhd", p, v, preferred_element_type=acc)
    return o.reshape(o.shape[0], o.shape[1], -1)


class Attention(nnx.Module):
    """Multi-head (grouped-query) attention with separate q/k/v/out projections.

    `attn(x (B, Lq, D), kv (B, Lk, D) = x, kv_valid (B, Lk) bool, mask (Lq, Lk) | (B, Lq, Lk)
    bool) -> (B, Lq, D)`. True in kv_valid / mask means "may attend". A query row with no
    allowed key yields zeros (then out_proj). KV head g serves query heads g*r .. g*r+r-1.
    qkv_init / out_init (pmjax only): `linear` init names (biases start at zero either way).
    """

    def __init__(self, dim: int, num_heads: int, num_kv_heads: int | None = None,
                 bias: bool = True, head_dim: int | None = None, attn_drop: float = 0.0,
                 proj_drop: float = 0.0, *, qkv_init: str = "xavier", out_init: str = "xavier",
                 rngs: nnx.Rngs):
        self.num_heads = num_heads
        self.num_kv_heads = num_kv_heads or num_heads
        if num_heads % self.num_kv_heads:
            raise ValueError(f"num_heads {num_heads} not a multiple of {self.num_kv_heads}")
        self.head_dim = head_dim or dim // num_heads
        q_out, kv_out = num_heads * self.head_dim, self.num_kv_heads * self.head_dim
        zb = {"torch": "torch_zero_bias"}.get
        self.q_proj = linear(dim, q_out, bias=bias, init=zb(qkv_init, qkv_init), rngs=rngs)
        self.k_proj = linear(dim, kv_out, bias=bias, init=zb(qkv_init, qkv_init), rngs=rngs)
        self.v_proj = linear(dim, kv_out, bias=bias, init=zb(qkv_init, qkv_init), rngs=rngs)
        self.out_proj = linear(q_out, dim, bias=bias, init=zb(out_init, out_init), rngs=rngs)
        self.attn_drop = attn_drop
        self.proj_drop = proj_drop

    def __call__(self, x, kv=None, kv_valid=None, mask=None, key=None):
        k1, k2 = split_key(key, 2)
        kv = x if kv is None else kv
        out = self.attend(self.q_proj(x), self.k_proj(kv), self.v_proj(kv), kv_valid, mask, key=k1)
        return dropout(self.out_proj(out), self.proj_drop, k2)

    def attend(self, q, k, v, kv_valid=None, mask=None, key=None):
        """The attention between projections: q (B, Lq, Hq*Dh), k, v (B, Lk, Hkv*Dh) ->
        (B, Lq, Hq*Dh), the input of out_proj. kv_valid, mask as in __call__; key: the
        attention dropout's."""
        B, Lq, _ = q.shape
        Lk = k.shape[1]
        q = q.reshape(B, Lq, self.num_heads, self.head_dim)                    # (B, Lq, H, Dh)
        k = k.reshape(B, Lk, self.num_kv_heads, self.head_dim)                 # (B, Lk, Hkv, Dh)
        v = v.reshape(B, Lk, self.num_kv_heads, self.head_dim)
        allowed = jnp.ones((B, 1, Lq, Lk), bool)
        if kv_valid is not None:
            allowed = allowed & kv_valid[:, None, None, :]
        if mask is not None:
            mask = jnp.asarray(mask, bool)
            allowed = allowed & (mask[None, None] if mask.ndim == 2 else mask[:, None])
        p = attention_probs(q, k, allowed)                                     # (B, H, Lq, Lk)
        p = dropout(p.astype(q.dtype), self.attn_drop, key)
        return attention_values(p, v).astype(q.dtype)                          # (B, Lq, H*Dh)


class Block(nnx.Module):
    """Pre-norm transformer block: x + dp(attn(norm1 x)), then x + dp(mlp(norm2 x)). (B, L, D).
    The q/k/v projections start xavier on their stacked (3D, D) matrix where upstream fuses
    them (bias True: the agent encoder's qkv, nn.MultiheadAttention), else one by one."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0, bias: bool = True,
                 drop: float = 0.0, attn_drop: float = 0.0, drop_path: float = 0.0,
                 ln_eps: float = 1e-5, proj_drop: float = 0.0, *, rngs: nnx.Rngs):
        self.norm1 = LayerNorm(dim, ln_eps, rngs=rngs)
        self.attn = Attention(dim, num_heads, bias=bias, attn_drop=attn_drop,
                              proj_drop=proj_drop,
                              qkv_init="xavier_fused3" if bias else "xavier", rngs=rngs)
        self.norm2 = LayerNorm(dim, ln_eps, rngs=rngs)
        self.mlp = Mlp(dim, int(dim * mlp_ratio), dim, drop=drop, rngs=rngs)
        self.drop_path = drop_path

    def __call__(self, x, kv_valid=None, mask=None, key=None):
        k1, k2, k3, k4 = split_key(key, 4)
        x = x + drop_path(self.attn(self.norm1(x), kv_valid=kv_valid, mask=mask, key=k1),
                          self.drop_path, k2)
        return x + drop_path(self.mlp(self.norm2(x), key=k3), self.drop_path, k4)
