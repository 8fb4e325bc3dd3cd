"""Agent history encoder: a 1-D attention pyramid with an FPN (UPSTREAM_SPEC B.2).

Input (n, C_in, T) with channels [dx, dy, dspeed, valid]; output (n, D), the FPN feature at
the last time step. Shape letters: n agent rows (B*N), T history steps, C channels.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from pmcore.config import ModelConfig
from pmcore.fpn import fpn_suffix_starts, interpolation_matrix
from pmcore.masks import neighborhood_mask

from .layers import Block

__all__ = ["interpolate_linear", "Downsample", "AgentLevel", "AgentEncoder"]


def interpolate_linear(x: torch.Tensor, length: int) -> torch.Tensor:
    """Linear resize of (n, C, L_in) to (n, C, length), half-pixel centres.

    src = (dst + 0.5) * L_in / L_out - 0.5, clamped at >= 0; i0 = floor(src),
    i1 = min(i0 + 1, L_in - 1), w = src - i0. Equals F.interpolate(mode="linear",
    align_corners=False, size=length).
    """
    # torch's fused upsample kernel computes exactly this formula (one pass forward and
    # backward instead of two gathers, a scatter-add and three elementwise ops)
    return F.interpolate(x, size=length, mode="linear", align_corners=False)


class Downsample(nn.Module):
    """Conv1d(d -> 2d, k3, s2, p1, no bias) on (n, d, L) then LayerNorm: (n, L, d) -> (n, L', 2d)."""

    def __init__(self, dim: int, ln_eps: float):
        super().__init__()
        self.reduction = nn.Conv1d(dim, 2 * dim, 3, stride=2, padding=1, bias=False)
        self.norm = nn.LayerNorm(2 * dim, eps=ln_eps)

    def forward(self, x):
        x = self.reduction(x.transpose(1, 2)).transpose(1, 2)       # (n, L', 2d)
        return self.norm(x)


class AgentLevel(nn.Module):
    """`depth` attention blocks (neighbourhood-masked or full), then an optional Downsample.

    Returns (next level input (n, L', 2d) or None, this level's output (n, L, d)).
    """

    def __init__(self, dim: int, depth: int, heads: int, kernel: int, mlp_ratio: float,
                 drop_paths: list[float], downsample: bool, neighborhood: bool,
                 drop: float, attn_drop: float, ln_eps: float):
        super().__init__()
        self.blocks = nn.ModuleList(
            Block(dim, heads, mlp_ratio, bias=True, drop=drop, attn_drop=attn_drop,
                  drop_path=drop_paths[j], ln_eps=ln_eps, proj_drop=drop)
            for j in range(depth))
        self.downsample = Downsample(dim, ln_eps) if downsample else None
        self.kernel = kernel
        self.neighborhood = neighborhood

    def forward(self, x):
        mask = None
        if self.neighborhood:
            mask = torch.from_numpy(neighborhood_mask(x.shape[1], self.kernel)).to(x.device)
        for blk in self.blocks:
            x = blk(x, mask=mask)
        return (self.downsample(x) if self.downsample is not None else None), x


class AgentEncoder(nn.Module):
    """hist_embed: (n, C_in, T) -> (n, D)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        dims, D = cfg.agent_dims, cfg.embed_dim
        self.embed = nn.Conv1d(cfg.agent_in_chans, dims[0], 3, padding=1)
        total = sum(cfg.agent_depths)
        rates = np.linspace(0, cfg.agent_drop_path, total).tolist()
        levels, k = [], 0
        for i, dim in enumerate(dims):
            depth = cfg.agent_depths[i]
            levels.append(AgentLevel(
                dim, depth, cfg.agent_heads[i], cfg.agent_kernels[i], cfg.agent_mlp_ratio,
                rates[k:k + depth], downsample=i < len(dims) - 1,
                neighborhood=cfg.agent_attention == "neighborhood", drop=cfg.dropout,
                attn_drop=cfg.attn_dropout, ln_eps=cfg.ln_eps))
            k += depth
        self.levels = nn.ModuleList(levels)
        self.norms = nn.ModuleList(nn.LayerNorm(d, eps=cfg.ln_eps) for d in dims)
        self.lateral_convs = nn.ModuleList(nn.Conv1d(d, D, 3, padding=1) for d in dims)
        self.fpn_conv = nn.Conv1d(D, D, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.embed(x).transpose(1, 2)                           # (n, T, C0)
        outs = []
        for level, norm in zip(self.levels, self.norms):
            nxt, xo = level(x)
            outs.append(norm(xo).transpose(1, 2))                   # (n, C_i, L_i)
            x = nxt
        # Upstream computes the whole FPN and keeps its last step; only the steps that step
        # depends on are computed (the same sums; the full maps were a third of the encoder's
        # FLOPs). lat[i]: level i's steps a_i .. L_i - 1.
        lengths = [o.shape[-1] for o in outs]
        starts = fpn_suffix_starts(lengths)
        lat = []
        for conv, o, a in zip(self.lateral_convs, outs, starts):
            lo = max(a - 1, 0)                                      # one step of left context
            lat.append(conv(o[:, :, lo:])[:, :, a - lo:])           # (n, D, L_i - a_i)
        for i in range(len(lat) - 1, 0, -1):
            mat = interpolation_matrix(lengths[i], lengths[i - 1])[starts[i - 1]:, starts[i]:]
            mat_t = torch.from_numpy(mat.T.copy()).to(lat[i])       # (L_i - a_i, L_i-1 - a_i-1)
            lat[i - 1] = lat[i - 1] + torch.matmul(lat[i], mat_t)
        return self.fpn_conv(lat[0])[:, :, -1]                      # (n, D)
