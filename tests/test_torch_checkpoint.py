"""pmtorch checkpoints: exact resume, strict restore, best-k."""

import json
import warnings

import pytest
import torch

from pmcore.config import load_config
from pmtorch.checkpoint import BestK, CheckpointError, restore_checkpoint, save_checkpoint
from pmtorch.model import build_model
from pmtorch.optim import make_optimizer
from pmtorch.train import fit
from torch_fakes import fake_batch


def quiet_build(cfg, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return build_model(cfg, **kw)


class FakeLoader:
    """Three deterministic batches per epoch (dropout stays on: the RNG must be restored)."""

    def __init__(self, cfg):
        self.cfg = cfg

    def __len__(self):
        return 3

    def epoch(self, e, start=0):
        for i in range(start, 3):
            yield fake_batch(self.cfg, B=2, N=4, M=6, seed=100 * e + i)


def _run(tmp, max_steps, resume=None, perturb=False):
    cfg = load_config("tiny", [f"train.max_steps={max_steps}", "train.epochs=3"])
    torch.manual_seed(7)
    model = quiet_build(cfg)
    if perturb:
        with torch.no_grad():
            for p in model.parameters():
                if p.requires_grad:
                    p.add_(1.0)
    res = fit(model, cfg, FakeLoader(cfg), None, tmp, resume=resume, progress=False,
              echo=lambda *a: None)
    return model, res


def test_two_steps_checkpoint_two_steps_equals_four(tmp_path):
    torch.set_num_threads(1)
    straight, r4 = _run(tmp_path / "a", 4)
    assert r4["step"] == 4
    _, r2 = _run(tmp_path / "b", 2)
    last = tmp_path / "b" / "checkpoints" / "last"
    side = json.loads(last.with_suffix(".json").read_text())
    assert (side["step"], side["epoch"], side["batch_in_epoch"]) == (2, 0, 2)
    assert side["llm_sha256"] == "random:0" and side["config"]["name"] == "tiny"
    # a fresh model with other weights: everything must come from the checkpoint
    resumed, r = _run(tmp_path / "c", 4, resume=last, perturb=True)
    assert r["step"] == 4
    a, b = straight.state_dict(), resumed.state_dict()
    assert set(a) == set(b)
    worst = max(float((a[k].double() - b[k].double()).abs().max()) for k in a)
    assert worst <= 1e-6, worst


def test_restore_is_strict(tmp_path):
    cfg = load_config("tiny")
    model = quiet_build(cfg)
    opt = make_optimizer(model, cfg.train)
    p = save_checkpoint(tmp_path / "ck", model, opt, {"step": 0})
    other = quiet_build(load_config("tiny", ["model.trajectory_stream=true"]))
    with pytest.raises(CheckpointError, match="in model but not in checkpoint .*traj_embed"):
        restore_checkpoint(p, other)
    model.llm_sha256 = "abc"
    with pytest.raises(CheckpointError, match="LLM weights"):
        restore_checkpoint(p, model)
    with pytest.raises(CheckpointError, match="does not exist"):
        restore_checkpoint(tmp_path / "nothing", model)


def test_checkpoint_holds_no_frozen_tensors(tmp_path):
    from safetensors import safe_open
    cfg = load_config("tiny")
    model = quiet_build(cfg)
    save_checkpoint(tmp_path / "ck", model)
    with safe_open(str(tmp_path / "ck.safetensors"), framework="pt") as f:
        keys = list(f.keys())
    assert not any(k.startswith("model/llm.") for k in keys)
    assert "model/llm_in.weight" in keys and "rng/torch" in keys


def test_best_k_keeps_lowest(tmp_path):
    cfg = load_config("tiny")
    model = quiet_build(cfg)
    best = BestK(tmp_path, 2)
    for i, v in enumerate([3.0, 1.0, 2.0, 5.0, 0.5]):
        best.consider(v, f"s{i}", model)
    assert [e["value"] for e in best.entries] == [0.5, 1.0]
    assert sorted(p.name for p in tmp_path.glob("*.safetensors")) == ["s1.safetensors",
                                                                       "s4.safetensors"]
    assert best.best == tmp_path / "s4"
    assert json.loads((tmp_path / "s4.json").read_text())["minADE6"] == 0.5
