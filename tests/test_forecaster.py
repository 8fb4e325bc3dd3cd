"""The twins' Forecasters on the online path: equal to each other (weights converted with
parity.twins), equal to the training graph's clip loop on the dataset's frames, memory carried
between calls and dropped by reset / memory_break."""

import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from pmcore.batching import collate
from pmcore.config import load_config
from pmcore.contract import frame as frame_of
from pmcore.dataset import make_subscenes
from pmcore.ingest import load_scenario
from pmcore.llm_weights import random_llm_weights
from pmcore.online import OnlineScene
from pmcore.replay import read_observations

SAMPLES = Path(__file__).resolve().parents[2] / "shared" / "data" / "av2_samples"
SID = "00a0ec58-1fb9-4a2b-bfd7-f4e5da7a9eff"  # val: 23-27 agents, 63 lanes
TOL = 1e-5  # DESIGN.md: full forward, three frames
OUTPUTS = ("y_hat", "pi", "y_hat_others")

pytestmark = pytest.mark.skipif(not (SAMPLES / SID).is_dir(),
                                reason=f"{SAMPLES / SID} is absent (../shared/data)")


@pytest.fixture(scope="module")
def cfg():
    return load_config("tiny")


@pytest.fixture(scope="module")
def online_frames(cfg):
    """The scenario's three sub-scenes built online, padded to one shape (N 32, M 64: the
    buckets the dataset's collate gives this sample)."""
    obs, step, meta = read_observations(SAMPLES / SID, cfg.data.step_seconds)
    scene = OnlineScene(cfg.data, meta["map"], min_agents=32, min_lanes=64)
    return [scene.frame(obs.select(np.flatnonzero(step <= s - 1)), (s - 1) * 0.1,
                        meta["focal_track_id"]) for s in cfg.data.split_points]


@pytest.fixture(scope="module")
def twins_pair(cfg):
    from parity.twins import torch_to_jax_model
    from pmtorch.model import build_model

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t = build_model(cfg, llm_tensors=random_llm_weights(cfg.llm, 0), seed=0)
        j, _ = torch_to_jax_model(t)
    return t, j


def _np(d):
    return {k: np.asarray(v.cpu() if torch.is_tensor(v) else v, np.float64) for k, v in d.items()}


def _max_err(a, b):
    return max(float(np.abs(a[k] - b[k]).max()) for k in OUTPUTS)


def test_twins_agree_over_a_stream(twins_pair, online_frames):
    from pmjax.model import Forecaster as JaxForecaster
    from pmtorch.model import Forecaster as TorchForecaster

    torch.set_float32_matmul_precision("highest")
    t_fc, j_fc = TorchForecaster(twins_pair[0]), JaxForecaster(twins_pair[1])
    for g, fr in enumerate(online_frames):
        ot, oj = _np(t_fc.step(fr.arrays)), _np(j_fc.step(fr.arrays))
        assert _max_err(ot, oj) <= TOL, f"frame {g}: outputs differ by {_max_err(ot, oj):.3g}"
        mt, mj = _np(t_fc.memory), _np(j_fc.memory)
        assert set(mt) == set(mj)
        for k in mt:
            assert np.abs(mt[k] - mj[k]).max() <= TOL, f"frame {g}: memory {k} differs"
    assert t_fc.frames_seen == j_fc.frames_seen == 3
    # the global predictions too (same path in both: pmcore.online.to_prediction)
    t_fc.reset(), j_fc.reset()
    for fr in online_frames:
        pt, pj = t_fc.forecast(fr), j_fc.forecast(fr)
        assert np.abs(pt.modes - pj.modes).max() <= 1e-3    # float32 outputs + ~1e4 m origin
        assert np.abs(pt.probs - pj.probs).max() <= TOL
        assert pt.others.keys() == pj.others.keys()


def test_online_stream_equals_the_training_clip(cfg, twins_pair, online_frames):
    """Online builder + Forecaster == ingest + dataset + collate + the model's memory chain."""
    from pmtorch.model import Forecaster

    model = twins_pair[0]
    batch = collate([make_subscenes(load_scenario(SAMPLES / SID, split="val", cfg=cfg.data),
                                    cfg.data)], cfg)
    fc = Forecaster(model)
    memory = None
    for g, fr in enumerate(online_frames):
        ref_frame = {k: v for k, v in frame_of(batch, g).items()
                     if k not in ("target", "target_valid")}
        assert {k: v.shape for k, v in ref_frame.items()} == \
            {k: v.shape for k, v in fr.arrays.items()}
        with torch.no_grad():
            want, memory = model(ref_frame, memory)
        got = fc.step(fr.arrays)
        assert _max_err(_np(got), _np(want)) <= TOL, f"frame {g}"
        if g == 0:
            first = _np(got)
    # memory is carried: the third frame without memory differs from the stream's
    assert _max_err(first, _np(want)) > 1e-3


