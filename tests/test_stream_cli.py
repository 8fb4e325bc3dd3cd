"""`pmtorch stream` / `pmjax stream` on a real AV2 sample with the tiny preset: a prediction every
second through the online path, per-step latency printed, predictions.jsonl in global
coordinates, the animation and its last frame, and the one-line errors."""

import json
from pathlib import Path

import numpy as np
import pytest

from pmcore.replay import read_observations

SAMPLES = Path(__file__).resolve().parents[2] / "shared" / "data" / "av2_samples"
TRAIN = "0a0a2bb7-c4f4-44cd-958a-9ee15cb34aca"   # 110 steps: 9 predictions, 3 with full truth
TEST = "0a0af725-fbc3-41de-b969-3be718f694e2"    # 50 steps: 3 predictions, no future

pytestmark = pytest.mark.skipif(not SAMPLES.is_dir(),
                                reason=f"{SAMPLES} is absent (../shared/data)")


def _records(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "predictions.jsonl").read_text().splitlines()]


def _check_outputs(out: Path, sid: str, steps: list[int], anim_frames: int):
    from PIL import Image

    recs = _records(out)
    assert [r["step"] for r in recs] == steps
    assert [r["stream_frame"] for r in recs] == list(range(1, len(steps) + 1))  # memory carried
    obs, step, meta = read_observations(SAMPLES / sid)
    for r in recs:
        modes, probs = np.asarray(r["modes"]), np.asarray(r["probs"])
        assert modes.shape == (6, 60, 2) and np.isclose(probs.sum(), 1, atol=1e-3)
        # global coordinates: the focal track is where the scenario has it at that step
        here = obs.position[(obs.track_id == meta["focal_track_id"]) & (step == r["step"])][0]
        assert np.linalg.norm(modes[:, 0] - here, axis=-1).max() < 50
        assert r["focal_track_id"] == meta["focal_track_id"]
        assert set(r["latency_ms"]) == {"build", "model", "global"}
        assert "memoryless" in r
    with Image.open(out / "stream.gif") as im:
        assert im.n_frames == anim_frames
    with Image.open(out / "stream_last.png") as im:
        assert im.size[0] >= 600
    summary = json.loads((out / "summary.json").read_text())
    assert summary["predictions"] == len(steps) and "untrained" in summary["weights"]
    return recs


