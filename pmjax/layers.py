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

__all__ = [
    "Frozen", "FrozenCopy", "split_key", "keep_mask", "uniform_init", "normal_init", "const_init", "xavier_init", "dropout", "drop_path", "gelu", "Linear", "linear", "Conv1d", "conv1d", "layer_norm",
    "LayerNorm", "BatchNorm", "Mlp", "Attention", "Block",
]


class Frozen(nnx.Variable):
    """An array that is part of the model but never trained (the LLM block)."""


class FrozenCopy(Frozen):
    """A Frozen array derived from another one of the model (pmjax.packing.store_transposed:
    a frozen kernel stored transposed as well, for faster products). Not a weight of its own:
    never saved (checkpoints leave out every Frozen), converted (parity.naming skips it) or
    counted (pmjax.info); `refresh_transposed` recomputes it after the kernels are assigned."""


def split_key(key, n: int) -> list:
    """n independent keys, or n Nones when `key` is None (dropout off).

    A child is the pair (parent seed, salt): the salt is a Python int hashed from the
    parent's salt and the child index, so splitting costs nothing at run time and adds no
    HLO; `keep_mask` folds the salt into its counter hash as a constant. (jax.random.split
    ran threefry, which XLA:CPU compiles into a 5-trip while loop per split: 95 loops and
    ~1200 copies in a RealMotion train step.) `split_key_array` gives array seeds (one
    fused hash) where keys must be stacked, as for lax.scan.
    """
    if key is None:
        return [None] * n
    base, salt = key if isinstance(key, tuple) else (key, 0)
    return [(base, _fmix32_int(_fmix32_int(salt ^ 0x5BD1E995) + j + 1)) for j in range(n)]


def split_key_array(key, n: int):
    """(n, 2) uint32 child seeds of `key` (a PRNG key, seed array or split_key child), hashed
    from its words; None when key is None."""
    if key is None:
        return None
    a, b = _key_words(key)
    i = jax.lax.iota(jnp.uint32, n)
    w0 = _fmix32(_fmix32(i * jnp.uint32(_GOLDEN) + a) ^ b)
    w1 = _fmix32(_fmix32(w0 + b) ^ (i + jnp.uint32(_GOLDEN)))
    return jnp.stack([w0, w1], 1)


def _fmix32_int(h: int) -> int:
    """_fmix32 on a Python int (static salts)."""
    h &= 0xFFFFFFFF
    h ^= h >> 16
    h = (h * 0x85EBCA6B) & 0xFFFFFFFF
    h ^= h >> 13
    h = (h * 0xC2B2AE35) & 0xFFFFFFFF
    return h ^ (h >> 16)


_GOLDEN = 0x9E3779B9


def _fmix32(h):
    """murmur3's 32-bit finaliser: a bijection of uint32 with full avalanche."""
    h = h ^ (h >> 16)
    h = h * jnp.uint32(0x85EBCA6B)
    h = h ^ (h >> 13)
    h = h * jnp.uint32(0xC2B2AE35)
    return h ^ (h >> 16)


def _key_words(key):
    """A PRNG key (typed, any impl, or a raw uint32 array, or a split_key child) as two
    uint32 seed words."""
    if isinstance(key, tuple):
        base, salt = key
        a, b = _key_words(base)
        return _fmix32(a ^ jnp.uint32(salt)), b
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    w = jnp.asarray(key).reshape(-1).astype(jnp.uint32)
    a = w[0]
    b = _fmix32(w[-1] + jnp.uint32(_GOLDEN))
    for i in range(1, w.shape[0] - 1):       # rbg keys carry 4 words: fold them all in
        a = _fmix32(a ^ w[i])
    return _fmix32(a), b


def keep_mask(key, shape, p: float):
    """Bool mask of `shape`, each entry False with probability p, a pure function of `key`.

    Counter-based: entry i is kept when fmix32(fmix32(i * golden + a) ^ b) >= round(p 2^32),
    (a, b) the key's seed words. About 20x cheaper at run time than jax.random.bernoulli on
    XLA:CPU (whose rng_bit_generator expands to slow serial code: it was a third of a
    RealMotion train step) and it fuses into its consumer; not a cryptographic stream, but
    the masks of different keys and of neighbouring entries are independent to the
    statistics dropout needs (tests/test_jax_dropout.py).
    """
    a, b = _key_words(key)
    n = math.prod(shape)
    if n >= 2 ** 32:
        raise ValueError(f"keep_mask: {n} entries do not fit the 32-bit counter (shape {shape})")
    i = jax.lax.iota(jnp.uint32, n).reshape(shape)
    h = _fmix32(_fmix32(i * jnp.uint32(_GOLDEN) + a) ^ b)
    threshold = min(int(round(p * 2.0 ** 32)), 2 ** 32 - 1)
    return h >= jnp.uint32(threshold)


