"""Forecasting metrics in NumPy (float64), per sample, plus a sum/count accumulator.

Shapes: pred (B, K, F, 2), gt (B, F, 2), scores (B, K) (logits or probabilities: only their order
is used for top-k, softmax is taken where probabilities are needed). Top-k = the k modes with the
highest score, sorted descending (stable). Each metric returns (B,) values; means are taken by
MetricAccumulator or forecast_metrics.

Miss rate: upstream RealMotion (UPSTREAM_SPEC E) counts a miss when *every one of all K modes*
ends more than the threshold away (`k=None`); the official AV2 MR@k uses the top-k modes. With
k = K both agree.
"""

from __future__ import annotations

import numpy as np

__all__ = ["top_k", "softmax", "min_ade", "min_fde", "miss_rate", "brier_min_fde",
           "brier_min_fde_upstream", "forecast_metric_values", "forecast_metrics",
           "MetricAccumulator"]


def softmax(logits: np.ndarray) -> np.ndarray:
    """(B, K) -> (B, K) probabilities, float64."""
    z = np.asarray(logits, np.float64)
    z = np.exp(z - z.max(-1, keepdims=True))
    return z / z.sum(-1, keepdims=True)


def top_k(scores: np.ndarray, k: int | None) -> np.ndarray:
    """(B, K) -> (B, k) mode indices, highest score first (all K when k is None)."""
    scores = np.asarray(scores, np.float64)
    order = np.argsort(-scores, axis=-1, kind="stable")
    return order if k is None else order[:, :k]


def _errors(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """(B, K, F) per-step L2 error."""
    pred = np.asarray(pred, np.float64)
    gt = np.asarray(gt, np.float64)
    if pred.ndim != 4 or gt.ndim != 3 or pred.shape[0] != gt.shape[0] or pred.shape[2:] != gt.shape[1:]:
        raise ValueError(f"pred must be (B, K, F, 2) and gt (B, F, 2); got {pred.shape}, {gt.shape}")
    return np.linalg.norm(pred - gt[:, None], axis=-1)


def _pick(x: np.ndarray, idx: np.ndarray) -> np.ndarray:
    return np.take_along_axis(x, idx, axis=1)


def min_ade(pred, gt, scores, k: int | None = None) -> np.ndarray:
    """(B,) min over the top-k modes of the mean per-step L2 error."""
    return _pick(_errors(pred, gt).mean(-1), top_k(scores, k)).min(1)


def min_fde(pred, gt, scores, k: int | None = None) -> np.ndarray:
    """(B,) min over the top-k modes of the final-step L2 error."""
    return _pick(_errors(pred, gt)[..., -1], top_k(scores, k)).min(1)


def miss_rate(pred, gt, scores, threshold: float = 2.0, k: int | None = None) -> np.ndarray:
    """(B,) 1.0 where every considered mode's endpoint error exceeds `threshold` (m), else 0.0.

    k=None: all K modes (upstream); k: the top-k modes by score (official AV2 MR@k). A
    non-finite endpoint error (a NaN prediction) is a miss, never a hit."""
    return (~(min_fde(pred, gt, scores, k) <= threshold)).astype(np.float64)


def brier_min_fde(pred, gt, logits, k: int | None = None, probs=None) -> np.ndarray:
    """(B,) official AV2 brier-minFDE: FDE of the min-FDE mode among the top-k + (1 - p)^2 of it.

    p = softmax(logits) over all K modes (or `probs` when given), not renormalised over top-k.
    """
    p = softmax(logits) if probs is None else np.asarray(probs, np.float64)
    idx = top_k(logits if probs is None else p, k)
    fde = _pick(_errors(pred, gt)[..., -1], idx)               # (B, k)
    best = fde.argmin(1)[:, None]
    return (_pick(fde, best) + (1.0 - _pick(_pick(p, idx), best)) ** 2)[:, 0]


def brier_min_fde_upstream(pred, gt, logits, k: int | None = None, probs=None) -> np.ndarray:
    """(B,) upstream variant: min over the top-k modes of FDE_k + (1 - p_k)^2 (<= the official)."""
    p = softmax(logits) if probs is None else np.asarray(probs, np.float64)
    idx = top_k(logits if probs is None else p, k)
    return (_pick(_errors(pred, gt)[..., -1], idx) + (1.0 - _pick(p, idx)) ** 2).min(1)


def forecast_metric_values(pred, logits, gt, eval_cfg) -> dict[str, np.ndarray]:
    """Per-sample (B,) values: minADE{k}, minFDE{k} for k in eval.top_k; for kk = max(top_k):
    MR{kk} (official MR@kk; equals upstream's all-mode MR when kk = K), brier_minFDE{kk},
    brier_minFDE{kk}_upstream."""
    out = {}
    for k in eval_cfg.top_k:
        out[f"minADE{k}"] = min_ade(pred, gt, logits, k)
        out[f"minFDE{k}"] = min_fde(pred, gt, logits, k)
    kk = max(eval_cfg.top_k)
    out[f"MR{kk}"] = miss_rate(pred, gt, logits, eval_cfg.miss_threshold, kk)
    out[f"brier_minFDE{kk}"] = brier_min_fde(pred, gt, logits, kk)
    out[f"brier_minFDE{kk}_upstream"] = brier_min_fde_upstream(pred, gt, logits, kk)
    return out


def forecast_metrics(pred, logits, gt, eval_cfg) -> dict[str, float]:
    """Means over the batch of forecast_metric_values."""
    return {k: float(v.mean()) for k, v in forecast_metric_values(pred, logits, gt, eval_cfg).items()}


class MetricAccumulator:
    """Sums and counts of per-sample metric values; `merge` adds another (e.g. from each rank)."""

    def __init__(self):
        self.sums: dict[str, float] = {}
        self.counts: dict[str, int] = {}

    def add(self, values: dict[str, np.ndarray]) -> None:
        for name, v in values.items():
            v = np.asarray(v, np.float64).reshape(-1)
            self.sums[name] = self.sums.get(name, 0.0) + float(v.sum())
            self.counts[name] = self.counts.get(name, 0) + v.size

    def update(self, pred, logits, gt, eval_cfg) -> None:
        self.add(forecast_metric_values(pred, logits, gt, eval_cfg))

    def merge(self, other: "MetricAccumulator") -> "MetricAccumulator":
        for name in other.sums:
            self.sums[name] = self.sums.get(name, 0.0) + other.sums[name]
            self.counts[name] = self.counts.get(name, 0) + other.counts[name]
        return self

    def state(self) -> tuple[list[str], np.ndarray]:
        """(names, (2, len) float64 [sums; counts]): an array to all-reduce with a sum."""
        names = sorted(self.sums)
        return names, np.array([[self.sums[n] for n in names], [self.counts[n] for n in names]],
                               np.float64)

    @classmethod
    def from_state(cls, names, arr) -> "MetricAccumulator":
        acc = cls()
        for i, n in enumerate(names):
            acc.sums[n], acc.counts[n] = float(arr[0, i]), int(arr[1, i])
        return acc

    def compute(self) -> dict[str, float]:
        return {n: self.sums[n] / self.counts[n] for n in sorted(self.sums) if self.counts[n]}
