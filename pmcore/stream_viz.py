"""The animation of a replayed stream (pmcore.replay): matplotlib, written with PillowWriter (GIF)
or FFMpegWriter (MP4).

One animation frame per drawn 10 Hz step: the map's lane centrelines, every agent's position
and last 3 s coloured by type, the focal track in red, and the latest prediction (made at the
last full second): the K modes with their probabilities (line width and opacity follow the
probability, the value is written at each endpoint), the memory-less forecast of the same frame
dashed grey, and the focal ground truth where the scenario holds it. Axes are metres from the
focal track's position at the first prediction; the view follows the focal track.
"""

from __future__ import annotations

import textwrap
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402

from pmcore.ingest import COMBINED_TYPE  # noqa: E402

__all__ = ["animate_stream", "draw_step", "check_format"]

_TYPE_COLORS = ("tab:blue", "tab:green", "tab:orange", "tab:gray")  # combined types 0..3
_TYPE_NAMES = ("vehicle / bus", "pedestrian", "cyclist / motorcyclist", "other")
_MODE = "tab:purple"
_TITLE_CHARS = 100   # characters per title line at fontsize 8 on the 7.2-inch figure


def _legend(ax, with_baseline: bool) -> None:
    h = [Line2D([], [], color="tab:red", lw=2, marker="o", ms=5, label="focal track (3 s)")]
    h += [Line2D([], [], color=c, lw=1, marker="o", ms=3, label=n)
          for c, n in zip(_TYPE_COLORS, _TYPE_NAMES)]
    h += [Line2D([], [], color=_MODE, lw=2, label="prediction with memory (p)"),
          Line2D([], [], color="black", lw=1.2, ls=":", label="ground truth")]
    if with_baseline:
        h.append(Line2D([], [], color="0.45", lw=1, ls="--", label="without memory (top mode)"))
    h.append(Line2D([], [], color="0.8", lw=1, label="lane centreline"))
    # Below the axes: inside, it hid whatever trajectory ran through its corner.
    ax.legend(handles=h, loc="upper center", bbox_to_anchor=(0.5, -0.07), ncol=4, fontsize=6.5,
              frameon=False)


def draw_step(ax, i: int, ctx: dict) -> None:
    """Draws replay step i on `ax` (cleared first); ctx from animate_stream."""
    ax.cla()
    obs, step, o = ctx["obs"], ctx["step"], ctx["offset"]
    T = ctx["history"]
    focal = ctx["focal"]
    rows = np.flatnonzero((step <= i) & (step > i - T) & np.isfinite(obs.position).all(1))
    pos = obs.position - o
    now = np.flatnonzero(step == i)
    fpos = pos[now][obs.track_id[now] == focal]
    centre = fpos[0] if len(fpos) else ctx["last_centre"]
    ctx["last_centre"] = centre
    E = ctx["extent"]
    ax.add_collection(LineCollection(ctx["lanes"], colors="0.8", linewidths=0.8, zorder=1))
    tracks = obs.track_id[rows]
    lines, colors, dots, dot_colors = [], [], [], []
    for tid in np.unique(tracks):
        r = rows[tracks == tid]
        r = r[np.argsort(step[r])]
        c = "tab:red" if tid == focal else _TYPE_COLORS[ctx["types"].get(tid, 3)]
        lines.append(pos[r])
        colors.append(c)
        if step[r[-1]] == i:
            dots.append(pos[r[-1]])
            dot_colors.append(c)
    is_focal = np.array([c == "tab:red" for c in colors], bool)
    ax.add_collection(LineCollection(lines, colors=colors, zorder=3,
                                     linewidths=np.where(is_focal, 2.2, 1.0)))
    if dots:
        big = np.array([c == "tab:red" for c in dot_colors])
        ax.scatter(*np.array(dots).T, c=dot_colors, s=np.where(big, 36, 12), zorder=5,
                   edgecolors="none")
    rec = None
    for r in ctx["records"]:
        if r["step"] <= i:
            rec = r
    if rec is not None:
        probs = np.asarray(rec["probs"])
        modes = np.asarray(rec["modes"]) - o                              # (K, F, 2)
        if "memoryless" in rec:
            base = rec["memoryless"]
            top = np.asarray(base["modes"])[int(np.argmax(base["probs"]))] - o
            ax.plot(top[:, 0], top[:, 1], color="0.45", lw=1, ls="--", zorder=5)
        truth = ctx["truth"][rec["step"]]
        ok = np.isfinite(truth).all(1)
        if ok.any():
            ax.plot(truth[ok, 0] - o[0], truth[ok, 1] - o[1], color="black", lw=1.2, ls=":",
                    zorder=6)
        pmax = max(float(probs.max()), 1e-9)
        placed: list[np.ndarray] = []
        for k in np.argsort(-probs):                        # most likely first
            a = 0.25 + 0.75 * probs[k] / pmax
            ax.plot(modes[k, :, 0], modes[k, :, 1], color=_MODE, alpha=a,
                    lw=0.8 + 2.2 * probs[k] / pmax, zorder=7)
            end = modes[k, -1]
            ax.scatter(*end, color=_MODE, alpha=a, s=10, zorder=7, edgecolors="none")
            if np.all(np.abs(end - centre) < E):            # labels of close endpoints stack
                near = sum(np.linalg.norm(end - q) < 0.06 * E for q in placed)
                placed.append(end)
                ax.annotate(f"p={probs[k]:.2f}", end, fontsize=6.5, color=_MODE, zorder=8,
                            xytext=(4, 2 - 8 * near), textcoords="offset points")
    ax.set_xlim(centre[0] - E, centre[0] + E)
    ax.set_ylim(centre[1] - E, centre[1] + E)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(alpha=0.25)
    t = i * ctx["dt"]
    head = f"{ctx['scenario_id'][:8]}  t = {t:4.1f} s"
    if rec is None:
        sub = f"collecting history: first prediction at t = {(T - 1) * ctx['dt']:.1f} s"
    else:
        age = rec["stream_frame"] - 1
        sub = (f"prediction made at t = {rec['t']:.1f} s, stream frame {rec['stream_frame']} "
               f"(memory of {age} earlier frame{'s' if age != 1 else ''}), "
               f"model {rec['latency_ms']['model']:.0f} ms")
        if "errors" in rec:
            e = rec["errors"]
            sub += f"\nminADE {e['minADE']:.2f} m, minFDE {e['minFDE']:.2f} m"
            if "memoryless" in rec:
                b = rec["memoryless"]["errors"]
                sub += f"  (without memory: {b['minADE']:.2f} / {b['minFDE']:.2f} m)"
    lines = [head] + textwrap.wrap(ctx["title"], _TITLE_CHARS)
    lines += [w for part in sub.split("\n") for w in textwrap.wrap(part, _TITLE_CHARS)]
    ax.set_title("\n".join(lines), fontsize=8, loc="left")
    _legend(ax, any("memoryless" in r for r in ctx["records"]))


