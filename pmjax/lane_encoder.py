"""Lane encoder: a PointNet over the P centreline points (UPSTREAM_SPEC B.3).

Input (n, P, C_in) with channels [x - cx, y - cy, valid]; output (n, D). n = B*M lane rows,
padded lanes included; which of them count toward the BatchNorm statistics is the caller's
`weight` (pmcore.masks.lane_bn_mask: upstream's rows by default).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from pmcore.config import ModelConfig
from pmjax.layers import BatchNorm, linear

__all__ = ["PointMlp", "LaneEncoder"]


class PointMlp(nnx.Module):
    """fc1 -> BatchNorm over all n*P points -> ReLU -> fc2, per point: (n, P, I) -> (n, P, O).
    The upstream k=1 Conv1d stack, with the torch Conv1d default init U(+-1/sqrt(fan_in)) (B.9)."""

    def __init__(self, c_in: int, hidden: int, c_out: int, momentum: float, eps: float, *,
                 rngs: nnx.Rngs):
        self.fc1 = linear(c_in, hidden, init="torch", rngs=rngs)
        self.norm = BatchNorm(hidden, eps=eps, momentum=momentum)
        self.fc2 = linear(hidden, c_out, init="torch", rngs=rngs)

    def __call__(self, x, shared=None, weight=None, train: bool = False):
        """x (n, P, I) -> (n, P, O). weight (n,): lane i counts weight[i] times in the BatchNorm
        statistics (see LaneEncoder). shared (n, I_s): per-lane features that upstream
        broadcasts over P and concatenates before x; fc1's kernel rows are split so that
        `shared @ W[:I_s]` is computed once per lane instead of once per point (the same
        sums; a third of the lane encoder's FLOPs)."""
        n, p, _ = x.shape
        if shared is None:
            h = self.fc1(x)
        else:
            d_s, w = shared.shape[-1], self.fc1.kernel[...]
            per_lane = shared @ w[:d_s] + self.fc1.bias[...]            # (n, hidden)
            h = x @ w[d_s:] + per_lane[:, None]                         # (n, P, hidden)
        h = h.reshape(n * p, -1)                                        # (n*P, hidden)
        if weight is not None:
            weight = jnp.repeat(weight, p)                              # (n*P,) per point
        h = jax.nn.relu(self.norm(h, weight, train=train)).reshape(n, p, -1)
        return self.fc2(h)


class LaneEncoder(nnx.Module):
    """lane_embed: first_conv, max-pool, [global, per-point] concat, second_conv, max-pool."""

    def __init__(self, cfg: ModelConfig, *, rngs: nnx.Rngs):
        m, e = cfg.bn_momentum, cfg.bn_eps
        self.first_conv = PointMlp(cfg.lane_in_chans, 128, 256, m, e, rngs=rngs)
        self.second_conv = PointMlp(512, 256, cfg.embed_dim, m, e, rngs=rngs)

    def __call__(self, x, weight=None, train: bool = False):
        """x (n, P, C_in) -> (n, D). weight (n,): lane i stands for weight[i] identical lanes
        in the BatchNorm statistics (in training; the output rows are per lane either way)."""
        h = self.first_conv(x, weight=weight, train=train)             # (n, P, 256)
        g = jnp.max(h, axis=1)                                          # (n, 256)
        # upstream: second_conv(concat([broadcast(g), h], -1)); g's part of fc1 once per lane
        h = self.second_conv(h, shared=g, weight=weight, train=train)  # (n, P, D)
        return jnp.max(h, axis=1)                                       # (n, D)
