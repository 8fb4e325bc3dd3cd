"""Fault injection: bad inputs and damaged files give one-line errors (exit 2, the file, key or
value named, no traceback), non-finite values never become weights, checkpoints or a "best",
damaged checkpoints are skipped on --resume with the log cut back to the restored step, and an
output folder belongs to one run. Small on purpose: one tiny pmtorch run (two steps) is shared;
the pmjax checkpoints come from one narrow model that is never compiled for training; the
pmjax CLI runs that compile a train step are `heavy`."""

import json
import os
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from pmcore.config import ConfigError, load_config
from pmcore.errors import NonFiniteError
from pmcore.llm_weights import (FORMAT, LLMWeightsError, load_llm_weights, random_llm_weights,
                                save_llm_weights)
from pmcore.rundir import LOCK_NAME, RunLock, claim_run_dir, truncate_log

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
TORCH_FAST = ["--set", "train.epochs=1", "--set", "data.batch_size=2", "--set",
              "eval.plot_scenes=0", "--set", "train.ckpt_every_steps=1", "--set",
              "train.log_every=1", "--quiet", "--threads", "1"]
# a narrow pmjax model: built quickly, never compiled for training here
JAX_NARROW = ["llm.kind=none", "model.embed_dim=8", "model.num_heads=1", "model.agent_dims=[8]",
              "model.agent_depths=[1]", "model.agent_heads=[1]", "model.agent_kernels=[3]",
              "model.encoder_depth=1", "model.interaction_blocks=1"]


def _one_line_error(err: str, *names: str) -> str:
    """The stderr of a failed command: no traceback, one `error:` line naming `names`."""
    assert "Traceback" not in err, err
    lines = [line for line in err.splitlines() if ": error: " in line]
    assert len(lines) == 1, err
    for name in names:
        assert str(name) in lines[0], (name, lines[0])
    return lines[0]


def _pmjax(argv):
    from pmjax.cli import main
    return main(argv)


def _pmtorch(argv):
    from pmtorch.cli import main
    return main(argv)


# ----------------------------------------------------------------------------- errors
@pytest.mark.parametrize("override,named", [
    ("train.lr=abc", "--set train.lr=abc"), ("train.lr=-1", "--set train.lr=-1"),
    ("train.lr=nan", "finite"), ("model.dropout=1.5", "model.dropout"),
    ("data.batch_size=0", "data.batch_size"), ("train.epochs=0", "train.epochs")])
@pytest.mark.parametrize("twin", ["pmjax", "pmtorch"])
def test_bad_config_values_name_the_override(twin, override, named, tmp_path, capsys):
    run = _pmjax if twin == "pmjax" else _pmtorch
    assert run(["train", "--config", "tiny", "--set", override, "--synthetic", "2",
                "--out", str(tmp_path / "run")]) == 2
    line = _one_line_error(capsys.readouterr().err, named, f"--set {override}")
    assert "tiny.toml" not in line           # the override, not the preset file
    assert not (tmp_path / "run").exists()   # refused before anything was written


def test_config_error_in_a_preset_file_names_the_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[train]\nlr = -0.5\n")
    with pytest.raises(ConfigError, match=r"bad\.toml.*train\.lr must be > 0"):
        load_config(bad)


@pytest.mark.parametrize("twin", ["pmjax", "pmtorch"])
def test_synthetic_zero_is_a_usage_error(twin, tmp_path, capsys):
    run = _pmjax if twin == "pmjax" else _pmtorch
    with pytest.raises(SystemExit) as e:
        run(["train", "--config", "tiny", "--synthetic", "0", "--out", str(tmp_path)])
    assert e.value.code == 2
    _one_line_error(capsys.readouterr().err, "--synthetic", ">= 1")