def test_pmtorch_stream(tmp_path, capsys):
    from pmtorch.cli import main

    out = tmp_path / "s"
    rc = main(["stream", "--config", "tiny", "--scenario", str(SAMPLES / TRAIN), "--out",
               str(out), "--anim-step", "10", "--threads", "1"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "seeded initial weights" in text and "untrained" in text
    assert text.count(" ms, model ") == 9
    recs = _check_outputs(out, TRAIN, list(range(29, 110, 10)), anim_frames=11)
    # the ground truth is complete for the first three predictions only
    assert [("errors" in r) for r in recs] == [True] * 3 + [False] * 6
    assert all(r["errors"]["minADE"] > 0 for r in recs[:3])
    # memory at work: the stream's forecast differs from the memory-less one after frame 1
    diff = [np.abs(np.asarray(r["modes"]) - np.asarray(r["memoryless"]["modes"])).max()
            for r in recs]
    assert diff[0] < 1e-6 and min(diff[1:]) > 1e-4


def test_stream_errors(tmp_path, capsys):
    from pmtorch.cli import main

    assert main(["stream", "--config", "tiny", "--scenario", str(tmp_path / "nope"),
                 "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("pmtorch stream: error:") and "nope" in err[0]
    from matplotlib.animation import FFMpegWriter

    if not FFMpegWriter.isAvailable():   # refused before any prediction, in one line
        assert main(["stream", "--config", "tiny", "--scenario", str(SAMPLES / TEST),
                     "--out", str(tmp_path / "m"), "--format", "mp4"]) == 2
        cap = capsys.readouterr()
        assert "needs ffmpeg" in cap.err and " ms, model " not in cap.out


def test_pmjax_stream(tmp_path, capsys):
    from pmjax.cli import main

    out = tmp_path / "s"
    rc = main(["stream", "--config", "tiny", "--scenario", str(SAMPLES / TEST), "--out",
               str(out), "--anim-step", "10"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "seeded initial weights" in text and text.count(" ms, model ") == 3
    recs = _check_outputs(out, TEST, [29, 39, 49], anim_frames=5)
    assert not any("errors" in r for r in recs)     # a test-split scenario: no future


def test_pmtorch_stream_from_a_checkpoint(tmp_path, capsys):
    """--ckpt: the stream's predictions are those of the checkpoint's weights (changed from the
    seeded ones), run here through the online builder and a Forecaster directly."""
    import warnings

    from pmcore.config import load_config
    from pmcore.online import OnlineScene
    from pmtorch.checkpoint import save_checkpoint
    from pmtorch.cli import main
    from pmtorch.model import Forecaster, build_model

    cfg = load_config("tiny")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = build_model(cfg, seed=cfg.train.seed)
    import torch

    with torch.no_grad():   # other trainable weights than the seeded ones, the same LLM block
        for p in model.decoder.parameters():
            p.add_(torch.randn_like(p) * 0.1)
    save_checkpoint(tmp_path / "ck", model, meta={"step": 0})
    out = tmp_path / "s"
    assert main(["stream", "--config", "tiny", "--ckpt", str(tmp_path / "ck"), "--scenario",
                 str(SAMPLES / TEST), "--out", str(out), "--format", "none", "--no-baseline",
                 "--threads", "1"]) == 0
    assert "weights of checkpoint" in capsys.readouterr().out
    recs = _records(out)
    obs, step, meta = read_observations(SAMPLES / TEST)
    scene = OnlineScene(cfg.data, meta["map"], min_agents=16, min_lanes=144)
    fc = Forecaster(model)
    for r in recs:
        fr = scene.frame(obs.select(np.flatnonzero(step <= r["step"])), r["t"],
                         meta["focal_track_id"])
        want = fc.forecast(fr)
        np.testing.assert_allclose(np.asarray(r["modes"]), want.modes, atol=2e-3)  # 3 decimals
        np.testing.assert_allclose(np.asarray(r["probs"]), want.probs, atol=2e-3)


@pytest.mark.heavy
def test_pmjax_stream_from_a_checkpoint(tmp_path, capsys):
    """pmjax stream --ckpt DIR restores an orbax checkpoint folder and streams its weights."""
    import warnings

    import jax
    from flax import nnx

    from pmcore.config import load_config
    from pmcore.online import OnlineScene
    from pmjax.checkpoint import Checkpointer
    from pmjax.cli import main
    from pmjax.model import Forecaster, build_model
    from pmjax.train import Trainer

    cfg = load_config("tiny")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = build_model(cfg, seed=cfg.train.seed)
    key = jax.random.key(1)   # other trainable weights than the seeded ones (not the LLM's)
    params = nnx.state(model.decoder, nnx.Param)
    nnx.update(model.decoder, jax.tree.map(
        lambda x: x + 0.1 * jax.random.normal(key, x.shape, x.dtype), params))
    ck = Checkpointer(tmp_path / "ck")
    ck.save(Trainer(model, cfg, 1), 0, 0)
    ck.close()
    out = tmp_path / "s"
    assert main(["stream", "--config", "tiny", "--ckpt", str(tmp_path / "ck"), "--scenario",
                 str(SAMPLES / TEST), "--out", str(out), "--format", "none",
                 "--no-baseline"]) == 0
    assert "weights of checkpoint" in capsys.readouterr().out
    obs, step, meta = read_observations(SAMPLES / TEST)
    scene = OnlineScene(cfg.data, meta["map"], min_agents=16, min_lanes=144)
    fc = Forecaster(model)
    for r in _records(out):
        fr = scene.frame(obs.select(np.flatnonzero(step <= r["step"])), r["t"],
                         meta["focal_track_id"])
        np.testing.assert_allclose(np.asarray(r["modes"]), fc.forecast(fr).modes, atol=2e-3)