def dropout(x, rate: float, key):
    """Inverted dropout (zero with probability rate, scale 1 / (1 - rate)) with `keep_mask`;
    identity when key is None or rate == 0."""
    if key is None or rate <= 0.0:
        return x
    if rate >= 1.0:
        return jnp.zeros_like(x)
    keep = keep_mask(key, x.shape, rate)
    return jnp.where(keep, x / (1.0 - rate), 0.0).astype(x.dtype)


def drop_path(x, rate: float, key):
    """Per-sample stochastic depth on axis 0, scaled by 1 / keep; identity without a key."""
    if key is None or rate <= 0.0:
        return x
    if rate >= 1.0:
        return jnp.zeros_like(x)
    keep = keep_mask(key, (x.shape[0],) + (1,) * (x.ndim - 1), rate)
    return jnp.where(keep, x / (1.0 - rate), 0.0).astype(x.dtype)


def gelu(x):
    """Exact (erf) GELU, as torch.nn.GELU()."""
    return jax.nn.gelu(x, approximate=False)


def _np_init(sample, traced):
    """An initializer drawing from NumPy, seeded by the jax key's bits.

    JAX's threefry compiles once per shape on CPU (about a second each), which made building a
    model take tens of seconds; NumPy draws are immediate. Under tracing (nnx.eval_shape,
    jit) the key is abstract and `traced(key, shape, dtype)` (plain jax.random) is used.
    """
    def init(key, shape, dtype=jnp.float32):
        if isinstance(key, jax.core.Tracer):
            return traced(key, shape, dtype)
        bits = np.asarray(jax.random.key_data(key)).ravel().astype(np.uint64)
        return jnp.asarray(sample(np.random.default_rng(bits), tuple(shape)).astype(dtype))
    return init


def uniform_init(bound: float):
    return _np_init(lambda g, s: g.uniform(-bound, bound, s),
                    lambda k, s, d: jax.random.uniform(k, s, d, -bound, bound))


def normal_init(std: float):
    return _np_init(lambda g, s: g.normal(0.0, std, s),
                    lambda k, s, d: std * jax.random.normal(k, s, d))


def const_init(value: float):
    return _np_init(lambda g, s: np.full(s, value), lambda k, s, d: jnp.full(s, value, d))


def xavier_init():
    """xavier-uniform for a (fan_in, fan_out) kernel: U(+-sqrt(6 / (fan_in + fan_out)))."""
    def init(key, shape, dtype=jnp.float32):
        return uniform_init(math.sqrt(6.0 / (shape[0] + shape[1])))(key, shape, dtype)
    return init


_uniform = uniform_init


class Linear(nnx.Linear):
    """nnx.Linear (the same leaves, kernel (in, out) and bias) applied to its input flattened to
    rows, (..., in) -> (R, in) -> (..., out).

    The same sums. What changes is the weight gradient's product: autodiff of the product on a
    (B, L, in) input contracts two axes, B and L, of both operands, and XLA:CPU then fused a
    transposed copy of the cotangent into the elementwise fusion that produces it (dropout's
    mask hash and the norms' backward, evaluated per element in the transposed order). On
    rows it is one (in, R) x (R, out) product. A transformer block's forward and backward got
    6-16 % faster (docs/PERFORMANCE.md item 23).
    """

    def __call__(self, inputs, out_sharding=None):
        if inputs.ndim <= 2:
            return super().__call__(inputs, out_sharding)
        y = super().__call__(inputs.reshape(-1, inputs.shape[-1]), out_sharding)
        return y.reshape(*inputs.shape[:-1], y.shape[-1])


def linear(d_in: int, d_out: int, *, bias: bool = True, init: str = "xavier",
           rngs: nnx.Rngs) -> Linear:
    """A Linear with an upstream initialisation (UPSTREAM_SPEC B.9, C.4).

    init: "xavier" (xavier-uniform kernel, zero bias), "xavier_fused3" (xavier on a fused
    (3*d_out, d_in) qkv matrix, zero bias), "torch" (torch default: kernel and bias
    U(+-1/sqrt(d_in))), "torch_zero_bias" (torch-default kernel, zero bias), "zeros".
    """
    zeros = const_init(0.0)
    if init == "xavier":
        k, b = xavier_init(), zeros
    elif init == "xavier_fused3":
        k, b = _uniform(math.sqrt(6.0 / (d_in + 3 * d_out))), zeros
    elif init == "torch":
        k = b = _uniform(1.0 / math.sqrt(d_in))
    elif init == "torch_zero_bias":
        k, b = _uniform(1.0 / math.sqrt(d_in)), zeros
    elif init == "zeros":
        k = b = zeros
    else:
        raise ValueError(f"unknown linear init {init!r}")
    return Linear(d_in, d_out, use_bias=bias, kernel_init=k, bias_init=b, rngs=rngs)


