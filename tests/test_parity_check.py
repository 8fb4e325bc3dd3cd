"""parity check: every preset in configs/ passes in both directions; a 1e-3 perturbation is caught.

Widths: `tiny` runs at its own width, which defines the CI width; every other preset runs at
the CI width (parity.sweep.ci_width: embed 32, agent dims 8/16/32, LLM 4 query heads of 16 with
the preset's query : key-value ratio), keeping its tree (levels, streams, attention kind and
biases, LLM kind and layer count, history and frame count), so the same code paths are compared.
Full width compiles the same programs with wider arrays and costs minutes per preset on 2 CPU
cores; `pangumotion` at full size was checked by hand in both directions (docs/parity/) and
runs here under PM_PARITY_FULL=1.

Training part (loss, gradients, BatchNorm statistics, one optimizer step) in CI for the presets
whose CI tree is tiny's (tiny, demo, pangumotion and its one-layer ablations: one shared XLA
compile) and the single-frame presets (cheap compiles). The others (more LLM layers, the AT
stream, LLaMA, RealMotion) need one three-frame forward + backward compile each (about 40 s of
CPU here): forward taps in CI, training part under PM_PARITY_FULL=1. Compiles are shared
through the module-level jit caches of parity.check and parity.train_parts.
"""

import json
import os


import numpy as np  # noqa: E402
import pytest  # noqa: E402

from parity import check, sweep  # noqa: E402
from parity.cli import main  # noqa: E402
from pmcore.config import CONFIG_DIR, load_config  # noqa: E402

PRESETS = sorted(p.stem for p in CONFIG_DIR.glob("*.toml"))
DIRECTIONS = ["torch2jax", "jax2torch"]
full = pytest.mark.skipif("1" not in (os.environ.get("PM_PARITY_FULL"), os.environ.get("PM_FULL")),
                          reason="heavy parity check (XLA compile of train graphs); set PM_PARITY_FULL=1")


def _tree(cfg):
    """What decides the compiled graphs at the CI width: model, LLM shape, history/frames."""
    c = check.parity_config(sweep.ci_width(cfg))
    llm = (c.llm.kind, len(c.llm.layers), c.llm.hidden_size, c.llm.intermediate_size,
           c.llm.num_heads, c.llm.num_kv_heads, c.llm.bias, c.llm.rms_eps, c.llm.compute_dtype)
    return c.model, llm, c.data.history_steps, c.data.split_points


def train_in_ci(name: str) -> bool:
    cfg = load_config(name)
    return cfg.data.num_frames == 1 or _tree(cfg) == _tree(load_config("tiny"))


def _assert_pass(rows, cfg, train: bool):
    bad = check.first_failure(rows)
    assert bad is None, f"first failing tap {bad.name}: {bad}\n" + check.format_table(rows)
    G = cfg.data.num_frames
    taps = {"hist_embed", "lane_embed", "tokens", "blocks.0", "norm", "y_hat", "pi",
            "out.y_hat", "memory.x_encoder"}
    if cfg.llm.enabled:
        taps |= {"llm_in", "llm", "llm_out", "post_norm"} | {
            f"llm.layers.{i}" for i in range(len(cfg.llm.layers))}
    if cfg.model.scene_stream and G > 1:
        taps.add("scene_interact")
    if cfg.model.trajectory_stream and G > 1:
        taps |= {"traj_interact", "y_hat_refined"}
    names = {r.name for r in rows}
    missing = {t for t in taps if f"frame{G - 1}/{t}" not in names}
    assert not missing, f"taps not compared: {sorted(missing)}"
    if train:
        assert {"loss", "grad/blocks.0.attn.q_proj.weight", "step/decoder.loc.fc1.weight",
                "bn/lane_embed.first_conv.norm.running_var"} <= names, sorted(names)[:20]
        assert not any(r.note.startswith("skipped") for r in rows)
        assert sum(r.name.startswith("grad/") for r in rows) == sum(
            r.name.startswith("step/") for r in rows) > 100


@pytest.mark.parametrize("direction", DIRECTIONS)
@pytest.mark.parametrize("preset", PRESETS)
def test_every_preset_passes(preset, direction):
    width = "full" if preset == "tiny" else "ci"
    train = train_in_ci(preset)
    s, rows = sweep.check_one(preset, direction, width, train=train)
    cfg = sweep.ci_width(load_config(preset))
    _assert_pass(rows, cfg, train)
    assert s.ok and s.failed == 0


