"""parity check: every preset in configs/ passes in both directions; a 1e-3 perturbation is caught.

Precision: the sweep runs the default, float64 (every row twin against twin at 1e-9). The
float32 mode and its max-pool rule (the lane encoder's gradients against float64) are tested
on tiny's tree (the perturbation, rule and Pangu-checkpoint tests below), whose float32 and
float64 compiles the module shares.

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
through the module-level jit caches of parity.check and parity.train_parts and through
pmjax.programs (the optimizer update).
"""

import json
import os
from pathlib import Path

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from parity import check, hf, sweep, train_parts  # noqa: E402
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


# jax2torch converts through the same parity.naming table in reverse (bit-exact round trips:
# tests/test_parity_presets.py): in CI for tiny, for the other presets a re-proof (heavy).
# torch2jax with the train step runs in CI for tiny and pangumotion only: the other presets
# that train here have tiny's module tree (or one frame of it), so their train steps re-prove
# the same code at about a minute each on 2 cores (heavy); eval-only presets all run.
_TRAIN_IN_CI = ("tiny", "pangumotion")


def _in_ci(preset: str, direction: str) -> bool:
    if preset == "tiny":
        return True
    return direction == "torch2jax" and (preset in _TRAIN_IN_CI or not train_in_ci(preset))


CASES = [(p, d) if _in_ci(p, d) else pytest.param(p, d, marks=pytest.mark.heavy)
         for p in PRESETS for d in DIRECTIONS]


@pytest.mark.parametrize("preset,direction", CASES)
def test_every_preset_passes(preset, direction):
    """The presets run with the padded frozen block (`llm.pack_tokens=false`), so that the
    full-width presets share tiny's compiled tree: each twin's packed block equals its padded
    one (tests/test_pack_tokens.py) and the packed per-layer taps are compared below, so the
    packed twins agree whenever the padded ones do."""
    width = "full" if preset == "tiny" else "ci"
    train = train_in_ci(preset)
    sets = ["llm.pack_tokens=false"] if load_config(preset).llm.enabled else []
    s, rows = sweep.check_one(preset, direction, width, train=train, overrides=sets)
    cfg = sweep.ci_width(load_config(preset))
    _assert_pass(rows, cfg, train)
    assert s.ok and s.failed == 0


def test_packed_tokens_compare_every_layer_tap():
    """llm.pack_tokens in both twins: the packed forward's per-layer taps are compared too (pmjax
    records them on the grid, zero at padding, as pmtorch does). Forward only, three layers at
    the CI width; the packed training part: `parity check --config tiny --set
    llm.pack_tokens=true --direction both` (docs/parity/)."""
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
               "--tol", "frame0/blocks.0=1e-18", "--forward-only"])
    text = capsys.readouterr().out
    assert rc == 1 and "first failing tap: frame0/blocks.0" in text
    rep = json.loads(out.read_text())
    assert rep["ok"] is False and rep["first_failure"] == "frame0/blocks.0"
    assert rep["precision"] == "float64"
    assert any(r["name"] == "frame0/post_norm" and r["ok"] for r in rep["rows"])
    with pytest.raises(SystemExit) as e:   # argparse: usage and one error line, status 2
        main(["check", "--config", "tiny", "--precision", "float16"])
    assert e.value.code == 2 and "--precision" in capsys.readouterr().err


