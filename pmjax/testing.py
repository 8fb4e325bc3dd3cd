"""Random batches in the pmcore.contract BATCH_FIELDS layout, for tests and shape checks."""

from __future__ import annotations

import numpy as np

from pmcore.config import Config

_COMPILES: list[float] | None = None

__all__ = ["random_batch", "backend_compiles"]


def random_batch(cfg: Config, B: int = 2, N: int = 8, M: int = 16, seed: int = 0,
                 G: int | None = None) -> dict[str, np.ndarray]:
    """(G, B, ...) arrays with padding: the last agents and lanes of sample 1 are invalid."""
    rng = np.random.default_rng(seed)
    G = cfg.data.num_frames if G is None else G
    T, F, P = cfg.data.history_steps, cfg.data.future_steps, cfg.data.lane_points
    f32 = np.float32
    x_valid = rng.random((G, B, N, T)) < 0.9
    x_key = np.ones((G, B, N), bool)
    lane_valid = rng.random((G, B, M, P)) < 0.95
    lane_key = np.ones((G, B, M), bool)
    if B > 1:
        x_key[:, 1, N // 2:] = False
        lane_key[:, 1, M // 2:] = False
    x_valid &= x_key[..., None]
    x_valid[:, :, 0] = True
    lane_valid &= lane_key[..., None]
    lane_pos = np.where(lane_valid[..., None], rng.normal(0, 20, (G, B, M, P, 2)), 0).astype(f32)
    pos = np.cumsum(rng.normal(0, 0.5, (G, B, N, T, 2)), axis=3).astype(f32)
    pos = np.where(x_valid[..., None], pos, 0).astype(f32)
    diff = np.zeros_like(pos)
    pair = x_valid[..., 1:] & x_valid[..., :-1]
    diff[..., 1:, :] = np.where(pair[..., None], pos[..., 1:, :] - pos[..., :-1, :], 0)
    vel = np.where(x_valid, rng.random((G, B, N, T)) * 10, 0).astype(f32)
    vdiff = np.zeros_like(vel)
    vdiff[..., 1:] = np.where(pair, vel[..., 1:] - vel[..., :-1], 0)
    target = np.cumsum(rng.normal(0.5, 0.3, (G, B, N, F, 2)), axis=3).astype(f32)
    target_valid = (rng.random((G, B, N, F)) < 0.9) & x_key[..., None]
    target_valid[:, :, 0] = True
    target = np.where(target_valid[..., None], target, 0).astype(f32)
    ts = np.broadcast_to((np.asarray(cfg.data.split_points[-G:]) * cfg.data.step_seconds)
                         .astype(f32)[:, None], (G, B)).copy()
    return {
        "x_positions": pos, "x_positions_diff": diff.astype(f32), "x_velocity_diff": vdiff,
        "x_angles": np.where(x_valid, rng.uniform(-np.pi, np.pi, (G, B, N, T)), 0).astype(f32),
        "x_valid": x_valid, "x_key_valid": x_key,
        "x_centers": np.where(x_key[..., None], pos[..., -1, :], 0).astype(f32),
        "x_type": np.where(x_key, rng.integers(0, cfg.model.num_actor_types, (G, B, N)), 0)
        .astype(np.int32),
        "lane_positions": lane_pos, "lane_centers": lane_pos[..., 9:11, :].mean(-2),
        "lane_angles": rng.uniform(-np.pi, np.pi, (G, B, M)).astype(f32),
        "lane_valid": lane_valid, "lane_key_valid": lane_key,
        "origin": rng.normal(0, 100, (G, B, 2)).astype(f32),
        "theta": rng.uniform(-np.pi, np.pi, (G, B)).astype(f32),
        "timestamp": ts, "target": target, "target_valid": target_valid,
    }


def backend_compiles() -> int:
    """XLA backend compiles in this process since the first call (a `jax.monitoring` listener,
    registered once): take it before and after a call to check that nothing was compiled."""
    global _COMPILES
    if _COMPILES is None:
        import jax

        _COMPILES = []
        jax.monitoring.register_event_duration_secs_listener(
            lambda name, secs, **kw: _COMPILES.append(secs)
            if name == "/jax/core/compile/backend_compile_duration" else None)
    return len(_COMPILES)
