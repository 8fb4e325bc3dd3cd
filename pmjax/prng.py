"""pmjax's randomness without threefry: hashed PRNG keys and the NumPy-drawn initialisers.

`split_key` / `split_key_array` derive child keys by hashing (murmur3's finaliser `fmix32`),
`key_words` reads any key as two uint32 seed words (pmjax.layers.keep_mask's counter hash
starts from them); `uniform_init`, `normal_init`, `const_init`, `xavier_init` draw the upstream
initialisations (UPSTREAM_SPEC B.9, C.4) from NumPy, seeded by a module's key in the build
order (pmjax.layers.linear; pmtorch's twin is the post-pass pmtorch/init.py).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["split_key", "split_key_array", "fmix32_int", "fmix32", "key_words", "GOLDEN",
           "uniform_init", "normal_init", "const_init", "xavier_init"]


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
    return [(base, fmix32_int(fmix32_int(salt ^ 0x5BD1E995) + j + 1)) for j in range(n)]


def split_key_array(key, n: int):
    """(n, 2) uint32 child seeds of `key` (a PRNG key, seed array or split_key child), hashed
    from its words; None when key is None."""
    if key is None:
        return None
    a, b = key_words(key)
    i = jax.lax.iota(jnp.uint32, n)
    w0 = fmix32(fmix32(i * jnp.uint32(GOLDEN) + a) ^ b)
    w1 = fmix32(fmix32(w0 + b) ^ (i + jnp.uint32(GOLDEN)))
    return jnp.stack([w0, w1], 1)


def fmix32_int(h: int) -> int:
    """fmix32 on a Python int (static salts)."""
    h &= 0xFFFFFFFF
    h ^= h >> 16
    h = (h * 0x85EBCA6B) & 0xFFFFFFFF
    h ^= h >> 13
    h = (h * 0xC2B2AE35) & 0xFFFFFFFF
    return h ^ (h >> 16)


GOLDEN = 0x9E3779B9


def fmix32(h):
    """murmur3's 32-bit finaliser: a bijection of uint32 with full avalanche."""
    h = h ^ (h >> 16)
    h = h * jnp.uint32(0x85EBCA6B)
    h = h ^ (h >> 13)
    h = h * jnp.uint32(0xC2B2AE35)
    return h ^ (h >> 16)


def key_words(key):
    """A PRNG key (typed, any impl, or a raw uint32 array, or a split_key child) as two
    uint32 seed words."""
    if isinstance(key, tuple):
        base, salt = key
        a, b = key_words(base)
        return fmix32(a ^ jnp.uint32(salt)), b
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    w = jnp.asarray(key).reshape(-1).astype(jnp.uint32)
    a = w[0]
    b = fmix32(w[-1] + jnp.uint32(GOLDEN))
    for i in range(1, w.shape[0] - 1):       # rbg keys carry 4 words: fold them all in
        a = fmix32(a ^ w[i])
    return fmix32(a), b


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
