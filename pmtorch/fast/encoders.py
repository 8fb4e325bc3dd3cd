"""The encoders on the rows that differ (model.pack_encoders): drop-ins for the reference
forward's `hist_embed(hist)` (every agent slot) and `lane_embed(lanes, weight=)` (every lane
slot) in pmtorch.model, with the same values to float32 rounding (tests/test_fast_paths.py).

- Agents: only the valid agents' rows are encoded, as upstream does (UPSTREAM_SPEC B.2; a padded
  agent's features are zero either way).
- Lanes: a padded lane's input is all zeros, so every point of it is one and the same row at
  each BatchNorm. The lanes with any non-zero input are encoded plus one all-zero lane whose
  BatchNorm weight is the summed weight of every all-zero lane: the same statistics, and its
  output is copied to each of them.
- bucketed (model.pack_buckets): each row count padded to the smallest of
  `pmcore.batching.pack_sizes` that holds it (padding rows of weight 0, outputs dropped), so
  that a device which compiles per shape meets a few row counts.

Shape letters: B batch, N agent slots, n lane rows, P points, C channels, T steps, D width.
"""

from __future__ import annotations

import torch

from pmcore.batching import pack_size

from .rows import Rows, pack_plan, unpack

__all__ = ["encode_agents", "encode_lanes"]


def encode_agents(encoder, hist: torch.Tensor, valid: torch.Tensor,
                  bucketed: bool = False) -> torch.Tensor:
    """hist (B*N, C, T), valid (B, N) bool -> (B, N, D): `encoder` (AgentEncoder) on the valid
    rows, zeros for the others. A frame without a valid agent encodes every row (nothing to
    gather) and zeroes them, as the reference does."""
    B, N = valid.shape
    index = pack_plan(valid)
    if not index.numel():
        return encoder(hist).view(B, N, -1) * valid[..., None].to(hist.dtype)
    rows = Rows(index, B * N, bucketed)
    return unpack(encoder(hist.index_select(0, rows.gather)), rows.scatter, B, N)


def encode_lanes(encoder, lanes: torch.Tensor, weight: torch.Tensor,
                 bucketed: bool = False) -> torch.Tensor:
    """lanes (n, P, C), weight (n,) (each row's count in the BatchNorm statistics) -> (n, D):
    `encoder` (LaneEncoder) on the rows with any non-zero input plus one all-zero row standing
    for the others."""
    n, P, C = lanes.shape
    nonzero = lanes.ne(0).flatten(1).any(1)                                   # (n,)
    rows = nonzero.nonzero().squeeze(1)                                       # (R,)
    R = rows.numel()
    w = weight.to(lanes.dtype)
    if R == n or R == 0:
        return encoder(lanes, weight=w)
    extra = pack_size(R + 1, n) - R if bucketed else 1                        # zero rows
    x = torch.cat([lanes.index_select(0, rows), lanes.new_zeros(extra, P, C)])
    wx = torch.cat([w.index_select(0, rows), (w * ~nonzero).sum(0, keepdim=True),
                    w.new_zeros(extra - 1)])                                  # (R + extra,)
    y = encoder(x, weight=wx)                                                 # (R + extra, D)
    return y[R:R + 1].repeat(n, 1).index_copy(0, rows, y[:R])