@pytest.mark.heavy
def test_twins_agree_with_the_trajectory_stream(online_frames):
    """realmotion: the AT stream's memory (x_mode, glo_y_hat) carried too (extra compiles)."""
    from parity.twins import torch_to_jax_model
    from pmjax.model import Forecaster as JaxForecaster
    from pmtorch.model import Forecaster as TorchForecaster
    from pmtorch.model import build_model

    torch.set_float32_matmul_precision("highest")
    t = build_model(load_config("realmotion"), seed=0)
    t_fc, j_fc = TorchForecaster(t), JaxForecaster(torch_to_jax_model(t)[0])
    for g, fr in enumerate(online_frames):
        ot, oj = _np(t_fc.step(fr.arrays)), _np(j_fc.step(fr.arrays))
        assert _max_err(ot, oj) <= TOL, f"frame {g}: outputs differ by {_max_err(ot, oj):.3g}"


def test_reset_and_memory_break(twins_pair, online_frames):
    from pmtorch.model import Forecaster

    fc = Forecaster(twins_pair[0])
    streamed = [fc.forecast(fr) for fr in online_frames]
    assert fc.frames_seen == 3
    fresh = Forecaster(twins_pair[0]).forecast(online_frames[2])
    assert np.abs(fresh.modes - streamed[2].modes).max() > 1e-3     # memory changed the answer
    fc.reset()
    assert fc.memory is None and fc.frames_seen == 0
    again = fc.forecast(online_frames[2])
    np.testing.assert_allclose(again.modes, fresh.modes, atol=1e-6)
    # time going backwards starts a new stream: frame 1 after frame 2 is forecast memory-less
    back = fc.forecast(online_frames[1])
    alone = Forecaster(twins_pair[0]).forecast(online_frames[1])
    assert fc.frames_seen == 1
    np.testing.assert_allclose(back.modes, alone.modes, atol=1e-6)


def test_degenerate_scenes_reach_the_model_cleanly(cfg, twins_pair):
    """A frame of the focal agent alone on a map without lanes (every slot but one padding)
    runs through the Forecaster to finite global predictions, with no other agents."""
    from pmcore.online import Observations
    from pmtorch.model import Forecaster

    t = np.arange(30) * 0.1
    obs = Observations(["f"] * 30, ["vehicle"] * 30, t, np.stack([100 + 5 * t, 0 * t], 1),
                       np.zeros(30), np.tile([5.0, 0.0], (30, 1)))
    scene = OnlineScene(cfg.data, np.zeros((0, cfg.data.lane_points, 2), np.float32))
    fr = scene.frame(obs, 2.9, "f")
    pred = Forecaster(twins_pair[0]).forecast(fr)
    assert np.isfinite(pred.modes).all() and np.isfinite(pred.probs).all()
    assert pred.others == {} and np.isclose(pred.probs.sum(), 1)


def test_row_order_does_not_change_the_forecast(cfg, twins_pair, online_frames):
    """Rows in time order (as a vehicle stack receives them) instead of the parquet's track
    order: other agent order in the frame, the same forecast for every track."""
    from pmtorch.model import Forecaster

    obs, step, meta = read_observations(SAMPLES / SID, cfg.data.step_seconds)
    scene = OnlineScene(cfg.data, meta["map"], min_agents=32, min_lanes=64)
    rows = np.flatnonzero(step <= 49)
    by_time = rows[np.argsort(step[rows], kind="stable")]
    fr = scene.frame(obs.select(by_time), 4.9, meta["focal_track_id"])
    assert list(fr.track_ids) != list(online_frames[2].track_ids)
    assert sorted(fr.track_ids) == sorted(online_frames[2].track_ids)
    a = Forecaster(twins_pair[0]).forecast(fr)
    b = Forecaster(twins_pair[0]).forecast(online_frames[2])
    np.testing.assert_allclose(a.modes, b.modes, atol=1e-3)
    np.testing.assert_allclose(a.probs, b.probs, atol=1e-5)
    assert a.others.keys() == b.others.keys()
    for k in a.others:
        np.testing.assert_allclose(a.others[k], b.others[k], atol=1e-3)
