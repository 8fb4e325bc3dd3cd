"""pmcore.dataset: the continuous-scene reorganisation on the real AV2 samples.

Checks against the raw parquet by hand (pandas, not pmcore) and against the upstream agent counts
measured in ../shared/data/upstream/ANCHORS.md ("Preprocessing").
"""

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pmcore.config import load_config
from pmcore.contract import ContractError, validate_sample
from pmcore.dataset import SceneDataset, make_subscenes, wrap_angle

SAMPLES = Path(__file__).resolve().parents[2] / "shared" / "data" / "av2_samples"
IDS = {
    "00a0ec58-1fb9-4a2b-bfd7-f4e5da7a9eff": "val",
    "0a0a2bb7-c4f4-44cd-958a-9ee15cb34aca": "train",
    "0a1e6f0a-1817-4a98-b02e-db8c9327d151": "train",
    "0a0af725-fbc3-41de-b969-3be718f694e2": "test",
}
# ANCHORS.md "Preprocessing": agents kept per sub-scene (t = 3 s / 4 s / 5 s), lanes kept.
AGENTS = {"00a0ec58": (25, 23, 27), "0a0a2bb7": (13, 12, 13), "0a0af725": (10, 13, 11),
          "0a1e6f0a": (18, 17, 20)}
AGENTS_SINGLE = {"00a0ec58": 27, "0a0a2bb7": 13, "0a0af725": 11, "0a1e6f0a": 20}
LANES = {"00a0ec58": 63, "0a0a2bb7": 53, "0a0af725": 134, "0a1e6f0a": 71}
# ANCHORS.md: agents with at least one valid target step, per sub-scene.
WITH_TARGET = {"00a0ec58": (22, 21, 26), "0a0a2bb7": (11, 11, 11), "0a1e6f0a": (15, 16, 17)}

needs_data = pytest.mark.skipif(not SAMPLES.is_dir(),
                                reason=f"real AV2 samples not found at {SAMPLES}")


def _ingest(sid: str, total_steps: int) -> dict:
    """A preprocessed scenario: pmcore.ingest when present, else built here from av2 + pandas."""
    d = SAMPLES / sid
    try:
        from pmcore.ingest import load_scenario
    except ImportError:
        load_scenario = None
    if load_scenario is not None:
        return load_scenario(d, split=IDS[sid])
    from av2.geometry.interpolate import compute_midpoint_line
    from av2.map.map_api import ArgoverseStaticMap
    df = pd.read_parquet(d / f"scenario_{sid}.parquet")
    steps = sorted(df["timestep"].unique())
    ids = list(df["track_id"].unique())
    A = len(ids)
    pos = np.zeros((A, total_steps, 2), np.float32)
    ang = np.zeros((A, total_steps), np.float32)
    vel = np.zeros((A, total_steps), np.float32)
    valid = np.zeros((A, total_steps), bool)
    fine = ["vehicle", "pedestrian", "motorcyclist", "cyclist", "bus", "static", "background",
            "construction", "riderless_bicycle", "unknown"]
    comb = {0: 0, 4: 0, 1: 1, 2: 2, 3: 2}
    attr = np.zeros((A, 3), np.uint8)
    for a, (tid, g) in enumerate(df.groupby("track_id", sort=False)):
        assert tid == ids[a]
        t = np.searchsorted(steps, g["timestep"].to_numpy())
        pos[a, t] = g[["position_x", "position_y"]].to_numpy()
        ang[a, t] = g["heading"].to_numpy()
        vel[a, t] = np.hypot(g["velocity_x"], g["velocity_y"])
        valid[a, t] = True
        ft = fine.index(g["object_type"].iloc[0])
        attr[a] = (ft, g["object_category"].iloc[0], comb.get(ft, 3))
    am = ArgoverseStaticMap.from_json(d / f"log_map_archive_{sid}.json")
    lanes = []
    for seg in am.get_scenario_lane_segments():
        c, _ = compute_midpoint_line(seg.left_lane_boundary.xyz, seg.right_lane_boundary.xyz, 20)
        lanes.append(c[:, :2])
    focal = ids.index(df["focal_track_id"].iloc[0])
    return {
        "x_positions": pos, "x_angles": ang, "x_velocity": vel, "x_valid": valid,
        "x_attr": attr, "agent_ids": np.array(ids), "focal_idx": np.int64(focal),
        "scored_idx": np.flatnonzero(attr[:, 1] == 2).astype(np.int64),
        "lane_positions": np.array(lanes, np.float32), "lane_attr": np.zeros((len(lanes), 3),
                                                                            np.float32),
        "scenario_id": np.array(sid), "city": np.array(df["city"].iloc[0]),
        "split": np.array(IDS[sid]), "num_observed": np.int64(len(steps)),
    }


