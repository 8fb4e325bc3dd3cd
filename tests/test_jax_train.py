"""pmjax training: learning on synthetic scenes, frozen block, weight-decay groups, exact resume
from an orbax checkpoint (data-parallel equality: test_jax_sharded.py)."""

import jax
import numpy as np
import pytest
from flax import nnx

from pmcore.config import load_config
from pmcore.llm_weights import random_llm_weights
from pmjax.layers import Frozen
from pmjax.model import PanguMotion, build_model
from pmjax.optim import decay_group_sizes, decay_mask
from pmjax.testing import backend_compiles
from pmjax.train import Trainer

# Compile time on 2 shared CPU cores rules these tests: one sub-scene per clip (the `_I`
# layout, T = 30), dropout off, one bucket shape. Memory across frames is covered in eval by
# test_jax_model.py; the multi-frame train step is the same code with G > 1.
OVERRIDES = ["data.split_points=[50]", "data.history_steps=30", "model.dropout=0",
             "model.attn_dropout=0", "model.drop_path=0", "model.agent_drop_path=0",
             "data.agent_bucket=32", "data.lane_bucket=80"]


@pytest.fixture(scope="module")
def synthetic_batches(tmp_path_factory):
    """8 synthetic scenes (pmcore.synthetic -> pmcore.preprocess) as two batches of 4."""
    from pmcore.batching import collate
    from pmcore.dataset import SceneDataset
    from pmcore.preprocess import preprocess
    from pmcore.synthetic import write_synthetic

    cfg = load_config("tiny", OVERRIDES)
    d = tmp_path_factory.mktemp("syn")
    write_synthetic(d / "raw", 8, seed=0)
    preprocess(d / "raw", d / "data", workers=1, cfg=cfg.data, progress=False)
    ds = SceneDataset(d / "data", cfg.data)
    assert len(ds) == 8
    batches = [collate([ds[i] for i in range(j, j + 4)], cfg) for j in (0, 4)]
    assert batches[0]["x_valid"].shape == batches[1]["x_valid"].shape  # one compile
    return cfg, batches


@pytest.fixture(scope="module")
def trained(synthetic_batches):
    cfg, batches = synthetic_batches
    model = build_model(cfg, llm_tensors=random_llm_weights(cfg.llm, 0))
    frozen0 = jax.tree.map(np.array, nnx.state(model, Frozen))
    trainer = Trainer(model, cfg, steps_per_epoch=2)
    rng = jax.random.key(0)
    ade = [float(trainer.step(batches[i % 2], rng)["minADE6"]) for i in range(24)]
    return cfg, trainer, frozen0, ade


@pytest.mark.slow
def test_tiny_learns_synthetic_scenes(trained):
    ade = trained[3]
    assert np.isfinite(ade).all()
    # mean over one epoch (both batches), last vs first
    assert np.mean(ade[-2:]) <= 0.5 * np.mean(ade[:2]), ade


@pytest.mark.slow
def test_frozen_block_unchanged_and_not_in_optimizer(trained):
    _, trainer, frozen0, _ = trained
    model, opt = nnx.merge(trainer.graphdef, trainer.state)
    frozen1 = nnx.state(model, Frozen)
    for (p0, a), (p1, b) in zip(nnx.to_flat_state(frozen0), nnx.to_flat_state(frozen1)):
        assert p0 == p1
        np.testing.assert_array_equal(np.asarray(a.get_value()), np.asarray(b.get_value()))
    opt_paths = {"/".join(map(str, p)) for p, _ in nnx.to_flat_state(nnx.state(opt))}
    assert not any("llm/" in p for p in opt_paths)
    assert any("blocks/0/attn/q_proj/kernel" in p for p in opt_paths)
    assert int(opt.step[...]) == 24


@pytest.mark.parametrize("preset,decay,no_decay", [("pangumotion", 2_730_368, 19_025),
                                                    ("realmotion", 2_881_920, 26_313)])
def test_weight_decay_groups_match_upstream(preset, decay, no_decay):
    model = nnx.eval_shape(lambda: PanguMotion(load_config(preset), rngs=nnx.Rngs(0)))
    assert decay_group_sizes(model) == (decay, no_decay)
    params = nnx.state(model, nnx.Param)
    mask = decay_mask(params)
    sizes = {True: 0, False: 0}
    for m, v in zip(jax.tree.leaves(mask), jax.tree.leaves(params)):
        sizes[bool(m)] += int(np.prod(v.shape))
    assert (sizes[True], sizes[False]) == (decay, no_decay)


@pytest.mark.slow
def test_resume_equals_straight_run(synthetic_batches, tmp_path):
    from pmjax.checkpoint import CheckpointError, Checkpointer

    cfg, batches = synthetic_batches
    batch = batches[0]
    rng = jax.random.key(3)

    def fresh():
        # steps_per_epoch=2 as in `trained`: the same optimizer, so the compiled step is reused
        return Trainer(build_model(cfg, llm_tensors=random_llm_weights(cfg.llm, 0)), cfg, 2)

    straight = fresh()
    # pmjax.programs: one train step per (model graph, cfg, steps per epoch, mesh)
    assert fresh().train_step is straight.train_step
    assert Trainer(straight.model, cfg, 3).train_step is not straight.train_step
    for _ in range(4):
        straight.step(batch, rng)
    first = fresh()
    for _ in range(2):
        first.step(batch, rng)
    ck = Checkpointer(tmp_path / "ck", keep_best=2)
    ck.save(first, epoch=2, batch_in_epoch=0)
    resumed = fresh()
    meta = ck.restore(resumed)
    assert meta["step"] == 2 and meta["llm_identity"] == "tensors"
    assert resumed.step_count == 2
    compiles = backend_compiles()
    for _ in range(2):
        resumed.step(batch, rng)
    # the restored state is placed as a fresh one (committed), so the compiled step is reused
    assert backend_compiles() == compiles, "the restored state recompiled the train step"
    for a, b in zip(jax.tree.leaves(straight.state), jax.tree.leaves(resumed.state)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-6)
    other = fresh()  # a model whose frozen block has another identity is refused
    model, opt = nnx.merge(other.graphdef, other.state)
    model.llm_identity = "random:99"
    other.graphdef, other.state = nnx.split((model, opt))
    with pytest.raises(CheckpointError, match="random:99"):
        ck.restore(other)
    ck.close()

