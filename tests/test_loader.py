"""The ecosystem loaders over pmcore.loader: Grain (pmjax.data) and torch DataLoader
(pmtorch.data) worker processes give pmcore.batching.BatchLoader's batches for the same seed,
shares of a data-parallel run have one shape, and a run killed mid-epoch resumes exactly."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pmcore.config import load_config

OVERRIDES = ["data.split_points=[50]", "data.history_steps=30", "model.dropout=0",
             "model.attn_dropout=0", "model.drop_path=0", "model.agent_drop_path=0",
             "train.epochs=2", "train.log_every=1"]


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    """12 synthetic train scenes (3 batches of 4 per epoch) and 4 val scenes, preprocessed."""
    from pmcore.dataset import SceneDataset
    from pmcore.preprocess import preprocess
    from pmcore.synthetic import write_synthetic

    cfg = load_config("tiny", OVERRIDES)
    d = tmp_path_factory.mktemp("loader")
    write_synthetic(d / "raw", 12, seed=0)
    write_synthetic(d / "raw", 4, seed=1, split="val")
    preprocess(d / "raw", d / "data", workers=1, cfg=cfg.data, progress=False)
    ds = SceneDataset(d / "data", cfg.data, split="train")
    assert len(ds) == 12 and ds.source == "samples"
    return cfg, ds, SceneDataset(d / "data", cfg.data, split="val")


def _same(a: list[dict], b: list[dict]) -> None:
    assert len(a) == len(b) and len(a) > 0
    for x, y in zip(a, b):
        assert sorted(x) == sorted(y)
        for k in x:
            assert x[k].dtype == y[k].dtype and np.array_equal(x[k], y[k]), k


def test_twins_loaders_give_the_same_batches(scenes):
    from pmcore.batching import BatchLoader
    from pmjax.data import GrainLoader
    from pmtorch.data import TorchLoader

    cfg, ds, _ = scenes
    kw = dict(batch_size=4, seed=5, shuffle=True)
    ref = BatchLoader(ds, cfg, num_workers=0, **kw)
    want = [b for e in (0, 1) for b in ref.epoch(e)]
    grain = GrainLoader(ds, cfg, rank=0, world=1, num_workers=1, **kw)
    torch_ = TorchLoader(ds, cfg, num_workers=1, **kw)
    for loader in (grain, torch_):
        _same(want, [b for e in (0, 1) for b in loader.epoch(e)])
        loader.close()
    # epoch orders differ per epoch and follow the seed
    assert want[0]["scenario_id"].tolist() != want[3]["scenario_id"].tolist()
    # two ranks: each batch's shares have one padded shape and the shares cover the epoch
    shares = [list(GrainLoader(ds, cfg, rank=r, world=2, num_workers=0, **kw).epoch(1))
              for r in range(2)]
    for a, b in zip(*shares):
        assert a["x_valid"].shape == b["x_valid"].shape
        assert a["lane_valid"].shape == b["lane_valid"].shape
    seen = {s for share in shares for b in share for s in b["scenario_id"].tolist()}
    assert seen == {s for b in ref.epoch(1) for s in b["scenario_id"].tolist()}


def test_grain_state_resumes_mid_epoch(scenes):
    """The Grain iterator's state (JSON, as in the checkpoint meta) rebuilds the pipeline at the
    next batch an uninterrupted run reads."""
    from pmjax.data import GrainLoader

    cfg, ds, _ = scenes
    kw = dict(batch_size=4, seed=2, shuffle=True, rank=0, world=1, num_workers=1)
    straight = GrainLoader(ds, cfg, **kw)
    full = [b for e in (0, 1) for b in straight.epoch(e)]
    straight.close()
    first = GrainLoader(ds, cfg, **kw)
    list(first.epoch(0))
    it = first.epoch(1)
    next(it)
    state = json.loads(json.dumps(first.state()))
    first.close()
    assert state["record"] == 4 and state["start"] == 0 and state["grain"] is not None
    resumed = GrainLoader(ds, cfg, **kw)
    resumed.restore(state)
    rest = list(resumed.epoch(1, 1))
    assert resumed.state()["start"] == 0  # Grain's set_state, not a fresh pipeline at record 4
    resumed.close()
    _same(full[4:], rest)


_NO_LEAK = """
import sys
from pmcore.config import load_config
from pmcore.dataset import SceneDataset
from pmjax.data import GrainLoader
cfg = load_config("tiny", sys.argv[2:])
ds = SceneDataset(sys.argv[1], cfg.data, split="train")
loader = GrainLoader(ds, cfg, batch_size=4, seed=0, shuffle=True, rank=0, world=1,
                     num_workers=1, epochs=1)
