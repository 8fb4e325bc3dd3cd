"""pmjax.loss.clip_loss runs frames 2..G as one lax.scan body: the same losses, last-frame
outputs, memory and BatchNorm running statistics as the unrolled loop (train-mode
statistics, dropout off). Gradients of the two agreed to 3e-7 on the tiny preset
(docs/PERFORMANCE.md, "pmjax step profile"); eager here, as a jitted gradient of both
compiles for minutes."""

import jax
import numpy as np
import pytest
from flax import nnx

from pmcore.config import load_config
from pmcore.llm_weights import random_llm_weights
from pmjax.loss import clip_loss
from pmjax.model import build_model
from pmjax.testing import random_batch


@pytest.mark.heavy  # also shown by parity check's training part (pmjax clip_loss scans)
def test_scan_equals_unrolled_loop():
    cfg = load_config("tiny")
    batch = random_batch(cfg, B=2, N=8, M=16, seed=3, G=3)
    out = {}
    for scan in (False, True):
        model = build_model(cfg, llm_tensors=random_llm_weights(cfg.llm, 0))
        loss, aux = clip_loss(model, batch, cfg, train=True, scan=scan, trim_last=False)
        stats = jax.tree.map(np.asarray, nnx.state(model, nnx.BatchStat))
        out[scan] = (float(loss), [float(v["loss"]) for v in aux["frames"]],
                     jax.tree.map(np.asarray, aux["outputs"]), jax.tree.map(np.asarray, aux["memory"]),
                     stats)
    (l0, f0, o0, m0, s0), (l1, f1, o1, m1, s1) = out[False], out[True]
    assert len(f1) == 3
    np.testing.assert_allclose(l1, l0, rtol=1e-5)
    np.testing.assert_allclose(f1, f0, rtol=1e-5)
    for a, b in zip(jax.tree.leaves(o0) + jax.tree.leaves(m0), jax.tree.leaves(o1) + jax.tree.leaves(m1)):
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-5)
    moved = 0.0
    for a, b in zip(jax.tree.leaves(s0), jax.tree.leaves(s1)):
        np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-6)
    fresh = nnx.state(build_model(cfg, llm_tensors=random_llm_weights(cfg.llm, 0)), nnx.BatchStat)
    for a, b in zip(jax.tree.leaves(fresh), jax.tree.leaves(s1)):
        moved = max(moved, float(np.abs(np.asarray(a) - b).max()))
    assert moved > 1e-3  # the scan's BatchNorm updates reached the model
