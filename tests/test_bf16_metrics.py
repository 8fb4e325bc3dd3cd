"""bfloat16 against float32 LLM compute on a trained tiny model.

The tiny preset is trained for 24 steps (pmtorch, float32, the parity default) on 8 synthetic
scenes, then evaluated on 16 held-out synthetic scenes (another seed, split val) with
llm.compute_dtype float32 and bfloat16: pmtorch (autocast, and the packed fast path with its
once-cast bf16 weights) and pmjax (the same trained weights through parity.twins, eager).

Frozen block weights: the tiny preset's random block (N(0, 0.02) matrices) changes its unit-RMS
input by only ~6 %, so bf16 rounding inside it would barely reach the outputs and the comparison
would say little. These tests use random matrices of unit gain (std 1 / sqrt(fan_in)) instead:
the block then changes its input by ~100 %, as a real LLM layer does (asserted below).

Tolerance, from the measured spread. Continuous metrics (minADE/minFDE at 1 and 6 modes,
brier-minFDE6): |bf16 - fp32| <= BF16_METRIC_REL[twin] * fp32 value. Largest relative
difference over those metrics, measured on this setup with 3 model seeds, plus 16 scenes / 40
steps (3 seeds) and a narrower tiny (1 seed): pmtorch 0.5-4.5e-4 (7 runs; here 4.5e-4, minFDE6
5.8e-3 m of 12.9 m), pmjax 0.8-11e-4 (5 runs; here 1.8e-4 eager, 2.9e-4 jitted). pmjax is looser
because its own bf16 path also rounds the residual stream (2^-9 per element), where torch
autocast rounds only matmul inputs; its predictions move 4-5e-4 relative L2 against 1-3e-4.
Tolerances: pmtorch 1e-3 (2.2x its largest), pmjax 3e-3 (2.7x); both far below what training
changes (minADE6 16.9 m -> 6.4 m: 0.6). What they catch: relative noise of 1 % / 3 % / 10 % on
the frozen matrices changes these metrics by at most 7e-4 / 2.2e-3 / 7.9e-3, skipping the
block's attention and MLP by 1.5-2.2e-2, so a bf16 path computing with weights ~2 % (pmtorch) or
~5 % (pmjax) off, or without the block, fails. MR6 (a 2 m threshold on the final
point): at most one of the 16 scenes may flip (a millimetre shift flips only a scene whose final
error lies that close to 2 m); measured: none flipped.
"""

from __future__ import annotations

import warnings


import numpy as np
import pytest
import torch

from pmcore.batching import BatchLoader, collate
from pmcore.config import load_config
from pmcore.contract import frame, model_arrays
from pmcore.dataset import SceneDataset
from pmcore.llm_weights import random_llm_weights
from pmcore.metrics import forecast_metrics
from pmcore.preprocess import preprocess
from pmcore.synthetic import write_synthetic

BF16_METRIC_REL = {"torch": 1e-3, "jax": 3e-3}
N_TRAIN, N_VAL = 8, 16
BASE = ["model.dropout=0.0", "model.attn_dropout=0.0", "model.drop_path=0.0",
        "model.agent_drop_path=0.0", "train.epochs=12", "train.lr=1e-2", "train.min_lr=1e-3",
        "train.eval_every_epochs=0"]
# float32 reference and the bf16 ways of pmtorch (name -> extra overrides)
TORCH_WAYS = {"float32": [], "bfloat16": ["llm.compute_dtype=bfloat16"],
              "bfloat16_packed": ["llm.compute_dtype=bfloat16", "llm.pack_tokens=true"]}


def unit_gain_llm_weights(llm_cfg, seed: int = 0) -> dict:
    """random_llm_weights with every matrix rescaled to std 1 / sqrt(fan_in) (file layout:
    (out, in)); biases N(0, 0.02) and unit norms unchanged."""
    w = random_llm_weights(llm_cfg, seed)
    return {k: (v / 0.02 / np.sqrt(v.shape[1])).astype(np.float32) if v.ndim == 2 else v
            for k, v in w.items()}


def _build(cfg, weights):
    from pmtorch.model import build_model

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return build_model(cfg, llm_tensors=weights)


def _metrics(out: dict, batch: dict, cfg) -> dict:
    return forecast_metrics(np.asarray(out["y_hat"]), np.asarray(out["pi"]),
                            batch["target"][-1][:, 0], cfg.eval)


