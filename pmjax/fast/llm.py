"""The frozen block on packed real tokens (llm.pack_tokens): a drop-in for
`LLMStack(x, kv_valid, taps, n_query)` that computes the same values on every real token
(tests/test_fast_paths.py) with the stack's own modules.

The real tokens of the whole batch are gathered into one (T, H) matrix, T the smallest of
`pmcore.batching.pack_sizes(B * S)` that holds them, so the norms, the projections and the MLP
(98 % of the FLOPs) run on (nearly) real tokens only; attention runs within each scene on the
(B, S) grid (`Attention.attend` on the scattered q, k, v: B S^2 score pairs, not the T^2 of a
segment mask). Shapes must be static under jit, so every size is a branch of one `lax.switch`:
a (B, S) grid compiles once, and only the chosen branch runs. Padded positions of the result
are zero. n_query: the last layer computes only the first n_query tokens of each scene as
queries (the agents, when a sub-scene's memory is not needed); every real token stays a key.

The frozen linears are `TransposedLinear`s: each kernel (in, out) also kept as `kernel_t`
(out, in), a FrozenCopy, so that a product x (T, in) . kernel_t contracts the minor axis of
both operands; XLA:CPU's dots run 1.5-1.7x faster that way at the 27-32 rows of a batch-1
clip's last frame, 1.15-1.2x at its ~90 (the PanguMotion stream step -10 %,
docs/PERFORMANCE.md item 21). One more copy of the block in memory; `pmjax.fast.refresh`
recomputes the copies whenever the kernels are assigned.

Shape letters: B batch, S tokens per scene, T packed rows, H hidden.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from pmcore.batching import pack_sizes
from pmjax.layers import FrozenCopy
from pmjax.llm import LLMStack

__all__ = ["fast_llm", "PackedLLMStack", "TransposedLinear", "store_frozen"]


def _plan(kv_valid):
    """kv_valid (B, S) -> index (B*S,): the real tokens' grid positions in order, then B*S
    (a zero row); dest (B*S,): each grid position's packed slot (B*S for padding)."""
    flat = kv_valid.reshape(-1)
    n = flat.shape[0]
    dest = jnp.where(flat, jnp.cumsum(flat.astype(jnp.int32)) - 1, n)
    index = jnp.full((n,), n, jnp.int32).at[dest].set(jnp.arange(n, dtype=jnp.int32), mode="drop")
    return index, dest


def _to_grid(a, slots, T):
    """Packed rows a (T, C) at `slots` (any int shape; >= T: padding) -> slots.shape + (C,),
    zero at padded positions."""
    return jnp.concatenate([a, jnp.zeros((1, a.shape[-1]), a.dtype)])[jnp.minimum(slots, T)]


def _to_rows(g, idx):
    """The (B, S, C) grid -> its rows idx (T,), index B*S giving a zero row."""
    B, S, C = g.shape
    return jnp.concatenate([g.reshape(B * S, C), jnp.zeros((1, C), g.dtype)])[idx]


def _wide(a):
    """bfloat16 -> float32 (the final norm's input, as in LLMStack); float32 / float64 as is."""
    return a.astype(jnp.promote_types(a.dtype, jnp.float32))


def _pad_queries(h, S):
    """(B, n, H) -> (B, S, H) with zero rows n..S-1."""
    B, n, H = h.shape
    return h if n == S else jnp.concatenate([h, jnp.zeros((B, S - n, H), h.dtype)], 1)


