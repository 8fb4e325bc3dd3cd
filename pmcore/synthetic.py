"""Synthetic Argoverse 2 scenarios in the real AV2 file layout, for the demo and tests.

`write_synthetic(out, n, seed, split)` writes `<out>/<split>/<id>/scenario_<id>.parquet` and
`log_map_archive_<id>.json` that av2's `load_argoverse_scenario_parquet` and
`ArgoverseStaticMap.from_json` read unchanged (column set, dtypes and JSON structure copied from
the real samples). Content (pmcore.synthetic_map for the roads): an intersection with 3-4 arms;
vehicles that follow lane routes (straight, left and right turns) with smooth speed changes of
0-15 m/s and stop at a red light on half of the arms; pedestrians on the sidewalks; cyclists on
bike lanes; parked static objects; one focal track (category 3, fully observed), scored tracks
(2), unscored tracks (1), fragments (0) that appear late or disappear, and the `AV` track.
110 steps at 10 Hz (test split: the first 50 only). Deterministic in (seed, scene index).
"""

from __future__ import annotations

import uuid
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pmcore.synthetic_map import RoadMap, av2_map_json, build_map, heading_of

__all__ = ["write_synthetic", "synthetic_scene", "PARQUET_SCHEMA", "CITIES"]

STEPS, OBSERVED, DT = 110, 50, 0.1
CITIES = ("austin", "miami", "pittsburgh", "dearborn", "washington-dc", "palo-alto")
PARQUET_SCHEMA = pa.schema([
    ("observed", pa.bool_()), ("track_id", pa.string()), ("object_type", pa.string()),
    ("object_category", pa.int64()), ("timestep", pa.int64()), ("position_x", pa.float64()),
    ("position_y", pa.float64()), ("heading", pa.float64()), ("velocity_x", pa.float64()),
    ("velocity_y", pa.float64()), ("scenario_id", pa.string()), ("start_timestamp", pa.float64()),
    ("end_timestamp", pa.float64()), ("num_timestamps", pa.int64()),
    ("focal_track_id", pa.string()), ("city", pa.string()),
])


class _Path:
    """A dense polyline with arc length, sampled at arbitrary s (beyond the end: invalid)."""

    def __init__(self, pts: np.ndarray, stop: float | None = None):
        keep = np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-6])
        self.pts = pts[keep]
        self.s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(self.pts, axis=0),
                                                                 axis=1))])
        self.h = np.unwrap(heading_of(self.pts))
        self.length = float(self.s[-1])
        self.stop = stop

    def at(self, s: np.ndarray):
        x = np.interp(s, self.s, self.pts[:, 0])
        y = np.interp(s, self.s, self.pts[:, 1])
        return np.stack([x, y], axis=1), np.interp(s, self.s, self.h), (s >= 0) & (s <= self.length)


def _route_path(road: RoadMap, route: list[int]) -> _Path:
    pts, stop = [], None
    for lid in route:
        lane = road.lanes[lid]
        if lane.is_intersection and stop is None:
            stop = float(np.linalg.norm(np.diff(np.concatenate(pts), axis=0), axis=1).sum()) - 4.0
        pts.append(lane.points if not pts else lane.points[1:])
    return _Path(np.concatenate(pts), stop)


def _speeds(rng, v0: float, vmax: float) -> np.ndarray:
    """Free-flow speed (STEPS,): v0 blending smoothly into v1 around a random time."""
    v1 = float(np.clip(v0 + rng.normal(0.0, 3.0), 0.0, vmax))
    tc, acc = rng.uniform(0.0, STEPS * DT), rng.uniform(0.8, 2.5)
    tau = max(abs(v1 - v0) / acc, 0.5)
    u = np.clip((np.arange(STEPS) * DT - tc) / tau + 0.5, 0.0, 1.0)
    return v0 + (v1 - v0) * u * u * (3 - 2 * u)


def _drive(rng, path: _Path, s0: float, v_free: np.ndarray, red: bool) -> np.ndarray:
    """Arc length (STEPS,) along path; brakes to a stop before the stop line when red."""
    s, v, brake = np.empty(STEPS), float(v_free[0]), False
    s[0] = s0
    a_brake = rng.uniform(1.5, 3.0)
    if red and path.stop is not None and s0 > path.stop - v * v / 12.0:
        red = False  # too close to stop: drives through (amber)
    for t in range(1, STEPS):
        if red and path.stop is not None and s[t - 1] < path.stop:
            gap = max(path.stop - s[t - 1], 1e-3)
            brake = brake or v * v / (2 * gap) >= a_brake
        if brake:
            gap = max(path.stop - s[t - 1], 1e-3)
            v_new = max(0.0, v - v * v / (2 * gap) * DT) if gap > 0.05 else 0.0
        else:
            v_new = float(v_free[t])
        s[t] = s[t - 1] + 0.5 * (v + v_new) * DT
        v = v_new
    return s


