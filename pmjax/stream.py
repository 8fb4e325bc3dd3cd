"""Streaming interaction (UPSTREAM_SPEC B.5, B.8): pose encoding, MLN, cross-attention blocks.

Shape letters: B batch, Sq query tokens, Sk memory tokens, D width.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from pmjax.layers import (
    Attention,
    LayerNorm,
    Mlp,
    drop_path,
    layer_norm,
    linear,
)
from pmjax.prng import split_key

__all__ = ["pose_encoding", "MLN", "InterBlock", "InteractionModule"]


def pose_encoding(pose, num_freqs: int):
    """NeRF encoding of (B, 4) poses: [sin(1p), cos(1p), sin(2p), cos(2p), ...] -> (B, 8*n)."""
    parts = []
    for i in range(num_freqs):
        f = float(2 ** i)
        parts += [jnp.sin(f * pose), jnp.cos(f * pose)]
    return jnp.concatenate(parts, axis=-1)


class MLN(nnx.Module):
    """Motion-aware layer norm: gamma(c) * LN(x) + beta(c), c = ReLU(reduce(pose_enc)).

    x (B, S, D), enc (B, E) -> (B, S, D). reduce keeps the torch default init (B.5); gamma
    starts as weight 0, bias 1; beta as 0, 0 (`reset_film`).
    """

    def __init__(self, dim: int, enc_dim: int, ln_eps: float, *, rngs: nnx.Rngs):
        self.reduce = linear(enc_dim, dim, init="torch", rngs=rngs)
        self.gamma = linear(dim, dim, init="zeros", rngs=rngs)
        self.beta = linear(dim, dim, init="zeros", rngs=rngs)
        self.ln_eps = ln_eps
        self.reset_film()

    def reset_film(self):
        self.gamma.kernel[...] = jnp.zeros_like(self.gamma.kernel[...])
        self.gamma.bias[...] = jnp.ones_like(self.gamma.bias[...])
        self.beta.kernel[...] = jnp.zeros_like(self.beta.kernel[...])
        self.beta.bias[...] = jnp.zeros_like(self.beta.bias[...])

    def __call__(self, x, enc):
        x = layer_norm(x, self.ln_eps)
        c = jax.nn.relu(self.reduce(enc))[:, None, :]                  # (B, 1, D)
        return self.gamma(c) * x + self.beta(c)


class InterBlock(nnx.Module):
    """Pre-norm cross-attention: q = x + dp(attn(n1 x, n1 mem)); q + dp(mlp(n2 q)).

    Upstream's attention (B.5): with bias, nn.MultiheadAttention (stacked xavier in_proj,
    torch-default out_proj); without, the fork's CustomMultiheadAttention (xavier everywhere).
    """

    def __init__(self, dim, num_heads, mlp_ratio, bias, drop, attn_drop, drop_path, ln_eps, *,
                 rngs: nnx.Rngs):
        self.norm1 = LayerNorm(dim, ln_eps, rngs=rngs)
        self.attn = Attention(dim, num_heads, bias=bias, attn_drop=attn_drop,
                              qkv_init="xavier_fused3" if bias else "xavier",
                              out_init="torch" if bias else "xavier", rngs=rngs)
        self.norm2 = LayerNorm(dim, ln_eps, rngs=rngs)
        self.mlp = Mlp(dim, int(dim * mlp_ratio), dim, drop=drop, init="torch", rngs=rngs)
        self.drop_path = drop_path

    def __call__(self, x, mem, kv_valid=None, mask=None, key=None):
        k1, k2, k3, k4 = split_key(key, 4)
        a = self.attn(self.norm1(x), self.norm1(mem), kv_valid=kv_valid, mask=mask, key=k1)
        x = x + drop_path(a, self.drop_path, k2)
        return x + drop_path(self.mlp(self.norm2(x), key=k3), self.drop_path, k4)


class InteractionModule(nnx.Module):
    """One MLN shared by query and memory, optional additive embeddings, then InterBlocks.

    `(x (B, Sq, D), mem (B, Sk, D), cur_pose (B, 4), mem_pose (B, 4), kv_valid (B, Sk),
    mask (B, Sq, Sk), x_add, mem_add) -> (B, Sq, D)`.
    """

    def __init__(self, cfg, *, rngs: nnx.Rngs):
        D = cfg.embed_dim
        self.num_freqs = cfg.pose_frequencies
        self.mln = MLN(D, 2 * cfg.pose_dim * cfg.pose_frequencies, cfg.ln_eps, rngs=rngs)
        self.inter_blocks = nnx.List([
            InterBlock(D, cfg.num_heads, cfg.mlp_ratio, cfg.attention_bias, cfg.dropout,
                       cfg.attn_dropout, cfg.drop_path, cfg.ln_eps, rngs=rngs)
            for _ in range(cfg.interaction_blocks)])

    def __call__(self, x, mem, cur_pose, mem_pose, kv_valid=None, mask=None, x_add=None,
                 mem_add=None, key=None):
        x = self.mln(x, pose_encoding(cur_pose, self.num_freqs))
        mem = self.mln(mem, pose_encoding(mem_pose, self.num_freqs))
        if x_add is not None:
            x = x + x_add
        if mem_add is not None:
            mem = mem + mem_add
        for blk, k in zip(self.inter_blocks, split_key(key, len(self.inter_blocks))):
            x = blk(x, mem, kv_valid=kv_valid, mask=mask, key=k)
        return x
