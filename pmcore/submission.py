"""AV2 challenge submission (UPSTREAM_SPEC E), once for both twins: the last frame's focal
predictions back in the global frame (pmcore.geometry.to_global, float64) with the
probabilities softmax(pi), written with av2's ChallengeSubmission."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pmcore.geometry import to_global
from pmcore.metrics import softmax

__all__ = ["add_predictions", "write_submission", "SUBMISSION_NAME"]

SUBMISSION_NAME = "submission.parquet"


def add_predictions(predictions: dict, batch: dict, outputs: dict) -> None:
    """Adds one batch: {scenario_id: (probs (K,), {focal_track_id: traj (K, F, 2)})}.

    batch: a collated batch (its last frame's `origin` (B, 2), `theta` (B,)); outputs: the last
    frame's host `y_hat` (B, K, F, 2) and `pi` (B, K)."""
    y_hat, pi = np.asarray(outputs["y_hat"]), np.asarray(outputs["pi"])
    traj = to_global(y_hat, np.asarray(batch["origin"][-1]), np.asarray(batch["theta"][-1]))
    probs = softmax(pi)                                                   # (B, K) float64
    for b in range(y_hat.shape[0]):
        p = probs[b] / probs[b].sum()
        predictions[str(batch["scenario_id"][b])] = (p, {str(batch["focal_track_id"][b]): traj[b]})


def write_submission(predictions: dict, path: str | Path) -> Path:
    """av2's ChallengeSubmission(predictions).to_parquet(path) (it checks shapes and probs)."""
    from av2.datasets.motion_forecasting.eval.submission import ChallengeSubmission

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    ChallengeSubmission(predictions).to_parquet(path)
    return path