def _motion(rng, path: _Path, s: np.ndarray, lateral: float, noise: float) -> dict:
    pos, head, valid = path.at(s)
    normal = np.stack([-np.sin(head), np.cos(head)], axis=1)
    pos = pos + lateral * normal + rng.normal(0.0, noise, pos.shape)
    speed = np.gradient(s, DT)
    vel = speed[:, None] * np.stack([np.cos(head), np.sin(head)], axis=1)
    return {"pos": pos, "heading": head + rng.normal(0.0, noise / 4, STEPS), "vel": vel,
            "valid": valid}


def _vehicle(rng, road, routes, light, vmax, full: bool):
    path = _route_path(road, routes[int(rng.integers(len(routes)))])
    v_free = _speeds(rng, rng.uniform(0.0, vmax) if not full else rng.uniform(3.0, vmax), vmax)
    dist = float(np.sum(v_free) * DT)
    if full and dist > path.length - 2.0:
        v_free *= (path.length - 2.0) / dist
        dist = path.length - 2.0
    hi = path.length - dist - 1.0 if full else 0.9 * path.length
    s0 = rng.uniform(0.0, max(hi, 0.0))
    red = path.stop is not None and np.cos(2 * (path.at(np.array([path.stop]))[1][0] - light)) > 0
    s = _drive(rng, path, s0, v_free, bool(red))
    return _motion(rng, path, s, rng.normal(0.0, 0.15), 0.02)


def _pedestrian(rng, road):
    walk = road.sidewalks[int(rng.integers(len(road.sidewalks)))]
    path = _Path(walk if rng.random() < 0.5 else walk[::-1])
    v = 0.0 if rng.random() < 0.2 else rng.uniform(0.6, 1.7)
    speeds = np.clip(v + 0.1 * np.sin(np.arange(STEPS) * DT * rng.uniform(0.5, 2.0)), 0.0, None)
    s = rng.uniform(0.0, path.length) + np.concatenate([[0.0], np.cumsum(speeds[:-1] * DT)])
    return _motion(rng, path, s, rng.normal(0.0, 0.5), 0.03)


def _static(rng, road):
    walk = road.sidewalks[int(rng.integers(len(road.sidewalks)))]
    path = _Path(walk)
    s = np.full(STEPS, rng.uniform(0.0, path.length))
    return _motion(rng, path, s, rng.normal(1.0, 0.3), 0.01)


def _window(rng) -> np.ndarray:
    t = np.arange(STEPS)
    lo = int(rng.integers(0, 70)) if rng.random() < 0.5 else 0
    hi = lo + int(rng.integers(10, STEPS - lo + 1))
    return (t >= lo) & (t < hi)


def _agents(rng, road: RoadMap) -> list[dict]:
    """Tracks as dicts: type, category, pos (STEPS, 2), heading, vel (STEPS, 2), valid."""
    light = rng.uniform(-np.pi, np.pi)
    bike = road.bike_routes or road.routes
    focal_type = rng.choice(["vehicle", "vehicle", "vehicle", "vehicle", "bus", "cyclist"])
    focal = (_vehicle(rng, road, bike, light, 7.0, True) if focal_type == "cyclist"
             else _vehicle(rng, road, road.routes, light, 15.0 if focal_type == "vehicle" else 11.0,
                           True))
    out = [dict(focal, type=str(focal_type), category=3, id=None)]
    out.append(dict(_vehicle(rng, road, road.routes, light, 15.0, True), type="vehicle",
                    category=1, id="AV"))
    for _ in range(int(rng.integers(2, 4))):
        out.append(dict(_vehicle(rng, road, road.routes, light, 15.0, True), type="vehicle",
                        category=2, id=None))
    others = [("vehicle", _vehicle, (road.routes, light, 15.0))] * int(rng.integers(6, 16))
    others += [("bus", _vehicle, (road.routes, light, 11.0))] * int(rng.random() < 0.3)
    others += [("cyclist", _vehicle, (bike, light, 7.0))] * int(rng.integers(0, 3))
    others += [("motorcyclist", _vehicle, (road.routes, light, 15.0))] * int(rng.random() < 0.1)
    others += [("pedestrian", None, ())] * int(rng.integers(1, 6))
    others += [(str(rng.choice(["static", "background", "construction", "vehicle"])), "static", ())
               ] * int(rng.integers(0, 4))
    for kind, fn, args in others:
        if fn is None:
            m = _pedestrian(rng, road)
        elif fn == "static":
            m = _static(rng, road)
        else:
            m = fn(rng, road, *args, False)
        category = 1 if (m["valid"].all() and rng.random() < 0.3) else 0
        if category == 0 and rng.random() < 0.6:
            m["valid"] = m["valid"] & _window(rng)
        if m["valid"].sum() >= 5:
            out.append(dict(m, type=kind, category=category, id=None))
    return out


