"""Replay of a raw AV2 scenario through the online path (`pmjax stream` / `pmtorch stream`).

The scenario's parquet is read as the rows a vehicle stack would have received
(`read_observations`), stepped at 10 Hz; from the first step with a full history on, every
`every` steps (1 s) the rows of the last T steps go through `pmcore.online.OnlineScene` and a
twin's `Forecaster.forecast`, whose memory carries from one prediction to the next. Every frame
is padded to the largest agent and lane counts of the stream, so a jitted twin compiles one
shape (twice: the first frame runs without memory). A second
Forecaster, reset before every prediction, gives the memory-less forecast beside it.

Writes under --out: `predictions.jsonl` (one line per prediction: time, latency, focal modes,
probabilities and other agents' futures in global coordinates, errors against the ground truth
where the scenario holds it), `stream.gif` (or `.mp4`) and `stream_last.png` (pmcore.stream_viz).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from pmcore.errors import DataError, positive_int
from pmcore.ingest import TRACK_COLUMNS, ScenarioError, scenario_paths
from pmcore.online import Observations, OnlineInputError, OnlineScene

__all__ = ["read_observations", "add_stream_arguments", "run_stream", "focal_errors",
           "focal_truth", "check_scenario"]


def read_observations(scenario: str | Path, step_seconds: float = 0.1):
    """(Observations in parquet row order, timestep (R,) int64, meta) of a raw AV2 scenario.

    meta: scenario_id, focal_track_id, city, map (the map JSON path), steps (last timestep + 1).
    Times are timestep * step_seconds (seconds since the scenario's first step).
    """
    sid, parquet, map_path = scenario_paths(scenario)
    try:
        table = pq.read_table(parquet, columns=list(TRACK_COLUMNS)).to_pydict()
    except Exception as e:  # pyarrow: ArrowInvalid / OSError / KeyError on a bad file
        raise ScenarioError(sid, f"cannot read parquet {parquet}: {type(e).__name__}: {e}") \
            from None
    if not table["timestep"]:
        raise ScenarioError(sid, f"{parquet}: no track rows")
    step = np.asarray(table["timestep"], np.int64)

    def num(name):
        return np.array([np.nan if v is None else v for v in table[name]], np.float64)

    obs = Observations(
        track_id=np.array(table["track_id"], dtype=str),
        object_type=np.array(table["object_type"], dtype=str),
        time=step * float(step_seconds),
        position=np.stack([num("position_x"), num("position_y")], 1),
        heading=num("heading"),
        velocity=np.stack([num("velocity_x"), num("velocity_y")], 1))
    meta = {"scenario_id": sid, "focal_track_id": str(table["focal_track_id"][0]),
            "city": str(table["city"][0]), "map": map_path, "steps": int(step.max()) + 1}
    return obs, step, meta


def check_scenario(scenario: str | Path) -> None:
    """Raises ScenarioError unless `scenario` holds a parquet and its map JSON (checked before a
    model is built)."""
    sid, _, map_path = scenario_paths(scenario)
    if not map_path.is_file():
        raise ScenarioError(sid, f"map file {map_path} does not exist")


def focal_errors(modes: np.ndarray, truth: np.ndarray) -> dict:
    """minADE / minFDE (m) of modes (K, F, 2) against a complete future truth (F, 2)."""
    d = np.linalg.norm(modes - truth[None], axis=-1)                      # (K, F)
    return {"minADE": float(d.mean(1).min()), "minFDE": float(d[:, -1].min())}


def add_stream_arguments(s: argparse.ArgumentParser) -> None:
    """The `stream` flags both twins take (besides --config / --set / --ckpt)."""
    s.add_argument("--scenario", required=True,
                   help="raw AV2 scenario folder (scenario_<id>.parquet and "
                        "log_map_archive_<id>.json)")
    s.add_argument("--out", required=True, help="output folder")
    s.add_argument("--format", choices=("gif", "mp4", "none"), default="gif",
                   help="animation format (mp4 needs ffmpeg; none: predictions only)")
    s.add_argument("--every", type=positive_int, default=10,
                   help="steps between predictions (10 = one per second, as trained)")
    s.add_argument("--anim-step", type=positive_int, default=1,
                   help="draw every n-th 10 Hz step in the animation")
    s.add_argument("--extent", type=float, default=60.0,
                   help="half-width of the animation's view around the focal agent (m)")
    s.add_argument("--no-baseline", action="store_true",
                   help="skip the memory-less forecast drawn beside the stream's")


def focal_truth(obs: Observations, step: np.ndarray, focal: str, i: int, F: int):
    """(F, 2) focal positions at steps i+1 .. i+F, NaN where unobserved."""
    out = np.full((F, 2), np.nan)
    rows = np.flatnonzero((obs.track_id == focal) & (step > i) & (step <= i + F))
    out[step[rows] - i - 1] = obs.position[rows]
    return out


def run_stream(args, cfg, make_forecaster, prog: str, weights: str, echo=print) -> dict:
    """Replays args.scenario (module doc); `make_forecaster()` returns a fresh twin Forecaster.

    Returns the summary written to <out>/summary.json.
    """
    from pmcore.stream_viz import animate_stream, check_format

    if args.format != "none":
        check_format(args.format)   # before any model call
    d = cfg.data
    obs, step, meta = read_observations(args.scenario, d.step_seconds)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    scene = OnlineScene(d, meta["map"], city=meta["city"], name=meta["scenario_id"])
    T, F = d.history_steps, d.future_steps
    if meta["steps"] < T:
        raise DataError(f"{args.scenario}: {meta['steps']} steps, fewer than the history "
                        f"({T} steps) a prediction needs")
    echo(f"{prog}: {weights}")
    echo(f"{prog}: scenario {meta['scenario_id']} ({meta['city']}), {meta['steps']} steps at "
         f"{1 / d.step_seconds:.0f} Hz, focal track {meta['focal_track_id']}, "
         f"{len(scene.lanes)} lanes; a prediction every {args.every * d.step_seconds:g} s")
    focal = meta["focal_track_id"]
    steps = range(T - 1, meta["steps"], args.every)
    buffers = {i: np.flatnonzero((step <= i) & (step > i - T)) for i in steps}  # the vehicle's
    # one padded shape for the whole stream (a jitted twin compiles it once): the largest
    # N and M of its frames, as a vehicle would fix them with min_agents / min_lanes
    for i in steps:
        try:
            a = scene.frame(obs.select(buffers[i]), i * d.step_seconds, focal).arrays
        except OnlineInputError:
            continue
        scene.min_agents = max(scene.min_agents, a["x_valid"].shape[1])
        scene.min_lanes = max(scene.min_lanes, a["lane_valid"].shape[1])
    stream = make_forecaster()
    baseline = None if args.no_baseline else make_forecaster()
    records = []
    for i in steps:
        t = i * d.step_seconds
        rows = buffers[i]
        t0 = time.perf_counter()
        try:
            frame = scene.frame(obs.select(rows), t, focal)
        except OnlineInputError as e:
            echo(f"{prog}: t={t:5.1f} s: no prediction ({e}); the memory is reset")
            stream.reset()
            continue
        build_ms = (time.perf_counter() - t0) * 1e3
        pred = stream.forecast(frame)
        rec = {"step": i, "t": round(t, 6), "stream_frame": stream.frames_seen,
               "latency_ms": {"build": round(build_ms, 3), **stream.last_timing},
               "agents": len(frame.track_ids), "lanes": int(frame.fields["lane_valid"].shape[0]),
               **pred.to_json()}
        truth = focal_truth(obs, step, focal, i, F)
        if baseline is not None:
            baseline.reset()
            alone = baseline.forecast(frame).to_json()
            rec["memoryless"] = {"probs": alone["probs"], "modes": alone["modes"]}
        if np.isfinite(truth).all():
            rec["errors"] = focal_errors(pred.modes, truth)
            if baseline is not None:
                rec["memoryless"]["errors"] = focal_errors(
                    np.asarray(rec["memoryless"]["modes"]), truth)
        records.append(rec)
        lat = rec["latency_ms"]
        err = (f", minADE {rec['errors']['minADE']:.2f} m" if "errors" in rec else "")
        echo(f"{prog}: t={t:5.1f} s frame {rec['stream_frame']}: {rec['agents']} agents, "
             f"{rec['lanes']} lanes; build {lat['build']:.1f} ms, model {lat['model']:.1f} ms, "
             f"to global {lat['global']:.2f} ms{err}")
    if not records:
        raise DataError(f"{args.scenario}: no step gave a prediction (focal track "
                        f"{focal} never observed with a full history)")
    with open(out / "predictions.jsonl", "w") as f:
        for r in records:
            f.write(json.dumps(r) + "\n")
    paths = {"predictions": str(out / "predictions.jsonl")}
    if args.format != "none":
        trained = "trained" if getattr(args, "ckpt", None) else "untrained"
        paths.update(animate_stream(out, args.format, obs, step, meta, scene.lanes, records,
                                    d, extent=args.extent, anim_step=args.anim_step,
                                    title=f"{prog}, {trained} weights"))
    model_ms = [r["latency_ms"]["model"] for r in records]
    summary = {"scenario_id": meta["scenario_id"], "weights": weights,
               "predictions": len(records), "files": paths,
               "latency_ms": {k: {"first": records[0]["latency_ms"][k],
                                  "median_rest": (float(np.median([r["latency_ms"][k]
                                                                   for r in records[1:]]))
                                                  if len(records) > 1 else None)}
                              for k in records[0]["latency_ms"]}}
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    echo(f"{prog}: {len(records)} predictions (model {model_ms[0]:.1f} ms first, "
         f"{np.median(model_ms[1:] or model_ms):.1f} ms median after); wrote "
         + ", ".join(paths.values()))
    return summary
