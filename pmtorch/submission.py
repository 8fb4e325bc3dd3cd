"""AV2 challenge submission (UPSTREAM_SPEC E): focal predictions back in the global frame.

Local coordinates are p_local = (p - origin) @ R(theta), so p = p_local @ R(theta)^T + origin,
with R^T = [[cos, sin], [-sin, cos]]; computed in float64. Probabilities are softmax(pi).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pmcore.geometry import to_global
from pmcore.metrics import softmax

__all__ = ["local_to_global", "add_predictions", "write_submission"]


def local_to_global(traj: np.ndarray, theta: float, origin: np.ndarray) -> np.ndarray:
    """(..., 2) local positions of one frame -> (..., 2) global, float64 (pmcore.geometry)."""
    return to_global(traj, np.asarray(origin).reshape(2), np.asarray(theta).reshape(()))


def add_predictions(predictions: dict, batch: dict, outputs: dict) -> None:
    """Adds one batch: {scenario_id: (probs (K,), {focal_track_id: traj (K, F, 2)})}.

    outputs: the last frame's numpy `y_hat` (B, K, F, 2) and `pi` (B, K).
    """
    probs = softmax(outputs["pi"])                                       # (B, K) float64
    for b in range(outputs["y_hat"].shape[0]):
        traj = local_to_global(outputs["y_hat"][b], batch["theta"][-1][b], batch["origin"][-1][b])
        p = probs[b] / probs[b].sum()
        predictions[str(batch["scenario_id"][b])] = (p, {str(batch["focal_track_id"][b]): traj})


def write_submission(predictions: dict, path: str | Path) -> Path:
    """av2's ChallengeSubmission(predictions).to_parquet(path) (validates shapes and probs)."""
    from av2.datasets.motion_forecasting.eval.submission import ChallengeSubmission

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    ChallengeSubmission(predictions).to_parquet(path)
    return path
