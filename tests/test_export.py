"""`pmtorch export` (ONNX) and `pmjax export` (jax.export) of the stream step, run without the
project: a three-frame online stream of a real AV2 sample through ONNX Runtime (CPU) and through
the deserialized StableHLO, in a subprocess that cannot import pmcore / pmtorch / pmjax / torch
(tests/export_runner.py), equal to the twins' Forecasters within 1e-5."""

import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from pmcore.config import load_config
from pmcore.online import OnlineScene
from pmcore.replay import read_observations
from small_trees import ONE_BLOCK

SAMPLES = Path(__file__).resolve().parents[2] / "shared" / "data" / "av2_samples"
SID = "00a0ec58-1fb9-4a2b-bfd7-f4e5da7a9eff"  # val: 23-27 agents, 63 lanes
RUNNER = Path(__file__).with_name("export_runner.py")
TOL = 1e-5
OUTPUTS = ("y_hat", "pi", "y_hat_others")

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not (SAMPLES / SID).is_dir(),
                                 reason=f"{SAMPLES / SID} is absent (../shared/data)")]


def _frames(cfg, fixed: bool):
    """The sample's three sub-scenes built online: padded to one shape (fixed, N 32, M 64), or
    each to its own buckets (shapes that change along the stream)."""
    obs, step, meta = read_observations(SAMPLES / SID, cfg.data.step_seconds)
    pad = dict(min_agents=32, min_lanes=64) if fixed else {}
    scene = OnlineScene(cfg.data, meta["map"], **pad)
    return [scene.frame(obs.select(np.flatnonzero(step <= s - 1)), (s - 1) * 0.1,
                        meta["focal_track_id"]).arrays for s in cfg.data.split_points]


def _run_outside(tmp, kind: str, artefact: Path, frames: list[dict]) -> list[dict]:
    """The runner in a fresh interpreter that refuses the project's and torch's imports."""
    for g, fr in enumerate(frames):
        np.savez(tmp / f"frame{g}.npz", **fr)
    res = subprocess.run([sys.executable, str(RUNNER), kind, str(artefact), str(tmp),
                          str(len(frames))], capture_output=True, text=True, timeout=900,
                         cwd=tmp, env={**os.environ, "PYTHONPATH": ""})
    assert res.returncode == 0, res.stderr[-3000:]
    with np.load(tmp / "outputs.npz") as z:
        return [{k: z[f"{g}.{k}"] for k in OUTPUTS} for g in range(len(frames))]


def _err(a: dict, b: dict, frame: dict) -> float:
    """Max abs difference over the outputs of real agents: `y_hat_others` rows of padding
    slots are not defined (llm.pack_tokens leaves them zero, the exported padded grid computes
    them) and pmcore.online.to_prediction never reads them."""
    real = np.asarray(frame["x_key_valid"])[:, 1:]                          # (1, N - 1)
    errs = []
    for k in OUTPUTS:
        d = np.abs(np.asarray(a[k], np.float64) - np.asarray(b[k], np.float64))
        errs.append(float((d[real] if k == "y_hat_others" else d).max()))
    return max(errs)


