"""pmjax training: learning on synthetic scenes, data-parallel equality, frozen block,
weight-decay groups, exact resume from an orbax checkpoint."""

import os
import subprocess
import sys
import textwrap
from pathlib import Path


import jax
import numpy as np
import pytest
from flax import nnx

from pmcore.config import load_config
from pmcore.llm_weights import random_llm_weights
from pmjax.layers import Frozen
from pmjax.model import PanguMotion, build_model
from pmjax.optim import decay_group_sizes, decay_mask
from pmjax.train import Trainer

ROOT = Path(__file__).resolve().parents[1]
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
    for _ in range(2):
        resumed.step(batch, rng)
    for a, b in zip(jax.tree.leaves(straight.state), jax.tree.leaves(resumed.state)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-6)
    other = fresh()  # a model whose frozen block has another identity is refused
    model, opt = nnx.merge(other.graphdef, other.state)
    model.llm_identity = "random:99"
    other.graphdef, other.state = nnx.split((model, opt))
    with pytest.raises(CheckpointError, match="random:99"):
        ck.restore(other)
    ck.close()


SHARDED = textwrap.dedent("""
    import sys
    from pmjax.host import tune_host
    assert tune_host()["cpu_async_dispatch"] == "off (tuned)"  # as the CLIs run: sync dispatch
    import jax, numpy as np
    from flax import nnx
    from pmcore.config import load_config
    from pmcore.llm_weights import random_llm_weights
    from pmjax.loss import clip_loss
    from pmjax.model import build_model
    from pmjax.testing import random_batch
    from pmjax.train import Trainer, make_mesh, shard_batch
    assert jax.device_count() == 2, jax.devices()
    cfg = load_config("tiny", sys.argv[1:])
    batch = random_batch(cfg, B=4, N=8, M=16, seed=1)
    rng = jax.random.key(0)

    def grads(state, graphdef, b):
        model = nnx.merge(graphdef, state)[0]
        f = lambda m: clip_loss(m, b, cfg, train=True)[0]
        return nnx.grad(f, argnums=nnx.DiffState(0, nnx.Param))(model)

    runs = []
    for mesh in (None, make_mesh()):
        t = Trainer(build_model(cfg, llm_tensors=random_llm_weights(cfg.llm, 0)), cfg, 1,
                    mesh=mesh)
        g = jax.jit(grads, static_argnums=1)(t.state, t.graphdef, shard_batch(batch, mesh))
        losses = [float(t.step(batch, rng)["loss"])]
        # running stats after the first step (from equal parameters)
        stats = jax.device_get(nnx.state(nnx.merge(t.graphdef, t.state)[0], nnx.BatchStat))
        losses.append(float(t.step(batch, rng)["loss"]))
        runs.append((jax.tree.leaves(jax.device_get(g)), losses, jax.tree.leaves(stats)))
    (g0, l0, s0), (g1, l1, s1) = runs
    gerr = max(float(np.abs(a - b).max()) for a, b in zip(g0, g1))
    serr = max(float((np.abs(a - b) / np.maximum(np.abs(a), 1.0)).max()) for a, b in zip(s0, s1))
    lerr = max(abs(a - b) / max(abs(a), 1.0) for a, b in zip(l0, l1))
    print("ERR grads", gerr, "bn", serr, "loss", lerr, l0, l1)
    assert gerr <= 1e-6 and serr <= 1e-6 and lerr <= 1e-6, (gerr, serr, lerr)
""")


@pytest.mark.slow
def test_two_device_step_equals_single_device():
    """Gradients, BatchNorm stats and losses of a 2-device sharded step equal one device's,
    with pmjax.host's settings (as the CLIs run). (Parameters after AdamW are not compared at 1e-6: Adam maps ulp-level differences of
    near-zero gradients to lr-sized updates.)"""
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2")
    env["JAX_PLATFORMS"] = "cpu"
    args = OVERRIDES
    r = subprocess.run([sys.executable, "-c", SHARDED, *args], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-4000:]
    assert "ERR grads" in r.stdout