@pytest.fixture(scope="module")
def cfg():
    return load_config("pangumotion").data


@pytest.fixture(scope="module")
def scenarios(cfg):
    if not SAMPLES.is_dir():
        pytest.skip(f"real AV2 samples not found at {SAMPLES}")
    return {sid: _ingest(sid, cfg.total_steps) for sid in IDS}


@needs_data
@pytest.mark.parametrize("sid", sorted(IDS))
def test_agent_and_lane_counts_match_upstream(scenarios, cfg, sid):
    s = make_subscenes(scenarios[sid], cfg)
    validate_sample(s)
    short = sid[:8]
    assert tuple(s["x_key_valid"].sum(1)) == AGENTS[short]
    assert tuple(s["lane_key_valid"].sum(1)) == (LANES[short],) * 3
    assert s["x_positions"].shape[:3] == (3, max(AGENTS[short]), cfg.history_steps)
    if IDS[sid] == "test":
        assert "target" not in s and "target_valid" not in s
    else:
        assert s["target"].shape == (3, max(AGENTS[short]), cfg.future_steps, 2)
        assert tuple(s["target_valid"].any(-1).sum(1)) == WITH_TARGET[short]


@needs_data
@pytest.mark.parametrize("sid", sorted(IDS))
def test_single_frame_config_agent_counts(scenarios, sid):
    cfg1 = load_config("realmotion_i").data
    s = make_subscenes(scenarios[sid], cfg1)
    assert s["x_valid"].shape[:1] + s["x_valid"].shape[2:] == (1, 50)
    assert int(s["x_key_valid"].sum()) == AGENTS_SINGLE[sid[:8]]


@needs_data
@pytest.mark.parametrize("sid", ["00a0ec58-1fb9-4a2b-bfd7-f4e5da7a9eff",
                                 "0a0a2bb7-c4f4-44cd-958a-9ee15cb34aca"])
def test_focal_features_by_hand_from_parquet(scenarios, cfg, sid):
    s = make_subscenes(scenarios[sid], cfg)
    df = pd.read_parquet(SAMPLES / sid / f"scenario_{sid}.parquet")
    foc = df[df["track_id"] == df["focal_track_id"].iloc[0]].set_index("timestep").sort_index()
    xy = foc[["position_x", "position_y"]].to_numpy()             # (110, 2) float64
    hd = foc["heading"].to_numpy()
    sp = np.hypot(foc["velocity_x"], foc["velocity_y"]).to_numpy()
    T, F = cfg.history_steps, cfg.future_steps
    assert s["focal_track_id"] == df["focal_track_id"].iloc[0] and s["split"] == IDS[sid]
    for g, sp_ in enumerate(cfg.split_points):
        c = sp_ - 1
        th = hd[c]
        # rotate by -theta: the focal agent's heading becomes +x
        loc = (xy - xy[c]) @ np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
        np.testing.assert_allclose(s["origin"][g], xy[c], atol=1e-3)
        np.testing.assert_allclose(s["theta"][g], th, atol=1e-6)
        assert s["timestamp"][g] == pytest.approx(sp_ * 0.1)
        np.testing.assert_allclose(s["x_centers"][g, 0], 0, atol=1e-3)
        np.testing.assert_allclose(s["x_positions"][g, 0], loc[sp_ - T:sp_], atol=2e-3)
        np.testing.assert_allclose(s["x_angles"][g, 0, -1], 0, atol=1e-6)
        np.testing.assert_allclose(s["x_angles"][g, 0], wrap_angle(hd[sp_ - T:sp_] - th),
                                   atol=1e-5)
        # heading along +x: the last history step moves forward, not sideways
        dx, dy = s["x_positions_diff"][g, 0, -1]
        assert dx > 0 and abs(dy) < 0.2 * dx + 1e-2
        np.testing.assert_allclose(s["x_positions_diff"][g, 0, 1:], np.diff(loc[sp_ - T:sp_], axis=0),
                                   atol=2e-3)
        assert np.all(s["x_positions_diff"][g, 0, 0] == 0)
        np.testing.assert_allclose(s["x_velocity_diff"][g, 0, 1:], np.diff(sp[sp_ - T:sp_]),
                                   atol=1e-4)
        np.testing.assert_allclose(s["target"][g, 0], loc[sp_:sp_ + F], atol=2e-3)
        assert s["target_valid"][g, 0].all()


