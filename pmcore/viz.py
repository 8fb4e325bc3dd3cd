"""Plots (matplotlib, Agg): one scene in its local frame, and a learning curve from a JSONL log."""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

__all__ = ["batch_item", "plot_scene", "plot_batch_scene", "plot_learning_curve", "FIGSIZE", "DPI"]

FIGSIZE = (6.0, 6.0)
DPI = 100
_TYPE_COLORS = ("tab:blue", "tab:green", "tab:orange", "tab:gray")  # combined types 0..3
_TYPE_NAMES = ("vehicle", "pedestrian", "cyclist", "other")  # pmcore.ingest.COMBINED_TYPE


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
    """Writes one PNG of a scene in the focal frame (metres, the focal agent's current position
    at the origin, its heading along +x).

    item: a sample (G, N, ...) (or `batch_item(batch, b)`, or one frame (N, ...)); `frame` picks
      the sub-scene. pred: (K, F, 2) displacements of `agent` from its current position (the
      target convention); probs: (K,) mode probabilities (uniform when None).
      extent: half-width of the square view (m); None fits the agents and modes (20..150 m).
    Draws lanes (valid points), agent histories coloured by type (the focal agent red), the
    ground-truth futures (dashed) and the predicted modes, each mode's opacity proportional to
    its probability; the legend names each of these, the modes with their probabilities.
    """
    f = _frame(item, frame)
    fig, ax = plt.subplots(figsize=FIGSIZE, dpi=DPI)
    try:
        labelled: set[str] = set()

        def label(text: str) -> str:
            """Each legend entry once (matplotlib skips labels starting with '_')."""
            if text in labelled:
                return "_" + text
            labelled.add(text)
            return text

        for pts, ok in zip(f["lane_positions"], f["lane_valid"]):
            if ok.any():
                ax.plot(pts[ok, 0], pts[ok, 1], color="0.75", lw=0.8, zorder=1,
                        label=label("lane centrelines"))
        n_real = np.flatnonzero(f["x_key_valid"])
        for n in n_real:
            ok = f["x_valid"][n]
            kind = int(f["x_type"][n]) % 4
            c = _TYPE_COLORS[kind] if n != agent else "tab:red"
            name = "focal history" if n == agent else f"{_TYPE_NAMES[kind]} history"
            ax.plot(f["x_positions"][n, ok, 0], f["x_positions"][n, ok, 1], color=c,
                    lw=1.6 if n == agent else 1.0, zorder=3, label=label(name))
            ax.scatter(*f["x_centers"][n], color=c, s=12 if n != agent else 30, zorder=4)
            if "target" in f and f["target_valid"][n].any():
                tv = f["target_valid"][n]
                fut = f["target"][n, tv] + f["x_centers"][n]
                ax.plot(fut[:, 0], fut[:, 1], color=c, ls="--", lw=0.9, zorder=3,
                        label=label("focal ground truth" if n == agent else
                                    "ground truth (others)"))
        if pred is not None:
            pred = np.asarray(pred, np.float64)
            k = pred.shape[0]
            p = np.full(k, 1.0 / k) if probs is None else np.asarray(probs, np.float64)
            alpha = 0.15 + 0.85 * p / max(p.max(), 1e-12)
            ctr = f["x_centers"][agent]
            for m in np.argsort(-p, kind="stable"):
                tr = pred[m] + ctr
                ax.plot(tr[:, 0], tr[:, 1], color="tab:purple", alpha=float(alpha[m]), lw=1.5,
                        zorder=5, label=f"mode {m + 1}: p = {p[m]:.2f}")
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
        ax.set_xlabel("x (m, along the focal agent's heading)", fontsize=8)
        ax.set_ylabel("y (m)", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.2)
        if labelled or pred is not None:
            ax.legend(loc="upper left", fontsize=6, framealpha=0.85)
        title = " ".join(str(item[k]) for k in ("scenario_id", "split") if k in item)
        ax.set_title(f"{title} t={float(f['timestamp']):.1f}s", fontsize=8)
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.tight_layout()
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


def _split_of(row: dict) -> str:
    """"train" or "val": the row's "split" (logs without it: rows with "loss" are train)."""
    return str(row.get("split") or ("train" if "loss" in row else "val"))


def plot_batch_scene(batch: dict, outputs: dict, b: int, out) -> str:
    """Scene b of a batch with the model's modes and probabilities (outputs of a clip's last
    frame, numpy) as <out>/plots/scene_<scenario id>.png; returns the path."""
    from pmcore.metrics import softmax

    sid = str(batch["scenario_id"][b])
    return str(plot_scene(batch_item(batch, b), outputs["y_hat"][b],
                          softmax(outputs["pi"][b:b + 1])[0],
                          path=Path(out) / "plots" / f"scene_{sid}.png"))


def plot_learning_curve(jsonl_path: str | Path, png_path: str | Path,
                        title: str | None = None) -> Path:
    """Plots a run's log (pmcore.rundata.LOG_NAME) to a PNG: loss (left) and minADE6 (right,
    metres) over the train step, training batches and validation as separate, labelled series.

    Lines of the log are JSON objects with "step" and any of "split", "loss", "val_loss",
    "minADE6", "epoch". title: default "<the log's folder>: learning curve".
    """
    jsonl_path = Path(jsonl_path)
    rows = _read_jsonl(jsonl_path)
    train = [r for r in rows if _split_of(r) == "train"]
    val = [r for r in rows if _split_of(r) != "train"]
    series = {
        "loss": [("train loss (batch)", [(r["step"], r["loss"]) for r in train if "loss" in r],
                  "tab:blue", {"lw": 1.0}),
                 ("val loss", [(r["step"], r["val_loss"]) for r in val if "val_loss" in r],
                  "tab:orange", {"lw": 1.2, "marker": "o", "ms": 4})],
        "minADE6 (m)": [("train minADE6 (batch)",
                         [(r["step"], r["minADE6"]) for r in train if "minADE6" in r],
                         "tab:cyan", {"lw": 0.8, "alpha": 0.8}),
                        ("val minADE6", [(r["step"], r["minADE6"]) for r in val
                                         if "minADE6" in r],
                         "tab:red", {"lw": 1.2, "marker": "o", "ms": 4})],
    }
    if not any(pts for panel in series.values() for _, pts, _, _ in panel):
        raise ValueError(f"{jsonl_path}: no line with 'loss', 'val_loss' or 'minADE6'")
    fig, axes = plt.subplots(1, 2, figsize=(10.0, 4.0), dpi=DPI)
    try:
        for ax, (ylabel, panel) in zip(axes, series.items()):
            for name, pts, color, style in panel:
                if pts:
                    ax.plot(*zip(*pts), color=color, label=name, **style)
            ax.set_xlabel("train step")
            ax.set_ylabel(ylabel)
            ax.grid(alpha=0.3)
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=8)
        name = title or f"{jsonl_path.resolve().parent.name}: learning curve"
        fig.suptitle(name, fontsize=10)
        png_path = Path(png_path)
        png_path.parent.mkdir(parents=True, exist_ok=True)
        fig.tight_layout()
        fig.savefig(png_path, dpi=DPI)
    finally:
        plt.close(fig)
    return png_path
