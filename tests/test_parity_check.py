"""parity check: the twins agree tap by tap, both directions; a 1e-3 perturbation is caught.

The jitted pmjax forward compiles once per model tree, so the tiny tests share one compile.
"""

import json
import os

import numpy as np
import pytest

from parity import check
from parity.cli import main
from pmcore.config import load_config

pytest.importorskip("pmtorch.model", reason="pmtorch/model.py not written yet")
pytest.importorskip("pmjax.model", reason="pmjax/model.py not written yet")


# The training part and the larger trees each cost an XLA compile of a three-frame forward +
# backward (minutes on 2 shared cores): opt in with PM_PARITY_FULL=1.
full = pytest.mark.skipif(os.environ.get("PM_PARITY_FULL") != "1",
                          reason="heavy parity check (XLA compile of train graphs); set PM_PARITY_FULL=1")


@pytest.fixture(scope="module")
def tiny():
    cfg = check.parity_config(load_config("tiny"))
    return cfg, check.load_batch(cfg, seed=0)


def _assert_pass(rows):
    bad = check.first_failure(rows)
    assert bad is None, f"first failing tap {bad.name}: {bad}\n" + check.format_table(rows)
    names = {r.name for r in rows}
    for tap in ("hist_embed", "lane_embed", "tokens", "scene_interact", "blocks.0", "norm",
                "llm_in", "llm.layers.0", "llm", "llm_out", "post_norm", "y_hat", "pi"):
        assert f"frame2/{tap}" in names


def test_tiny_torch2jax_forward_passes(tiny):
    cfg, batch = tiny
    _assert_pass(check.run_check(cfg, batch, direction="torch2jax", train=False))


@full
def test_tiny_torch2jax_training_part_passes(tiny):
    cfg, batch = tiny
    rows = check.run_check(cfg, batch, direction="torch2jax")
    _assert_pass(rows)
    names = {r.name for r in rows}
    assert {"loss", "grad/blocks.0.attn.q_proj.weight", "step/llm_in.weight",
            "bn/lane_embed.first_conv.norm.running_var"} <= names
    assert not any(r.note.startswith("skipped") for r in rows)


def test_tiny_jax2torch_passes(tiny):
    cfg, batch = tiny
    _assert_pass(check.run_check(cfg, batch, direction="jax2torch", train=False))


@pytest.mark.parametrize("side", ["jax"])
def test_perturbed_weight_fails_and_names_the_tap(tiny, side):
    cfg, batch = tiny

    def perturb(t, j):
        if side == "jax":
            b = j.blocks[1].mlp.fc2.bias
            b[...] = b[...].at[3].add(1e-3)
        else:
            import torch

            with torch.no_grad():
                t.blocks[1].mlp.fc2.bias[3] += 1e-3

    rows = check.run_check(cfg, batch, perturb=perturb, train=False)
    bad = check.first_failure(rows)
    assert bad is not None and bad.name == "frame0/blocks.1"
    assert 5e-4 < bad.max_abs < 2e-3
    ok = {r.name for r in rows if r.ok}
    assert {"frame0/hist_embed", "frame0/blocks.0"} <= ok


def test_cli_exit_codes_and_json(tmp_path, capsys):
    out = tmp_path / "check.json"
    rc = main(["check", "--config", "tiny", "--synthetic", "2", "--json", str(out),
               "--tol", "frame0/blocks.0=1e-12", "--forward-only"])
    text = capsys.readouterr().out
    assert rc == 1 and "first failing tap: frame0/blocks.0" in text
    rep = json.loads(out.read_text())
    assert rep["ok"] is False and rep["first_failure"] == "frame0/blocks.0"
    assert any(r["name"] == "frame0/post_norm" and r["ok"] for r in rep["rows"])


def test_compare_metrics():
    r = check.compare("x", np.array([1.0, -2.0]), np.array([1.0, -2.0 + 1e-6]), 1e-5)
    assert r.ok and abs(r.max_abs - 1e-6) < 1e-12 and abs(r.max_rel - 5e-7) < 1e-12
    g = check.compare("g", np.array([3.0, 4.0]), np.array([3.0, 4.001]), 1e-4, metric="norm")
    assert not g.ok and abs(g.max_rel - 2e-4) < 1e-9  # 1e-3 / ||(3, 4)|| = 2e-4
    assert not check.compare("n", np.array([np.nan]), np.array([0.0]), 1.0).ok
    assert not check.compare("s", np.zeros(2), np.zeros(3), 1.0).ok


NARROW = ["model.embed_dim=32", "model.num_heads=4", "model.agent_dims=[8, 16, 32]",
          "model.agent_heads=[1, 2, 4]"]


@full
@pytest.mark.parametrize("preset", ["realmotion", "pangumotion_i"])
def test_other_trees_at_reduced_width(preset):
    """RealMotion (both streams, neighborhood attention, biases) and the no-stream Pangu tree."""
    over = NARROW + (["llm.hidden_size=64", "llm.intermediate_size=96", "llm.num_heads=4",
                      "llm.num_kv_heads=2", "llm.head_dim=16"]
                     if load_config(preset).llm.enabled else [])
    cfg = check.parity_config(load_config(preset, over))
    rows = check.run_check(cfg, check.load_batch(cfg, seed=1))
    _assert_pass_any(rows)
    if cfg.model.trajectory_stream:
        assert "frame2/y_hat_refined" in {r.name for r in rows}


@full
@pytest.mark.parametrize("direction", ["torch2jax", "jax2torch"])
def test_full_size_pangumotion_both_directions(direction):
    cfg = check.parity_config(load_config("pangumotion"))
    _assert_pass(check.run_check(cfg, check.load_batch(cfg, seed=2), direction=direction))


def _assert_pass_any(rows):
    bad = check.first_failure(rows)
    assert bad is None, f"first failing tap {bad.name}: {bad}\n" + check.format_table(rows)