@needs_data
def test_other_agents_targets_are_displacements_from_own_position(scenarios, cfg):
    sid = "00a0ec58-1fb9-4a2b-bfd7-f4e5da7a9eff"
    s = make_subscenes(scenarios[sid], cfg)
    T = cfg.history_steps
    for g in range(3):
        n = int(s["x_key_valid"][g].sum())
        ctr = s["x_positions"][g, :n, T - 1]
        np.testing.assert_array_equal(s["x_centers"][g, :n], ctr)
        assert s["x_valid"][g, :n, T - 1].all()                    # valid at the current step
        # within the radius of the focal agent, and near some lane point (outlier rule)
        assert (np.linalg.norm(ctr, axis=-1) < cfg.agent_radius).all()
        pts = s["lane_positions"][g].reshape(-1, 2)
        dmin = np.sqrt(((ctr[:, None] - pts[None]) ** 2).sum(-1)).min(-1)
        assert (dmin[1:] < cfg.outlier_distance).all()
        # type mask: combined type 3 never has targets
        assert not s["target_valid"][g, :n][s["x_type"][g, :n] == 3].any()
        # padding rows are all zero / False
        assert not s["x_valid"][g, n:].any() and not s["target"][g, n:].any()


@needs_data
def test_lane_centres_and_angles_from_middle_points(scenarios, cfg):
    sid = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
    sc = scenarios[sid]
    s = make_subscenes(sc, cfg)
    g, c = 2, cfg.split_points[2] - 1
    o = sc["x_positions"][int(sc["focal_idx"]), c].astype(np.float64)
    th = float(sc["x_angles"][int(sc["focal_idx"]), c])
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    lanes = (sc["lane_positions"].astype(np.float64) - o) @ rot     # (L, P, 2)
    inside = (np.abs(lanes) < cfg.lane_box).all(-1)                  # (L, P)
    assert inside.any(-1).all() and not inside.all()                  # kept, some points zeroed
    np.testing.assert_array_equal(s["lane_valid"][g], inside)
    np.testing.assert_allclose(s["lane_positions"][g], np.where(inside[..., None], lanes, 0),
                               atol=2e-3)
    # centre and angle from points 9 and 10, taken before the out-of-box points are zeroed
    np.testing.assert_allclose(s["lane_centers"][g], lanes[:, 9:11].mean(1), atol=2e-3)
    d = lanes[:, 10] - lanes[:, 9]
    np.testing.assert_allclose(s["lane_angles"][g], np.arctan2(d[:, 1], d[:, 0]), atol=1e-3)


