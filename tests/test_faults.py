"""Fault injection: bad inputs and damaged files give one-line errors (exit 2, the file, key or
value named, no traceback), non-finite weights files are refused, and an output folder belongs
to one run. (Damaged and non-finite checkpoints on resume: tests/test_resume_faults.py.)"""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pmcore.config import ConfigError, load_config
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
