"""pmcore.ingest on the real AV2 samples, checked against pandas, av2's loaders and av2 geometry."""

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from av2.datasets.motion_forecasting.scenario_serialization import load_argoverse_scenario_parquet
from av2.geometry.interpolate import compute_midpoint_line
from av2.map.map_api import ArgoverseStaticMap

from pmcore.centerlines import midpoint_lines
from pmcore.config import DataConfig
from pmcore.contract import validate_scenario
from pmcore.ingest import ScenarioError, ingest_scenario, load_scenario

SAMPLES = Path(__file__).parents[2] / "shared" / "data" / "av2_samples"
IDS = {"val": "00a0ec58-1fb9-4a2b-bfd7-f4e5da7a9eff",
       "train": "0a0a2bb7-c4f4-44cd-958a-9ee15cb34aca",
       "nosplit": "0a1e6f0a-1817-4a98-b02e-db8c9327d151",
       "test": "0a0af725-fbc3-41de-b969-3be718f694e2"}
# Written out by hand from UPSTREAM_SPEC A.1 (not taken from pmcore).
FINE = {"vehicle": 0, "pedestrian": 1, "motorcyclist": 2, "cyclist": 3, "bus": 4, "static": 5,
        "background": 6, "construction": 7, "riderless_bicycle": 8, "unknown": 9}
COMBINED = {"vehicle": 0, "bus": 0, "pedestrian": 1, "motorcyclist": 2, "cyclist": 2}

needs_samples = pytest.mark.skipif(not SAMPLES.is_dir(),
                                   reason=f"real AV2 samples not found at {SAMPLES}")


def _dir(key):
    return SAMPLES / IDS[key]


def _parquet(key):
    return _dir(key) / f"scenario_{IDS[key]}.parquet"


@needs_samples
@pytest.mark.parametrize("key", list(IDS))
def test_tracks_match_parquet_and_av2(key):
    sc = load_scenario(_dir(key))
    dims = validate_scenario(sc)
    df = pd.read_parquet(_parquet(key))
    # Actors in parquet row order of first appearance (upstream: df.track_id.unique()).
    assert list(sc["agent_ids"]) == list(df["track_id"].unique())
    assert dims["S"] == 110 and dims["A"] == df["track_id"].nunique()

    # Focal agent: every value against the rows read directly with pandas.
    focal_id = df["focal_track_id"].iloc[0]
    f = int(sc["focal_idx"])
    assert sc["agent_ids"][f] == focal_id
    rows = df[df["track_id"] == focal_id]
    t = rows["timestep"].to_numpy()
    assert sc["x_valid"][f].sum() == len(rows) and sc["x_valid"][f, t].all()
    np.testing.assert_allclose(sc["x_positions"][f, t, 0], rows["position_x"], rtol=0, atol=1e-3)
    np.testing.assert_allclose(sc["x_positions"][f, t, 1], rows["position_y"], rtol=0, atol=1e-3)
    np.testing.assert_allclose(sc["x_angles"][f, t], rows["heading"], atol=1e-6)
    speed = np.sqrt(rows["velocity_x"] ** 2 + rows["velocity_y"] ** 2)
    np.testing.assert_allclose(sc["x_velocity"][f, t], speed, atol=1e-5)
    assert sc["x_attr"][f].tolist() == [FINE[rows["object_type"].iloc[0]], 3,
                                        COMBINED.get(rows["object_type"].iloc[0], 3)]
    assert str(sc["city"]) == df["city"].iloc[0]
    assert sorted(sc["scored_idx"].tolist()) == sorted(
        list(sc["agent_ids"]).index(i) for i in df[df.object_category == 2].track_id.unique())

    # Every track against av2's own loader (which orders tracks by id).
    scenario = load_argoverse_scenario_parquet(_parquet(key))
    index = {a: i for i, a in enumerate(sc["agent_ids"])}
    assert set(index) == {tr.track_id for tr in scenario.tracks}
    for tr in scenario.tracks:
        i = index[tr.track_id]
        steps = [s.timestep for s in tr.object_states]
        pos = np.array([s.position for s in tr.object_states])
        assert sorted(np.flatnonzero(sc["x_valid"][i]).tolist()) == sorted(steps)
        np.testing.assert_allclose(sc["x_positions"][i, steps], pos, atol=1e-3, rtol=0)
        assert sc["x_attr"][i, 0] == FINE[tr.object_type.value]
        assert sc["x_attr"][i, 1] == tr.category.value
        assert sc["x_attr"][i, 2] == COMBINED.get(tr.object_type.value, 3)


@needs_samples
@pytest.mark.parametrize("key", ["val", "test"])
def test_lanes_match_av2(key):
    sc, report = ingest_scenario(_dir(key))
    am = ArgoverseStaticMap.from_json(_dir(key) / f"log_map_archive_{IDS[key]}.json")
    segs = am.get_scenario_lane_segments()
    assert sc["lane_positions"].shape == (len(segs), 20, 2)
    assert report.dropped_lanes == 0 and report.resampled_lanes == 0
    lane_type = {"VEHICLE": 0, "BIKE": 1, "BUS": 2}
    for j, seg in enumerate(segs):
        centre, width = compute_midpoint_line(seg.left_lane_boundary.xyz,
                                              seg.right_lane_boundary.xyz, num_interp_pts=20)
        np.testing.assert_allclose(sc["lane_positions"][j], centre[:, :2], atol=1e-3, rtol=0)
        np.testing.assert_allclose(sc["lane_attr"][j], [lane_type[seg.lane_type.value], width,
                                                        float(seg.is_intersection)], atol=1e-5)
    # The batched centrelines equal av2's to float64 rounding.
    c64, w64, _ = midpoint_lines([s.left_lane_boundary.xyz for s in segs],
                                 [s.right_lane_boundary.xyz for s in segs], 20)
    ref = np.array([compute_midpoint_line(s.left_lane_boundary.xyz, s.right_lane_boundary.xyz,
                                          20)[0][:, :2] for s in segs])
    np.testing.assert_allclose(c64, ref, atol=1e-9, rtol=0)


