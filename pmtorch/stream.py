"""Streaming interaction (UPSTREAM_SPEC B.5, B.8): pose encoding, MLN, cross-attention blocks.

Shape letters: B batch, Sq query tokens, Sk memory tokens, D width.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .layers import Attention, Mlp, drop_path

__all__ = ["pose_encoding", "MLN", "InterBlock", "InteractionModule"]


def pose_encoding(pose: torch.Tensor, num_freqs: int) -> torch.Tensor:
    """NeRF encoding of (B, 4) poses: [sin(1p), cos(1p), sin(2p), cos(2p), ...] -> (B, 8*n)."""
    parts = []
    for i in range(num_freqs):
        f = float(2 ** i)
        parts += [torch.sin(f * pose), torch.cos(f * pose)]
    return torch.cat(parts, dim=-1)


class MLN(nn.Module):
    """Motion-aware layer norm: gamma(c) * LN(x) + beta(c), c = ReLU(reduce(pose_enc)).

    x (B, S, D), enc (B, E) -> (B, S, D). gamma starts as weight 0, bias 1; beta as 0, 0.
    """

    def __init__(self, dim: int, enc_dim: int, ln_eps: float):
        super().__init__()
        self.reduce = nn.Linear(enc_dim, dim)
        self.gamma = nn.Linear(dim, dim)
        self.beta = nn.Linear(dim, dim)
        self.ln_eps = ln_eps
        self.reset_film()

    def reset_film(self):
        nn.init.zeros_(self.gamma.weight)
        nn.init.ones_(self.gamma.bias)
        nn.init.zeros_(self.beta.weight)
        nn.init.zeros_(self.beta.bias)

    def forward(self, x, enc):
        x = F.layer_norm(x, x.shape[-1:], eps=self.ln_eps)
        c = F.relu(self.reduce(enc))[:, None, :]                    # (B, 1, D)
        return self.gamma(c) * x + self.beta(c)


class InterBlock(nn.Module):
    """Pre-norm cross-attention: q = x + dp(attn(n1 x, n1 mem)); q + dp(mlp(n2 q))."""

    def __init__(self, dim, num_heads, mlp_ratio, bias, drop, attn_drop, drop_path, ln_eps):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=ln_eps)
        self.attn = Attention(dim, num_heads, bias=bias, attn_drop=attn_drop)
        self.norm2 = nn.LayerNorm(dim, eps=ln_eps)
        self.mlp = Mlp(dim, int(dim * mlp_ratio), dim, drop=drop)
        self.drop_path = drop_path

    def forward(self, x, mem, kv_valid=None, mask=None):
        a = self.attn(self.norm1(x), self.norm1(mem), kv_valid=kv_valid, mask=mask)
        x = x + drop_path(a, self.drop_path, self.training)
        return x + drop_path(self.mlp(self.norm2(x)), self.drop_path, self.training)


class InteractionModule(nn.Module):
    """One MLN shared by query and memory, optional additive embeddings, then InterBlocks.

    `(x (B, Sq, D), mem (B, Sk, D), cur_pose (B, 4), mem_pose (B, 4), kv_valid (B, Sk),
    mask (B, Sq, Sk), x_add, mem_add) -> (B, Sq, D)`.
    """

    def __init__(self, cfg):
        super().__init__()
        D = cfg.embed_dim
        self.num_freqs = cfg.pose_frequencies
        self.mln = MLN(D, 2 * cfg.pose_dim * cfg.pose_frequencies, cfg.ln_eps)
        self.inter_blocks = nn.ModuleList(
            InterBlock(D, cfg.num_heads, cfg.mlp_ratio, cfg.attention_bias, cfg.dropout,
                       cfg.attn_dropout, cfg.drop_path, cfg.ln_eps)
            for _ in range(cfg.interaction_blocks))

    def forward(self, x, mem, cur_pose, mem_pose, kv_valid=None, mask=None, x_add=None,
                mem_add=None):
        x = self.mln(x, pose_encoding(cur_pose, self.num_freqs))
        mem = self.mln(mem, pose_encoding(mem_pose, self.num_freqs))
        if x_add is not None:
            x = x + x_add
        if mem_add is not None:
            mem = mem + mem_add
        for blk in self.inter_blocks:
            x = blk(x, mem, kv_valid=kv_valid, mask=mask)
        return x