def _assert_close(got: dict, ref: dict, twin: str, what: str):
    for k, v in ref.items():
        if k.startswith("MR"):
            assert abs(got[k] - v) <= 1.0 / N_VAL + 1e-12, (what, k, got[k], v)
        else:
            assert abs(got[k] - v) <= BF16_METRIC_REL[twin] * abs(v), (what, k, got[k], v)


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    """2 torch threads on 2 shared cores oversubscribe badly (OpenMP barrier stalls)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def trained(tmp_path_factory, one_torch_thread):
    """(cfg, llm weights, trained pmtorch model, held-out batch, untrained metrics)."""
    from pmtorch.train import fit, run_clip

    d = tmp_path_factory.mktemp("bf16")
    cfg = load_config("tiny", BASE)
    for name, n, seed, split in (("train", N_TRAIN, 0, "train"), ("val", N_VAL, 1, "val")):
        write_synthetic(d / f"raw_{name}", n, seed=seed, split=split)
        preprocess(d / f"raw_{name}", d / name, cfg=cfg.data, progress=False)
    train, val = SceneDataset(d / "train", cfg.data), SceneDataset(d / "val", cfg.data)
    assert (len(train), len(val)) == (N_TRAIN, N_VAL)
    held_out = collate([val[i] for i in range(N_VAL)], cfg)        # one padded shape
    weights = unit_gain_llm_weights(cfg.llm)
    model = _build(cfg, weights)
    untrained = _metrics(run_clip(model, held_out), held_out, cfg)
    res = fit(model, cfg, BatchLoader(train, cfg, shuffle=True, seed=0), None, None,
              progress=False, echo=lambda *a: None)
    assert res["step"] == 24
    return cfg, weights, model, held_out, untrained


def test_block_changes_its_input_like_a_real_layer(trained):
    """The unit-gain block's output differs from its normalised input by ~100 % (the tiny
    preset's N(0, 0.02) block: ~6 %), so bf16 error inside it reaches the forecasts."""
    cfg, _, model, batch, _ = trained
    from pmtorch.model import to_tensors

    f = to_tensors(frame(model_arrays(batch), 0))
    model.eval()
    with torch.no_grad():
        out, _ = model(f, None, taps=True)
    x, y = out["taps"]["llm_in"], out["taps"]["llm"]
    unit = x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + cfg.llm.rms_eps)
    real = torch.cat([f["x_key_valid"], f["lane_key_valid"]], 1)
    rel = float((y - unit)[real].norm() / unit[real].norm())
    assert rel > 0.5, rel


def test_torch_bf16_metrics_match_fp32(trained):
    from pmtorch.train import run_clip

    cfg, weights, model, batch, untrained = trained
    state = model.state_dict()
    outs, metrics = {}, {}
    for way, sets in TORCH_WAYS.items():
        c = load_config("tiny", BASE + sets)
        m = _build(c, weights)
        m.load_state_dict(state)
        outs[way] = run_clip(m, batch)
        metrics[way] = _metrics(outs[way], batch, c)
    ref = metrics["float32"]
    # training moved the held-out metrics (so agreement below is about a trained model)
    for k in ("minADE6", "minFDE6", "brier_minFDE6"):
        assert ref[k] < 0.6 * untrained[k], (k, untrained[k], ref[k])
    for way in ("bfloat16", "bfloat16_packed"):
        d = np.linalg.norm(outs[way]["y_hat"] - outs["float32"]["y_hat"])
        assert d > 1e-6 * np.linalg.norm(outs["float32"]["y_hat"]), way   # bf16 really ran
        _assert_close(metrics[way], ref, "torch", way)


@pytest.mark.heavy  # pmjax eager forward over three frames, twice (pmjax bf16 is for GPU/TPU)
def test_jax_bf16_metrics_match_fp32(trained):
    """The same trained weights in pmjax (parity.twins): float32 equals pmtorch's metrics
    (parity, 1e-5 relative), bfloat16 (pmjax's own bf16 path, residual stream in bf16) is
    within the tolerance of float32. Eager: no XLA compile of the whole clip."""
    from parity.twins import torch_to_jax_model
    from pmtorch.train import run_clip

    cfg, _, model, batch, _ = trained
    torch_ref = _metrics(run_clip(model, batch), batch, cfg)
    j, _ = torch_to_jax_model(model)
    arrays = model_arrays(batch)
    outs, metrics = {}, {}
    for dtype in ("float32", "bfloat16"):
        j.llm.compute_dtype = dtype
        mem = None
        for g in range(arrays["x_key_valid"].shape[0]):
            out, mem = j(frame(arrays, g), mem)
        outs[dtype] = np.asarray(out["y_hat"])
        metrics[dtype] = _metrics(out, batch, cfg)
    for k, v in torch_ref.items():
        assert abs(metrics["float32"][k] - v) <= 1e-5 * max(abs(v), 1.0), (k, metrics["float32"][k], v)
    assert np.linalg.norm(outs["bfloat16"] - outs["float32"]) > 1e-6 * np.linalg.norm(outs["float32"])
    _assert_close(metrics["bfloat16"], metrics["float32"], "jax", "pmjax bfloat16")
