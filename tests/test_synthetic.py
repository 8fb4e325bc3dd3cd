"""pmcore.synthetic: real AV2 layout (av2 loaders read it unchanged), content, determinism."""

import json

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
from av2.datasets.motion_forecasting.scenario_serialization import load_argoverse_scenario_parquet
from av2.map.map_api import ArgoverseStaticMap

from pmcore.ingest import load_scenario
from pmcore.preprocess import preprocess
from pmcore.synthetic import synthetic_scene, write_synthetic

REAL = ("observed track_id object_type object_category timestep position_x position_y heading "
        "velocity_x velocity_y scenario_id start_timestamp end_timestamp num_timestamps "
        "focal_track_id city").split()


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    root = tmp_path_factory.mktemp("syn")
    return root, write_synthetic(root, 6, seed=3)


def test_av2_loaders_read_it(scenes):
    root, dirs = scenes
    assert len(dirs) == 6 and all(d.parent == root / "train" for d in dirs)
    for d in dirs:
        sid = d.name
        pqf = d / f"scenario_{sid}.parquet"
        assert pq.read_schema(pqf).names == REAL
        df = pd.read_parquet(pqf)
        assert df["timestep"].dtype == np.int64 and df["object_category"].dtype == np.int64
        scenario = load_argoverse_scenario_parquet(pqf)
        assert scenario.scenario_id == sid and len(scenario.timestamps_ns) == 110
        assert np.isclose(scenario.timestamps_ns[1] - scenario.timestamps_ns[0], 1e8)
        tracks = {t.track_id: t for t in scenario.tracks}
        focal = tracks[scenario.focal_track_id]
        assert focal.category.value == 3
        assert [s.timestep for s in focal.object_states] == list(range(110))
        assert [s.observed for s in focal.object_states] == [t < 50 for t in range(110)]
        assert "AV" in tracks and len(tracks["AV"].object_states) == 110
        cats = {t.category.value for t in scenario.tracks}
        assert {0, 2, 3} <= cats
        assert any(len(t.object_states) < 110 for t in scenario.tracks)  # late / early tracks
        kinds = {t.object_type.value for t in scenario.tracks}
        assert "vehicle" in kinds

        am = ArgoverseStaticMap.from_json(d / f"log_map_archive_{sid}.json")
        segs = am.get_scenario_lane_segments()
        ids = {s.id for s in segs}
        assert len(segs) > 10 and any(s.is_intersection for s in segs)
        for s in segs:
            assert set(s.successors) <= ids and set(s.predecessors) <= ids
            assert len(s.left_lane_boundary.xyz) >= 2
            for n in (s.left_neighbor_id, s.right_neighbor_id):
                assert n is None or n in ids
        # Graph symmetry: p -> q as successor iff q lists p as predecessor.
        by_id = {s.id: s for s in segs}
        for s in segs:
            for q in s.successors:
                assert s.id in by_id[q].predecessors
        assert am.get_scenario_ped_crossings() and am.get_scenario_vector_drivable_areas()


def test_motion_is_lane_following_and_plausible(scenes):
    _, dirs = scenes
    near, acc = [], []
    for d in dirs:
        sc = load_scenario(d)
        lanes = sc["lane_positions"].reshape(-1, 2)
        for i in range(len(sc["agent_ids"])):
            v = sc["x_valid"][i]
            fine = int(sc["x_attr"][i, 0])
            if fine == 0:  # vehicles: speed range, smooth, on a lane centreline
                assert sc["x_velocity"][i][v].max() <= 15.5
                pts = sc["x_positions"][i][v]
                dist = np.linalg.norm(pts[:, None] - lanes[None], axis=2).min(axis=1)
                near.append(np.median(dist))
                both = v[1:] & v[:-1]
                acc.append(np.abs(np.diff(sc["x_velocity"][i]) / 0.1)[both].max(initial=0))
        f = int(sc["focal_idx"])
        assert sc["x_valid"][f].all()
    assert np.median(near) < 0.6, near
    assert np.percentile(acc, 90) < 6.0, acc


def test_deterministic_in_seed():
    a = synthetic_scene(7, 2)
    b = synthetic_scene(7, 2)
    c = synthetic_scene(8, 2)
    assert a[0] == b[0] and a[1].equals(b[1]) and json.dumps(a[2]) == json.dumps(b[2])
    assert a[0] != c[0] and not a[1].equals(c[1])
    assert synthetic_scene(7, 3)[0] != a[0]


def test_test_split_has_50_steps(tmp_path):
    (d,) = write_synthetic(tmp_path, 1, seed=5, split="test")
    df = pd.read_parquet(next(d.glob("*.parquet")))
    assert df["timestep"].max() == 49 and df["observed"].all() and df["num_timestamps"][0] == 110
    sc = load_scenario(d)
    assert str(sc["split"]) == "test" and int(sc["num_observed"]) == 50


def test_preprocess_without_failure(tmp_path):
    # (speed: `pmcore bench preprocess --synthetic N` prints it; no timed assertion here)
    write_synthetic(tmp_path / "raw", 20, seed=11)
    summary = preprocess(tmp_path / "raw", tmp_path / "out", workers=1, progress=False)
    assert not summary.failed and len(summary.done) == 20 and not summary.repairs