@needs_data
def test_lane_box_and_outlier_rules_on_shrunken_limits(scenarios, cfg):
    """With a small box, lanes and points outside it are dropped / zeroed, agents re-filtered."""
    sid = "00a0ec58-1fb9-4a2b-bfd7-f4e5da7a9eff"
    small = dataclasses.replace(cfg, lane_box=20.0, agent_radius=40.0)
    s = make_subscenes(scenarios[sid], small)
    for g in range(3):
        m = s["lane_key_valid"][g]
        lp, lv = s["lane_positions"][g][m], s["lane_valid"][g][m]
        assert 0 < m.sum() < LANES["00a0ec58"]
        assert (np.abs(lp[lv]) < 20).all() and not lp[~lv].any()
        n = int(s["x_key_valid"][g].sum())
        assert n < AGENTS["00a0ec58"][g]
        assert (np.linalg.norm(s["x_centers"][g, :n], axis=-1) < 40).all()


@needs_data
def test_scene_dataset_reads_index_and_files(scenarios, cfg, tmp_path):
    from pmcore.preprocess import save_npz, scenario_entry, write_index

    rows = []
    for sid, sc in scenarios.items():
        p = tmp_path / IDS[sid] / f"{sid}.npz"
        save_npz(p, {k: np.asarray(v) for k, v in sc.items()})
        rows.append(scenario_entry(tmp_path, p, sc, cfg))
    write_index(tmp_path, rows, cfg)
    ds = SceneDataset(tmp_path, cfg, split="train")
    assert len(ds) == 2 and ds.source == "samples"
    sizes = ds.sizes(exact=True)
    assert sorted(map(tuple, sizes)) == [(13, 53), (20, 71)]
    # the built samples (.pms) are the samples make_subscenes builds from the .npz, bit for bit
    for i in range(len(ds)):
        got, want = ds[i], make_subscenes(scenarios[Path(ds.path(i)).stem], cfg)
        assert sorted(got) == sorted(want)
        for k, v in want.items():
            if isinstance(v, str):
                assert got[k] == v, k
            else:
                assert got[k].dtype == v.dtype and np.array_equal(got[k], v), k
    assert ds.sizes(exact=True).tolist() == sizes.tolist()
    everything = SceneDataset(tmp_path, cfg)
    assert len(everything) == 4
    # other sub-scene settings: samples built from the scenarios (not the stale .pms)
    other = dataclasses.replace(cfg, agent_radius=20.0)
    rebuilt = SceneDataset(tmp_path, other, split="train")
    assert rebuilt.source == "scenarios"
    assert rebuilt[0]["x_valid"].shape[1] < ds[0]["x_valid"].shape[1]
    assert rebuilt.sizes(exact=True)[0, 0] == rebuilt[0]["x_valid"].shape[1]
    files = SceneDataset([tmp_path / "test" / "0a0af725-fbc3-41de-b969-3be718f694e2.npz"], cfg)
    assert "target" not in files[0] and files[0]["split"] == "test"
    with pytest.raises(IndexError):
        files[1]
    # a tree of an older pmcore (index version 1, no samples): one line that says what to do
    index = json.loads((tmp_path / "index.json").read_text())
    (tmp_path / "index.json").write_text(json.dumps({"scenarios": index["scenarios"]}))
    with pytest.raises(ContractError, match="re-run pmcore preprocess"):
        SceneDataset(tmp_path, cfg)


def test_missing_index_is_a_clear_error(tmp_path, cfg):
    with pytest.raises(FileNotFoundError, match="index.json"):
        SceneDataset(tmp_path, cfg)