@pytest.mark.parametrize("twin", ["pmjax", "pmtorch"])
def test_data_folder_errors(twin, tmp_path, capsys):
    """The same refusals in both twins; a raw folder without a val split is refused before
    anything is preprocessed (training scenes are never used as validation)."""
    empty, raw = tmp_path / "empty", tmp_path / "raw"
    empty.mkdir()
    from pmcore.synthetic import write_synthetic
    write_synthetic(raw, 1, seed=0, split="train")
    run = _pmjax if twin == "pmjax" else _pmtorch
    cases = [(tmp_path / "missing", "no such directory"),
             (empty, "no index.json and no scenario_*.parquet"),
             (raw, "no val scenes (1 train)")]
    for folder, what in cases:
        assert run(["train", "--config", "tiny", "--data", str(folder),
                    "--out", str(tmp_path / "out")]) == 2
        line = _one_line_error(capsys.readouterr().err, f"--data {folder}", what)
        if folder == raw:
            assert "<raw>/val/<scenario_id>/" in line and "never on training scenes" in line
    assert not (tmp_path / "out").exists()


def test_pmjax_eval_without_checkpoint_writes_nothing(tmp_path, capsys):
    run = tmp_path / "run"
    assert _pmjax(["eval", "--config", "tiny", "--synthetic", "64", "--out", str(run)]) == 2
    _one_line_error(capsys.readouterr().err, f"no pmjax checkpoint in {run / 'checkpoints'}")
    assert not run.exists()   # no synthetic scenes were written first


def test_llm_weights_files_that_are_not_weights(tmp_path):
    from safetensors.numpy import save_file

    cfg = load_config("tiny").llm
    pickle_like = tmp_path / "pytorch_model.bin"
    pickle_like.write_bytes(b"\x80\x04\x95" + os.urandom(200))
    noise = tmp_path / "noise.safetensors"
    noise.write_bytes(os.urandom(300))
    plain = tmp_path / "model.safetensors"
    save_file({"a": np.zeros(3, np.float32)}, str(plain))
    good = save_llm_weights(tmp_path / "good.safetensors", random_llm_weights(cfg), cfg,
                            kind="pangu", source_layers=cfg.layers)
    truncated = tmp_path / "truncated.safetensors"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    cases = [(pickle_like, "a Python pickle"), (noise, "not a safetensors file"),
             (plain, f"without the '{FORMAT}' metadata"), (tmp_path, "is a directory"),
             (tmp_path / "absent.safetensors", "does not exist"),
             (truncated, "damaged")]
    for path, what in cases:
        with pytest.raises(LLMWeightsError) as e:
            load_llm_weights(path, cfg)
        text = str(e.value)
        assert str(path) in text and what in text, text
        assert "parity convert" in text or "convert it again" in text, text
    assert set(load_llm_weights(good, cfg)) == set(random_llm_weights(cfg))


def test_nonfinite_llm_weights_are_refused(tmp_path):
    from safetensors.numpy import save_file

    cfg = load_config("tiny").llm
    t = random_llm_weights(cfg)
    with pytest.raises(LLMWeightsError, match="not finite"):   # never written ...
        save_llm_weights(tmp_path / "w.safetensors", {**t, "layers.0.mlp.up_proj.weight":
                         np.full_like(t["layers.0.mlp.up_proj.weight"], np.nan)}, cfg,
                         kind="pangu", source_layers=cfg.layers)
    good = save_llm_weights(tmp_path / "w.safetensors", t, cfg, kind="pangu",
                            source_layers=cfg.layers)
    from safetensors import safe_open
    with safe_open(str(good), framework="numpy") as f:
        meta = f.metadata()
    t["layers.0.self_attn.k_proj.bias"] = t["layers.0.self_attn.k_proj.bias"].copy()
    t["layers.0.self_attn.k_proj.bias"][3] = np.inf
    bad = tmp_path / "bad.safetensors"
    save_file(t, str(bad), metadata=meta)                      # ... nor loaded
    with pytest.raises(LLMWeightsError) as e:
        load_llm_weights(bad, cfg)
    assert str(bad) in str(e.value) and "layers.0.self_attn.k_proj.bias" in str(e.value)
    assert "1 infinite" in str(e.value)