@needs_samples
def test_test_split_has_only_observed_steps():
    sc = load_scenario(_dir("test"))
    assert str(sc["split"]) == "test" and int(sc["num_observed"]) == 50
    assert sc["x_valid"].shape[1] == 110
    assert not sc["x_valid"][:, 50:].any()
    assert sc["x_valid"][int(sc["focal_idx"]), :50].all()
    full = load_scenario(_dir("train"))
    assert str(full["split"]) == "train" and int(full["num_observed"]) == 110


@needs_samples
def test_split_from_layout_then_argument(tmp_path):
    (tmp_path / "val").mkdir()
    (tmp_path / "val" / IDS["val"]).symlink_to(_dir("val"))
    assert str(load_scenario(tmp_path / "val" / IDS["val"], split="test")["split"]) == "val"
    assert str(load_scenario(_dir("val"), split="val")["split"]) == "val"
    with pytest.raises(ScenarioError, match="split"):
        load_scenario(_dir("val"), split="holdout")


@needs_samples
def test_lane_points_follow_config():
    sc = load_scenario(_parquet("train"), cfg=DataConfig(lane_points=11))
    assert sc["lane_positions"].shape[1:] == (11, 2)


def test_cul_de_sac_gets_p_points():
    """A one-point boundary: the point repeated, the other side resampled to P points."""
    right = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [10.0, 10.0, 0.0]])
    left = np.array([[5.0, 5.0, 0.0]])
    normal_l = np.array([[0.0, 4.0, 0.0], [20.0, 4.0, 0.0]])
    normal_r = np.array([[0.0, 0.0, 0.0], [20.0, 0.0, 0.0]])
    c, w, single = midpoint_lines([left, normal_l], [right, normal_r], 5)
    assert c.shape == (2, 5, 2) and single.tolist() == [True, False]
    # Right boundary resampled by arc length (total 20): 0, 5, 10, 15, 20 m along it.
    arc = np.array([[0, 0], [5, 0], [10, 0], [10, 5], [10, 10]], float)
    np.testing.assert_allclose(c[0], (arc + [5.0, 5.0]) / 2)
    np.testing.assert_allclose(w[0], np.linalg.norm(arc - [5.0, 5.0], axis=1).mean())
    np.testing.assert_allclose(c[1], [[x, 2.0] for x in (0, 5, 10, 15, 20)])
    assert w[1] == pytest.approx(4.0)


def test_typed_errors_and_repairs(tmp_path):
    from pmcore.synthetic import write_synthetic

    dirs = write_synthetic(tmp_path, 4, seed=9)
    pq_of = [d / f"scenario_{d.name}.parquet" for d in dirs]
    focal = [pd.read_parquet(p)["focal_track_id"][0] for p in pq_of]

    df = pd.read_parquet(pq_of[0])
    df.loc[df.track_id == df.track_id[0], "object_type"] = "hovercraft"
    df.to_parquet(pq_of[0])
    with pytest.raises(ScenarioError, match="hovercraft") as e:
        load_scenario(dirs[0])
    assert e.value.scenario_id == dirs[0].name

    df = pd.read_parquet(pq_of[1])
    df = df[~((df.track_id == focal[1]) & (df.timestep == 39))]
    df.to_parquet(pq_of[1])
    with pytest.raises(ScenarioError, match=r"steps \[39\]"):
        load_scenario(dirs[1])

    df = pd.read_parquet(pq_of[2])
    dup = df[df.track_id == focal[2]].iloc[[10]].copy()
    dup["position_x"] += 100.0
    pd.concat([df, dup], ignore_index=True).to_parquet(pq_of[2])
    sc, rep = ingest_scenario(dirs[2])
    assert rep.duplicate_observations == 1
    f = int(sc["focal_idx"])
    assert sc["x_positions"][f, int(dup.timestep.iloc[0]), 0] == np.float32(dup.position_x.iloc[0])

    df = pd.read_parquet(pq_of[3])
    df.loc[df.index[:2], "timestep"] = 500
    df.to_parquet(pq_of[3])
    sc, rep = ingest_scenario(dirs[3])
    assert rep.dropped_observations == 2 and sc["x_valid"].shape[1] == 110


def test_actor_order_is_first_appearance_not_av2_sorted(tmp_path):
    """av2's loader sorts tracks by id (groupby); upstream and we keep parquet row order."""
    from pmcore.synthetic import write_synthetic

    (d,) = write_synthetic(tmp_path, 1, seed=2)
    pqf = d / f"scenario_{d.name}.parquet"
    df = pd.read_parquet(pqf)
    order = list(df.track_id.unique())[::-1]  # reversed track blocks
    df = pd.concat([df[df.track_id == t] for t in order], ignore_index=True)
    df.to_parquet(pqf)
    sc = load_scenario(d)
    assert list(sc["agent_ids"]) == order
    assert [t.track_id for t in load_argoverse_scenario_parquet(pqf).tracks] == sorted(order)
    f = int(sc["focal_idx"])
    assert sc["agent_ids"][f] == df.focal_track_id[0]
