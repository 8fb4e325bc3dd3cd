"""Streaming interaction (UPSTREAM_SPEC B.5, B.8): pose encoding, MLN, InterBlock.

Shape letters: B batch, Lq queries, Lk memory tokens, D = model.embed_dim.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from pmcore.config import ModelConfig
from pmjax.layers import (Attention, LayerNorm, Mlp, const_init, drop_path, layer_norm, linear,
                          split_key)

__all__ = ["pose_encoding", "MLN", "InterBlock", "InteractionModule", "wrap_angle"]


def wrap_angle(a):
    """((a + pi) mod 2 pi) - pi."""
    return jnp.mod(a + jnp.pi, 2 * jnp.pi) - jnp.pi


def pose_encoding(pose, num_frequencies: int):
    """NeRF encoding: pose (B, P) -> (B, 2 * P * n) = [sin(1 p), cos(1 p), sin(2 p), ...]."""
    parts = []
    for i in range(num_frequencies):
        f = float(2 ** i)
        parts += [jnp.sin(f * pose), jnp.cos(f * pose)]
    return jnp.concatenate(parts, axis=-1)


class MLN(nnx.Module):
    """Motion-aware LayerNorm: gamma(c) * LN(x) + beta(c), c = ReLU(reduce(pose_enc)).

    Init (B.5): reduce torch default; gamma weight 0 bias 1; beta weight 0 bias 0.
    """

    def __init__(self, d_pose: int, dim: int, eps: float, *, rngs: nnx.Rngs):
        self.reduce = linear(d_pose, dim, init="torch", rngs=rngs)
        self.gamma = nnx.Linear(dim, dim, kernel_init=const_init(0.0),
                                bias_init=const_init(1.0), rngs=rngs)
        self.beta = nnx.Linear(dim, dim, kernel_init=const_init(0.0),
                               bias_init=const_init(0.0), rngs=rngs)
        self.eps = eps

    def __call__(self, x, pose_enc):
        """x (B, L, D), pose_enc (B, E) -> (B, L, D)."""
        c = jax.nn.relu(self.reduce(pose_enc))[:, None]               # (B, 1, D)
        return self.gamma(c) * layer_norm(x, self.eps) + self.beta(c)


class InterBlock(nnx.Module):
    """q = x + dp(attn(norm1 x, norm1 mem)); out = q + dp(mlp(norm2 q))."""

    def __init__(self, cfg: ModelConfig, *, rngs: nnx.Rngs):
        D = cfg.embed_dim
        # orig nn.MultiheadAttention: stacked xavier in_proj, torch-default out_proj;
        # fork CustomMultiheadAttention (no biases): xavier everywhere.
        fused = cfg.attention_bias
        self.norm1 = LayerNorm(D, cfg.ln_eps, rngs=rngs)
        self.attn = Attention(D, cfg.num_heads, bias=cfg.attention_bias,
                              attn_drop=cfg.attn_dropout,
                              qkv_init="xavier_fused3" if fused else "xavier",
                              out_init="torch" if fused else "xavier", rngs=rngs)
        self.norm2 = LayerNorm(D, cfg.ln_eps, rngs=rngs)
        self.mlp = Mlp(D, int(D * cfg.mlp_ratio), D, drop=cfg.dropout, init="torch", rngs=rngs)
        self.drop_path = cfg.drop_path

    def __call__(self, x, mem, kv_valid=None, mask=None, key=None):
        k1, k2, k3, k4 = split_key(key, 4)
        a = self.attn(self.norm1(x), kv=self.norm1(mem), kv_valid=kv_valid, mask=mask, key=k1)
        q = x + drop_path(a, self.drop_path, k2)
        return q + drop_path(self.mlp(self.norm2(q), key=k3), self.drop_path, k4)


class InteractionModule(nnx.Module):
    """MLN on query and memory (their own poses), optional additive embeddings, InterBlocks."""

    def __init__(self, cfg: ModelConfig, *, rngs: nnx.Rngs):
        d_pose = 2 * cfg.pose_dim * cfg.pose_frequencies
        self.mln = MLN(d_pose, cfg.embed_dim, cfg.ln_eps, rngs=rngs)
        self.inter_blocks = nnx.List([InterBlock(cfg, rngs=rngs)
                                      for _ in range(cfg.interaction_blocks)])
        self.num_frequencies = cfg.pose_frequencies

    def __call__(self, x, mem, pose, mem_pose, x_add=None, mem_add=None, kv_valid=None,
                 mask=None, key=None):
        """x (B, Lq, D), mem (B, Lk, D), pose / mem_pose (B, 4), kv_valid (B, Lk),
        mask (B, Lq, Lk) -> (B, Lq, D)."""
        x = self.mln(x, pose_encoding(pose, self.num_frequencies))
        mem = self.mln(mem, pose_encoding(mem_pose, self.num_frequencies))
        if x_add is not None:
            x = x + x_add
        if mem_add is not None:
            mem = mem + mem_add
        for blk, k in zip(self.inter_blocks, split_key(key, len(self.inter_blocks))):
            x = blk(x, mem, kv_valid=kv_valid, mask=mask, key=k)
        return x
