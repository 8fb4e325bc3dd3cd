"""pmtorch CLI: info, train -> eval -> predict on synthetic scenes, torchrun with 2 processes
(the same command lines through both twins: test_cli_twins.py)."""

import json
import os
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from pmcore.config import load_config
from pmtorch.cli import main
from pmtorch.info import param_counts
from pmtorch.model import PanguMotion
from pmcore.geometry import to_global

ROOT = Path(__file__).resolve().parents[1]
FAST = ["--set", "train.epochs=1", "--set", "data.batch_size=2", "--set", "eval.plot_scenes=1"]


@pytest.fixture(autouse=True)
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def test_info_json(tmp_path):
    out = tmp_path / "info.json"
    assert main(["info", "--config", "pangumotion", "--json", str(out)]) == 0
    with torch.device("meta"):
        want = param_counts(PanguMotion(load_config("pangumotion")))
    assert json.loads(out.read_text()) == want


def test_npu_request_fails_clearly(capsys):
    from pmtorch.device import npu_status
    if npu_status()[0]:
        pytest.skip("an NPU is present")
    assert main(["train", "--config", "tiny", "--synthetic", "2", "--out", "/nonexistent",
                 "--device", "npu"]) == 2
    err = capsys.readouterr().err
    assert "--device npu" in err and "torch-npu" in err


def test_train_eval_predict(tmp_path):
    from av2.datasets.motion_forecasting.eval.submission import ChallengeSubmission
    from pmcore.dataset import SceneDataset, load_scenario_npz
    from pmcore.synthetic import write_synthetic

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        run = tmp_path / "run"
        assert main(["train", "--config", "tiny", "--synthetic", "4", "--out", str(run),
                     "--json", str(run / "r.json"), "--quiet", *FAST]) == 0
        rep = json.loads((run / "r.json").read_text())
        assert rep["steps"] == 2 and rep["world"] == 1 and "minADE6" in rep["metrics"]
        assert (run / "learning_curve.png").exists() and len(rep["plots"]) == 1
        last = rep["last_checkpoint"]
        pre = run / "data" / "processed"
        ev = tmp_path / "eval.json"
        tiny = ["--config", "tiny"]
        assert main(["eval", *tiny, "--ckpt", last, "--data", str(pre), "--out",
                     str(tmp_path / "e"), "--json", str(ev), "--quiet"]) == 0
        # the checkpoint restores exactly what training evaluated last
        assert json.loads(ev.read_text())["metrics"]["minADE6"] == pytest.approx(
            rep["metrics"]["minADE6"], rel=1e-6)
        # without --ckpt, eval takes the best checkpoint of the run in --out
        assert main(["eval", *tiny, "--data", str(pre), "--out", str(run), "--json", str(ev),
                     "--quiet"]) == 0
        assert json.loads(ev.read_text())["metrics"]["minADE6"] == pytest.approx(
            min(r["minADE6"] for r in rep["history"]), rel=1e-6)
        # the run's own synthetic test split: predict right after `train --synthetic N`
        assert main(["predict", *tiny, "--synthetic", "4", "--out", str(run), "--quiet"]) == 0
        own = ChallengeSubmission.from_parquet(run / "submission.parquet")
        test_ids = [e["id"] for e in json.loads((pre / "index.json").read_text())["scenarios"]
                    if e["split"] == "test"]
        assert sorted(own.predictions) == sorted(test_ids) and len(test_ids) == 1
        write_synthetic(tmp_path / "test_raw", 2, seed=5, split="test")
        assert main(["predict", *tiny, "--ckpt", last, "--data", str(tmp_path / "test_raw"),
                     "--out", str(tmp_path / "p"), "--quiet"]) == 0
    sub = ChallengeSubmission.from_parquet(tmp_path / "p" / "submission.parquet")
    assert len(sub.predictions) == 2
    for probs, tracks in sub.predictions.values():
        assert probs.shape == (6,) and np.isclose(probs.sum(), 1)
        (traj,) = tracks.values()
        assert traj.shape == (6, 60, 2)

    # the local -> global convention, checked on ground truth: target of the last frame's focal
    # agent mapped to global equals the raw global positions at steps 50..109
    ds = SceneDataset(pre, load_config("tiny").data, split="val")
    sample, scen = ds[0], load_scenario_npz(ds.path(0))
    glob = to_global(sample["target"][-1][0], sample["origin"][-1], sample["theta"][-1])
    np.testing.assert_allclose(glob, scen["x_positions"][int(scen["focal_idx"]), 50:110],
                               atol=1e-3)


def test_torchrun_two_processes(tmp_path):
    torchrun = shutil.which("torchrun", path=str(Path(sys.executable).parent))
    if torchrun is None:
        pytest.skip("torchrun not installed beside python")
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONWARNINGS="ignore")
    cmd = [torchrun, "--standalone", "--nproc-per-node", "2", "-m", "pmtorch", "train",
           "--config", "tiny", "--synthetic", "4", "--out", str(tmp_path), "--device", "cpu",
           "--json", str(tmp_path / "r.json"), "--quiet", *FAST]
    r = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    rep = json.loads((tmp_path / "r.json").read_text())
    assert rep["world"] == 2 and "gloo" in rep["device"] and rep["steps"] == 1
    assert (tmp_path / "checkpoints" / "last.safetensors").exists()
