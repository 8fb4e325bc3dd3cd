"""The focal frame of a sub-scene and its inverse (UPSTREAM_SPEC A.3 step 1).

A sub-scene's local coordinates are p_local = (p - origin) @ R(theta) for row vectors, with
R = [[cos, -sin], [sin, cos]] (`pmcore.dataset.subscene`). Predictions go back with
p = p_local @ R^T + origin, R^T = [[cos, sin], [-sin, cos]]; `to_global` is the one
implementation of that inverse (the twins' submissions and the online path use it).
"""

from __future__ import annotations

import numpy as np

__all__ = ["to_global"]


def to_global(points, origin, theta) -> np.ndarray:
    """Local positions back to global coordinates, in float64.

    points: (*L, 2) local positions (e.g. (B, K, F, 2) modes, or (K, F, 2) of one scene).
    origin: (*B, 2) and theta: (*B,) the frames' poses, where *B is a prefix of *L (B = (), one
      frame for every point; B = (B,), one frame per leading index).
    Returns (*L, 2) float64: points @ [[cos, sin], [-sin, cos]] + origin.
    """
    p = np.asarray(points, np.float64)
    th = np.asarray(theta, np.float64)
    o = np.asarray(origin, np.float64)
    if p.shape[-1:] != (2,) or o.shape != th.shape + (2,) or p.shape[:th.ndim] != th.shape:
        raise ValueError(f"to_global: points {p.shape}, origin {o.shape} and theta {th.shape} "
                         "do not fit ((*L, 2), (*B, 2), (*B,), *B a prefix of *L)")
    extra = (1,) * (p.ndim - 1 - th.ndim)
    c, s = np.cos(th).reshape(th.shape + extra), np.sin(th).reshape(th.shape + extra)
    o = o.reshape(th.shape + extra + (2,))
    x, y = p[..., 0], p[..., 1]
    return np.stack([x * c - y * s, x * s + y * c], -1) + o
