"""Plots (matplotlib, Agg): one scene in its local frame, and a learning curve from a JSONL log."""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

__all__ = ["batch_item", "plot_scene", "plot_learning_curve", "FIGSIZE", "DPI"]

FIGSIZE = (6.0, 6.0)
DPI = 100
_TYPE_COLORS = ("tab:blue", "tab:green", "tab:orange", "tab:gray")  # combined types 0..3


def batch_item(batch: dict, b: int) -> dict:
    """Scene b of a (G, B, ...) batch as a (G, N, ...) sample-like dict (strings included)."""
    return {k: (v[b] if v.ndim == 1 and v.dtype.kind == "U" else v[:, b]) for k, v in batch.items()}


def _frame(item: dict, frame: int) -> dict:
    """(G, N, ...) sample -> (N, ...) arrays of one sub-scene; a single frame passes through."""
    if item["x_positions"].ndim == 4:
        return {k: (v[frame] if isinstance(v, np.ndarray) and v.dtype.kind != "U" else v)
                for k, v in item.items()}
    return item


def plot_scene(item: dict, pred: np.ndarray | None = None, probs: np.ndarray | None = None,
               path: str | Path = "scene.png", frame: int = -1, agent: int = 0,
               extent: float | None = None) -> Path:
    """Writes one PNG of a scene in the focal frame.

    item: a sample (G, N, ...) (or `batch_item(batch, b)`, or one frame (N, ...)); `frame` picks
      the sub-scene. pred: (K, F, 2) displacements of `agent` from its current position (the
      target convention); probs: (K,) shading of the modes (uniform when None).
      extent: half-width of the square view (m); None fits the agents and modes (20..150 m).
    Draws lanes (valid points), agent histories coloured by type, ground-truth futures (dashed)
    and the predicted modes, each mode's opacity proportional to its probability.
    """
    f = _frame(item, frame)
    fig, ax = plt.subplots(figsize=FIGSIZE, dpi=DPI)
    try:
        for pts, ok in zip(f["lane_positions"], f["lane_valid"]):
            if ok.any():
                ax.plot(pts[ok, 0], pts[ok, 1], color="0.75", lw=0.8, zorder=1)
        n_real = np.flatnonzero(f["x_key_valid"])
        for n in n_real:
            ok = f["x_valid"][n]
            c = _TYPE_COLORS[int(f["x_type"][n]) % 4] if n != agent else "tab:red"
            ax.plot(f["x_positions"][n, ok, 0], f["x_positions"][n, ok, 1], color=c,
                    lw=1.6 if n == agent else 1.0, zorder=3)
            ax.scatter(*f["x_centers"][n], color=c, s=12 if n != agent else 30, zorder=4)
            if "target" in f and f["target_valid"][n].any():
                tv = f["target_valid"][n]
                fut = f["target"][n, tv] + f["x_centers"][n]
                ax.plot(fut[:, 0], fut[:, 1], color=c, ls="--", lw=0.9, zorder=3)
        if pred is not None:
            pred = np.asarray(pred, np.float64)
            k = pred.shape[0]
            p = np.full(k, 1.0 / k) if probs is None else np.asarray(probs, np.float64)
            alpha = 0.15 + 0.85 * p / max(p.max(), 1e-12)
            ctr = f["x_centers"][agent]
            for m in range(k):
                tr = pred[m] + ctr
                ax.plot(tr[:, 0], tr[:, 1], color="tab:purple", alpha=float(alpha[m]), lw=1.5,
                        zorder=5)
                ax.scatter(*tr[-1], color="tab:purple", alpha=float(alpha[m]), s=14, zorder=5)
        if extent is None:  # fit the real agents, their futures and the modes
            pts = [f["x_positions"][n_real][f["x_valid"][n_real]].reshape(-1, 2)]
            if "target" in f:
                pts.append((f["target"] + f["x_centers"][:, None])[f["target_valid"]])
            if pred is not None:
                pts.append((pred + f["x_centers"][agent]).reshape(-1, 2))
            pts = np.concatenate(pts)
            extent = float(np.clip(np.abs(pts).max() * 1.15 if len(pts) else 0, 20.0, 150.0))
        ax.set_xlim(-extent, extent)
        ax.set_ylim(-extent, extent)
        ax.set_aspect("equal")
        title = " ".join(str(item[k]) for k in ("scenario_id", "split") if k in item)
        ax.set_title(f"{title} t={float(f['timestamp']):.1f}s", fontsize=8)
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=DPI)
    finally:
        plt.close(fig)
    return path


def _read_jsonl(path: Path) -> list[dict]:
    rows = []
    for i, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}:{i}: not a JSON line ({e.msg})") from None
        if "step" not in rows[-1]:
            raise ValueError(f"{path}:{i}: no 'step' key")
    return rows


def plot_learning_curve(jsonl_path: str | Path, png_path: str | Path) -> Path:
    """Plots "loss" over "step" (and "minADE6" on a second axis, where logged) to a PNG.

    Lines of the log are JSON objects with "step" and any of "loss", "minADE6", "epoch".
    """
    jsonl_path = Path(jsonl_path)
    rows = _read_jsonl(jsonl_path)
    loss = [(r["step"], r["loss"]) for r in rows if "loss" in r]
    ade = [(r["step"], r["minADE6"]) for r in rows if "minADE6" in r]
    if not loss and not ade:
        raise ValueError(f"{jsonl_path}: no line with 'loss' or 'minADE6'")
    fig, ax = plt.subplots(figsize=(7.0, 4.0), dpi=DPI)
    try:
        if loss:
            ax.plot(*zip(*loss), color="tab:blue", lw=1.0, label="loss")
            ax.set_ylabel("loss", color="tab:blue")
        ax.set_xlabel("step")
        if ade:
            ax2 = ax.twinx()
            ax2.plot(*zip(*ade), color="tab:red", marker="o", ms=3, lw=1.0, label="minADE6")
            ax2.set_ylabel("minADE6 (m)", color="tab:red")
        ax.grid(alpha=0.3)
        ax.set_title(jsonl_path.name, fontsize=9)
        png_path = Path(png_path)
        png_path.parent.mkdir(parents=True, exist_ok=True)
        fig.tight_layout()
        fig.savefig(png_path, dpi=DPI)
    finally:
        plt.close(fig)
    return png_path
