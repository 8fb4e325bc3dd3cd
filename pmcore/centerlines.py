"""Lane centrelines for many lane segments at once: av2's `compute_midpoint_line`, batched.

For boundaries with at least two points this computes what `compute_midpoint_line(left, right,
num_interp_pts=P)` computes (each boundary resampled to P points equally spaced by chordal arc
length with av2's `interp_arc` rule, then averaged; width = mean 3-D left-right distance), for
all L lanes in one NumPy pass instead of a Python loop (tests compare against av2 to 1e-9).

A boundary with a single point (cul-de-sac) is where av2 returns max(M, N) points instead of P.
Here the single point is repeated P times and the other side resampled to P points, so every lane
has exactly P points (av2's pivot-arc rule, at P rungs).
"""

from __future__ import annotations

import numpy as np
from av2.geometry.interpolate import interp_arc

__all__ = ["midpoint_lines", "interp_arcs"]


def _pad(polylines: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(L, Nmax, C) padded with each polyline's last point, and the lengths (L,)."""
    n = np.array([len(p) for p in polylines], dtype=np.int64)
    C = polylines[0].shape[1]
    out = np.empty((len(polylines), int(n.max()), C), np.float64)
    for i, p in enumerate(polylines):
        out[i, : len(p)] = p
        out[i, len(p):] = p[-1]
    return out, n


def interp_arcs(points: np.ndarray, n: np.ndarray, P: int) -> np.ndarray:
    """av2 `interp_arc(P, points[i, :n[i]])` for every i: (L, Nmax, C), (L,) -> (L, P, C)."""
    L, Nmax, _ = points.shape
    eq = np.linspace(0.0, 1.0, P)                                      # (P,)
    chord = np.linalg.norm(np.diff(points, axis=1), axis=2)            # (L, Nmax-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        chord = chord / chord.sum(axis=1, keepdims=True)
    cumarc = np.zeros((L, Nmax))
    cumarc[:, 1:] = np.cumsum(chord, axis=1)
    cumarc[np.arange(Nmax)[None, :] >= n[:, None]] = np.inf           # padding never binned
    # np.digitize(eq, cumarc) for increasing bins: number of bins <= each value.
    tbins = (cumarc[:, None, :] <= eq[None, :, None]).sum(axis=2)     # (L, P)
    tbins[(tbins <= 0) | (eq <= 0)[None, :]] = 1
    last = np.broadcast_to((n - 1)[:, None], tbins.shape)
    hi = (tbins >= n[:, None]) | (eq >= 1)[None, :]
    tbins[hi] = last[hi]
    rows = np.arange(L)[:, None]
    c0 = cumarc[rows, tbins - 1]
    with np.errstate(invalid="ignore", divide="ignore"):
        s = (eq[None, :] - c0) / chord[rows, tbins - 1]                # (L, P)
    a, b = points[rows, tbins - 1], points[rows, tbins]                # (L, P, C)
    return a + (b - a) * s[..., None]


def midpoint_lines(lefts: list[np.ndarray], rights: list[np.ndarray], P: int
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centrelines (L, P, 2), widths (L,) and a cul-de-sac flag (L,) for L boundary pairs.

    lefts[i], rights[i]: (M_i, 3) and (N_i, 3) boundary polylines (xyz), each at least 1 point.
    Non-finite results (e.g. a boundary whose first two points coincide) are left as NaN for the
    caller to drop, as av2 would produce them.
    """
    L = len(lefts)
    centre = np.zeros((L, P, 3))
    width = np.zeros(L)
    single = np.array([len(a) == 1 or len(b) == 1 for a, b in zip(lefts, rights)], bool)
    normal = np.flatnonzero(~single)
    if len(normal):
        lp, ln = _pad([lefts[i] for i in normal])
        rp, rn = _pad([rights[i] for i in normal])
        le, re = interp_arcs(lp, ln, P), interp_arcs(rp, rn, P)        # (L', P, 3)
        centre[normal] = (le + re) / 2.0
        width[normal] = np.linalg.norm(le - re, axis=2).mean(axis=1)
    for i in np.flatnonzero(single):
        one, arc = (lefts[i], rights[i]) if len(lefts[i]) == 1 else (rights[i], lefts[i])
        with np.errstate(invalid="ignore", divide="ignore"):
            arc = interp_arc(P, points=arc) if len(arc) > 1 else np.repeat(arc, P, axis=0)
        one = np.repeat(one, P, axis=0)
        centre[i] = (one + arc) / 2.0
        width[i] = np.linalg.norm(one - arc, axis=1).mean()
    return centre[..., :2], width, single