def test_llm_weights_error_through_the_cli(tmp_path, capsys):
    weights = tmp_path / "w.safetensors"
    weights.write_bytes(os.urandom(64))
    assert _pmtorch(["train", "--config", "tiny", "--set", f"llm.weights={weights}",
                     "--set", "llm.allow_random=false", "--synthetic", "1",
                     "--out", str(tmp_path / "run"), "--quiet"]) == 2
    _one_line_error(capsys.readouterr().err, str(weights), "not a safetensors file")


def test_parity_convert_truncated_safetensors(tmp_path, capsys):
    import torch
    from safetensors.torch import save_file

    from parity.cli import main
    from parity.hf import PANGU

    hf = tmp_path / "hf"
    hf.mkdir()
    config = {"architectures": ["PanguEmbeddedForCausalLM"], "model_type": "PanguEmbedded",
              "hidden_size": 1536, "intermediate_size": 6144, "num_hidden_layers": 26,
              "num_attention_heads": 12, "num_key_value_heads": 6, "hidden_act": "silu",
              "rms_norm_eps": 1e-05, "bias": True}
    (hf / "config.json").write_text(json.dumps(config))
    st = hf / "model.safetensors"
    save_file({"model.layers.25.input_layernorm.weight": torch.ones(1536)}, str(st))
    st.write_bytes(st.read_bytes()[:-100])
    assert PANGU is not None
    assert main(["convert", "pangu", "--hf", str(hf), "--layers", "25",
                 "--out", str(tmp_path / "w.safetensors")]) == 2
    _one_line_error(capsys.readouterr().err, str(st), "truncated or damaged")
    assert not (tmp_path / "w.safetensors").exists()


def test_preprocess_unwritable_out_and_bad_map(tmp_path, capsys):
    from pmcore.cli import main
    from pmcore.synthetic import write_synthetic

    write_synthetic(tmp_path / "raw", 1, seed=0, split="train")
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    assert main(["preprocess", "--raw", str(tmp_path / "raw"), "--out", str(blocker / "out"),
                 "--quiet"]) == 2
    _one_line_error(capsys.readouterr().err, f"cannot write to {blocker / 'out'}")
    if os.geteuid() != 0:   # root writes into read-only folders
        ro = tmp_path / "ro"
        ro.mkdir(mode=0o555)
        assert main(["preprocess", "--raw", str(tmp_path / "raw"), "--out", str(ro),
                     "--quiet"]) == 2
        _one_line_error(capsys.readouterr().err, f"cannot write to {ro}")
    (map_json,) = (tmp_path / "raw").glob("**/log_map_archive_*.json")
    map_json.write_text(json.dumps({"lanes": []}))
    assert main(["preprocess", "--raw", str(tmp_path / "raw"), "--out", str(tmp_path / "p"),
                 "--quiet"]) == 2
    out = capsys.readouterr()
    assert f"map file {map_json} is not an AV2 log map archive" in out.out
    assert "'drivable_areas'" in out.out and "KeyError" not in out.out
    _one_line_error(out.err, "every one of the 1 scenarios failed")


def test_debug_flag_and_env_show_the_traceback(tmp_path, monkeypatch):
    argv = ["train", "--config", "tiny", "--set", "train.lr=-1", "--synthetic", "2",
            "--out", str(tmp_path)]
    with pytest.raises(ConfigError, match="--set train.lr=-1"):
        _pmtorch(argv + ["--debug"])
    monkeypatch.setenv("PM_DEBUG", "1")
    with pytest.raises(ConfigError):
        _pmtorch(argv)


def test_console_script_exit_status_and_stderr(tmp_path):
    """The installed `pmjax` script: exit status 2, one line on stderr, no traceback."""
    env = {k: v for k, v in os.environ.items() if k != "PM_DEBUG"}
    r = subprocess.run([str(BIN / "pmjax"), "train", "--config", "tiny", "--set",
                        "train.lr=abc", "--synthetic", "2", "--out", str(tmp_path / "r")],
                       capture_output=True, text=True, env=env, timeout=120, cwd=ROOT)
    assert r.returncode == 2
    line = _one_line_error(r.stderr, "--set train.lr=abc", "train.lr must be a float")
    assert line.startswith("pmjax train: error: ")


