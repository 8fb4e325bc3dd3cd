"""Lane encoder: a PointNet over the P centreline points (UPSTREAM_SPEC B.3).

Input (n, P, C_in) with channels [x - cx, y - cy, valid]; output (n, D). n = B*M lane rows,
padded lanes included; which of them count toward the BatchNorm statistics is the caller's
`weight` (pmcore.masks.lane_bn_mask: upstream's rows by default).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from pmcore.config import ModelConfig

from .layers import BatchNorm

__all__ = ["PointMlp", "LaneEncoder"]


class PointMlp(nn.Module):
    """fc1 -> BatchNorm over all n*P points -> ReLU -> fc2, per point: (n, P, I) -> (n, P, O)."""

    def __init__(self, c_in: int, hidden: int, c_out: int, momentum: float, eps: float):
        super().__init__()
        self.fc1 = nn.Linear(c_in, hidden)
        self.norm = BatchNorm(hidden, eps=eps, momentum=momentum)
        self.fc2 = nn.Linear(hidden, c_out)

    def forward(self, x, shared=None, weight=None):
        """x (n, P, I) -> (n, P, O). weight (n,): lane i counts weight[i] times in the BatchNorm
        statistics (see LaneEncoder). shared (n, I_s): per-lane features that upstream
        broadcasts over P and concatenates before x; fc1's weight columns are split so that
        `shared @ W[:, :I_s]^T` is computed once per lane instead of once per point (the same
        sums; a third of the lane encoder's FLOPs)."""
        n, p, _ = x.shape
        if shared is None:
            h = self.fc1(x)
        else:
            d_s, w = shared.shape[-1], self.fc1.weight
            per_lane = F.linear(shared, w[:, :d_s], self.fc1.bias)   # (n, hidden)
            h = F.linear(x, w[:, d_s:]) + per_lane[:, None]          # (n, P, hidden)
        h = h.reshape(n * p, -1)                                    # (n*P, hidden)
        if weight is not None:
            weight = weight.repeat_interleave(p)                    # (n*P,) per point
        h = F.relu(self.norm(h, weight)).reshape(n, p, -1)         # (n, P, hidden)
        return self.fc2(h)


class LaneEncoder(nn.Module):
    """lane_embed: first_conv, max-pool, [global, per-point] concat, second_conv, max-pool."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        m, e = cfg.bn_momentum, cfg.bn_eps
        self.first_conv = PointMlp(cfg.lane_in_chans, 128, 256, m, e)
        self.second_conv = PointMlp(512, 256, cfg.embed_dim, m, e)

    def forward(self, x: torch.Tensor, weight: torch.Tensor | None = None) -> torch.Tensor:
        """x (n, P, C_in) -> (n, D). weight (n,): lane i stands for weight[i] identical lanes in
        the BatchNorm statistics (in training; the output rows are per lane either way)."""
        h = self.first_conv(x, weight=weight)                       # (n, P, 256)
        g = h.max(dim=1).values                                     # (n, 256)
        # upstream: second_conv(cat([broadcast(g), h], -1)); g's part of fc1 once per lane
        h = self.second_conv(h, shared=g, weight=weight)            # (n, P, D)
        return h.max(dim=1).values                                  # (n, D)