class Conv1d(nnx.Module):
    """1-D convolution on (B, L, C) with nnx.Conv's leaves: kernel (K, I, O), bias (O,).

    im2col: the K shifted (strided) slices concatenated to (B, L', K*I) and one matmul of its
    B*L' rows with the (K*I, O) kernel (rows, like Linear, so that the weight gradient
    contracts one axis). On XLA:CPU this beat lax.conv_general_dilated (whose kernel- and
    input-gradient convolutions were ~0.3 s of a RealMotion train step) and K separate
    shifted matmuls (docs/PERFORMANCE.md, "pmjax step profile"). torch Conv1d default init
    U(+-1/sqrt(I * K)).
    """

    def __init__(self, c_in: int, c_out: int, kernel: int = 3, *, stride: int = 1,
                 padding: int = 1, bias: bool = True, rngs: nnx.Rngs):
        init = uniform_init(1.0 / math.sqrt(c_in * kernel))
        self.kernel = nnx.Param(init(rngs.params(), (kernel, c_in, c_out)))
        self.bias = nnx.Param(init(rngs.params(), (c_out,))) if bias else None
        self.stride, self.padding, self.kernel_size = stride, padding, kernel

    def __call__(self, x):
        K, s, p = self.kernel_size, self.stride, self.padding
        w = self.kernel[...]
        out_len = (x.shape[1] + 2 * p - K) // s + 1
        xp = jnp.pad(x, ((0, 0), (p, p), (0, 0)))
        cols = jnp.concatenate([xp[:, k:k + s * (out_len - 1) + 1:s] for k in range(K)], -1)
        # one (B*L', K*I) x (K*I, O) product on rows, as in Linear (item 24)
        y = jnp.dot(cols.reshape(-1, cols.shape[-1]), w.reshape(K * w.shape[1], w.shape[2]),
                    precision=jax.lax.Precision.HIGHEST).reshape(x.shape[0], out_len, -1)
        return y + self.bias[...] if self.bias is not None else y


def conv1d(c_in: int, c_out: int, kernel: int = 3, *, stride: int = 1, padding: int = 1,
           bias: bool = True, rngs: nnx.Rngs) -> Conv1d:
    return Conv1d(c_in, c_out, kernel, stride=stride, padding=padding, bias=bias, rngs=rngs)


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
    """BatchNorm with torch semantics over every axis but the channel axis (the last by default).

    Training: normalise with the biased batch variance, update running stats as
    `new = (1 - momentum) * old + momentum * batch`, with the unbiased variance for `var`.
    Eval: normalise with the running stats. Leaves: scale, bias (Param), mean, var (BatchStat).
    """

    def __init__(self, dim: int, momentum: float, eps: float):
        one, zero = np.ones((dim,), np.float32), np.zeros((dim,), np.float32)
        self.scale = nnx.Param(jnp.asarray(one))
        self.bias = nnx.Param(jnp.asarray(zero))
        self.mean = nnx.BatchStat(jnp.asarray(zero))
        self.var = nnx.BatchStat(jnp.asarray(one))
        self.momentum = momentum
        self.eps = eps

    def __call__(self, x, train: bool = False, axis: int = -1, weight=None):
        """x (..., C) -> (..., C); with axis=0, x (C, ...) -> (C, ...).

        weight (training only): x's shape without the channel axis, or broadcastable to it;
        row i counts weight[i] times in the batch statistics (0 leaves it out). Without it
        every row counts once.
        """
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
    """fc1 -> act -> dropout -> fc2 -> dropout. (..., in) -> (..., out)."""

    def __init__(self, d_in: int, hidden: int, d_out: int, *, act: str = "gelu",
                 drop: float = 0.0, init: str = "xavier", rngs: nnx.Rngs):
        self.fc1 = linear(d_in, hidden, init=init, rngs=rngs)
        self.fc2 = linear(hidden, d_out, init=init, rngs=rngs)
        self.act = act
        self.drop = drop

    def __call__(self, x, key=None):
        k1, k2 = split_key(key, 2)
        h = self.fc1(x)
        h = gelu(h) if self.act == "gelu" else jax.nn.relu(h)
        h = dropout(h, self.drop, k1)
        return dropout(self.fc2(h), self.drop, k2)