def check_format(fmt: str) -> None:
    """Raises ValueError when the animation format cannot be written here (mp4 without ffmpeg)."""
    from matplotlib.animation import FFMpegWriter

    if fmt == "mp4" and not FFMpegWriter.isAvailable():
        raise ValueError("--format mp4 needs ffmpeg on PATH; use --format gif")


def animate_stream(out: Path, fmt: str, obs, step, meta: dict, lanes: np.ndarray,
                   records: list[dict], cfg, extent: float = 60.0, anim_step: int = 1,
                   title: str = "") -> dict:
    """Writes <out>/stream.<fmt> (every `anim_step`-th step, at 10 / anim_step fps) and
    <out>/stream_last.png (the last prediction scored against the ground truth, or the last
    prediction when none is); returns {name: path}."""
    from matplotlib.animation import FFMpegWriter, FuncAnimation, PillowWriter

    from pmcore.replay import focal_truth

    focal = meta["focal_track_id"]
    first = np.flatnonzero((obs.track_id == focal) & (step == records[0]["step"]))[0]
    types = {}
    for tid, ty in zip(obs.track_id, obs.object_type):
        types.setdefault(tid, COMBINED_TYPE.get(ty, 3))
    ctx = {"obs": obs, "step": step, "offset": obs.position[first].copy(), "focal": focal,
           "lanes": np.asarray(lanes, np.float64) - obs.position[first], "records": records,
           "types": types, "history": cfg.history_steps, "dt": cfg.step_seconds,
           "extent": float(extent), "scenario_id": meta["scenario_id"], "title": title,
           "truth": {r["step"]: focal_truth(obs, step, focal, r["step"], cfg.future_steps)
                     for r in records},
           "last_centre": np.zeros(2)}
    fig, ax = plt.subplots(figsize=(7.2, 7.8), dpi=100)
    paths = {}
    try:
        fig.subplots_adjust(left=0.1, right=0.97, bottom=0.15, top=0.86)
        steps = list(range(0, meta["steps"], anim_step))
        fps = max(1.0, 1.0 / (cfg.step_seconds * anim_step))
        check_format(fmt)
        writer = FFMpegWriter(fps=fps) if fmt == "mp4" else PillowWriter(fps=fps)
        path = Path(out) / f"stream.{fmt}"
        anim = FuncAnimation(fig, lambda i: draw_step(ax, i, ctx), frames=steps, blit=False)
        anim.save(path, writer=writer)
        paths["animation"] = str(path)
        scored = [r for r in records if "errors" in r]
        draw_step(ax, (scored or records)[-1]["step"], ctx)
        png = Path(out) / "stream_last.png"
        fig.savefig(png)
        paths["last_frame"] = str(png)
    finally:
        plt.close(fig)
    return paths
