"""pmcore.online: a real scenario replayed step by step through the online builder gives the
sub-scenes `pmcore preprocess` + the dataset make from it, field by field; imperfect input gets
the documented behaviour or a one-line OnlineInputError; predictions go back to global
coordinates as the dataset's own ground truth does."""

from pathlib import Path

import numpy as np
import pytest

from pmcore.config import load_config
from pmcore.dataset import SceneDataset, subscene
from pmcore.geometry import to_global
from pmcore.online import Observations, OnlineInputError, OnlineScene, memory_break, \
    to_prediction
from pmcore.preprocess import load_npz, preprocess
from pmcore.replay import read_observations

SAMPLES = Path(__file__).resolve().parents[2] / "shared" / "data" / "av2_samples"
needs_samples = pytest.mark.skipif(not SAMPLES.is_dir(),
                                   reason=f"{SAMPLES} is absent (../shared/data)")
VAL = "00a0ec58-1fb9-4a2b-bfd7-f4e5da7a9eff"


@pytest.fixture(scope="module")
def cfg():
    return load_config("tiny").data


@pytest.fixture(scope="module")
def processed(cfg, tmp_path_factory):
    out = tmp_path_factory.mktemp("processed")
    summary = preprocess(SAMPLES, out, workers=1, cfg=cfg, progress=False)
    assert not summary.failed, summary.failed
    return out


def _online(cfg, sid, **kw):
    obs, step, meta = read_observations(SAMPLES / sid, cfg.step_seconds)
    return obs, step, meta, OnlineScene(cfg, meta["map"], **kw)