sizes = [b["x_valid"].shape[1] for b in loader.epoch(0)]  # to the run's end, as fit reads it
print("batches", sizes)
"""


def test_grain_run_releases_its_shared_memory(scenes):
    """A Grain run with a worker, read to its end as fit reads it and left open, leaves no
    shared-memory block behind: the interpreter exits without the resource tracker's "leaked
    shared_memory" warning (the loader closes itself after the run's last record, and its
    close frees the batch Grain's prefetch thread still holds)."""
    import subprocess
    import sys
    from pathlib import Path

    _, ds, _ = scenes
    root = Path(ds.path(0)).parents[1]
    r = subprocess.run([sys.executable, "-c", _NO_LEAK, str(root), *OVERRIDES],
                       capture_output=True, text=True, timeout=120,
                       cwd=Path(__file__).resolve().parents[1])
    assert r.returncode == 0, r.stderr[-2000:]
    assert "batches [4, 4, 4]" in r.stdout
    assert "leaked shared_memory" not in r.stderr, r.stderr[-2000:]
    assert "Traceback" not in r.stderr, r.stderr[-2000:]


@pytest.mark.heavy
def test_torch_fit_killed_mid_epoch_resumes_exactly(scenes, tmp_path):
    """pmtorch fit on TorchLoader: stopped after 4 of 6 steps (epoch 1, batch 1), resumed from
    its checkpoint, the parameters equal an uninterrupted run's. Heavy: 12 train steps, over a
    minute on 2 shared cores."""
    import dataclasses

    import torch

    from pmtorch.data import TorchLoader
    from pmtorch.model import build_model
    from pmtorch.train import fit

    cfg, ds, _ = scenes

    def run(out, max_steps, resume=None):
        c = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, max_steps=max_steps))
        torch.manual_seed(0)
        model = build_model(c, seed=0)
        loader = TorchLoader(ds, c, batch_size=4, seed=0, shuffle=True, num_workers=0)
        res = fit(model, c, loader, None, out, resume=resume, progress=False,
                  echo=lambda *a: None)
        return model, res

    straight, r = run(tmp_path / "a", 0)
    assert r["step"] == 6
    _, r = run(tmp_path / "b", 4)
    side = json.loads((tmp_path / "b" / "checkpoints" / "last.json").read_text())
    assert (r["step"], side["epoch"], side["batch_in_epoch"]) == (4, 1, 1)
    assert side["loader"]["record"] == 4
    resumed, r = run(tmp_path / "b", 0, resume="latest")
    assert r["step"] == 6
    for (n, a), b in zip(straight.state_dict().items(), resumed.state_dict().values()):
        assert torch.equal(a, b), n


@pytest.mark.heavy
def test_jax_fit_killed_mid_epoch_resumes_exactly(scenes, tmp_path):
    """pmjax fit on GrainLoader (1 worker) with orbax checkpoints: stopped after 4 of 6 steps,
    resumed with the saved Grain state, the state equals an uninterrupted run's."""
    import dataclasses

    import jax

    from flax import nnx

    from pmcore.llm_weights import random_llm_weights
    from pmjax.data import GrainLoader
    from pmjax.model import build_model
    from pmjax.train import fit

    cfg, ds, _ = scenes

    def run(out, max_steps, resume=False):
        c = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, max_steps=max_steps))
        loader = GrainLoader(ds, c, batch_size=4, seed=0, shuffle=True, rank=0, world=1,
                             num_workers=1)
        model = build_model(c, llm_tensors=random_llm_weights(c.llm, 0))
        res = fit(model, c, loader, None, out, resume="latest" if resume else None,
                  progress=False, echo=lambda *a: None)   # the loader state: in the checkpoint
        loader.close()
        return res["step"], model

    steps, straight = run(tmp_path / "a", 0)
    assert steps == 6
    assert run(tmp_path / "b", 4)[0] == 4
    steps, resumed = run(tmp_path / "b", 0, resume=True)
    assert steps == 6
    for a, b in zip(jax.tree.leaves(nnx.state(straight)), jax.tree.leaves(nnx.state(resumed))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