def _packed(stack, T, x, index, dest, kv_valid, n_query, taps=None):
    """The stack on the first T slots of the plan (all real tokens fit) -> (B, S, H)."""
    B, S, _ = x.shape
    idx, slots = index[:T], dest.reshape(B, S)
    grid = lambda a: _to_grid(a, slots, T)
    h = _to_rows(x, idx)                                                       # (T, H)
    last = len(stack.layers) - 1
    for j, layer in enumerate(stack.layers):
        attn = layer.self_attn
        n = layer.input_layernorm(h)
        k, v = grid(attn.k_proj(n)), grid(attn.v_proj(n))                     # (B, S, Hkv*Dh)
        if n_query is not None and j == last:
            agents = slots[:, :n_query]                                        # (B, n)
            q = attn.q_proj(_to_grid(n, agents, T))
            a = _to_grid(h, agents, T) + attn.out_proj(attn.attend(q, k, v, kv_valid))
            a = (a + layer.mlp(layer.post_attention_layernorm(a))) * kv_valid[:, :n_query, None]
            if taps is not None:
                taps[f"llm.layers.{j}"] = _pad_queries(a, S)
            return _pad_queries(stack.norm(_wide(a)) * kv_valid[:, :n_query, None], S)
        o = _to_rows(attn.attend(grid(attn.q_proj(n)), k, v, kv_valid), idx)  # (T, Hq*Dh)
        h = h + attn.out_proj(o)
        h = h + layer.mlp(layer.post_attention_layernorm(h))
        if taps is not None:
            taps[f"llm.layers.{j}"] = grid(h)
    return grid(stack.norm(_wide(h)))


def fast_llm(stack, x, kv_valid=None, taps: dict | None = None, n_query: int | None = None):
    """`stack(x, kv_valid, taps, n_query)` (an LLMStack) on packed rows: x (B, S, H), kv_valid
    (B, S) -> (B, S, H) float32 (float64 for float64 inputs), zero at padded slots (and, with
    n_query, at slots >= n_query). With `taps` (parity check) every layer's output goes on the
    grid, from one static branch of all B * S slots instead of the switch."""
    B, S, _ = x.shape
    if kv_valid is None:
        kv_valid = jnp.ones((B, S), bool)
    out = jnp.promote_types(x.dtype, jnp.float32)
    low = stack.low_precision()
    x = x.astype(jnp.bfloat16) if stack.compute_dtype == "bfloat16" else x
    index, dest = _plan(kv_valid)
    if taps is not None:
        t = {}
        y = _packed(low, B * S, x, index, dest, kv_valid, n_query, t)
        taps.update({k: v.astype(out) for k, v in t.items()})
        return y.astype(out)
    graphdef, state = nnx.split(low)
    sizes = pack_sizes(B * S)
    branches = [lambda s, x, i, d, kv, T=T: _packed(nnx.merge(graphdef, s), T, x, i, d, kv, n_query)
                for T in sizes]
    branch = jnp.searchsorted(jnp.asarray(sizes), jnp.sum(kv_valid))           # first size >= count
    return jax.lax.switch(branch, branches, state, x, index, dest, kv_valid).astype(out)


class PackedLLMStack(LLMStack):
    """An LLMStack whose forward is `fast_llm`."""

    def __call__(self, x, kv_valid=None, taps: dict | None = None, n_query: int | None = None):
        return fast_llm(self, x, kv_valid, taps, n_query)


class TransposedLinear(nnx.Linear):
    """A frozen nnx.Linear whose product reads `kernel_t` (out, in), its kernel transposed."""

    def __call__(self, inputs, out_sharding=None):
        y = jnp.einsum("...i,oi->...o", inputs, self.kernel_t[...].astype(inputs.dtype))
        return y if self.bias is None else y + self.bias[...].astype(y.dtype)

    def refresh(self) -> None:
        self.kernel_t = FrozenCopy(jnp.array(self.kernel[...].T))


def store_frozen(stack: nnx.Module, dtype) -> int:
    """Casts the stack's Frozen matrices (ndim 2; norm vectors stay float32) to dtype, in place,
    once, so that a bfloat16 step does not cast them again. Returns how many arrays were cast."""
    from pmjax.layers import Frozen

    n = 0
    for _, sub in nnx.iter_modules(stack):
        for name, val in list(vars(sub).items()):
            if isinstance(val, Frozen) and val[...].ndim == 2 and val[...].dtype != dtype:
                val[...] = val[...].astype(dtype)
                n += 1
    return n
