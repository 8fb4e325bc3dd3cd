"""Both twins against upstream's own numbers (../shared/data/upstream_ref, README there).

Upstream RealMotion and RealMotion-I were built from their configs with seed 0 and run on the
real AV2 samples: eval outputs and memory per frame, one train step (loss, per-frame losses,
every gradient, BatchNorm statistics after it) and the upstream metrics. Here each checkpoint is
imported with `parity convert upstream` (a pmtorch and a pmjax checkpoint) and both twins must
reproduce those numbers, on upstream's own input tensors and on this project's preprocessing of
the same samples with the presets' bucket settings (padded further than upstream pads).

Tolerances (the references are float32 runs of upstream):
- eval outputs and memory: 1e-5 max abs (DESIGN.md: every tap of a three-frame forward);
- losses: 2e-6 relative; BatchNorm running statistics: 1e-5 relative to their magnitude;
- gradients: max abs error over the gradient's L2 norm (floored at GRAD_FLOOR x the global norm,
  as `parity check` does), 1e-4; behind the lane encoder's max-pools (`lane_embed.*`) float32
  argmaxes flip at near-ties (value gaps below 1e-6, a different summation order suffices), so
  in float32 those rows get LANE_F32 and a float64 run of the twin must meet F64 on every
  gradient instead;
- metrics: 1e-5 relative.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from pmcore.config import load_config

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
REF = SHARED / "upstream_ref"
SAMPLES = SHARED / "av2_samples"
pytestmark = pytest.mark.skipif(not (REF.is_dir() and SAMPLES.is_dir()),
                                reason=f"upstream reference runs not found at {REF} / {SAMPLES}")

PRESET = {"RealMotion": "realmotion", "RealMotion_I": "realmotion_i"}
VAL_IDS = ("00a0ec58-1fb9-4a2b-bfd7-f4e5da7a9eff", "0a0a2bb7-c4f4-44cd-958a-9ee15cb34aca",
           "0a1e6f0a-1817-4a98-b02e-db8c9327d151")
TEST_IDS = ("0a0af725-fbc3-41de-b969-3be718f694e2",)
EVAL_TOL, LOSS_TOL, BN_TOL, GRAD_TOL, LANE_F32, F64, METRIC_TOL = 1e-5, 2e-6, 1e-5, 1e-4, 1e-3, 2e-5, 1e-5
DIRECT = [("RealMotion", "torch"), ("RealMotion", "jax"), ("RealMotion_I", "torch"),
          pytest.param("RealMotion_I", "jax", marks=pytest.mark.heavy)]


# ----------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    """{model: {"torch": pmtorch checkpoint, "jax": pmjax checkpoint}} written by the CLI."""
    from parity.cli import main

    root = tmp_path_factory.mktemp("upstream_ref")
    out = {}
    for name, preset in PRESET.items():
        src = REF / name / "upstream_seed0.ckpt"
        out[name] = {}
        for fw in ("torch", "jax"):
            dst = root / f"{name}_{fw}"
            assert main(["convert", "upstream", str(src), str(dst), "--config", preset,
                         "--framework", fw]) == 0
            out[name][fw] = dst
    return out


_CACHE: dict = {}


def _cfg(name):
    from parity.check import parity_config

    return parity_config(load_config(PRESET[name]))   # upstream's reference step: dropout off


def torch_model(converted, name, dtype=torch.float32):
    from pmtorch.checkpoint import restore_checkpoint
    from pmtorch.model import PanguMotion

    m = PanguMotion(_cfg(name))
    restore_checkpoint(converted[name]["torch"], m, restore_rng=False)
    return m.to(dtype)


def jax_model(converted, name):
    """The pmjax model restored from the converted orbax checkpoint (cached per module)."""
    key = ("jax", name)
    if key not in _CACHE:
        from pmjax.checkpoint import Checkpointer
        from pmjax.model import build_model
        from pmjax.train import Trainer

        cfg = _cfg(name)
        trainer = Trainer(build_model(cfg, seed=9), cfg, steps_per_epoch=1)
        ck = Checkpointer(converted[name]["jax"])
        ck.restore(trainer)
        ck.close()
        _CACHE[key] = trainer.model
    from flax import nnx

    return nnx.clone(_CACHE[key])


def upstream_frames(name, split):
    """Upstream's own input batch as our per-frame dicts (parity.upstream.frames_from_upstream)."""
    from parity.upstream import frames_from_upstream

    with np.load(REF / name / f"inputs_{split}.npz", allow_pickle=False) as z:
        return frames_from_upstream({k: z[k] for k in z.files})


