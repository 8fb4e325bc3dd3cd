"""AV2 submission (UPSTREAM_SPEC E): focal-frame predictions to global coordinates, parquet."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pmcore.geometry import to_global  # noqa: F401  (the inverse of the focal frame)
from pmcore.metrics import softmax

__all__ = ["to_global", "write_submission"]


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