@needs_data
def test_preprocessed_tree_to_batches(cfg, tmp_path):
    """pmcore.preprocess output -> SceneDataset -> BatchLoader, end to end."""
    from pmcore.batching import BatchLoader
    from pmcore.preprocess import preprocess
    raw = tmp_path / "raw"
    for sid, split in IDS.items():
        shutil.copytree(SAMPLES / sid, raw / split / sid)
    preprocess(raw, tmp_path / "out", workers=1, cfg=cfg, progress=False)
    train = SceneDataset(tmp_path / "out", cfg, split="train")
    assert len(train) == 2 and len(SceneDataset(tmp_path / "out", cfg)) == 4
    batches = list(BatchLoader(train, cfg, batch_size=2, num_workers=1).epoch(0))
    assert len(batches) == 1
    b = batches[0]
    assert b["x_valid"].shape[:3] == (3, 2, 24) and b["lane_valid"].shape[2] == 80
    assert sorted(b["x_key_valid"].sum(2)[:, 0].tolist() + b["x_key_valid"].sum(2)[:, 1].tolist()) \
        == sorted(AGENTS["0a0a2bb7"] + AGENTS["0a1e6f0a"])
    with pytest.raises(ContractError, match="lane_points"):
        SceneDataset(tmp_path / "out", dataclasses.replace(cfg, lane_points=10))


# A hand-built scenario (always runs): S = 6 slots, sub-scenes at s = 3 and 4, T = 3, F = 2,
# P = 4, radius / box 50 m, outlier distance 5 m. The focal agent (index 1) drives north at
# 1 m/step from (10, 20), so the frame rotates by -90 deg: local (x, y) = (dy, -dx).
SMALL = dataclasses.replace(load_config("tiny").data, history_steps=3, future_steps=2,
                            split_points=(3, 4), observed_steps=4, total_steps=6, lane_points=4,
                            agent_radius=50.0, lane_box=50.0, outlier_distance=5.0)


def _hand_scenario() -> dict:
    t = np.arange(6, dtype=np.float32)
    one = np.ones(6, np.float32)
    tracks = [  # (x(t), y(t), heading, valid, combined type)
        (12 * one, 20 + t, np.pi, np.ones(6, bool), 0),                  # 0: 2 m east of focal
        (10 * one, 20 + t, np.pi / 2, np.ones(6, bool), 0),              # 1: focal
        (30 * one, 20 + t, 0.0, np.ones(6, bool), 1),                    # 2: 20 m from lanes
        (11 * one, 18 + t, 0.0, np.arange(6) != 2, 0),                   # 3: missing at t = 2
        (10 * one, 100 * one, 0.0, np.ones(6, bool), 0),                 # 4: outside radius
        (9 * one, 30 * one, -np.pi + 0.1, np.ones(6, bool), 3),          # 5: static (type 3)
        (5.5 * one, 22 * one, 0.0, np.ones(6, bool), 1),                 # 6: near the zeroed pts
    ]
    A = len(tracks)
    pos = np.zeros((A, 6, 2), np.float32)
    ang = np.zeros((A, 6), np.float32)
    valid = np.zeros((A, 6), bool)
    attr = np.zeros((A, 3), np.uint8)
    for a, (x, y, h, v, ct) in enumerate(tracks):
        pos[a, v] = np.stack([x, y], -1)[v]
        ang[a, v] = h
        valid[a] = v
        attr[a, 2] = ct
    vel = np.where(valid, t, 0).astype(np.float32)
    lanes = np.array([[[11, 15], [11, 20], [11, 25], [11, 30]],            # A: kept
                      [[200, 200], [201, 200], [202, 200], [203, 200]],    # B: outside the box
                      [[11, 20], [11, 45], [11, 70], [11, 95]]], np.float32)  # C: last point out
    return {"x_positions": pos, "x_angles": ang, "x_velocity": vel, "x_valid": valid,
            "x_attr": attr, "agent_ids": np.array([f"a{i}" for i in range(A)]),
            "focal_idx": np.int64(1), "scored_idx": np.zeros(0, np.int64),
            "lane_positions": lanes, "lane_attr": np.zeros((3, 3), np.float32),
            "scenario_id": np.array("hand"), "city": np.array("c"), "split": np.array("train"),
            "num_observed": np.int64(6)}