def test_cli_torch_device_absent_is_one_line(capsys):
    """`--torch-device cuda` without CUDA: one error line naming the flag, exit 2, before
    any model is built or compiled."""
    import torch

    if torch.cuda.is_available():
        pytest.skip("a CUDA device is present")
    assert main(["check", "--config", "tiny", "--synthetic", "2", "--forward-only",
                 "--torch-device", "cuda"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--torch-device cuda" in err[0] and "Traceback" not in err[0], err


def test_cli_several_presets_both_directions(tmp_path, capsys):
    """Two presets whose CI-width forward is the one test_every_preset_passes compiled (tiny's
    tree): the sweep's lines, JSON and exit codes, without compiles of their own."""
    out = tmp_path / "all.json"
    rc = main(["check", "--config", "tiny", "demo", "--direction", "both", "--width",
               "ci", "--forward-only", "--json", str(out)])
    lines = capsys.readouterr().out.strip().splitlines()
    assert rc == 0, "\n".join(lines)
    assert len(lines) == 5 and lines[-1].startswith("ok: 4 of 4 checks")
    assert lines[0].split()[:3] == ["tiny", "torch2jax", "ci"] and " ok " in lines[0]
    rep = json.loads(out.read_text())
    assert rep["ok"] and [(c["config"], c["direction"]) for c in rep["checks"]] == [
        ("tiny", "torch2jax"), ("tiny", "jax2torch"), ("demo", "torch2jax"),
        ("demo", "jax2torch")]
    # a failing row fails the sweep and is named on its line
    rc = main(["check", "--config", "tiny", "demo", "--width", "ci", "--forward-only",
               "--tol", "frame0/blocks.0=1e-18"])
    lines = capsys.readouterr().out.strip().splitlines()
    assert rc == 1 and "first frame0/blocks.0;" in lines[0] and lines[-1].startswith("FAILED: 0 of 2")


def test_compare_metrics():
    r = check.compare("x", np.array([1.0, -2.0]), np.array([1.0, -2.0 + 1e-6]), 1e-5)
    assert r.ok and abs(r.max_abs - 1e-6) < 1e-12 and abs(r.max_rel - 5e-7) < 1e-12
    g = check.compare("g", np.array([3.0, 4.0]), np.array([3.0, 4.001]), 1e-4, metric="norm")
    assert not g.ok and abs(g.max_rel - 2e-4) < 1e-9  # 1e-3 / ||(3, 4)|| = 2e-4
    assert not check.compare("n", np.array([np.nan]), np.array([0.0]), 1.0).ok
    assert not check.compare("s", np.zeros(2), np.zeros(3), 1.0).ok


# ---------------------------------------------------------------- precision and the max-pool rule

def test_float64_check_is_tight_and_scoped(tiny):
    """The default check runs both twins in float64 (errors at float64 rounding, ~1e-14, far
    below FLOAT64_TOLS: a float32 cast left in either twin would show as ~1e-7) and turns
    jax_enable_x64 on for its own duration only."""
    import jax
    import jax.numpy as jnp

    cfg, batch = tiny
    rows = check.run_check(cfg, batch)
    assert check.first_failure(rows) is None, check.format_table(rows)
    worst = sweep.worst_by_kind(rows)
    assert set(worst) == {"tap", "loss", "grad", "bn", "step"}
    assert max(worst.values()) < 1e-12, worst
    taps = [r for r in rows if r.name.startswith("frame")]
    assert taps and all(r.metric == "rel" and r.tol == check.FLOAT64_TOLS["tap"] for r in taps)
    assert all(r.tol == check.FLOAT64_TOLS["grad"] for r in rows if r.name.startswith("grad/"))
    assert not any(r.note.startswith("max-pool rule") for r in rows)
    assert not jax.config.jax_enable_x64 and jnp.zeros(1).dtype == jnp.float32
    with pytest.raises(ValueError, match="precision"):
        check.run_check(cfg, batch, precision="float16")


def _bump(t, j, key: str, index: tuple, side: str, delta: float = 1e-4) -> None:
    """Adds delta to entry `index` (torch layout) of parameter `key` in one twin."""
    import torch
    from flax import nnx

    from parity import naming

    if side == "torch":
        with torch.no_grad():
            dict(t.named_parameters())[key][index] += delta
        return
    e = naming.key_table(t)[key]
    owner = j
    for p in e.path[:-1]:
        owner = owner[p] if isinstance(p, int) else getattr(owner, p)
    var = getattr(owner, e.path[-1])
    assert isinstance(var, nnx.Param)
    jindex = index[::-1] if e.transform == "transpose" else index   # kernel (in, out)
    var[...] = var[...].at[jindex].add(delta)


@pytest.mark.parametrize("precision", ["float64", "float32"])
@pytest.mark.parametrize("key,index,side,tap", [
    ("lane_embed.first_conv.fc1.weight", (5, 0), "jax", "frame0/lane_embed"),
    ("blocks.1.mlp.fc2.weight", (3, 7), "torch", "frame0/blocks.1"),
])
def test_single_weight_perturbation_fails_and_is_named(tiny, precision, key, index, side, tap):
    """1e-4 on one weight of one twin (a lane-encoder weight, behind the max-pools, and one
    elsewhere): the check fails in both precisions, its first failing row is that module's
    tap, the parameter's step row fails, and in float32 the max-pool rule does not hide it
    (the float64 twins' lane-encoder gradients disagree: grad64 rows fail)."""
    cfg, batch = tiny
    rows = check.run_check(cfg, batch, precision=precision,
                           perturb=lambda t, j: _bump(t, j, key, index, side))
    bad = check.first_failure(rows)
    assert bad is not None and bad.name == tap, check.format_table(rows[:40])
    by = {r.name: r for r in rows}
    assert by["frame0/hist_embed"].ok and not by[f"step/{key}"].ok
    if precision == "float32" and key.startswith("lane_embed."):
        assert any(not r.ok for n, r in by.items() if n.startswith("grad64/lane_embed."))
    if precision == "float64":   # every gradient row behind it moves by far more than 1e-9
        assert not by[f"grad/{key}"].ok


def test_float32_check_applies_the_max_pool_rule(tiny):
    """float32: the lane encoder's gradients are judged against float64 (each twin's error
    within MAX_POOL_BUDGET, plus a grad64 row: the float64 twins against each other), every
    other gradient twin against twin at 1e-4."""
    cfg, batch = tiny
    rows = check.run_check(cfg, batch, precision="float32")
    assert check.first_failure(rows) is None, check.format_table(rows)
    grads = [r for r in rows if r.name.startswith("grad/")]
    lane = [r for r in grads if r.name.startswith("grad/lane_embed.")]
    assert len(lane) == 12 and all(r.note.startswith("max-pool rule") for r in lane)
    assert all(r.tol == check.MAX_POOL_BUDGET and set(r.parts) == {"pmtorch", "pmjax", "twins"}
               for r in lane)
    others = [r for r in grads if r not in lane]
    assert others and all(r.tol == check.DEFAULT_TOLS["grad"] and not r.parts for r in others)
    g64 = [r for r in rows if r.name.startswith("grad64/")]
    assert [r.name[7:] for r in g64] == [r.name[5:] for r in lane]
    assert all(r.tol == check.FLOAT64_TOLS["grad"] and r.max_rel < 1e-12 for r in g64)
    assert check.behind_max_pool("lane_embed.second_conv.fc2.bias")
    assert not check.behind_max_pool("hist_embed.embed.weight")


def test_max_pool_rule_passes_a_flip_and_catches_a_difference():
    """The rule on arrays: a float32 twin whose max-pool picked another point (an error of
    1e-3 of the norm, as the near-tie flips of docs/parity/README.md) fails twin against twin
    at 1e-4 but passes against float64; float64 twins that differ fail grad64."""
    rng = np.random.default_rng(0)
    ref = rng.normal(size=(64, 3))
    flip = np.zeros_like(ref)
    flip[7, 1] = 1e-3 * np.linalg.norm(ref)
    reference = {"torch": {"k": ref}, "jax": {"k": ref + 1e-15}, "floor": 0.0}
    tol_for = lambda n, kind, tols, defaults=check.DEFAULT_TOLS: check._tol_for(
        n, kind, tols, defaults)
    r, r64 = train_parts._max_pool_rows("k", ref + flip, ref, reference, {}, check.compare,
                                        tol_for)
    assert not check.compare("k", ref + flip, ref, 1e-4, metric="norm").ok
    assert r.ok and r64.ok and abs(r.parts["twins"] - 1e-3) < 1e-6 and r.parts["pmjax"] == 0
    reference["jax"]["k"] = ref + flip * 1e-3          # the float64 twins 1e-6 apart
    r, r64 = train_parts._max_pool_rows("k", ref + flip, ref, reference, {}, check.compare,
                                        tol_for)
    assert r.ok and not r64.ok
    r, _ = train_parts._max_pool_rows("k", ref + 20 * flip, ref, reference, {}, check.compare,
                                      tol_for)
    assert not r.ok                                    # 2e-2 against float64: over the budget


# A Pangu-layout HF checkpoint at the CI width (hidden 64, 4 query and 2 key-value heads of 16,
# intermediate 128; 26 layers as openPangu-Embedded-1B): the real file layout, narrow arrays.
NARROW_PANGU = hf.SourceSpec("pangu", "PanguEmbeddedForCausalLM", 64, 26, 4, 2, 128, True, 1e-5)


def write_pangu_checkpoint(root: Path, spec: hf.SourceSpec, layers=(24, 25), std: float = 0.02,
                           seed: int = 0) -> Path:
    """config.json, one bf16 safetensors shard per layer (std `std` matrices and biases, unit
    norms, each attention's `rotary_emb.inv_freq` in float32) and model.safetensors.index.json."""
    import torch
    from safetensors.torch import save_file

    H, I, hd = spec.hidden_size, spec.intermediate_size, spec.hidden_size // spec.num_heads
    kv = spec.num_kv_heads * hd
    shapes = {"self_attn.q_proj.weight": (H, H), "self_attn.q_proj.bias": (H,),
              "self_attn.k_proj.weight": (kv, H), "self_attn.k_proj.bias": (kv,),
              "self_attn.v_proj.weight": (kv, H), "self_attn.v_proj.bias": (kv,),
              "self_attn.o_proj.weight": (H, H), "self_attn.o_proj.bias": (H,),
              "mlp.gate_proj.weight": (I, H), "mlp.up_proj.weight": (I, H),
              "mlp.down_proj.weight": (H, I)}
    g = torch.Generator().manual_seed(seed)
    root.mkdir(parents=True, exist_ok=True)
    weight_map = {}
    for n, i in enumerate(layers):
        t = {f"model.layers.{i}.{k}": (torch.randn(s, generator=g) * std).to(torch.bfloat16)
             for k, s in shapes.items()}
        for k in ("input_layernorm.weight", "post_attention_layernorm.weight"):
            t[f"model.layers.{i}.{k}"] = torch.ones(H, dtype=torch.bfloat16)
        t[f"model.layers.{i}.self_attn.rotary_emb.inv_freq"] = 1.0 / (
            4e6 ** (torch.arange(0, hd, 2).float() / hd))
        name = f"model-{n + 1:05d}-of-{len(layers):05d}.safetensors"
        save_file(t, str(root / name))
        weight_map.update({k: name for k in t})
    (root / "model.safetensors.index.json").write_text(
        json.dumps({"metadata": {"total_size": 0}, "weight_map": weight_map}))
    (root / "config.json").write_text(json.dumps({
        "architectures": [spec.architecture], "model_type": "PanguEmbedded",
        "hidden_size": H, "intermediate_size": I, "num_hidden_layers": spec.num_layers,
        "num_attention_heads": spec.num_heads, "num_key_value_heads": spec.num_kv_heads,
        "hidden_act": "silu", "rms_norm_eps": spec.rms_eps, "rope_theta": 4000000.0,
        "bias": spec.bias, "torch_dtype": "bfloat16"}))
    return root


@pytest.fixture(scope="module")
def narrow_pangu(tmp_path_factory):
    root = tmp_path_factory.mktemp("pangu_narrow")
    hf_dir = write_pangu_checkpoint(root / "hf", NARROW_PANGU)
    return hf.convert_hf(hf_dir, [25], root / "pangu_layers_25.safetensors", NARROW_PANGU)


# Seed 15 (model and batch) of pangumotion at the CI width with that checkpoint: a near-tie in a
# lane max-pool that pmtorch's float32 resolves the other way than pmjax's and float64 (found by
# scanning seeds 0-22: flips at seeds 15 and 18, docs/parity/README.md).
FLIP_SEED = 15


def test_pangu_checkpoint_with_a_near_tie_flip(narrow_pangu):
    """The user case at the CI width: a frozen layer from a Pangu-layout checkpoint (two bf16
    shards, index, inv_freq, std 0.02), `--set llm.weights=FILE`. float64: every row within
    1e-9 (at rounding). float32: the twins' lane-encoder gradients differ by more than the
    float32 gradient tolerance (1e-4 of the norm), so twin against twin fails, and the
    max-pool rule passes (each twin within MAX_POOL_BUDGET of float64, the float64 twins equal
    to rounding)."""
    # the padded LLM grid: pangumotion's tree at the CI width is then tiny's, whose compiles the
    # other checks of this module share (the packed block is checked by test_every_preset_passes)
    kw = dict(overrides=[f"llm.weights={narrow_pangu}", "llm.pack_tokens=false"], seed=FLIP_SEED)
    s, rows = sweep.check_one("pangumotion", "torch2jax", "ci", precision="float64", **kw)
    assert s.ok and s.precision == "float64", check.format_table(rows)
    assert max(s.worst.values()) < 1e-12, s.worst
    s, rows = sweep.check_one("pangumotion", "torch2jax", "ci", precision="float32", **kw)
    assert s.ok, check.format_table([r for r in rows if not r.ok])
    lane = [r for r in rows if r.parts]
    assert len(lane) == 12
    twin = max(lane, key=lambda r: r.parts["twins"])
    assert twin.parts["twins"] > check.DEFAULT_TOLS["grad"], twin   # twin vs twin would fail
    assert max(twin.parts["pmtorch"], twin.parts["pmjax"]) > check.DEFAULT_TOLS["grad"]
    assert s.worst["grad64"] < 1e-12


@pytest.mark.heavy
def test_full_width_pangu_checkpoint_twin_flip(tmp_path):
    """Full width, the user's checkpoint shape (layers 24 and 25 of openPangu-Embedded-1B's
    layout, bf16, std 0.02), converted with `parity convert pangu --layers 25`: in float32 the
    twins' lane-encoder gradients differ by more than 1e-4 of the norm (a near-tie flip in one
    twin; measured 2.8e-4 on the AMD EPYC), the max-pool rule passes; float64 passes."""
    hf_dir = write_pangu_checkpoint(tmp_path / "hf", hf.PANGU)
    out = tmp_path / "pangu_layers_25.safetensors"
    assert main(["convert", "pangu", "--hf", str(hf_dir), "--layers", "25", "--out", str(out)]) == 0
    for precision in ("float32", "float64"):
        s, rows = sweep.check_one("pangumotion", "torch2jax", "full", precision=precision,
                                  overrides=[f"llm.weights={out}"])
        assert s.ok, check.format_table([r for r in rows if not r.ok])
        if precision == "float32":
            assert max(r.parts["twins"] for r in rows if r.parts) > check.DEFAULT_TOLS["grad"]
