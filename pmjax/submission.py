"""AV2 submission (UPSTREAM_SPEC E): focal-frame predictions to global coordinates, parquet."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pmcore.metrics import softmax

__all__ = ["to_global", "write_submission"]


def to_global(y_hat: np.ndarray, origin: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """y_hat (B, K, F, 2) in the focal frame -> global (B, K, F, 2), float64:
    y_hat @ [[cos, sin], [-sin, cos]] + origin."""
    y = np.asarray(y_hat, np.float64)
    c, s = np.cos(np.asarray(theta, np.float64)), np.sin(np.asarray(theta, np.float64))
    rot = np.stack([np.stack([c, s], -1), np.stack([-s, c], -1)], -2)      # (B, 2, 2)
    return np.einsum("bkfi,bij->bkfj", y, rot) + np.asarray(origin, np.float64)[:, None, None]


def write_submission(path: str | Path, rows: list[tuple[str, str, np.ndarray, np.ndarray]]) -> Path:
    """rows: (scenario_id, focal_track_id, global trajectories (K, F, 2), logits (K,)).
    Written with av2's ChallengeSubmission (probabilities = softmax(logits))."""
    from av2.datasets.motion_forecasting.eval.submission import ChallengeSubmission

    preds = {}
    for sid, track, traj, logits in rows:
        probs = softmax(np.asarray(logits)[None])[0]
        preds[str(sid)] = (probs, {str(track): np.asarray(traj, np.float64)})
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    ChallengeSubmission(predictions=preds).to_parquet(path)
    return path
