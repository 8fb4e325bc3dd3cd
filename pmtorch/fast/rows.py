"""Packed rows of a padded (B, S) grid: the gather / scatter indices every fast path uses.

Shape letters: B batch, S slots per scene, T packed (real) rows, H features.
"""

from __future__ import annotations

import torch

from pmcore.batching import pack_size

__all__ = ["bucketed", "pack_plan", "pack", "unpack", "Rows"]

def bucketed(setting: str, device: torch.device) -> bool:
    """Whether packed row counts are padded to `pmcore.batching.pack_sizes` (model.pack_buckets):
    "auto" on an Ascend NPU only (it compiles its kernels per shape; elsewhere the exact count
    costs nothing), "on" / "off" anywhere."""
    return setting == "on" or (setting == "auto" and device.type == "npu")


def pack_plan(valid: torch.Tensor) -> torch.Tensor:
    """valid (B, S) bool -> index (T,) of its True slots in the flattened (B*S) grid."""
    return valid.reshape(-1).nonzero().squeeze(1)


def pack(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """x (B, S, H) -> (T, H), the rows `index` of the flattened grid."""
    return x.reshape(-1, x.shape[-1]).index_select(0, index)


def unpack(y: torch.Tensor, index: torch.Tensor, B: int, S: int) -> torch.Tensor:
    """y (T, H) -> (B, S, H) with y at `index` and zeros elsewhere (differentiable). Rows whose
    index is B * S (padding rows, `Rows`) are dropped."""
    out = y.new_zeros(B * S + 1, y.shape[-1])
    return out.index_copy(0, index, y)[:B * S].view(B, S, -1)


class Rows:
    """Packed rows of a grid of `total` slots: `gather` (rows,) reads the grid (padding rows
    read slot 0), `scatter` (rows,) writes it (padding rows write slot `total`, which `unpack`
    drops). bucketed: the T real rows padded to `pack_size(T, total)`; otherwise both are the
    exact index (T,)."""

    def __init__(self, index: torch.Tensor, total: int, bucketed: bool = False):
        pad = pack_size(index.numel(), total) - index.numel() if bucketed else 0
        self.gather = torch.cat([index, index.new_zeros(pad)]) if pad else index
        self.scatter = torch.cat([index, index.new_full((pad,), total)]) if pad else index
        self.total, self.bucketed = total, bucketed

    def subset(self, picks: torch.Tensor):
        """picks (Tq,): positions among the real rows. Returns (picks padded with position 0 as
        the subset's rows are, to select packed rows; the subset's Rows on the grid)."""
        sub = Rows(self.gather.index_select(0, picks), self.total, self.bucketed)
        pad = sub.gather.numel() - picks.numel()
        return (torch.cat([picks, picks.new_zeros(pad)]) if pad else picks), sub