# ----------------------------------------------------------------------------- run folders
def test_lock_refuses_a_second_run_with_the_holders_pid(tmp_path, capsys):
    out = tmp_path / "run"
    with RunLock(out, "test"):
        assert (out / LOCK_NAME).read_text().split()[0] == str(os.getpid())
        for run in (_pmjax, _pmtorch):
            assert run(["train", "--config", "tiny", "--synthetic", "2", "--out", str(out)]) == 2
            _one_line_error(capsys.readouterr().err, f"in use by pid {os.getpid()}", LOCK_NAME)
    assert not (out / LOCK_NAME).exists()   # released


def test_stale_lock_of_a_dead_pid_is_taken_over(tmp_path, capsys):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    out = tmp_path / "run"
    out.mkdir()
    (out / LOCK_NAME).write_text(f"{dead.pid} somehost pmtorch train\n")
    with RunLock(out, "pmjax train"):
        assert (out / LOCK_NAME).read_text().split()[0] == str(os.getpid())
    err = capsys.readouterr().err
    assert f"stale lock of pid {dead.pid}" in err and "warning" in err


@pytest.mark.parametrize("twin", ["pmjax", "pmtorch"])
def test_existing_run_needs_resume_or_overwrite(twin, tmp_path, capsys):
    log = "log.jsonl"
    out = tmp_path / "run"
    out.mkdir()
    (out / log).write_text('{"step": 1, "loss": 1.0}\n')
    run = _pmjax if twin == "pmjax" else _pmtorch
    assert run(["train", "--config", "tiny", "--synthetic", "2", "--out", str(out)]) == 2
    _one_line_error(capsys.readouterr().err, str(out), "--resume", "--overwrite")
    assert (out / log).read_text() == '{"step": 1, "loss": 1.0}\n'   # untouched


def test_overwrite_removes_run_outputs_and_keeps_data(tmp_path, capsys):
    out = tmp_path / "run"
    (out / "checkpoints").mkdir(parents=True)
    (out / "checkpoints" / "last.json").write_text("{}")
    (out / "data").mkdir()
    (out / "data" / "index.json").write_text("{}")
    (out / "log.jsonl").write_text("{}\n")
    with pytest.raises(Exception, match="--overwrite"):
        claim_run_dir(out, ("checkpoints", "log.jsonl"), False, False, ("checkpoints",
                      "log.jsonl"), "t")
    assert claim_run_dir(out, ("checkpoints", "log.jsonl"), False, True,
                         ("checkpoints", "log.jsonl"), "t")
    assert not (out / "checkpoints").exists() and not (out / "log.jsonl").exists()
    assert (out / "data" / "index.json").exists()
    assert "--overwrite" in capsys.readouterr().err


def test_truncate_log_drops_later_and_cut_rows(tmp_path):
    log = tmp_path / "m.jsonl"
    log.write_text('{"step": 1}\n{"step": 2}\n{"step": 2, "minADE6": 3}\n{"step": 3}\n{"ste')
    assert truncate_log(log, 2) == 2
    assert [json.loads(x)["step"] for x in log.read_text().splitlines()] == [1, 2, 2]
    assert truncate_log(log, 2) == 0


# ----------------------------------------------------------------------------- pmtorch run
@pytest.fixture(scope="module")
def torch_run(tmp_path_factory):
    """A finished two-step pmtorch run (a checkpoint after each step; best after the eval)."""
    out = tmp_path_factory.mktemp("torch") / "run"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert _pmtorch(["train", "--config", "tiny", "--synthetic", "4", "--out", str(out),
                         *TORCH_FAST]) == 0
    return out


