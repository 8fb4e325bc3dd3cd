"""Random batches in the pmcore.contract BATCH_FIELDS layout, for pmtorch tests (no data files).

Not a data generator for training quality: shapes, dtypes, masks and padding only.
"""

from __future__ import annotations

import numpy as np

from pmcore.config import Config


def fake_batch(cfg: Config, B: int = 2, N: int = 5, M: int = 7, seed: int = 0,
               n_valid: list[int] | None = None, m_valid: list[int] | None = None) -> dict:
    """A (G, B, ...) batch; sample b has n_valid[b] real agents and m_valid[b] real lanes."""
    rng = np.random.default_rng(seed)
    d = cfg.data
    G, T, F, P = d.num_frames, d.history_steps, d.future_steps, d.lane_points
    n_valid = n_valid or [N] * B
    m_valid = m_valid or [M] * B
    agent = np.zeros((B, N), bool)
    lane = np.zeros((B, M), bool)
    for b in range(B):
        agent[b, :n_valid[b]] = True
        lane[b, :m_valid[b]] = True
    x_valid = (rng.random((G, B, N, T)) > 0.1) & agent[None, :, :, None]
    x_valid[:, :, 0] = True
    x_valid[:, :, :, -1] |= agent[None]
    lane_valid = (rng.random((G, B, M, P)) > 0.1) & lane[None, :, :, None]
    lane_valid[..., 9:11] |= lane[None, :, :, None]
    f32 = np.float32
    pos = np.cumsum(rng.normal(0, 1, (G, B, N, T, 2)), axis=3).astype(f32) * x_valid[..., None]
    diff = np.zeros_like(pos)
    diff[..., 1:, :] = (pos[..., 1:, :] - pos[..., :-1, :]) * (x_valid[..., 1:, None]
                                                              & x_valid[..., :-1, None])
    lp = rng.normal(0, 20, (G, B, M, P, 2)).astype(f32) * lane_valid[..., None]
    tvalid = (rng.random((G, B, N, F)) > 0.2) & agent[None, :, :, None]
    tvalid[:, :, 0] = True
    out = {
        "x_positions": pos, "x_positions_diff": diff.astype(f32),
        "x_velocity_diff": (rng.normal(0, 0.3, (G, B, N, T)) * x_valid).astype(f32),
        "x_angles": (rng.uniform(-3, 3, (G, B, N, T)) * x_valid).astype(f32),
        "x_valid": x_valid, "x_key_valid": np.broadcast_to(agent, (G, B, N)).copy(),
        "x_centers": (pos[..., -1, :] * agent[None, ..., None]).astype(f32),
        "x_type": (rng.integers(0, 4, (G, B, N)) * agent[None]).astype(np.int32),
        "lane_positions": lp,
        "lane_centers": (lp[..., 9:11, :].mean(-2) * lane[None, ..., None]).astype(f32),
        "lane_angles": (rng.uniform(-3, 3, (G, B, M)) * lane[None]).astype(f32),
        "lane_valid": lane_valid, "lane_key_valid": np.broadcast_to(lane, (G, B, M)).copy(),
        "origin": rng.normal(0, 100, (G, B, 2)).astype(f32),
        "theta": rng.uniform(-3, 3, (G, B)).astype(f32),
        "timestamp": np.repeat(np.asarray(d.split_points, f32)[:, None] * f32(0.1), B, 1),
        "target": (rng.normal(0, 5, (G, B, N, F, 2)) * tvalid[..., None]).astype(f32),
        "target_valid": tvalid,
    }
    return out


def pad_batch(batch: dict, N: int, M: int) -> dict:
    """The same batch with agents padded to N and lanes to M (zeros / False)."""
    out = {}
    for k, v in batch.items():
        if k.startswith("x_") or k.startswith("target"):
            w = [(0, 0)] * v.ndim
            w[2] = (0, N - v.shape[2])
        elif k.startswith("lane_"):
            w = [(0, 0)] * v.ndim
            w[2] = (0, M - v.shape[2])
        else:
            out[k] = v
            continue
        out[k] = np.pad(v, w)
    return out
