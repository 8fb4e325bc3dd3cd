"""Lane encoder (UPSTREAM_SPEC B.3): a PointNet over each lane's points.

Shape letters: n = B*M lanes, P points, D = model.embed_dim.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from pmcore.config import ModelConfig
from pmjax.layers import BatchNorm, linear

__all__ = ["LaneEncoder", "PointMlp"]


class PointMlp(nnx.Module):
    """fc1 -> BatchNorm -> ReLU -> fc2, per point (the upstream k=1 Conv1d stack).

    The k=1 convs keep the torch Conv1d default init U(+-1/sqrt(fan_in)) (B.9).
    """

    def __init__(self, d_in: int, hidden: int, d_out: int, cfg: ModelConfig, *, rngs: nnx.Rngs):
        self.fc1 = linear(d_in, hidden, init="torch", rngs=rngs)
        self.norm = BatchNorm(hidden, cfg.bn_momentum, cfg.bn_eps)
        self.fc2 = linear(hidden, d_out, init="torch", rngs=rngs)

    def __call__(self, x, train: bool = False, shared=None):
        """x (n, P, d_in) -> (n, P, d_out); BatchNorm statistics over all n*P points.

        shared (n, d_s): per-lane features that upstream broadcasts over P and concatenates
        before x; fc1's kernel rows are split so that `shared @ W[:d_s]` is computed once per
        lane instead of once per point (the same sums: a third of the lane encoder's FLOPs).
        """
        if shared is None:
            h = self.fc1(x)
        else:
            w, d_s = self.fc1.kernel[...], shared.shape[-1]
            per_lane = shared @ w[:d_s] + self.fc1.bias[...]                    # (n, hidden)
            h = x @ w[d_s:] + per_lane[:, None]                                 # (n, P, hidden)
        return self.fc2(jax.nn.relu(self.norm(h, train=train)))


class LaneEncoder(nnx.Module):
    """(n, P, lane_in_chans) -> (n, D)."""

    def __init__(self, cfg: ModelConfig, *, rngs: nnx.Rngs):
        self.first_conv = PointMlp(cfg.lane_in_chans, 128, 256, cfg, rngs=rngs)
        self.second_conv = PointMlp(512, 256, cfg.embed_dim, cfg, rngs=rngs)

    def __call__(self, x, train: bool = False):
        h = self.first_conv(x, train=train)                              # (n, P, 256)
        g = jnp.max(h, axis=1)                                           # (n, 256)
        # upstream: second_conv(concat([broadcast(g), h], -1)), g's rows of fc1 once per lane
        h = self.second_conv(h, train=train, shared=g)                   # (n, P, D)
        return jnp.max(h, axis=1)                                        # (n, D)