def our_batch(name, ids):
    """This project's preprocessing of the same scenarios, collated with the preset's buckets."""
    key = ("batch", name, ids)
    if key not in _CACHE:
        from pmcore.batching import collate
        from pmcore.dataset import make_subscenes
        from pmcore.ingest import load_scenario

        cfg = _cfg(name)
        split = "test" if ids == TEST_IDS else "val"
        samples = [make_subscenes(load_scenario(SAMPLES / i, split=split), cfg.data) for i in ids]
        _CACHE[key] = {k: v for k, v in collate(samples, cfg).items() if v.dtype.kind not in "US"}
    return _CACHE[key]


def reference(name, what):
    with np.load(REF / name / f"{what}.npz", allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


# ------------------------------------------------------------------------ eval chains
def eval_torch(model, frames):
    model.eval()
    outs, mem = [], None
    with torch.no_grad():
        for f in frames:
            out, mem = model(f, mem)
            outs.append({**{k: v.double().numpy() for k, v in out.items()},
                         **{f"mem_{k}": v.double().numpy() for k, v in mem.items()}})
    return outs


def eval_jax(model, frames):
    from pmjax.model import Forecaster

    fc = Forecaster(model)
    outs = []
    for f in frames:
        out = fc.step(f)
        outs.append({**{k: np.asarray(v, np.float64) for k, v in out.items()},
                     **{f"mem_{k}": np.asarray(v, np.float64) for k, v in fc.memory.items()}})
    return outs


def run_eval(converted, name, twin, frames):
    m = torch_model(converted, name) if twin == "torch" else jax_model(converted, name)
    return (eval_torch if twin == "torch" else eval_jax)(m, frames)


def _frames_of(batch):
    G = batch["x_valid"].shape[0]
    return [{k: v[g] for k, v in batch.items()} for g in range(G)]


def _assert_close(got, want, tol, what):
    err = float(np.abs(np.asarray(got, np.float64) - want).max()) if np.size(want) else 0.0
    assert err <= tol, f"{what}: max abs error {err:.3g} > {tol:g}"


# ---------------------------------------------------------------- eval on upstream inputs
@pytest.mark.parametrize("name,twin", DIRECT)
@pytest.mark.parametrize("split", ["val", "test"])
def test_eval_on_upstream_inputs(converted, name, twin, split):
    """Every frame's y_hat, pi, y_hat_others and memory, fed upstream's own tensors."""
    if twin == "jax" and name == "RealMotion" and split == "test":
        pytest.skip("the val chain already compiles this graph; the test split adds compiles only")
    frames = upstream_frames(name, split)
    ref = reference(name, f"eval_{split}")
    outs = run_eval(converted, name, twin, frames)
    G = len(frames)
    checked = 0
    for g in range(G):
        for k in ("y_hat", "pi", "y_hat_others", "mem_x_encoder", "mem_x_mode", "mem_glo_y_hat"):
            rk = f"f{g}.{k}"
            if rk in ref:
                _assert_close(outs[g][k], ref[rk], EVAL_TOL, f"{twin} {name} {rk}")
                checked += 1
    assert checked >= 3 * G


# --------------------------------------------------------------- eval on our own batches
def _real_token_rows(batch_frame, n_up, m_up):
    """Index pairs (ours, upstream's) of the real tokens of a frame: agents first, then lanes."""
    N = batch_frame["x_key_valid"].shape[1]
    ours = np.r_[np.arange(n_up), N + np.arange(m_up)]
    theirs = np.r_[np.arange(n_up), n_up + np.arange(m_up)]
    valid = np.concatenate([batch_frame["x_key_valid"][:, :n_up],
                            batch_frame["lane_key_valid"][:, :m_up]], 1)     # (B, n_up + m_up)
    return ours, theirs, valid


@pytest.mark.parametrize("name,twin", DIRECT)
def test_eval_on_our_preprocessing(converted, name, twin):
    """The same outputs from `pmcore` preprocessing + the stream reorganisation + collate with
    the preset's buckets: padded agents and lanes change nothing on the real ones."""
    batch = our_batch(name, VAL_IDS)
    ref = reference(name, "eval_val")
    ref_in = reference(name, "inputs_val")
    outs = run_eval(converted, name, twin, _frames_of(batch))
    G = len(outs)
    g0 = G - len([k for k in ref if k.endswith(".y_hat")])     # RealMotion-I: the last frame
    for g in range(g0, G):
        r = g - g0
        n_up = ref_in[f"f{r}.x_key_valid_mask"].shape[1]
        m_up = ref_in[f"f{r}.lane_key_valid_mask"].shape[1]
        assert batch["lane_valid"].shape[2] > m_up or name == "RealMotion_I", \
            "the batch must be padded beyond upstream's per-frame maximum"
        _assert_close(outs[g]["y_hat"], ref[f"f{r}.y_hat"], EVAL_TOL, f"{twin} f{r}.y_hat")
        _assert_close(outs[g]["pi"], ref[f"f{r}.pi"], EVAL_TOL, f"{twin} f{r}.pi")
        real = batch["x_key_valid"][g][:, 1:n_up, None, None]
        _assert_close(np.where(real, outs[g]["y_hat_others"][:, :n_up - 1], 0),
                      np.where(real, ref[f"f{r}.y_hat_others"], 0), EVAL_TOL, f"{twin} f{r}.others")
        if f"f{r}.mem_x_encoder" in ref:
            ours, theirs, valid = _real_token_rows({k: v[g] for k, v in batch.items()}, n_up, m_up)
            got = outs[g]["mem_x_encoder"][:, ours] * valid[..., None]
            want = ref[f"f{r}.mem_x_encoder"][:, theirs] * valid[..., None]
            _assert_close(got, want, EVAL_TOL, f"{twin} f{r}.mem_x_encoder (real tokens)")
            for k in ("x_mode", "glo_y_hat"):
                _assert_close(outs[g][f"mem_{k}"], ref[f"f{r}.mem_{k}"], EVAL_TOL, f"{twin} f{r}.mem_{k}")
        if g == G - 1:
            _CACHE[("last_outputs", name, twin)] = outs[g]


@pytest.mark.parametrize("name,twin", DIRECT)
def test_metrics_equal_upstreams(converted, name, twin):
    """pmcore.metrics on the last frame of our eval reproduces upstream's torchmetrics."""
    from pmcore.config import EvalConfig
    from pmcore.metrics import forecast_metrics

    key = ("last_outputs", name, twin)
    if key not in _CACHE:
        test_eval_on_our_preprocessing(converted, name, twin)
    out = _CACHE[key]
    batch = our_batch(name, VAL_IDS)
    got = forecast_metrics(out["y_hat"], out["pi"], batch["target"][-1][:, 0], EvalConfig())
    want = json.loads((REF / name / "summary.json").read_text())["metrics_val"]
    names = {"minADE1": "minADE1", "minADE6": "minADE6", "minFDE1": "minFDE1",
             "minFDE6": "minFDE6", "MR": "MR6", "b-minFDE6": "brier_minFDE6_upstream"}
    for theirs, ours in names.items():
        assert got[ours] == pytest.approx(want[theirs], rel=METRIC_TOL), (theirs, got[ours])


# -------------------------------------------------------------------- the train step
def _grad_errors(grads: dict, ref_grads: dict) -> dict[str, float]:
    """Max abs error over max(the reference gradient's norm, GRAD_FLOOR x the global norm)."""
    from parity.train_parts import GRAD_FLOOR

    total = float(np.sqrt(sum(np.sum(np.square(v, dtype=np.float64)) for v in ref_grads.values())))
    out = {}
    for k, want in ref_grads.items():
        want = np.asarray(want, np.float64)
        scale = max(float(np.linalg.norm(want)), GRAD_FLOOR * total)
        out[k] = float(np.abs(np.asarray(grads[k], np.float64) - want).max()) / scale
    return out


def upstream_train_reference(name, model):
    """(loss, per-frame parts, {our key: gradient}, {our key: BatchNorm statistic})."""
    from parity import upstream

    ts = reference(name, "train_step")
    shapes = {k: tuple(p.shape) for k, p in model.named_parameters() if p.requires_grad}
    grads = upstream.map_state_dict({k[len("grad."):]: torch.from_numpy(v) for k, v in ts.items()
                                     if k.startswith("grad.")}, shapes)
    bn = {upstream.map_key(k[len("bn_after."):])[0]: v for k, v in ts.items()
          if k.startswith("bn_after.")}
    frames = sorted({k.split(".")[0] for k in ts if k.startswith("f") and k.endswith(".loss")})
    parts = [{p: float(ts[f"{f}.{p}"]) for p in ("loss", "reg_loss", "cls_loss", "others_reg_loss")}
             for f in frames]
    return float(ts["train_loss"]), parts, {k: v.numpy() for k, v in grads.items()}, bn


def train_torch(model, batch):
    from pmtorch.loss import clip_loss

    model.train()
    model.zero_grad(set_to_none=True)
    arrays = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in batch.items()}
    loss, aux = clip_loss(model, arrays, model.cfg)
    loss.backward()
    parts = [{k: float(v) for k, v in p.items()} for p in aux["frames"]]
    grads = {k: p.grad.double().numpy() for k, p in model.named_parameters() if p.requires_grad}
    sd = model.state_dict()
    bn = {k: sd[k].double().numpy() for k in sd if ".norm.running_" in k}
    return float(loss), parts, grads, bn


