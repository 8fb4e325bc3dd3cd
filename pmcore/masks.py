"""Attention masks shared by both twins (NumPy, static shapes)."""

from __future__ import annotations

import numpy as np

__all__ = ["neighborhood_mask"]


def neighborhood_mask(length: int, kernel: int) -> np.ndarray:
    """The NATTEN 1-D neighbourhood rule (dilation 1, non-causal) as a (L, L) bool mask.

    Query i may attend keys [s, s + k) with s = clamp(i - k // 2, 0, L - k): the window shifts
    inward at the borders instead of shrinking. With L < k every key is allowed.
    """
    if kernel < 1:
        raise ValueError(f"kernel must be >= 1, got {kernel}")
    if length <= kernel:
        return np.ones((length, length), dtype=bool)
    i = np.arange(length)
    start = np.clip(i - kernel // 2, 0, length - kernel)
    j = np.arange(length)
    return (j[None, :] >= start[:, None]) & (j[None, :] < start[:, None] + kernel)
