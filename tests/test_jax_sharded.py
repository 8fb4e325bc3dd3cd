"""pmjax data parallelism: a 2-device sharded train step equals one device's (a child process
with two host devices). Its own module so that a parallel test run (pytest-xdist, one module per
worker) runs it beside test_jax_train.py: it is one of the suite's longest tests."""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from small_trees import ONE_BLOCK
from test_jax_train import OVERRIDES

ROOT = Path(__file__).resolve().parents[1]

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
    args = [*OVERRIDES, *ONE_BLOCK]   # one block per stage: half the compiles
    r = subprocess.run([sys.executable, "-c", SHARDED, *args], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-4000:]
    assert "ERR grads" in r.stdout