def train_jax(model, batch, torch_ref):
    import jax.numpy as jnp
    from flax import nnx

    from parity import naming
    from pmjax.loss import clip_loss

    def f(m, b):
        loss, aux = clip_loss(m, b, None, train=True)
        return loss, (aux["frames"], aux["parts"])

    @nnx.jit
    def vg(m, b):
        (loss, aux), g = nnx.value_and_grad(f, argnums=nnx.DiffState(0, nnx.Param), has_aux=True)(m, b)
        return loss, aux, g, nnx.state(m, nnx.BatchStat)

    loss, (frames, _), g, stats = vg(model, {k: jnp.asarray(v) for k, v in batch.items()})
    table = naming.key_table(torch_ref)
    flat_g = {tuple(p): v for p, v in nnx.to_flat_state(g)}
    flat_s = {tuple(p): v for p, v in nnx.to_flat_state(stats)}
    grads = {k: naming._backward(np.asarray(flat_g[e.path].get_value(), np.float64), e.transform)
             for k, e in table.items() if e.kind == "param" and e.path in flat_g}
    bn = {k: np.asarray(flat_s[e.path].get_value(), np.float64) for k, e in table.items()
          if e.kind == "buffer" and e.path in flat_s}
    return float(loss), [{"loss": float(x["loss"])} for x in frames], grads, bn


