"""Masks shared by both twins: attention windows (NumPy, static shapes) and the lane rows that
BatchNorm counts (any array library)."""

from __future__ import annotations

import numpy as np

__all__ = ["neighborhood_mask", "lane_bn_mask", "last_lane_slot", "LANE_BN_ROWS"]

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


def last_lane_slot(lane_key_valid):
    """() : the frame's batch maximum of lanes, the highest real slot number (1-based; 0 when
    no scene has a lane). Slot numbers 1..M are the cumulative sum of an all-True mask (array
    methods only: NumPy, JAX and torch arrays alike)."""
    return ((lane_key_valid | True).cumsum(-1) * lane_key_valid).max()


def lane_bn_mask(lane_key_valid, rule: str = "upstream", last=None):
    """(B, M) bool: the lane slots whose points the lane encoder's BatchNorm counts in training.

    "upstream": every slot below the frame's batch maximum of lanes (the last real slot of any
    scene, plus one), the rows upstream's per-frame collate would have made, however far the
    batch is padded beyond them. Padded slots below that maximum hold all-zero inputs and are
    counted, as upstream counts them. "real": the real lanes only. last: the batch maximum to
    use instead of this array's (data parallelism: the maximum over every process's batch).

    Written with array methods and operators only, so that NumPy, JAX (under jit) and torch
    arrays give their own kind back: slot numbers 1..M are the cumulative sum of an all-True
    mask.
    """
    if rule == "real":
        return lane_key_valid
    if rule != "upstream":
        raise ValueError(f"lane BatchNorm rows must be one of {list(LANE_BN_ROWS)}, got {rule!r}")
    slot = (lane_key_valid | True).cumsum(-1)                 # (B, M): 1 .. M
    return slot <= (last_lane_slot(lane_key_valid) if last is None else last)
