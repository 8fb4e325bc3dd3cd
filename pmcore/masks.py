"""Masks shared by both twins: attention windows (NumPy, static shapes) and the lane rows that
BatchNorm counts (any array library)."""

from __future__ import annotations

import numpy as np

__all__ = ["neighborhood_mask", "lane_bn_mask", "LANE_BN_ROWS"]

LANE_BN_ROWS = ("upstream", "real")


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


def lane_bn_mask(lane_key_valid, rule: str = "upstream"):
    """(B, M) bool: the lane slots whose points the lane encoder's BatchNorm counts in training.

    "upstream": every slot below the frame's batch maximum of lanes (the last real slot of any
    scene, plus one), the rows upstream's per-frame collate would have made, however far the
    batch is padded beyond them. Padded slots below that maximum hold all-zero inputs and are
    counted, as upstream counts them. "real": the real lanes only.

    Written with array methods and operators only, so that NumPy, JAX (under jit) and torch
    arrays give their own kind back: slot numbers 1..M are the cumulative sum of an all-True
    mask.
    """
    if rule == "real":
        return lane_key_valid
    if rule != "upstream":
        raise ValueError(f"lane BatchNorm rows must be one of {list(LANE_BN_ROWS)}, got {rule!r}")
    slot = (lane_key_valid | True).cumsum(-1)                 # (B, M): 1 .. M
    last = (slot * lane_key_valid).max()                      # highest real slot number
    return slot <= last