@pytest.mark.parametrize("name,twin", DIRECT)
def test_train_step_on_our_batches(converted, name, twin):
    """Upstream's training_step on our default-bucket batch: loss, per-frame losses, every
    gradient, BatchNorm statistics after the step."""
    batch = our_batch(name, VAL_IDS)
    tm = torch_model(converted, name)
    want_loss, want_parts, want_g, want_bn = upstream_train_reference(name, tm)
    if twin == "torch":
        loss, parts, grads, bn = train_torch(tm, batch)
    else:
        loss, parts, grads, bn = train_jax(jax_model(converted, name), batch, tm)
    assert loss == pytest.approx(want_loss, rel=LOSS_TOL)
    trained = parts[-len(want_parts):]
    for g, (p, w) in enumerate(zip(trained, want_parts)):
        for k in p:
            assert p[k] == pytest.approx(w[k], rel=LOSS_TOL), (g, k)
    errs = _grad_errors(grads, want_g)
    for k, e in errs.items():
        tol = LANE_F32 if k.startswith("lane_embed.") else GRAD_TOL
        assert e <= tol, f"{twin} grad {k}: {e:.3g} of its norm > {tol:g}"
    assert set(bn) == set(want_bn)
    for k, w in want_bn.items():
        err = float(np.abs(bn[k] - w).max() / np.abs(w).max())
        assert err <= BN_TOL, f"{twin} {k}: relative error {err:.3g}"


@pytest.mark.parametrize("name,twin", [("RealMotion", "torch"), ("RealMotion_I", "torch"),
                                       pytest.param("RealMotion", "jax", marks=pytest.mark.heavy)])
def test_train_step_in_float64_meets_every_gradient(converted, name, twin):
    """The max-pool rule's other half: in float64 the twin's gradients, the lane encoder's
    included, are within F64 of upstream's float32 ones (upstream's own float32 rounding)."""
    from parity.check import float64_batch, float64_pair, precision_scope

    batch = our_batch(name, VAL_IDS)
    tm = torch_model(converted, name, torch.float64)
    want_loss, _, want_g, _ = upstream_train_reference(name, tm)
    if twin == "torch":
        loss, _, grads, _ = train_torch(tm, float64_batch(batch))
    else:
        with precision_scope("float64"):
            _, j64 = float64_pair(tm, jax_model(converted, name), copy_models=True)
            loss, _, grads, _ = train_jax(j64, float64_batch(batch), tm)
    assert loss == pytest.approx(want_loss, rel=LOSS_TOL)
    worst = max(_grad_errors(grads, want_g).items(), key=lambda kv: kv[1])
    assert worst[1] <= F64, f"float64 grad {worst[0]}: {worst[1]:.3g} of its norm"