class Attention(nnx.Module):
    """Multi-head attention with separate q/k/v/out projections, boolean masks and GQA.

    `attn(x, kv=None, kv_valid=None, mask=None)`: x (B, Lq, D), kv (B, Lk, D) (default x),
    kv_valid (B, Lk) True = real key, mask (Lq, Lk) or (B, Lq, Lk) True = may attend.
    A query row with no allowed key yields zeros. Softmax in float32 (float64 inputs: float64).
    qkv_init / out_init: `linear` init names (biases start at zero either way).
    """

    def __init__(self, dim: int, num_heads: int, num_kv_heads: int | None = None, *,
                 bias: bool = True, head_dim: int | None = None, attn_drop: float = 0.0,
                 proj_drop: float = 0.0, qkv_init: str = "xavier", out_init: str = "xavier",
                 rngs: nnx.Rngs):
        self.num_heads = num_heads
        self.num_kv_heads = num_kv_heads or num_heads
        self.head_dim = head_dim or dim // num_heads
        if self.num_heads % self.num_kv_heads:
            raise ValueError(f"num_heads {num_heads} not a multiple of num_kv_heads {num_kv_heads}")
        q_out, kv_out = self.num_heads * self.head_dim, self.num_kv_heads * self.head_dim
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
        B, Lq, _ = x.shape
        Lk = kv.shape[1]
        q = self.q_proj(x).reshape(B, Lq, self.num_heads, self.head_dim)       # (B, Lq, H, Dh)
        k = self.k_proj(kv).reshape(B, Lk, self.num_kv_heads, self.head_dim)   # (B, Lk, Hkv, Dh)
        v = self.v_proj(kv).reshape(B, Lk, self.num_kv_heads, self.head_dim)
        rep = self.num_heads // self.num_kv_heads
        if rep > 1:
            k = jnp.repeat(k, rep, axis=2)                                     # (B, Lk, H, Dh)
            v = jnp.repeat(v, rep, axis=2)
        acc = jnp.promote_types(q.dtype, jnp.float32)                       # float32 or wider
        s = jnp.einsum("bqhd,bkhd->bhqk", q, k).astype(acc) * self.head_dim ** -0.5
        allowed = jnp.ones((B, 1, Lq, Lk), bool)
        if kv_valid is not None:
            allowed = allowed & kv_valid[:, None, None, :]
        if mask is not None:
            mask = jnp.asarray(mask, bool)
            allowed = allowed & (mask[None, None] if mask.ndim == 2 else mask[:, None])
        s = jnp.where(allowed, s, -jnp.inf)
        smax = jnp.max(s, axis=-1, keepdims=True)
        smax = jnp.where(jnp.isfinite(smax), smax, 0.0)
        e = jnp.where(allowed, jnp.exp(s - smax), 0.0)
        denom = jnp.sum(e, axis=-1, keepdims=True)
        p = e / jnp.where(denom > 0, denom, 1.0)                               # (B, H, Lq, Lk)
        p = dropout(p.astype(x.dtype), self.attn_drop, k1)
        o = jnp.einsum("bhqk,bkhd->bqhd", p, v).reshape(B, Lq, -1)             # (B, Lq, H*Dh)
        return dropout(self.out_proj(o), self.proj_drop, k2)


class Block(nnx.Module):
    """Pre-norm transformer block: x + dp(attn(norm1 x)), x + dp(mlp(norm2 x)). (B, L, D)."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float, *, bias: bool,
                 eps: float, drop: float = 0.0, attn_drop: float = 0.0, drop_path: float = 0.0,
                 proj_drop: float = 0.0, qkv_init: str = "xavier", rngs: nnx.Rngs):
        self.norm1 = LayerNorm(dim, eps, rngs=rngs)
        self.attn = Attention(dim, num_heads, bias=bias, attn_drop=attn_drop,
                              proj_drop=proj_drop, qkv_init=qkv_init, rngs=rngs)
        self.norm2 = LayerNorm(dim, eps, rngs=rngs)
        self.mlp = Mlp(dim, int(dim * mlp_ratio), dim, drop=drop, rngs=rngs)
        self.drop_path = drop_path

    def __call__(self, x, kv_valid=None, mask=None, key=None):
        k1, k2, k3, k4 = split_key(key, 4)
        x = x + drop_path(self.attn(self.norm1(x), kv_valid=kv_valid, mask=mask, key=k1),
                          self.drop_path, k2)
        return x + drop_path(self.mlp(self.norm2(x), key=k3), self.drop_path, k4)
