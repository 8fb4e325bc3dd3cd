"""Fault injection on resume: damaged checkpoints are skipped on --resume with the log cut back
to the restored step, non-finite values never become weights, checkpoints or a "best", and a
checkpoint of another config names the keys. Small on purpose: one tiny pmtorch run (two steps)
is shared; the pmjax checkpoints come from one narrow model that is never compiled for training;
the pmjax CLI run that compiles a train step is `heavy`. (Bad inputs and run folders:
tests/test_faults.py.)"""

import json
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest

from pmcore.config import load_config
from pmcore.errors import NonFiniteError
from test_faults import JAX_NARROW, TORCH_FAST, _pmjax, _pmtorch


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
    """The check run_epochs makes on the host values of pmjax's train step (NumPy scalars)."""
    from pmcore.errors import check_finite_step
    from pmjax.train import check_finite_eval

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
