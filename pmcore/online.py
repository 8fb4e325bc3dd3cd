"""Online input: what a vehicle stack holds at time t -> one sub-scene frame, and back.

`OnlineScene(cfg, local_map)` holds the map's lanes (computed once); `scene.frame(obs, t,
focal_track_id)` turns the tracks observed up to t (`Observations`, global coordinates) into
one sub-scene frame exactly as `pmcore preprocess` + `pmcore.dataset.make_subscenes` make it
from the same scenario: the rows are put on the 10 Hz grid of the last T steps, ending at t,
with ingest's validity rules, and `pmcore.dataset.subscene` does the rest (focal frame, agent
selection, lanes, outliers, history features). `to_prediction(frame, outputs)` maps a model's
outputs back into global coordinates (`pmcore.geometry.to_global`).

Shape letters: R observation rows, A tracks in the window, N agents, M lanes, P lane points,
T history steps, F future steps, K modes.

Documented behaviour on imperfect input (counted in `OnlineFrame.report`, never an error):
- a row with a NaN / infinite / out-of-range position, heading or velocity is dropped (as
  ingest drops it): its slot is a missing observation;
- rows older than the window (t - (T - 1) dt) are ignored; a time between grid slots goes to the
  nearest slot, and of two rows in one slot the later row wins (as ingest);
- an object type outside AV2's ObjectType values is treated as "unknown" (combined type 3);
- tracks that appear or vanish inside the window have the slots they were observed in; a track
  not observed at t is not an agent of the frame (as in the dataset);
- a map without lanes gives M = 0 (every agent but the focal one is then an outlier);
- agents follow the focal track in the order of their first row (the parquet's track order in
  a replay, as ingest orders them); another row order permutes them, not the forecast.
Errors (`OnlineInputError`, one line): no rows, arrays of different lengths, a focal track
without a usable observation at t, a row later than t, a non-finite t.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from pmcore.batching import bucket
from pmcore.config import DataConfig
from pmcore.contract import BATCH_FIELDS, TARGET_FIELDS
from pmcore.dataset import subscene
from pmcore.errors import UserError
from pmcore.geometry import to_global
from pmcore.ingest import COMBINED_TYPE, FINE_TYPES, MAX_ABS_POSITION, MAX_SPEED, IngestReport
from pmcore.metrics import softmax

__all__ = ["StreamForecaster", "OnlineInputError", "Observations", "OnlineReport", "OnlineFrame",
           "OnlineScene", "Prediction", "to_prediction", "memory_break", "MAX_RELATIVE_TIME"]

# frame timestamps are float32: beyond this many seconds from the time origin they lose ms
MAX_RELATIVE_TIME = 1e5


class OnlineInputError(UserError, ValueError):
    """Online input that cannot make a frame; the message names the field or track."""


@dataclasses.dataclass
class Observations:
    """Track observations in global coordinates, one row per (track, time).

    track_id (R,) str, object_type (R,) str (AV2 ObjectType values, e.g. "vehicle"),
    time (R,) float seconds (any clock; see OnlineScene's time_origin), position (R, 2) m,
    heading (R,) rad, velocity (R, 2) m/s.
    """

    track_id: np.ndarray
    object_type: np.ndarray
    time: np.ndarray
    position: np.ndarray
    heading: np.ndarray
    velocity: np.ndarray

    def __post_init__(self):
        self.track_id = np.asarray(self.track_id).astype(str).reshape(-1)
        self.object_type = np.asarray(self.object_type).astype(str).reshape(-1)
        try:
            self.time = np.asarray(self.time, np.float64).reshape(-1)
            self.position = np.asarray(self.position, np.float64).reshape(-1, 2)
            self.heading = np.asarray(self.heading, np.float64).reshape(-1)
            self.velocity = np.asarray(self.velocity, np.float64).reshape(-1, 2)
        except (TypeError, ValueError) as e:
            raise OnlineInputError(f"observations: a numeric field is not numeric or not "
                                   f"(R,) / (R, 2) ({e})") from None
        sizes = {f.name: len(getattr(self, f.name)) for f in dataclasses.fields(self)}
        if len(set(sizes.values())) != 1:
            raise OnlineInputError(f"observations: fields have different row counts {sizes}")

    def __len__(self) -> int:
        return len(self.time)

    def select(self, rows) -> "Observations":
        """The rows `rows` (a mask or indices), in their order."""
        return Observations(*(getattr(self, f.name)[rows] for f in dataclasses.fields(self)))


@dataclasses.dataclass
class OnlineReport:
    """What the builder dropped or mapped in one frame (counts; 0 for clean input)."""

    dropped_rows: int = 0        # NaN / inf / out-of-range rows
    old_rows: int = 0            # rows before the window
    duplicate_rows: int = 0      # earlier rows of an already filled (track, slot)
    unknown_types: tuple = ()    # object types read as "unknown"


@dataclasses.dataclass
class OnlineFrame:
    """One sub-scene built online.

    fields: the unpadded frame, `pmcore.dataset.subscene`'s arrays (N, ...) / (M, ...) without
      targets; arrays: the model input, BATCH_FIELDS without targets and with B = 1, N and M
      padded to their buckets (or the builder's minimum sizes); track_ids (N,) the agents'
      ids, focal first; t the observation time; origin (2,), theta the focal pose at t.
    """

    fields: dict
    arrays: dict
    track_ids: np.ndarray
    focal_track_id: str
    t: float
    origin: np.ndarray
    theta: float
    report: OnlineReport


def _map_lanes(local_map, cfg: DataConfig) -> np.ndarray:
    """(L, P, 2) float32 lane centrelines of a map path, ArgoverseStaticMap or (L, P, 2) array."""
    from pmcore.ingest import ScenarioError, _lanes, map_lanes

    if isinstance(local_map, np.ndarray):
        lanes = local_map
    elif isinstance(local_map, (str, Path)):
        path = Path(local_map)
        if path.is_dir():
            found = sorted(path.glob("log_map_archive_*.json"))
            if len(found) != 1:
                raise OnlineInputError(f"map folder {path}: expected one log_map_archive_*.json, "
                                       f"found {len(found)}")
            path = found[0]
        try:
            lanes = _lanes("online", path, cfg, IngestReport())["lane_positions"]
        except ScenarioError as e:
            raise OnlineInputError(e.reason) from None
    elif hasattr(local_map, "get_scenario_lane_segments"):
        try:
            lanes = map_lanes("online", local_map, cfg, IngestReport())["lane_positions"]
        except ScenarioError as e:
            raise OnlineInputError(e.reason) from None
    else:
        raise OnlineInputError(f"local_map must be a log_map_archive JSON path, an "
                               f"ArgoverseStaticMap or (L, P, 2) centrelines, got "
                               f"{type(local_map).__name__}")
    lanes = np.asarray(lanes, np.float32)
    if lanes.ndim != 3 or lanes.shape[1:] != (cfg.lane_points, 2):
        raise OnlineInputError(f"map lanes have shape {lanes.shape}, expected (L, "
                               f"{cfg.lane_points}, 2)")
    if not np.isfinite(lanes).all():
        raise OnlineInputError("map lanes hold NaN or infinite points")
    return lanes


class OnlineScene:
    """Builds sub-scene frames from track observations and one local map.

    cfg: the DataConfig (history_steps T, step_seconds, radii, buckets) the model was trained
      with. local_map: a log_map_archive_<id>.json path (or its folder), an ArgoverseStaticMap,
      or (L, P, 2) centrelines. time_origin: subtracted from every time before the frame's
      float32 `timestamp` is formed; only differences between frames reach the model.
      min_agents / min_lanes: pad N and M to at least these sizes (a fixed compiled shape).
    The frame's `timestamp` is t - time_origin + dt: the dataset stamps the sub-scene whose
    current step is s - 1 with s dt.
    """

    def __init__(self, cfg, local_map, time_origin: float = 0.0, min_agents: int = 0,
                 min_lanes: int = 0, city: str = "", name: str = "online"):
        self.cfg: DataConfig = getattr(cfg, "data", cfg)
        self.lanes = _map_lanes(local_map, self.cfg)                   # (L, P, 2)
        self.time_origin = float(time_origin)
        self.min_agents, self.min_lanes = int(min_agents), int(min_lanes)
        self.city, self.name = city, name

    # ----------------------------------------------------------------- the grid
    def _grid(self, obs: Observations, t: float, report: OnlineReport):
        """(scenario-layout arrays over A tracks and T slots, track ids (A,))."""
        T, dt = self.cfg.history_steps, self.cfg.step_seconds
        back = (t - obs.time) / dt                                         # (R,) steps before t
        if (back < -0.5).any():
            late = float(obs.time[np.argmax(-back)])
            raise OnlineInputError(f"observation at time {late:.3f} s is later than t = "
                                   f"{t:.3f} s (pass only rows observed up to t)")
        slot = T - 1 - np.round(np.where(np.isfinite(back), back, T)).astype(np.int64)  # (R,)
        speed = np.hypot(obs.velocity[:, 0], obs.velocity[:, 1])
        finite = (np.isfinite(obs.position).all(1) & np.isfinite(obs.heading)
                  & np.isfinite(speed) & np.isfinite(obs.time)
                  & (np.abs(obs.position) < MAX_ABS_POSITION).all(1) & (speed < MAX_SPEED))
        in_window = slot >= 0
        report.dropped_rows = int((~finite).sum())
        report.old_rows = int((finite & ~in_window).sum())
        ok = finite & in_window
        uniq, first, inverse = np.unique(obs.track_id, return_index=True, return_inverse=True)
        order = np.argsort(first, kind="stable")                           # first appearance
        ids, first = uniq[order], first[order]
        rank = np.empty(len(order), np.int64)
        rank[order] = np.arange(len(order))
        track = rank[inverse.reshape(-1)]                                  # (R,) track index
        A = len(ids)
        flat = track * T + np.where(ok, slot, 0)
        keep = np.flatnonzero(ok)
        _, uniq = np.unique(flat[keep][::-1], return_index=True)           # last row wins
        report.duplicate_rows = int(len(keep) - len(uniq))
        keep = keep[::-1][uniq]
        idx = flat[keep]
        pos = np.zeros((A * T, 2), np.float32)
        ang, vel = np.zeros(A * T, np.float32), np.zeros(A * T, np.float32)
        valid = np.zeros(A * T, bool)
        pos[idx] = obs.position[keep]
        ang[idx], vel[idx], valid[idx] = obs.heading[keep], speed[keep], True
        # per-track type from its first row (as ingest)
        types = obs.object_type[first]
        unknown = sorted({str(x) for x in types if x not in FINE_TYPES})
        report.unknown_types = tuple(unknown)
        types = np.array([x if x in FINE_TYPES else "unknown" for x in types])
        attr = np.zeros((A, 3), np.uint8)
        attr[:, 0] = [FINE_TYPES[x] for x in types]
        attr[:, 2] = [COMBINED_TYPE[x] for x in types]
        scenario = {"x_positions": pos.reshape(A, T, 2), "x_angles": ang.reshape(A, T),
                    "x_velocity": vel.reshape(A, T), "x_valid": valid.reshape(A, T),
                    "x_attr": attr, "lane_positions": self.lanes}
        return scenario, ids

    # ---------------------------------------------------------------- the frame
    def frame(self, obs: Observations, t: float, focal_track_id: str) -> OnlineFrame:
        """The sub-scene of `focal_track_id` at time t from the rows of `obs` (OnlineFrame)."""
        if not isinstance(obs, Observations):
            raise OnlineInputError(f"observations must be an Observations, got "
                                   f"{type(obs).__name__}")
        t = float(t)
        if not np.isfinite(t):
            raise OnlineInputError(f"t = {t} is not a finite time")
        if abs(t - self.time_origin) > MAX_RELATIVE_TIME:
            raise OnlineInputError(f"t = {t} s is {t - self.time_origin:.0f} s from the time "
                                   f"origin {self.time_origin}: pass time_origin= near the "
                                   "stream's start (frame timestamps are float32)")
        if len(obs) == 0:
            raise OnlineInputError("empty scene: no observations (a frame needs at least the "
                                   "focal track at t)")
        focal_track_id = str(focal_track_id)
        if focal_track_id not in set(obs.track_id.tolist()):
            raise OnlineInputError(f"focal track {focal_track_id!r} has no observation")
        report = OnlineReport()
        scenario, ids = self._grid(obs, t, report)
        focal = int(np.flatnonzero(ids == focal_track_id)[0])
        T = self.cfg.history_steps
        if not scenario["x_valid"][focal, T - 1]:
            raise OnlineInputError(f"focal track {focal_track_id!r} has no usable observation "
                                   f"at t = {t:.3f} s (missing, or NaN / out of range): the "
                                   "frame is centred on it")
        scenario["focal_idx"] = np.array(focal, np.int64)
        fields, agents = subscene(scenario, self.cfg, T, with_targets=False, return_agents=True)
        fields["timestamp"] = np.asarray(t - self.time_origin + self.cfg.step_seconds,
                                         np.float32)
        return OnlineFrame(fields=fields, arrays=self.pad(fields), track_ids=ids[agents],
                           focal_track_id=focal_track_id, t=t, origin=fields["origin"],
                           theta=float(fields["theta"]), report=report)

    def pad(self, fields: dict) -> dict:
        """Unpadded frame fields -> model arrays (B = 1, N and M padded; 0 / False)."""
        n = max(bucket(fields["x_valid"].shape[0], self.cfg.agent_bucket), self.min_agents)
        m = max(bucket(fields["lane_valid"].shape[0], self.cfg.lane_bucket), self.min_lanes)
        out = {}
        for k, (letters, dtype) in BATCH_FIELDS.items():
            if k in TARGET_FIELDS:
                continue
            v = fields[k]
            axes = [a for a in letters.split() if a not in ("G", "B")]
            shape = [n if a == "N" else m if a == "M" else s for a, s in zip(axes, v.shape)]
            arr = np.zeros([1] + shape, dtype)
            arr[(0,) + tuple(slice(0, s) for s in v.shape)] = v
            out[k] = arr
        return out


@dataclasses.dataclass
class Prediction:
    """One frame's forecast in global coordinates (float64).

    modes (K, F, 2) the focal track's trajectories, probs (K,) softmax(pi), others
    {track_id: (F, 2)} the other agents' single-mode futures (dense predictor).
    """

    t: float
    focal_track_id: str
    modes: np.ndarray
    probs: np.ndarray
    others: dict

    def to_json(self, decimals: int = 3) -> dict:
        r = lambda a: np.round(np.asarray(a, np.float64), decimals).tolist()  # noqa: E731
        return {"t": round(self.t, 6), "focal_track_id": self.focal_track_id,
                "probs": r(self.probs), "modes": r(self.modes),
                "others": {k: r(v) for k, v in self.others.items()}}


def to_prediction(frame: OnlineFrame, outputs: dict) -> Prediction:
    """A model's outputs for `frame` (numpy: y_hat (1, K, F, 2), pi (1, K), y_hat_others
    (1, N - 1, F, 2)) -> Prediction in global coordinates.

    y_hat is the focal track's displacement from its own position at t (= the origin, so local
    positions); y_hat_others are each agent's displacements from its own position at t."""
    y_hat = np.asarray(outputs["y_hat"], np.float64)[0]                   # (K, F, 2)
    modes = to_global(y_hat, frame.origin, frame.theta)
    probs = softmax(np.asarray(outputs["pi"], np.float64)[:1])[0]
    n = len(frame.track_ids)
    others = {}
    if n > 1:
        disp = np.asarray(outputs["y_hat_others"], np.float64)[0, :n - 1]  # (N - 1, F, 2)
        local = disp + frame.fields["x_centers"][1:n, None].astype(np.float64)
        glob = to_global(local, frame.origin, frame.theta)
        others = {str(i): g for i, g in zip(frame.track_ids[1:], glob)}
    return Prediction(t=frame.t, focal_track_id=frame.focal_track_id, modes=modes,
                      probs=probs, others=others)