@needs_samples
def test_replay_equals_preprocess_and_dataset(cfg, processed):
    ds = SceneDataset(processed, cfg)
    assert len(ds) == 4
    for i in range(len(ds)):
        sample = ds[i]
        scen = load_npz(ds.path(i))
        obs, step, meta, scene = _online(cfg, sample["scenario_id"])
        frames = {}
        for now in range(meta["steps"]):          # the vehicle's clock, 10 Hz
            if now + 1 not in cfg.split_points:
                continue
            seen = np.flatnonzero(step <= now)    # every row received so far, in order
            frames[now + 1] = scene.frame(obs.select(seen), now * cfg.step_seconds,
                                          meta["focal_track_id"])
        assert sorted(frames) == list(cfg.split_points)
        for g, s in enumerate(cfg.split_points):
            fr = frames[s]
            n, m = fr.fields["x_valid"].shape[0], fr.fields["lane_valid"].shape[0]
            for k, v in fr.fields.items():
                want = sample[k][g]
                want = want[:n] if k.startswith("x_") else want[:m] if k.startswith("lane_") \
                    else want
                assert v.dtype == want.dtype and v.shape == want.shape, (k, v.shape, want.shape)
                np.testing.assert_array_equal(v, want, err_msg=f"{sample['scenario_id']} "
                                                               f"frame {g} field {k}")
            # beyond the frame's own agents / lanes the dataset holds only padding
            assert not sample["x_valid"][g, n:].any() and not sample["lane_valid"][g, m:].any()
            # the agents are the scenario's, focal first, by id
            _, idx = subscene(scen, cfg, s, with_targets=False, return_agents=True)
            np.testing.assert_array_equal(fr.track_ids, scen["agent_ids"][idx])
            assert fr.track_ids[0] == sample["focal_track_id"]
            # the padded model arrays: B = 1, buckets, the frame at the front
            a = fr.arrays
            assert a["x_valid"].shape[:2] == (1, -(-n // cfg.agent_bucket) * cfg.agent_bucket)
            np.testing.assert_array_equal(a["x_centers"][0, :n], fr.fields["x_centers"])
            assert not a["x_key_valid"][0, n:].any() and not a["lane_key_valid"][0, m:].any()


@needs_samples
def test_predictions_back_to_global(cfg, processed):
    """The dataset's ground truth, fed as if it were the model's output, comes back as the
    scenario's raw global positions (focal modes and other agents)."""
    ds = SceneDataset(sorted(processed.glob(f"*/{VAL}.npz")), cfg)
    sample, scen = ds[0], load_npz(ds.path(0))
    obs, step, meta, scene = _online(cfg, sample["scenario_id"])
    s = cfg.split_points[-1]
    fr = scene.frame(obs.select(np.flatnonzero(step < s)), (s - 1) * 0.1, meta["focal_track_id"])
    n = len(fr.track_ids)
    tgt, tv = sample["target"][-1][:n], sample["target_valid"][-1][:n]
    K = 6
    outputs = {"y_hat": np.repeat(tgt[:1][None], K, 1), "pi": np.zeros((1, K)),
               "y_hat_others": tgt[None, 1:]}
    pred = to_prediction(fr, outputs)
    raw = scen["x_positions"]
    rows = {str(a): j for j, a in enumerate(scen["agent_ids"])}
    focal = rows[fr.focal_track_id]
    np.testing.assert_allclose(pred.modes[0], raw[focal, s:s + 60], atol=2e-3)
    np.testing.assert_allclose(pred.probs, np.full(K, 1 / K))
    assert list(pred.others) == [str(t) for t in fr.track_ids[1:]]
    checked = 0
    for j, tid in enumerate(fr.track_ids[1:], 1):
        ok = tv[j]
        if ok.any():
            np.testing.assert_allclose(pred.others[str(tid)][ok], raw[rows[str(tid)], s:s + 60][ok],
                                       atol=2e-3)
            checked += 1
    assert checked >= 5


def test_to_global_inverts_the_focal_frame():
    rng = np.random.default_rng(0)
    origin, theta = rng.normal(size=(3, 2)) * 1e3, rng.uniform(-np.pi, np.pi, 3)
    glob = rng.normal(size=(3, 6, 60, 2)) * 50 + origin[:, None, None]
    c, s = np.cos(theta), np.sin(theta)
    rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)      # (B, 2, 2)
    local = np.einsum("bkfi,bij->bkfj", glob - origin[:, None, None], rot)
    np.testing.assert_allclose(to_global(local, origin, theta), glob, atol=1e-9)
    np.testing.assert_allclose(to_global(local[1], origin[1], theta[1]), glob[1], atol=1e-9)
    with pytest.raises(ValueError, match="do not fit"):
        to_global(local, origin[:2], theta[:2])


# ------------------------------------------------------------------- imperfect input
def _toy(cfg, **extra):
    """A straight road and three tracks over the last 3 s: focal "f" at 10 m/s, "a" that
    vanishes a second before t, "b" that appears a second before t."""
    lanes = np.zeros((2, cfg.lane_points, 2), np.float32)
    lanes[0, :, 0] = np.linspace(900, 1100, cfg.lane_points)
    lanes[0, :, 1] = 500.0
    lanes[1] = lanes[0] + [0, 3.5]
    rows = []
    for k in range(30):
        t = k * 0.1
        rows.append(("f", "vehicle", t, (1000 + 10 * t, 500.0), 0.0, (10.0, 0.0)))
        if k < 20:
            rows.append(("a", "vehicle", t, (1010 + 5 * t, 503.5), 0.0, (5.0, 0.0)))
        if k >= 20:
            rows.append(("b", "pedestrian", t, (1020.0, 501.0), 1.0, (0.5, 0.0)))
    rows += extra.get("rows", [])
    tid, typ, time, pos, hd, vel = zip(*rows)
    obs = Observations(tid, typ, time, pos, hd, vel)
    return OnlineScene(cfg, lanes), obs


def test_tracks_that_appear_and_vanish(cfg):
    scene, obs = _toy(cfg)
    fr = scene.frame(obs, 2.9, "f")
    assert list(fr.track_ids) == ["f", "b"]      # "a" is not observed at t: not an agent
    v = fr.fields["x_valid"]
    assert v[0].all() and v[1, 20:].all() and not v[1, :20].any()
    assert fr.fields["x_type"].tolist() == [0, 1]
    np.testing.assert_allclose(fr.fields["x_centers"][1], [1020 - 1029, 1.0], atol=1e-4)
    assert fr.fields["timestamp"] == np.float32(3.0)     # the dataset's s * dt


def test_documented_repairs(cfg):
    bad = [("f", "vehicle", -5.0, (950.0, 500.0), 0.0, (10.0, 0.0)),      # too old: ignored
           ("c", "hoverboard", 2.9, (1015.0, 500.5), 0.0, (1.0, 0.0))]    # unknown type
    scene, obs = _toy(cfg, rows=bad)
    obs.position[(obs.track_id == "b") & np.isclose(obs.time, 2.8), 0] = np.nan  # dropped
    fr = scene.frame(obs, 2.9, "f")
    assert fr.report.dropped_rows == 1 and fr.report.old_rows == 1
    assert fr.report.unknown_types == ("hoverboard",)
    assert list(fr.track_ids) == ["f", "b", "c"]
    assert fr.fields["x_type"][2] == 3                      # "unknown": combined type 3
    # the NaN row is a missing observation, and the rows after it were not shifted
    b = fr.fields["x_valid"][1]
    assert not b[28] and b[27] and b[29]
    # times off the 10 Hz grid go to the nearest slot
    scene2, obs2 = _toy(cfg)
    jitter = Observations(obs2.track_id, obs2.object_type, obs2.time + 0.03, obs2.position,
                          obs2.heading, obs2.velocity)
    fr2 = scene2.frame(jitter, 2.93, "f")
    np.testing.assert_array_equal(fr2.fields["x_positions_diff"],
                                  scene2.frame(obs2, 2.9, "f").fields["x_positions_diff"])


def test_no_lanes_keeps_only_the_focal_agent(cfg):
    _, obs = _toy(cfg)
    fr = OnlineScene(cfg, np.zeros((0, cfg.lane_points, 2), np.float32)).frame(obs, 2.9, "f")
    assert list(fr.track_ids) == ["f"] and fr.fields["lane_valid"].shape[0] == 0
    assert fr.arrays["lane_valid"].shape[1] == cfg.lane_bucket      # padded, none valid
    assert not fr.arrays["lane_key_valid"].any()


@pytest.mark.parametrize("case,match", [
    ("empty", "empty scene"),
    ("no_focal", "focal track 'zz' has no observation"),
    ("focal_nan", "no usable observation at t"),
    ("focal_gone", "no usable observation at t"),
    ("future", "later than t"),
    ("bad_t", "not a finite time"),
    ("far_t", "time_origin"),
    ("lengths", "different row counts"),
])
def test_errors(cfg, case, match):
    scene, obs = _toy(cfg)
    t, focal = 2.9, "f"
    if case == "empty":
        obs = obs.select(np.zeros(len(obs), bool))
    elif case == "no_focal":
        focal = "zz"
    elif case == "focal_nan":
        pos = obs.position.copy()
        pos[(obs.track_id == "f") & np.isclose(obs.time, 2.9)] = np.nan
        obs = Observations(obs.track_id, obs.object_type, obs.time, pos, obs.heading,
                           obs.velocity)
    elif case == "focal_gone":
        focal = "a"
    elif case == "future":
        t = 2.0
    elif case == "bad_t":
        t = float("nan")
    elif case == "far_t":
        t = 1.7e9
    with pytest.raises(OnlineInputError, match=match):
        if case == "lengths":
            Observations(obs.track_id, obs.object_type, obs.time[:-1], obs.position,
                         obs.heading, obs.velocity)
        scene.frame(obs, t, focal)


def test_memory_break(cfg):
    scene, obs = _toy(cfg)
    fr = scene.frame(obs, 2.9, "f")
    assert memory_break(None, fr) is None
    assert memory_break(("f", 1.9), fr) is None
    assert "focal track" in memory_break(("b", 1.9), fr)
    assert "not after" in memory_break(("f", 2.9), fr)


def test_map_errors(cfg, tmp_path):
    with pytest.raises(OnlineInputError, match="does not exist"):
        OnlineScene(cfg, tmp_path / "log_map_archive_x.json")
    with pytest.raises(OnlineInputError, match="expected one log_map_archive"):
        OnlineScene(cfg, tmp_path)
    with pytest.raises(OnlineInputError, match="must be a log_map_archive"):
        OnlineScene(cfg, None)
    with pytest.raises(OnlineInputError, match="expected \\(L, 20, 2\\)"):
        OnlineScene(cfg, np.zeros((3, 7, 2)))
    with pytest.raises(OnlineInputError, match="NaN"):
        OnlineScene(cfg, np.full((1, 20, 2), np.nan))
