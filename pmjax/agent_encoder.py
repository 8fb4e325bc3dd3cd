"""Agent history encoder (UPSTREAM_SPEC B.2): a 1-D attention pyramid with an FPN.

Shape letters: n = B*N agents, T history steps, C channels, D = model.embed_dim.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from pmcore.config import ModelConfig
from pmcore.fpn import fpn_suffix_starts, interpolation_matrix
from pmcore.masks import neighborhood_mask
from pmjax.layers import Block, LayerNorm, conv1d, split_key

__all__ = ["AgentEncoder", "AgentLevel", "Downsample", "interpolate_linear", "interpolation_matrix",
           "fpn_suffix_starts", "level_lengths"]


def interpolate_linear(x, length: int):
    """torch F.interpolate(mode="linear", align_corners=False) along axis 1.
    x (n, L_in, C) -> (n, length, C), as a constant matrix (a gather's backward, a scatter,
    compiles slowly on CPU)."""
    mat = interpolation_matrix(x.shape[1], length)
    return jnp.einsum("ol,nlc->noc", jnp.asarray(mat), x, precision=jax.lax.Precision.HIGHEST)


def level_lengths(T: int, levels: int) -> list[int]:
    """Temporal length at each level: stride-2, pad-1, kernel-3 convs (30 -> 15 -> 8)."""
    out = [T]
    for _ in range(levels - 1):
        out.append((out[-1] + 2 - 3) // 2 + 1)
    return out


class Downsample(nnx.Module):
    """Conv1d(d -> 2d, k3, s2, p1, no bias) then LayerNorm(2d). (n, L, d) -> (n, L', 2d)."""

    def __init__(self, dim: int, eps: float, *, rngs: nnx.Rngs):
        self.reduction = conv1d(dim, 2 * dim, 3, stride=2, padding=1, bias=False, rngs=rngs)
        self.norm = LayerNorm(2 * dim, eps, rngs=rngs)

    def __call__(self, x):
        return self.norm(self.reduction(x))


class AgentLevel(nnx.Module):
    """`blocks` (attention over time, banded for "neighborhood") and an optional `downsample`."""

    def __init__(self, dim: int, depth: int, heads: int, kernel: int, cfg: ModelConfig,
                 drop_paths, downsample: bool, *, rngs: nnx.Rngs):
        self.blocks = nnx.List([
            Block(dim, heads, cfg.agent_mlp_ratio, bias=True, eps=cfg.ln_eps, drop=cfg.dropout,
                  attn_drop=cfg.attn_dropout, proj_drop=cfg.dropout, drop_path=float(dp),
                  qkv_init="xavier_fused3", rngs=rngs)
            for dp in drop_paths])
        if downsample:
            self.downsample = Downsample(dim, cfg.ln_eps, rngs=rngs)
        else:
            self.downsample = None
        self.kernel = kernel
        self.neighborhood = cfg.agent_attention == "neighborhood"

    def __call__(self, x, key=None):
        """x (n, L, d) -> (xo (n, L, d) before downsampling, next (n, L', 2d) or None)."""
        mask = jnp.asarray(neighborhood_mask(x.shape[1], self.kernel)) if self.neighborhood else None
        for blk, k in zip(self.blocks, split_key(key, len(self.blocks))):
            x = blk(x, mask=mask, key=k)
        return x, (self.downsample(x) if self.downsample is not None else None)


class AgentEncoder(nnx.Module):
    """(n, T, agent_in_chans) history features -> (n, D) agent features (last FPN step)."""

    def __init__(self, cfg: ModelConfig, *, rngs: nnx.Rngs):
        dims, depths = cfg.agent_dims, cfg.agent_depths
        D = cfg.embed_dim
        self.embed = conv1d(cfg.agent_in_chans, dims[0], 3, padding=1, rngs=rngs)
        dpr = np.linspace(0.0, cfg.agent_drop_path, sum(depths))
        levels, start = [], 0
        for i, (d, depth) in enumerate(zip(dims, depths)):
            levels.append(AgentLevel(d, depth, cfg.agent_heads[i], cfg.agent_kernels[i], cfg,
                                     dpr[start:start + depth], i < len(dims) - 1, rngs=rngs))
            start += depth
        self.levels = nnx.List(levels)
        self.norms = nnx.List([LayerNorm(d, cfg.ln_eps, rngs=rngs) for d in dims])
        self.lateral_convs = nnx.List([conv1d(d, D, 3, padding=1, rngs=rngs) for d in dims])
        self.fpn_conv = conv1d(D, D, 3, padding=1, rngs=rngs)

    def __call__(self, x, key=None):
        x = self.embed(x)                                        # (n, T, C0)
        outs = []
        for level, norm, k in zip(self.levels, self.norms, split_key(key, len(self.levels))):
            xo, x = level(x, key=k)
            outs.append(norm(xo))                                # (n, L_i, C_i)
        # Upstream computes the whole FPN and keeps its last step; only the steps that step
        # depends on are computed here (the same sums; the full maps were a third of the
        # encoder's FLOPs). lat[i]: level i's steps a_i .. L_i - 1.
        starts = fpn_suffix_starts([o.shape[1] for o in outs])
        lat = []
        for conv, o, a in zip(self.lateral_convs, outs, starts):
            lo = max(a - 1, 0)                                   # one step of left context
            lat.append(conv(o[:, lo:])[:, a - lo:])              # (n, L_i - a_i, D)
        for i in range(len(lat) - 1, 0, -1):
            l_hi, l_lo = outs[i].shape[1], outs[i - 1].shape[1]
            mat = interpolation_matrix(l_hi, l_lo)[starts[i - 1]:, starts[i]:]
            lat[i - 1] = lat[i - 1] + jnp.einsum("ol,nlc->noc", jnp.asarray(mat), lat[i],
                                                 precision=jax.lax.Precision.HIGHEST)
        return self.fpn_conv(lat[0])[:, -1]                      # (n, D)