def _steps(log: Path) -> list:
    """(step, is an evaluation row) per log row (train rows carry "loss")."""
    return [(r["step"], "loss" not in r) for r in map(json.loads, log.read_text().splitlines())]


def test_torch_resume_skips_damaged_checkpoints_and_logs_no_step_twice(torch_run, tmp_path,
                                                                     capsys):
    run = tmp_path / "run"
    shutil.copytree(torch_run, run)
    ck = run / "checkpoints"
    assert json.loads((ck / "prev.json").read_text())["step"] == 1
    assert json.loads((ck / "last.json").read_text())["step"] == 2
    before = _steps(run / "log.jsonl")
    assert before == [(1, False), (2, False), (2, True)]
    best_before = (ck / "step00000002.safetensors").read_bytes()
    # a truncated last.safetensors, a truncated best sidecar, and a step logged after the
    # last checkpoint by a run that was killed
    data = (ck / "last.safetensors").read_bytes()
    (ck / "last.safetensors").write_bytes(data[: len(data) // 2])
    (ck / "step00000002.json").write_text('{"format": "pmtorch-ck')
    with open(run / "log.jsonl", "a") as f:
        f.write('{"step": 3, "loss": 1.0}\n')
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert _pmtorch(["train", "--config", "tiny", "--synthetic", "4", "--out", str(run),
                         "--resume", *TORCH_FAST]) == 0
    err = capsys.readouterr().err
    warn = [line for line in err.splitlines() if "warning" in line]
    # the damaged sidecar has no readable step, so it is tried after every intact checkpoint
    assert len(warn) == 1 and "last.safetensors" in warn[0] and "trying" in warn[0], err
    assert warn[0].endswith(str(ck / "prev"))
    assert "Traceback" not in err
    # resumed from prev (step 1): step 2 trained again, logged once, evaluated once
    assert _steps(run / "log.jsonl") == before
    best = json.loads((ck / "best.json").read_text())
    assert [e["name"] for e in best] == ["step00000002"]
    assert json.loads((ck / "last.json").read_text())["step"] == 2
    assert json.loads((ck / "step00000002.json").read_text())["step"] == 2   # written again
    # resumed exactly: step 2 trained again gives the straight run's weights, bit for bit
    assert (ck / "step00000002.safetensors").read_bytes() == best_before


def test_torch_restore_refuses_nonfinite_and_falls_back(torch_run, tmp_path):
    import torch
    from safetensors.torch import load_file, save_file

    from pmtorch.checkpoint import (CheckpointError, resume_candidates, restore_checkpoint,
                                    restore_newest)
    from pmtorch.model import build_model

    ck = tmp_path / "ck"
    shutil.copytree(torch_run / "checkpoints", ck)
    cfg = load_config("tiny")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = build_model(cfg, seed=cfg.train.seed)
    t = load_file(str(ck / "prev.safetensors"))
    key = next(k for k in t if k.startswith("model/") and t[k].is_floating_point())
    t[key][..., 0] = float("nan")
    save_file(t, str(ck / "prev.safetensors"))
    side = json.loads((ck / "prev.json").read_text())
    side.pop("safetensors_sha256")          # as if written by a save of NaN weights
    (ck / "prev.json").write_text(json.dumps(side))
    with pytest.raises(CheckpointError) as e:
        restore_checkpoint(ck / "prev", model)
    assert "prev.safetensors" in str(e.value) and key in str(e.value)
    assert "not finite" in str(e.value)
    (ck / "last.json").unlink()              # a deleted sidecar
    order = resume_candidates(ck)
    assert [p.name for p in order][:2] == ["step00000002", "prev"]
    seen = []
    used, side = restore_newest(order, model, warn=seen.append)
    assert used.name == "step00000002" and side["step"] == 2 and seen == []
    with pytest.raises(CheckpointError, match="not finite"):
        restore_newest([ck / "prev"], model, warn=seen.append)
    assert len(seen) == 1 and "prev.safetensors" in seen[0]
    assert torch.isfinite(next(model.parameters())).all()


def test_torch_nonfinite_loss_stops_before_any_checkpoint(torch_run, tmp_path):
    import torch

    from pmcore.batching import BatchLoader
    from pmcore.dataset import SceneDataset
    from pmtorch.model import build_model
    from pmtorch.train import fit

    cfg = load_config("tiny", ["data.batch_size=2", "train.epochs=1"])
    ds = SceneDataset(torch_run / "data" / "processed", cfg.data, split="train")
    loader = BatchLoader(ds, cfg, batch_size=2, seed=0, shuffle=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = build_model(cfg, seed=0)
    with torch.no_grad():
        model.decoder.loc.fc3.bias.fill_(float("nan"))
    ids = [str(s) for s in next(iter(loader.epoch(0)))["scenario_id"]]
    with pytest.raises(NonFiniteError) as e:
        fit(model, cfg, loader, loader, tmp_path / "out", progress=False, echo=lambda *a: None)
    text = str(e.value)
    assert text.startswith("train step 1: non-finite loss nan") and str(ids) in text
    ck = tmp_path / "out" / "checkpoints"
    assert not list(ck.glob("*.safetensors")) and not (ck / "best.json").exists()
    assert not (tmp_path / "out" / "log.jsonl").exists()


# ----------------------------------------------------------------------------- pmjax checkpoints
@pytest.fixture(scope="module")
def jax_ckpt(tmp_path_factory):
    """A narrow pmjax Trainer and a Checkpointer holding steps 1 and 2 (step counts set by
    hand: no train step is compiled)."""
    import jax.numpy as jnp
    from flax import nnx

    from pmjax.checkpoint import Checkpointer
    from pmjax.model import build_model
    from pmjax.train import Trainer

    cfg = load_config("tiny", JAX_NARROW)
    trainer = Trainer(build_model(cfg, seed=0), cfg, 2)
    d = tmp_path_factory.mktemp("jaxck") / "checkpoints"
    ck = Checkpointer(d, keep_best=2)

    def set_step(n):
        model, opt = nnx.merge(trainer.graphdef, trainer.state)
        opt.step.set_value(jnp.asarray(n, opt.step.get_value().dtype))
        trainer.graphdef, trainer.state = nnx.split((model, opt))

    for n in (1, 2):
        set_step(n)
        ck.save(trainer, epoch=0, batch_in_epoch=n)
    ck.close()
    return cfg, trainer, d


def _copy_ck(src: Path, dst: Path):
    from pmjax.checkpoint import Checkpointer
    shutil.copytree(src, dst)
    return Checkpointer(dst)


def test_jax_resume_falls_back_past_damaged_steps(jax_ckpt, tmp_path):
    cfg, trainer, d = jax_ckpt
    for damage in ("truncate", "meta"):
        ck = _copy_ck(d, tmp_path / damage)
        step2 = ck.directory / "last" / "2"
        if damage == "truncate":
            f = max((p for p in (step2 / "state").rglob("*") if p.is_file()),
                    key=lambda p: p.stat().st_size)
            f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
            named = f.relative_to(step2).as_posix()
        else:
            shutil.rmtree(step2 / "meta")
            named = "meta/"
        seen = []
        meta = ck.restore_newest(trainer, warn=seen.append)
        assert meta["step"] == 1 and meta["batch_in_epoch"] == 1
        assert meta["restored_from"] == str(ck.directory / "last" / "1")
        assert len(seen) == 1 and str(step2) in seen[0] and named in seen[0], seen
        assert trainer.step_count == 1
        ck.close()


def test_jax_restore_refuses_nonfinite_state(jax_ckpt, tmp_path):
    import jax.numpy as jnp
    from flax import nnx

    from pmjax.checkpoint import CheckpointError, Checkpointer
    from pmjax.train import Trainer

    cfg, trainer, _ = jax_ckpt
    model, opt = nnx.merge(trainer.graphdef, trainer.state)
    bad = Trainer(model, cfg, 2)
    m, o = nnx.merge(bad.graphdef, bad.state)
    m.decoder.pi.fc3.bias.set_value(jnp.full_like(m.decoder.pi.fc3.bias.get_value(), jnp.nan))
    bad.graphdef, bad.state = nnx.split((m, o))
    ck = Checkpointer(tmp_path / "ck")
    ck.save(bad, 0, 0)
    with pytest.raises(CheckpointError) as e:
        ck.restore(trainer)
    assert "not finite" in str(e.value) and "fc3" in str(e.value) and "bias" in str(e.value)
    ck.close()


def test_jax_checkpoint_of_another_config_names_the_keys(jax_ckpt, tmp_path):
    from pmjax.checkpoint import CheckpointError
    from pmjax.model import build_model
    from pmjax.train import Trainer

    cfg, _, d = jax_ckpt
    other_cfg = load_config("tiny", JAX_NARROW + ["model.embed_dim=4", "model.agent_dims=[4]"])
    other = Trainer(build_model(other_cfg, seed=0), other_cfg, 2)
    ck = _copy_ck(d, tmp_path / "ck")
    seen = []
    with pytest.raises(CheckpointError) as e:
        ck.restore_newest(other, warn=seen.append)
    text = str(e.value)
    assert "model.embed_dim (checkpoint 8, this run 4)" in text and "--config" in text
    assert "strict" not in text
    assert seen == []        # another model's checkpoint: no fallback to an older step
    ck.close()


def test_jax_nonfinite_step_names_step_and_scenarios():
    from pmjax.train import check_finite_eval, check_finite_step

    batch = {"scenario_id": np.array(["s-a", "s-b"])}
    check_finite_step(3, {"loss": np.float32(1.5), "grad_norm": np.float32(2.0)}, batch)
    with pytest.raises(NonFiniteError) as e:
        check_finite_step(7, {"loss": np.float32(np.nan), "grad_norm": np.float32(1.0)}, batch)
    assert str(e.value).startswith("train step 7: non-finite loss nan")
    assert "['s-a', 's-b']" in str(e.value) and "grad_norm" not in str(e.value)
    with pytest.raises(NonFiniteError, match="minADE6"):
        check_finite_eval(8, {"minADE6": float("nan"), "MR6": 0.0})


# ----------------------------------------------------------------------------- pmjax CLI (heavy)
@pytest.mark.heavy
def test_jax_cli_resume_after_damage_and_kill(tmp_path, capsys):
    """pmjax train (compiles the tiny train step): a truncated file in the newest checkpoint and
    a step logged after it; --resume restores the step before and logs no step twice."""
    from pmjax.checkpoint import Checkpointer

    out = tmp_path / "run"
    argv = ["train", "--config", "tiny", "--synthetic", "4", "--out", str(out),
            "--quiet", "--set", "train.epochs=1", "--set", "data.batch_size=2",
            "--set", "train.ckpt_every_steps=1", "--set", "train.log_every=1",
            "--set", "eval.plot_scenes=0"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert _pmjax(argv) == 0
        log = out / "log.jsonl"
        before = _steps(log)
        assert before == [(1, False), (2, False), (2, True)]
        ck = Checkpointer(out / "checkpoints")
        assert ck.latest_step() == 2
        ck.close()
        for p in (out / "checkpoints" / "best").iterdir():
            shutil.rmtree(p)
        f = max((p for p in (out / "checkpoints" / "last" / "2").rglob("*") if p.is_file()),
                key=lambda p: p.stat().st_size)
        f.write_bytes(f.read_bytes()[:10])
        with open(log, "a") as fh:
            fh.write('{"step": 3, "loss": 1.0}\n')
        assert _pmjax(argv) == 2                               # a run is there
        assert "--resume" in capsys.readouterr().err
        assert _pmjax(argv + ["--resume"]) == 0
    err = capsys.readouterr().err
    assert "Traceback" not in err and str(out / "checkpoints" / "last" / "2") in err
    assert _steps(log) == before