def test_packed_tokens_compare_every_layer_tap():
    """llm.pack_tokens in both twins: the packed forward's per-layer taps are compared too (pmjax
    records them on the grid, zero at padding, as pmtorch does; before, they were missing on the
    pmjax side and the check failed). Forward only, three layers at the CI width; the packed
    training part passed by hand (`parity check --config tiny --set llm.pack_tokens=true
    --direction both`, tenth session)."""
    s, rows = sweep.check_one("pangumotion_layers_23_25", "torch2jax", "ci",
                              overrides=["llm.pack_tokens=true"], train=False)
    assert s.ok, check.format_table(rows)
    names = {r.name for r in rows}
    assert {f"frame{g}/llm.layers.{i}" for g in range(3) for i in range(3)} <= names


@full
@pytest.mark.parametrize("preset", [p for p in PRESETS if not train_in_ci(p)])
def test_training_part_of_the_other_trees(preset):
    s, rows = sweep.check_one(preset, "torch2jax", "ci", train=True)
    _assert_pass(rows, sweep.ci_width(load_config(preset)), True)


@full
@pytest.mark.parametrize("direction", DIRECTIONS)
def test_full_size_pangumotion_both_directions(direction):
    s, rows = sweep.check_one("pangumotion", direction, "full", seed=2)
    _assert_pass(rows, load_config("pangumotion"), True)


def test_ci_width_keeps_each_presets_tree():
    """Same pmtorch state_dict keys (modules, layers, streams) at both widths, narrower arrays,
    and each preset's LLM head ratio (GQA 2:1 for Pangu, 1:1 for LLaMA) kept."""
    import torch

    from pmtorch.model import PanguMotion

    for name in PRESETS:
        cfg = load_config(name)
        ci = sweep.ci_width(cfg)
        with torch.device("meta"):
            a, b = PanguMotion(cfg), PanguMotion(ci)
        assert set(a.state_dict()) == set(b.state_dict()), name
        assert ci.model.embed_dim <= 32 and ci.model.agent_dims[-1] == ci.model.embed_dim
        if cfg.llm.enabled:
            assert ci.llm.hidden_size <= 64 and ci.llm.layers == cfg.llm.layers
            assert (ci.llm.num_heads // ci.llm.num_kv_heads
                    == cfg.llm.num_heads // cfg.llm.num_kv_heads), name
        assert (ci.model.scene_stream, ci.model.trajectory_stream, ci.model.agent_attention,
                ci.model.attention_bias, ci.data.split_points) == (
                cfg.model.scene_stream, cfg.model.trajectory_stream, cfg.model.agent_attention,
                cfg.model.attention_bias, cfg.data.split_points), name
    assert sweep.ci_width(load_config("tiny")) == load_config("tiny")
    assert sweep.resolve_names(["all"]) == PRESETS
    assert sweep.resolve_names(["tiny,demo", "tiny"]) == ["tiny", "demo"]


@pytest.fixture(scope="module")
def tiny():
    cfg = check.parity_config(load_config("tiny"))
    return cfg, check.load_batch(cfg, seed=0)


@pytest.mark.parametrize("side", ["jax", "torch"])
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


def test_cli_several_presets_both_directions(tmp_path, capsys):
    out = tmp_path / "all.json"
    rc = main(["check", "--config", "tiny", "realmotion_i", "--direction", "both", "--width",
               "ci", "--forward-only", "--json", str(out)])
    lines = capsys.readouterr().out.strip().splitlines()
    assert rc == 0, "\n".join(lines)
    assert len(lines) == 5 and lines[-1].startswith("ok: 4 of 4 checks")
    assert lines[0].split()[:3] == ["tiny", "torch2jax", "ci"] and " ok " in lines[0]
    rep = json.loads(out.read_text())
    assert rep["ok"] and [(c["config"], c["direction"]) for c in rep["checks"]] == [
        ("tiny", "torch2jax"), ("tiny", "jax2torch"), ("realmotion_i", "torch2jax"),
        ("realmotion_i", "jax2torch")]
    # a failing row fails the sweep and is named on its line
    rc = main(["check", "--config", "tiny", "realmotion_i", "--width", "ci", "--forward-only",
               "--tol", "frame0/blocks.0=1e-12"])
    lines = capsys.readouterr().out.strip().splitlines()
    assert rc == 1 and "first frame0/blocks.0;" in lines[0] and lines[-1].startswith("FAILED: 0 of 2")


def test_compare_metrics():
    r = check.compare("x", np.array([1.0, -2.0]), np.array([1.0, -2.0 + 1e-6]), 1e-5)
    assert r.ok and abs(r.max_abs - 1e-6) < 1e-12 and abs(r.max_rel - 5e-7) < 1e-12
    g = check.compare("g", np.array([3.0, 4.0]), np.array([3.0, 4.001]), 1e-4, metric="norm")
    assert not g.ok and abs(g.max_rel - 2e-4) < 1e-9  # 1e-3 / ||(3, 4)|| = 2e-4
    assert not check.compare("n", np.array([np.nan]), np.array([0.0]), 1.0).ok
    assert not check.compare("s", np.zeros(2), np.zeros(3), 1.0).ok
