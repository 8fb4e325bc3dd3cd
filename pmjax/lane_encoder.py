"""Lane encoder (UPSTREAM_SPEC B.3): a PointNet over each lane's points.

Shape letters: n = B*M lanes, P points, R = n*P point rows, D = model.embed_dim.

Inside the encoder the points are channel-major, (C, n, P), unlike the rest of the model
(docs/PERFORMANCE.md item 22); the module tree and the leaves (kernel (in, out), bias) are the
same as the point-major twin's, and so are the sums. Each product is `kernel^T @ h` with h
(in, R); its gradients are `dkernel = h @ dy^T`, which contracts the R point rows on the minor
axis of both operands, and `dh = kernel @ dy`. Point-major (h (R, in), as in pmtorch), the
weight gradient contracts the major axis of both, and XLA:CPU first wrote a transposed copy
of each 12800-row activation (on one thread, fused into the BatchNorm backward) for an Eigen
dot: the encoder's forward and backward took 20 % longer.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from pmcore.config import ModelConfig
from pmjax.layers import BatchNorm, linear

__all__ = ["LaneEncoder", "PointMlp"]


def _mm_t(kernel, h):
    """kernel (in, out) applied to channel-major h (in, R): kernel^T @ h -> (out, R)."""
    return jax.lax.dot_general(kernel, h, (((0,), (0,)), ((), ())))


class PointMlp(nnx.Module):
    """fc1 -> BatchNorm -> ReLU -> fc2, per point (the upstream k=1 Conv1d stack).

    The k=1 convs keep the torch Conv1d default init U(+-1/sqrt(fan_in)) (B.9).
    """

    def __init__(self, d_in: int, hidden: int, d_out: int, cfg: ModelConfig, *, rngs: nnx.Rngs):
        self.fc1 = linear(d_in, hidden, init="torch", rngs=rngs)
        self.norm = BatchNorm(hidden, cfg.bn_momentum, cfg.bn_eps)
        self.fc2 = linear(hidden, d_out, init="torch", rngs=rngs)

    def __call__(self, x, train: bool = False, shared=None, weight=None):
        """x (d_in, n, P), channel-major -> (d_out, n, P). BatchNorm statistics over the n*P
        points, lane i counted weight[i] times (weight (n,); default every lane once).

        shared (d_s, n): per-lane features that upstream broadcasts over P and concatenates
        before x; fc1's kernel rows are split so that `W[:d_s]^T @ shared` is computed once per
        lane instead of once per point (the same sums: a third of the lane encoder's FLOPs).
        """
        c, n, p = x.shape
        w, b = self.fc1.kernel[...], self.fc1.bias[...]
        rows = x.reshape(c, n * p)                                               # (d_in, R)
        if shared is None:
            h = _mm_t(w, rows) + b[:, None]                                      # (hidden, R)
        else:
            d_s = shared.shape[0]
            per_lane = _mm_t(w[:d_s], shared) + b[:, None]                      # (hidden, n)
            h = (_mm_t(w[d_s:], rows).reshape(-1, n, p) + per_lane[:, :, None]).reshape(-1, n * p)
        w = None if weight is None else jnp.repeat(weight, p)                 # (R,) per point
        h = jax.nn.relu(self.norm(h, train=train, axis=0, weight=w))
        y = _mm_t(self.fc2.kernel[...], h) + self.fc2.bias[...][:, None]         # (d_out, R)
        return y.reshape(-1, n, p)


class LaneEncoder(nnx.Module):
    """(n, P, lane_in_chans) -> (n, D)."""

    def __init__(self, cfg: ModelConfig, *, rngs: nnx.Rngs):
        self.first_conv = PointMlp(cfg.lane_in_chans, 128, 256, cfg, rngs=rngs)
        self.second_conv = PointMlp(512, 256, cfg.embed_dim, cfg, rngs=rngs)

    def __call__(self, x, train: bool = False, weight=None):
        """x (n, P, C_in) -> (n, D). weight (n,): lane i counts weight[i] times in the
        BatchNorm statistics in training (pmcore.masks.lane_bn_mask; default: every lane)."""
        x = jnp.transpose(x, (2, 0, 1))                                  # (C_in, n, P)
        h = self.first_conv(x, train=train, weight=weight)               # (256, n, P)
        g = jnp.max(h, axis=2)                                           # (256, n)
        # upstream: second_conv(concat([broadcast(g), h], -1)), g's rows of fc1 once per lane
        h = self.second_conv(h, train=train, shared=g, weight=weight)    # (D, n, P)
        return jnp.max(h, axis=2).T                                      # (n, D)
