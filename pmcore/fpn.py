"""The agent encoder's FPN as static index arithmetic shared by both twins (NumPy).

Upstream (UPSTREAM_SPEC B.2) builds the top-down pyramid lateral[i-1] += interpolate(lateral[i])
with torch F.interpolate(mode="linear", align_corners=False), then keeps only the last time step
of fpn_conv(lateral[0]). Both twins compute only the steps that last output depends on
(`fpn_suffix_starts`), with the interpolation as a constant matrix (`interpolation_matrix`).

Both are memoised (functools.lru_cache): pure functions of a few ints, built once per level
length; the cached matrix is read-only. No program or compile is shared through them.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

__all__ = ["interpolation_matrix", "fpn_suffix_starts"]


@lru_cache(maxsize=64)
def interpolation_matrix(l_in: int, length: int) -> np.ndarray:
    """The (length, l_in) float32 matrix of F.interpolate(mode="linear", align_corners=False):
    src = (dst + 0.5) * (L_in / L_out) - 0.5 clamped at >= 0, i0 = floor(src),
    i1 = min(i0 + 1, L_in - 1), weights 1 - w on i0 and w on i1, w = src - i0 (float32 index
    arithmetic, as torch's CPU kernel)."""
    scale = np.float32(l_in) / np.float32(length)
    src = (np.arange(length, dtype=np.float32) + np.float32(0.5)) * scale - np.float32(0.5)
    src = np.maximum(src, np.float32(0.0))
    i0 = np.minimum(np.floor(src).astype(np.int64), l_in - 1)
    i1 = np.minimum(i0 + 1, l_in - 1)
    w = (src - i0.astype(np.float32)).astype(np.float32)
    mat = np.zeros((length, l_in), np.float32)
    np.add.at(mat, (np.arange(length), i0), np.float32(1.0) - w)
    np.add.at(mat, (np.arange(length), i1), w)
    mat.flags.writeable = False              # cached: every forward of both twins reads it
    return mat


def fpn_suffix_starts(lengths) -> list[int]:
    """First step a_i of each level that the FPN's last output step depends on.

    fpn_conv (k3, p1) at the last step reads steps L0-2, L0-1 of level 0; level i's steps
    from a_i read, through the interpolation, level i+1 from a_{i+1} = the first column of
    the interpolation rows >= a_i that is non-zero.
    """
    return list(_suffix_starts(tuple(int(n) for n in lengths)))


@lru_cache(maxsize=64)
def _suffix_starts(lengths: tuple) -> tuple:
    starts = [max(lengths[0] - 2, 0)]
    for i in range(1, len(lengths)):
        rows = interpolation_matrix(lengths[i], lengths[i - 1])[starts[-1]:]
        starts.append(int(np.flatnonzero(rows.any(0)).min()))
    return tuple(starts)