def memory_break(last: tuple[str, float] | None, frame: OnlineFrame) -> str | None:
    """Why a stream's memory must not carry into `frame`, or None when it may.

    last: (focal_track_id, t) of the stream's previous frame, None at the start. The memory is
    one focal track's scene: another focal track, or a time not after the previous frame's,
    starts a new stream (the twins' Forecaster.forecast resets then).
    """
    if last is None:
        return None
    if frame.focal_track_id != last[0]:
        return f"focal track {last[0]!r} -> {frame.focal_track_id!r}"
    if not frame.t > last[1]:
        return f"time {frame.t:.3f} s is not after the previous frame's {last[1]:.3f} s"
    return None


class StreamForecaster:
    """What both twins' `Forecaster` keep between frames: `memory` (None at a stream's start),
    `frames_seen` (frames since the stream started, the memory's age), `last_timing` (model
    and to-global milliseconds of the last forecast) and the (focal track, t) the next
    forecast is checked against (memory_break).

    A twin supplies `_run(frame, memory) -> (outputs, new_memory)` (its eval-mode forward on
    the frame's arrays) and `_host(outputs) -> {name: NumPy array}`.
    """

    def reset(self) -> None:
        """Forget the memory: the next frame starts a new stream."""
        self.memory = None
        self.frames_seen = 0
        self.last_timing: dict[str, float] = {}
        self._last = None             # (focal_track_id, t) of the last forecast

    def step(self, frame: dict) -> dict:
        """frame arrays (B, ...) -> outputs y_hat (B, K, F, 2), pi (B, K), y_hat_others
        (B, N - 1, F, 2) as the twin's arrays; the memory moves on to this frame."""
        out, self.memory = self._run(frame, self.memory)
        self.frames_seen += 1
        return out

    def forecast(self, frame: OnlineFrame) -> Prediction:
        """An OnlineFrame -> its Prediction (global coordinates, float64; to_prediction). The
        memory is reset first when memory_break says it cannot carry (another focal track,
        time not moving on)."""
        import time

        if memory_break(self._last, frame) is not None:
            self.reset()
        t0 = time.perf_counter()
        out = self._host(self.step(frame.arrays))
        t1 = time.perf_counter()
        pred = to_prediction(frame, out)
        self.last_timing = {"model": round((t1 - t0) * 1e3, 3),
                            "global": round((time.perf_counter() - t1) * 1e3, 3)}
        self._last = (frame.focal_track_id, frame.t)
        return pred