def test_hand_scenario_selection_and_features():
    s = make_subscenes(_hand_scenario(), SMALL)
    validate_sample(s)
    assert s["focal_track_id"] == "a1" and s["scenario_id"] == "hand"
    # frame 0 (s = 3, current t = 2): focal, 0, 5, 6; 2 is an outlier, 3 invalid now, 4 too far
    # frame 1 (s = 4): 3 is back
    assert s["x_key_valid"].sum(1).tolist() == [4, 5]
    np.testing.assert_allclose(s["origin"], [[10, 22], [10, 23]])
    np.testing.assert_allclose(s["theta"], np.pi / 2)
    np.testing.assert_allclose(s["timestamp"], [0.3, 0.4], rtol=1e-6)
    g0 = {k: v[0] for k, v in s.items() if isinstance(v, np.ndarray)}
    np.testing.assert_allclose(g0["x_positions"][0], [[-2, 0], [-1, 0], [0, 0]], atol=1e-5)
    np.testing.assert_allclose(g0["x_positions"][1], [[-2, -2], [-1, -2], [0, -2]], atol=1e-5)
    np.testing.assert_allclose(g0["x_centers"][:4], [[0, 0], [0, -2], [8, 1], [0, 4.5]], atol=1e-5)
    np.testing.assert_allclose(g0["target"][1], [[1, 0], [2, 0]], atol=1e-5)   # own displacement
    assert g0["target_valid"][:3].tolist() == [[True, True], [True, True], [False, False]]
    np.testing.assert_allclose(g0["x_angles"][:3, -1], [0, np.pi / 2, np.pi / 2 + 0.1], atol=1e-5)
    np.testing.assert_allclose(g0["x_positions_diff"][1], [[0, 0], [1, 0], [1, 0]], atol=1e-5)
    np.testing.assert_allclose(g0["x_velocity_diff"][1], [0, 1, 1])
    assert g0["x_type"][:4].tolist() == [0, 0, 3, 1]
    # agent 3 in frame 1: history t = 1, 2, 3 with t = 2 missing -> no valid pair, zero position
    a3 = 2
    assert s["x_valid"][1, a3].tolist() == [True, False, True]
    assert not s["x_positions_diff"][1, a3].any() and not s["x_positions"][1, a3, 1].any()
    np.testing.assert_allclose(s["x_centers"][1, a3], [-2, -1], atol=1e-5)
    # lanes: B dropped; C keeps 3 points, the 4th (73 m ahead) zeroed; centre/angle before zeroing
    assert s["lane_valid"][0].tolist() == [[True] * 4, [True, True, True, False]]
    np.testing.assert_allclose(s["lane_positions"][0, 1], [[-2, -1], [23, -1], [48, -1], [0, 0]],
                               atol=1e-4)
    np.testing.assert_allclose(s["lane_centers"][0], [[0.5, -1], [35.5, -1]], atol=1e-4)
    np.testing.assert_allclose(s["lane_angles"][0], [0, 0], atol=1e-6)


def test_hand_scenario_outlier_rule_counts_zeroed_points():
    # agent 6 is 4.5 m from the zeroed lane point at the origin and > 5 m from every real one
    big_box = dataclasses.replace(SMALL, lane_box=1000.0, agent_radius=50.0)
    s = make_subscenes(_hand_scenario(), big_box)
    assert s["x_key_valid"].sum(1).tolist() == [3, 4]
    assert s["lane_key_valid"].sum(1).tolist() == [3, 3]


def test_hand_scenario_test_split_and_empty_map():
    sc = _hand_scenario()
    sc.update(num_observed=np.int64(4), split=np.array("test"))
    sc = {k: (v[:, :4] if k in ("x_positions", "x_angles", "x_velocity", "x_valid") else v)
          for k, v in sc.items()}                                        # only observed slots
    s = make_subscenes(sc, SMALL)
    assert "target" not in s and validate_sample(s)["N"] == 5
    sc["lane_positions"] = np.zeros((0, 4, 2), np.float32)
    s = make_subscenes(sc, SMALL)                 # no lane to be near: only the focal agent
    assert s["x_key_valid"].sum(1).tolist() == [1, 1] and s["lane_valid"].shape == (2, 0, 4)
