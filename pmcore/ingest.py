"""Argoverse 2 scenario ingest: parquet + map JSON -> one scenario dict (contract.SCENARIO_FIELDS).

UPSTREAM_SPEC A.1-A.2. The tracks table is read with pyarrow (as upstream reads it with pandas;
av2's `load_argoverse_scenario_parquet` builds a Python object per row, costs 20-60 ms per
scenario and re-sorts tracks by id, so it serves as the test reference instead). The map goes
through `ArgoverseStaticMap.from_json` and `lane_is_in_intersection`; centrelines are av2's
`compute_midpoint_line`, batched over lanes (pmcore.centerlines; tests compare against av2).

Shapes: A actors (order of first appearance in the parquet rows), S = data.total_steps time slots
(110, also for test), L lane segments, P = data.lane_points centreline points.

Robustness (UPSTREAM has none): a single-point boundary (cul-de-sac) is resampled to P points; a
row with NaN / inf / out-of-range values is dropped (its slot stays invalid) and counted; a map
with no lanes gives L = 0; everything else that makes a scenario unusable raises ScenarioError.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from av2.datasets.motion_forecasting.data_schema import ObjectType
from av2.map.lane_segment import LaneType
from av2.map.map_api import ArgoverseStaticMap

from pmcore.centerlines import midpoint_lines
from pmcore.config import DataConfig
from pmcore.contract import validate_scenario
from pmcore.errors import UserError

__all__ = [
    "ScenarioError", "IngestReport", "load_scenario", "ingest_scenario", "scenario_paths",
    "map_lanes", "MAX_ABS_POSITION", "MAX_SPEED",
    "FINE_TYPES", "COMBINED_TYPE", "LANE_TYPES", "SPLITS", "TRACK_COLUMNS",
]

# Fine type by ObjectType order (A.1): vehicle 0, pedestrian 1, ..., unknown 9.
FINE_TYPES: dict[str, int] = {t.value: i for i, t in enumerate(ObjectType)}
# Combined type (A.1): vehicle/bus 0, pedestrian 1, motorcyclist/cyclist 2, the rest 3.
COMBINED_TYPE: dict[str, int] = {
    t: {"vehicle": 0, "bus": 0, "pedestrian": 1, "motorcyclist": 2, "cyclist": 2}.get(t, 3)
    for t in FINE_TYPES
}
LANE_TYPES: dict[str, int] = {LaneType.VEHICLE.value: 0, LaneType.BIKE.value: 1,
                              LaneType.BUS.value: 2}
SPLITS = ("train", "val", "test")
TRACK_COLUMNS = ("track_id", "object_type", "object_category", "timestep", "position_x",
                 "position_y", "heading", "velocity_x", "velocity_y", "focal_track_id", "city")
# Observations beyond these bounds are treated as corrupt (AV2 city frames are within ~1e4 m).
MAX_ABS_POSITION = 1e6
MAX_SPEED = 200.0


class ScenarioError(UserError, ValueError):
    """A scenario that cannot be ingested; `reason` names the problem (file, key or value)."""

    def __init__(self, scenario_id: str, reason: str):
        super().__init__(f"scenario {scenario_id}: {reason}")
        self.scenario_id = scenario_id
        self.reason = reason


@dataclasses.dataclass
class IngestReport:
    """What ingest repaired or dropped in one scenario (all counts, 0 for clean data)."""

    dropped_observations: int = 0   # rows with NaN / inf / out-of-range values or timestep
    duplicate_observations: int = 0  # later rows for an already filled (track, timestep)
    resampled_lanes: int = 0        # single-point boundaries (cul-de-sacs) resampled to P
    dropped_lanes: int = 0          # lanes whose geometry is not finite


def scenario_paths(path: str | Path) -> tuple[str, Path, Path]:
    """(scenario_id, parquet, map JSON) for a scenario directory or its parquet file."""
    path = Path(path)
    if path.is_dir():
        found = sorted(path.glob("scenario_*.parquet"))
        if len(found) != 1:
            raise ScenarioError(path.name, f"expected one scenario_*.parquet in {path}, "
                                           f"found {len(found)}")
        path = found[0]
    sid = path.stem.rsplit("_", 1)[-1]
    if not path.exists():
        raise ScenarioError(sid, f"parquet file {path} does not exist")
    return sid, path, path.parent / f"log_map_archive_{sid}.json"


def _split_from_layout(parquet: Path) -> str | None:
    parent = parquet.parent.parent.name
    return parent if parent in SPLITS else None


def _read_tracks(sid: str, parquet: Path) -> pa.Table:
    try:
        schema = pq.read_schema(parquet)
        missing = [c for c in TRACK_COLUMNS if c not in schema.names]
        if missing:
            raise ScenarioError(sid, f"{parquet}: missing columns {missing}")
        table = pq.read_table(parquet, columns=list(TRACK_COLUMNS))
    except ScenarioError:
        raise
    except Exception as e:  # pyarrow raises ArrowInvalid / OSError on truncated files
        raise ScenarioError(sid, f"cannot read parquet {parquet}: {type(e).__name__}: {e}") from e
    if table.num_rows == 0:
        raise ScenarioError(sid, f"{parquet}: no track rows")
    return table


def _col(table: pa.Table, name: str) -> np.ndarray:
    """A numeric column as float64 (rows,), nulls as NaN."""
    try:
        col = pc.fill_null(table.column(name).cast(pa.float64()), np.nan)
        return np.asarray(col.to_numpy(), dtype=np.float64)
    except (TypeError, ValueError, pa.ArrowException) as e:
        raise ValueError(f"column {name!r}: {e}") from e


def _tracks(sid: str, table: pa.Table, cfg: DataConfig, report: IngestReport) -> dict:
    """Vectorised per-track arrays: (A, S, ...) from the (rows,) columns."""
    S = cfg.total_steps
    enc = table.column("track_id").cast(pa.string()).combine_chunks().dictionary_encode()
    track = np.asarray(enc.indices.to_numpy(zero_copy_only=False), dtype=np.int64)  # (rows,)
    agent_ids = [str(x) for x in enc.dictionary.to_pylist()]  # first-appearance order
    A = len(agent_ids)
    try:
        step = _col(table, "timestep")
        px, py = _col(table, "position_x"), _col(table, "position_y")
        heading = _col(table, "heading")
        vx, vy = _col(table, "velocity_x"), _col(table, "velocity_y")
        category = _col(table, "object_category")
    except ValueError as e:
        raise ScenarioError(sid, f"bad track column: {e}") from e

    # Per-track attributes come from each track's first row (as av2's loader does).
    first_row = np.full(A, -1, dtype=np.int64)
    rows = np.arange(len(track))
    first_row[track[::-1]] = rows[::-1]
    types = [str(x) for x in table.column("object_type").take(first_row).to_pylist()]
    bad_types = sorted({str(t) for t in types if t not in FINE_TYPES})
    if bad_types:
        raise ScenarioError(sid, f"unknown object_type {bad_types}; valid: {list(FINE_TYPES)}")
    cats = category[first_row]
    if not np.all(np.isin(cats, (0, 1, 2, 3))):
        raise ScenarioError(sid, f"object_category outside 0..3: {sorted(set(cats.tolist()))}")
    x_attr = np.stack([np.array([FINE_TYPES[t] for t in types]), cats.astype(np.int64),
                       np.array([COMBINED_TYPE[t] for t in types])], axis=1).astype(np.uint8)

    speed = np.hypot(vx, vy)
    ok = (np.isfinite(px) & np.isfinite(py) & np.isfinite(heading) & np.isfinite(speed)
          & np.isfinite(step) & (step >= 0) & (step < S) & (step == np.round(step))
          & (np.abs(px) < MAX_ABS_POSITION) & (np.abs(py) < MAX_ABS_POSITION)
          & (speed < MAX_SPEED))
    report.dropped_observations = int((~ok).sum())
    t = np.where(ok, step, 0).astype(np.int64)
    num_observed = int(t[ok].max()) + 1 if ok.any() else 0

    flat = track * S + t
    keep = np.flatnonzero(ok)
    _, uniq = np.unique(flat[keep][::-1], return_index=True)  # last row wins
    report.duplicate_observations = int(len(keep) - len(uniq))
    keep = keep[::-1][uniq]
    x_positions = np.zeros((A * S, 2), np.float32)
    x_angles = np.zeros(A * S, np.float32)
    x_velocity = np.zeros(A * S, np.float32)
    x_valid = np.zeros(A * S, bool)
    idx = flat[keep]
    x_positions[idx, 0], x_positions[idx, 1] = px[keep], py[keep]
    x_angles[idx], x_velocity[idx], x_valid[idx] = heading[keep], speed[keep], True

    focal = np.flatnonzero(x_attr[:, 1] == 3)
    if len(focal) == 0:
        raise ScenarioError(sid, "no focal track (no track with object_category 3)")
    if len(focal) > 1:
        named = str(table.column("focal_track_id")[0])
        focal = [i for i in focal if agent_ids[i] == named]
        if len(focal) != 1:
            raise ScenarioError(sid, "several tracks with object_category 3 and none is "
                                     f"focal_track_id {named!r}")
    focal_idx = int(focal[0])
    x_valid = x_valid.reshape(A, S)
    need = [s - 1 for s in cfg.split_points]
    missing = [s for s in need if not x_valid[focal_idx, s]]
    if missing:
        raise ScenarioError(sid, f"focal track {agent_ids[focal_idx]} has no valid observation "
                                 f"at steps {missing} (needed as sub-scene origins)")
    return {
        "x_positions": x_positions.reshape(A, S, 2), "x_angles": x_angles.reshape(A, S),
        "x_velocity": x_velocity.reshape(A, S), "x_valid": x_valid, "x_attr": x_attr,
        "agent_ids": np.array(agent_ids, dtype=str),
        "focal_idx": np.array(focal_idx, dtype=np.int64),
        "scored_idx": np.flatnonzero(x_attr[:, 1] == 2).astype(np.int64),
        "num_observed": np.array(num_observed, dtype=np.int64),
    }


MAP_KEYS = ("drivable_areas", "lane_segments", "pedestrian_crossings")


def _check_map_json(sid: str, map_path: Path) -> None:
    """Refuses a map file that is not JSON or not an AV2 log map archive, naming what it lacks."""
    import json

    try:
        raw = json.loads(map_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ScenarioError(sid, f"cannot read map {map_path}: not valid JSON ({e})") from None
    missing = [k for k in MAP_KEYS if not isinstance(raw, dict) or k not in raw]
    if missing:
        got = sorted(raw)[:8] if isinstance(raw, dict) else type(raw).__name__
        raise ScenarioError(sid, f"map file {map_path} is not an AV2 log map archive: it lacks "
                                 f"{missing} (it has {got}); use the log_map_archive_<id>.json "
                                 "of the AV2 download")
    if not isinstance(raw["lane_segments"], dict):
        raise ScenarioError(sid, f"map file {map_path}: lane_segments is a "
                                 f"{type(raw['lane_segments']).__name__}, expected an object "
                                 "of lane segments by id")


def _lanes(sid: str, map_path: Path, cfg: DataConfig, report: IngestReport) -> dict:
    """lane_positions (L, P, 2) and lane_attr (L, 3) from the map JSON."""
    if not map_path.exists():
        raise ScenarioError(sid, f"map file {map_path} does not exist")
    _check_map_json(sid, map_path)
    try:
        am = ArgoverseStaticMap.from_json(map_path)
    except Exception as e:
        raise ScenarioError(sid, f"cannot read map {map_path}: {type(e).__name__}: {e}") from e
    return map_lanes(sid, am, cfg, report, where=str(map_path))


def map_lanes(sid: str, am: ArgoverseStaticMap, cfg: DataConfig, report: IngestReport,
              where: str = "map") -> dict:
    """lane_positions (L, P, 2) and lane_attr (L, 3) of every lane segment of a loaded map
    (A.2 step 3; the online path uses it on the vehicle's local map)."""
    segments = am.get_scenario_lane_segments()
    map_path = where
    P = cfg.lane_points
    if not segments:
        return {"lane_positions": np.zeros((0, P, 2), np.float32),
                "lane_attr": np.zeros((0, 3), np.float32)}
    lefts = [seg.left_lane_boundary.xyz for seg in segments]
    rights = [seg.right_lane_boundary.xyz for seg in segments]
    for seg, a, b in zip(segments, lefts, rights):
        if len(a) == 0 or len(b) == 0:
            raise ScenarioError(sid, f"{map_path}: lane {seg.id} has an empty boundary")
    centre, width, single = midpoint_lines(lefts, rights, P)          # (L, P, 2), (L,), (L,)
    attr = np.array([(LANE_TYPES[getattr(seg.lane_type, "value", seg.lane_type)], 0.0,
                      float(am.lane_is_in_intersection(seg.id))) for seg in segments])
    attr[:, 1] = width
    ok = np.isfinite(centre).all(axis=(1, 2)) & np.isfinite(width)
    report.dropped_lanes = int((~ok).sum())
    report.resampled_lanes = int((single & ok).sum())
    return {"lane_positions": centre[ok].astype(np.float32),
            "lane_attr": attr[ok].astype(np.float32)}


def ingest_scenario(path: str | Path, split: str | None = None,
                    cfg: DataConfig | None = None) -> tuple[dict, IngestReport]:
    """Like load_scenario, plus the IngestReport of what was repaired or dropped."""
    cfg = cfg or DataConfig()
    sid, parquet, map_path = scenario_paths(path)
    report = IngestReport()
    table = _read_tracks(sid, parquet)
    out = _tracks(sid, table, cfg, report)
    out.update(_lanes(sid, map_path, cfg, report))
    chosen = _split_from_layout(parquet) or split
    if chosen is None:
        chosen = "train" if int(out["num_observed"]) > cfg.observed_steps else "test"
    if chosen not in SPLITS:
        raise ScenarioError(sid, f"split {chosen!r} is not one of {SPLITS}")
    out["scenario_id"] = np.array(sid, dtype=str)
    out["city"] = np.array(str(table.column("city")[0]), dtype=str)
    out["split"] = np.array(chosen, dtype=str)
    validate_scenario(out, where=f"scenario {sid} ({parquet})")
    return out, report


def load_scenario(scenario_dir_or_parquet: str | Path, split: str | None = None,
                  cfg: DataConfig | None = None) -> dict:
    """One AV2 scenario as a dict in the contract.SCENARIO_FIELDS layout.

    Args:
      scenario_dir_or_parquet: `<id>/` holding `scenario_<id>.parquet` and
        `log_map_archive_<id>.json`, or the parquet file itself.
      split: used when the layout is not `<root>/<split>/<id>/`; when both are absent, "train"
        if the scenario has future steps, else "test".
      cfg: DataConfig (total_steps S, lane_points P, split_points for the focal check).

    Returns:
      x_positions (A, S, 2), x_angles / x_velocity / x_valid (A, S), x_attr (A, 3),
      agent_ids (A,), lane_positions (L, P, 2), lane_attr (L, 3), and the scalars of
      SCENARIO_FIELDS.

    Raises:
      ScenarioError: missing or corrupt files, no focal track, unknown enum values, a focal
        track that is not observed at a sub-scene's current step.
    """
    return ingest_scenario(scenario_dir_or_parquet, split, cfg)[0]
