"""A channel-major drop-in for pmjax.lane_encoder.LaneEncoder (same leaves, same sums).

Inside the encoder the points are (C, n, P) instead of (n, P, C): each product is
`kernel^T @ h` with h (in, R), R = n*P point rows; its gradients `dkernel = h @ dy^T` contract
the R rows on the minor axis of both operands, and `dh = kernel @ dy`. Point-major, the
weight gradient contracts the major axis of both, and XLA:CPU first wrote a transposed copy
of each point activation (on one thread, fused into the BatchNorm backward) for its dot
(docs/PERFORMANCE.md item 22).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from pmjax.lane_encoder import LaneEncoder

__all__ = ["ChannelMajorLaneEncoder"]


def _mm_t(kernel, h):
    """kernel (in, out) applied to channel-major h (in, R): kernel^T @ h -> (out, R)."""
    return jax.lax.dot_general(kernel, h, (((0,), (0,)), ((), ())))


def _point_mlp(mlp, x, shared, weight, train):
    """pmjax.lane_encoder.PointMlp on channel-major x (I, n, P) -> (O, n, P); shared (I_s, n)."""
    c, n, p = x.shape
    w, b = mlp.fc1.kernel[...], mlp.fc1.bias[...]
    rows = x.reshape(c, n * p)                                               # (I, R)
    if shared is None:
        h = _mm_t(w, rows) + b[:, None]                                      # (hidden, R)
    else:
        d_s = shared.shape[0]
        per_lane = _mm_t(w[:d_s], shared) + b[:, None]                      # (hidden, n)
        h = (_mm_t(w[d_s:], rows).reshape(-1, n, p) + per_lane[:, :, None]).reshape(-1, n * p)
    w_rows = None if weight is None else jnp.repeat(weight, p)              # (R,) per point
    h = jax.nn.relu(mlp.norm.over_axis(h, 0, w_rows, train=train))
    y = _mm_t(mlp.fc2.kernel[...], h) + mlp.fc2.bias[...][:, None]           # (O, R)
    return y.reshape(-1, n, p)


class ChannelMajorLaneEncoder(LaneEncoder):
    def __call__(self, x, weight=None, train: bool = False):
        x = jnp.transpose(x, (2, 0, 1))                                       # (C_in, n, P)
        h = _point_mlp(self.first_conv, x, None, weight, train)               # (256, n, P)
        g = jnp.max(h, axis=2)                                                # (256, n)
        h = _point_mlp(self.second_conv, h, g, weight, train)                 # (D, n, P)
        return jnp.max(h, axis=2).T                                           # (n, D)
