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
from pmjax.layers import Block, Conv1d, LayerNorm
from pmjax.prng import split_key

__all__ = ["interpolate_linear", "Downsample", "AgentLevel", "AgentEncoder", "level_lengths",
           "interpolation_matrix", "fpn_suffix_starts"]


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

    def __init__(self, dim: int, ln_eps: float, *, rngs: nnx.Rngs):
        self.reduction = Conv1d(dim, 2 * dim, 3, stride=2, padding=1, bias=False, rngs=rngs)
        self.norm = LayerNorm(2 * dim, ln_eps, rngs=rngs)

    def __call__(self, x):
        return self.norm(self.reduction(x))


class AgentLevel(nnx.Module):
    """`depth` attention blocks (neighbourhood-masked or full), then an optional Downsample.

    Returns (next level input (n, L', 2d) or None, this level's output (n, L, d)).
    """

    def __init__(self, dim: int, depth: int, heads: int, kernel: int, mlp_ratio: float,
                 drop_paths: list[float], downsample: bool, neighborhood: bool,
                 drop: float, attn_drop: float, ln_eps: float, *, rngs: nnx.Rngs):
        self.blocks = nnx.List([
            Block(dim, heads, mlp_ratio, bias=True, drop=drop, attn_drop=attn_drop,
                  drop_path=float(drop_paths[j]), ln_eps=ln_eps, proj_drop=drop, rngs=rngs)
            for j in range(depth)])
        self.downsample = Downsample(dim, ln_eps, rngs=rngs) if downsample else None
        self.kernel = kernel
        self.neighborhood = neighborhood

    def __call__(self, x, key=None):
        mask = None
        if self.neighborhood:
            mask = jnp.asarray(neighborhood_mask(x.shape[1], self.kernel))
        for blk, k in zip(self.blocks, split_key(key, len(self.blocks))):
            x = blk(x, mask=mask, key=k)
        return (self.downsample(x) if self.downsample is not None else None), x


class AgentEncoder(nnx.Module):
    """hist_embed: (n, T, C_in) -> (n, D)."""

    def __init__(self, cfg: ModelConfig, *, rngs: nnx.Rngs):
        dims, D = cfg.agent_dims, cfg.embed_dim
        self.embed = Conv1d(cfg.agent_in_chans, dims[0], 3, padding=1, rngs=rngs)
        total = sum(cfg.agent_depths)
        rates = np.linspace(0, cfg.agent_drop_path, total).tolist()
        levels, k = [], 0
        for i, dim in enumerate(dims):
            depth = cfg.agent_depths[i]
            levels.append(AgentLevel(
                dim, depth, cfg.agent_heads[i], cfg.agent_kernels[i], cfg.agent_mlp_ratio,
                rates[k:k + depth], downsample=i < len(dims) - 1,
                neighborhood=cfg.agent_attention == "neighborhood", drop=cfg.dropout,
                attn_drop=cfg.attn_dropout, ln_eps=cfg.ln_eps, rngs=rngs))
            k += depth
        self.levels = nnx.List(levels)
        self.norms = nnx.List([LayerNorm(d, cfg.ln_eps, rngs=rngs) for d in dims])
        self.lateral_convs = nnx.List([Conv1d(d, D, 3, padding=1, rngs=rngs) for d in dims])
        self.fpn_conv = Conv1d(D, D, 3, padding=1, rngs=rngs)

    def __call__(self, x, key=None):
        x = self.embed(x)                                        # (n, T, C0)
        outs = []
        for level, norm, k in zip(self.levels, self.norms, split_key(key, len(self.levels))):
            nxt, xo = level(x, key=k)
            outs.append(norm(xo))                                # (n, L_i, C_i)
            x = nxt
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