def _track_ids(rng, n: int) -> list[str]:
    base = int(rng.integers(100_000, 800_000))
    offsets = np.sort(rng.choice(np.arange(1, 99_999), size=n, replace=False))
    ids = [str(base + int(o)) for o in offsets]
    return [ids[i] for i in rng.permutation(n)]


def synthetic_scene(seed: int, index: int = 0, split: str = "train") -> tuple[str, pa.Table, dict]:
    """(scenario_id, tracks table in the AV2 parquet schema, map JSON dict) of one scene."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(index)]))
    sid = str(uuid.UUID(bytes=rng.bytes(16), version=4))
    city = str(rng.choice(CITIES))
    road = build_map(rng)
    agents = _agents(rng, road)
    psi = rng.uniform(-np.pi, np.pi)
    rot = np.array([[np.cos(psi), -np.sin(psi)], [np.sin(psi), np.cos(psi)]])
    shift = rng.uniform(-3000.0, 6000.0, 2)

    def transform(xy):
        return xy @ rot.T + shift

    z = float(rng.uniform(-20.0, 40.0))
    ids = _track_ids(rng, len(agents))
    for a, i in zip(agents, ids):
        a["id"] = a["id"] or i
    focal_id = agents[0]["id"]
    steps = STEPS if split != "test" else OBSERVED
    cols = {k: [] for k in PARQUET_SCHEMA.names}
    for a in sorted(agents, key=lambda a: a["id"]):
        t = np.flatnonzero(a["valid"][:steps])
        if len(t) == 0:
            continue
        pos, vel = transform(a["pos"][t]), a["vel"][t] @ rot.T
        heading = (a["heading"][t] + psi + np.pi) % (2 * np.pi) - np.pi
        n = len(t)
        cols["observed"] += (t < OBSERVED).tolist()
        cols["track_id"] += [a["id"]] * n
        cols["object_type"] += [a["type"]] * n
        cols["object_category"] += [a["category"]] * n
        cols["timestep"] += t.tolist()
        cols["position_x"] += pos[:, 0].tolist()
        cols["position_y"] += pos[:, 1].tolist()
        cols["heading"] += heading.tolist()
        cols["velocity_x"] += vel[:, 0].tolist()
        cols["velocity_y"] += vel[:, 1].tolist()
    rows = len(cols["timestep"])
    start = float(315_970_000_000_000_000 + int(rng.integers(0, 30_000_000_000_000)))
    cols.update(scenario_id=[sid] * rows, start_timestamp=[start] * rows,
                end_timestamp=[start + (STEPS - 1) * 1e8] * rows, num_timestamps=[STEPS] * rows,
                focal_track_id=[focal_id] * rows, city=[city] * rows)
    table = pa.table(cols, schema=PARQUET_SCHEMA)
    return sid, table, av2_map_json(road, transform, z)


def write_synthetic(out_dir: str | Path, num_scenes: int, seed: int = 0,
                    split: str = "train") -> list[Path]:
    """Writes num_scenes scenes as `<out_dir>/<split>/<id>/`; returns the scenario directories."""
    import json

    if split not in ("train", "val", "test"):
        raise ValueError(f"split must be train, val or test, got {split!r}")
    paths = []
    for i in range(num_scenes):
        sid, table, amap = synthetic_scene(seed, i, split)
        d = Path(out_dir) / split / sid
        d.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, d / f"scenario_{sid}.parquet")
        (d / f"log_map_archive_{sid}.json").write_text(json.dumps(amap))
        paths.append(d)
    return paths