def _check_onnx(cfg_name, tmp_path, overrides=(), cli=False, capsys=None):
    pytest.importorskip("onnxruntime", reason="onnxruntime is not installed (pip install "
                        "'.[deploy]')")
    pytest.importorskip("onnxscript", reason="the ONNX exporter needs onnxscript")
    import torch

    from pmtorch.model import Forecaster, build_model

    cfg = load_config(cfg_name, list(overrides))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = build_model(cfg, seed=cfg.train.seed)
    out = tmp_path / "onnx" / "model.onnx"
    if cli:
        from pmtorch.cli import main

        args = ["export", "--config", cfg_name, "--out", str(out)]
        for o in overrides:
            args += ["--set", o]
        assert main(args) == 0
        text = capsys.readouterr().out
        assert "seeded initial weights" in text and "untrained" in text
    else:
        from pmtorch.export import export_onnx

        export_onnx(model, out)
    manifest = json.loads(out.with_suffix(".json").read_text())
    assert manifest["graphs"] == {"first": "model.first.onnx", "step": "model.onnx"}
    frames = _frames(cfg, fixed=False)
    assert len({fr["x_valid"].shape for fr in frames}) > 1   # the dynamic axes are exercised
    got = _run_outside(tmp_path, "onnx", out, frames)
    torch.set_float32_matmul_precision("highest")
    fc = Forecaster(model)
    errs = []
    for g, fr in enumerate(frames):
        want = {k: v.numpy() for k, v in fc.step(fr).items()}
        errs.append(_err(got[g], want, fr))
        assert errs[-1] <= TOL, f"frame {g}: ONNX Runtime differs from pmtorch by {errs[-1]:.3g}"
    # the memory is carried: the third frame alone differs from the stream's
    alone = {k: v.numpy() for k, v in Forecaster(model).step(frames[2]).items()}
    assert _err(alone, got[2], frames[2]) > 1e-3
    print(f"{cfg_name} {list(overrides)}: ONNX Runtime vs pmtorch, max abs error per frame "
          f"{[f'{e:.2e}' for e in errs]}")
    return errs


def _check_jax(cfg_name, tmp_path, overrides=(), cli=False, capsys=None):
    from pmjax.model import Forecaster, build_model

    cfg = load_config(cfg_name, list(overrides))
    out = tmp_path / "jx"
    if cli:
        from pmjax.cli import main

        args = ["export", "--config", cfg_name, "--out", str(out), "--shape", "32x64"]
        for o in overrides:
            args += ["--set", o]
        assert main(args) == 0
        assert "seeded initial weights" in capsys.readouterr().out
        out = out / "n32_m64"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = build_model(cfg, seed=cfg.train.seed)
    if not cli:
        from pmjax.export import export_steps

        export_steps(model, cfg, out, 32, 64)
    frames = _frames(cfg, fixed=True)
    got = _run_outside(tmp_path, "jax", out, frames)
    fc = Forecaster(model)
    errs = []
    for g, fr in enumerate(frames):
        errs.append(_err(got[g], fc.step(fr), fr))
        assert errs[-1] <= TOL, f"frame {g}: the exported step differs by {errs[-1]:.3g}"
    print(f"{cfg_name} {list(overrides)}: jax.export vs the pmjax Forecaster, max abs error "
          f"per frame {[f'{e:.2e}' for e in errs]}")
    return errs


# tiny with one block per stage and one agent level (every module kind and all three frames
# kept): the exporter traces each op of both graphs, so this halves the CI export (about 40 s
# instead of 90 s on 2 CPUs); the presets at their own depth are exported below (heavy).
def test_pmtorch_export_tiny(tmp_path, capsys):
    """`pmtorch export` without --ckpt: dynamic N / M, ONNX Runtime == pmtorch over a stream."""
    _check_onnx("tiny", tmp_path, ONE_BLOCK, cli=True, capsys=capsys)


@pytest.mark.heavy   # a third compile of tiny's step in a fresh process (about 2 min on 2 CPUs)
def test_pmjax_export_tiny(tmp_path, capsys):
    """`pmjax export` without --ckpt: the reloaded jax.export artefacts == the Forecaster."""
    _check_jax("tiny", tmp_path, cli=True, capsys=capsys)


@pytest.mark.heavy
@pytest.mark.parametrize("name,overrides", [
    ("tiny", ()),
    ("realmotion", ()),
    # full width, random frozen weights (no Pangu weights file here); the preset's
    # llm.pack_tokens is on and the export runs the padded grid
    ("pangumotion", ("llm.weights=random", "llm.allow_random=true")),
])
def test_pmtorch_export_presets(tmp_path, name, overrides):
    _check_onnx(name, tmp_path, overrides)


@pytest.mark.heavy
@pytest.mark.parametrize("name,overrides", [
    ("realmotion", ()),
    ("pangumotion", ("llm.weights=random", "llm.allow_random=true")),
])
def test_pmjax_export_presets(tmp_path, name, overrides):
    _check_jax(name, tmp_path, overrides)
