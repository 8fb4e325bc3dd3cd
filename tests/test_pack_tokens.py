"""llm.pack_tokens (the presets' default) is the same model as the padded grid, in both twins.

The packed frozen block computes only the real tokens; every output the heads, the loss and the
next frame read is the padded grid's within the tolerances: the outputs of the real agents and
the memory's real tokens (1e-5 max abs; pmtorch every frame of the eval chain, pmjax the last
frame of the train-mode clip, whose program it compiles anyway), the clip loss (1e-6 relative) and every trainable
gradient (1e-4 of its norm, floored as `parity check` floors). The padded rows of the memory
differ (the padded grid computes values there that nothing reads: they are masked as keys in
the next frame), so they are not compared. The batches hold scenes of very different sizes, so
that much of the token grid is padding (at full width: the bench's wide batch).
"""

import numpy as np
import pytest

from pmcore.config import load_config

NO_DROP = ["model.dropout=0.0", "model.attn_dropout=0.0", "model.drop_path=0.0",
           "model.agent_drop_path=0.0"]


def _cfg(pack: bool, name: str = "tiny"):
    return load_config(name, NO_DROP + [f"llm.pack_tokens={str(pack).lower()}"])


def _batch(cfg, wide: bool = False):
    from pmbench.batches import wide_batch
    from pmcore.contract import model_arrays
    from pmjax.testing import random_batch

    if wide:
        return model_arrays(wide_batch(cfg, 3))
    b = random_batch(cfg, B=3, N=8, M=16, seed=5)      # scene 1: half its slots padding
    for k in ("x_key_valid", "x_valid", "target_valid"):  # scene 2: 3 agents, 5 lanes
        b[k][:, 2, 3:] = False
    for k in ("lane_key_valid", "lane_valid"):
        b[k][:, 2, 5:] = False
    b["lane_positions"][:, 2, 5:] = 0.0
    b["lane_centers"][:, 2, 5:] = 0.0
    return b


def _run_torch(cfg, batch):
    import torch

    from pmtorch.loss import clip_loss
    from pmtorch.model import build_model

    model = build_model(cfg, seed=0).eval()
    outs, mem = {}, None
    with torch.no_grad():
        for g in range(batch["x_valid"].shape[0]):
            out, mem = model({k: v[g] for k, v in batch.items()}, mem)
            outs[g] = {**{k: v.double().numpy() for k, v in out.items()},
                       **{"mem_" + k: v.double().numpy() for k, v in mem.items()}}
    model.train()
    loss, _ = clip_loss(model, {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in batch.items()}, cfg)
    loss.backward()
    grads = {k: p.grad.double().numpy() for k, p in model.named_parameters() if p.requires_grad}
    return outs, float(loss.detach()), grads


def _run_jax(cfg, batch):
    """The train-mode clip (dropout off) as one jitted program: loss, gradients, and the last
    frame's outputs and memory (trim_last=False keeps it): one compile per setting."""
    import jax.numpy as jnp
    from flax import nnx

    from pmjax.loss import clip_loss
    from pmjax.model import build_model

    def f(m, b):
        loss, aux = clip_loss(m, b, None, train=True, trim_last=False)
        return loss, {**aux["outputs"], **{"mem_" + k: v for k, v in aux["memory"].items()}}

    @nnx.jit
    def run(m, b):
        return nnx.value_and_grad(f, argnums=nnx.DiffState(0, nnx.Param), has_aux=True)(m, b)

    (loss, out), g = run(build_model(cfg, seed=0), {k: jnp.asarray(v) for k, v in batch.items()})
    last = batch["x_valid"].shape[0] - 1
    outs = {last: {k: np.asarray(v, np.float64) for k, v in out.items()}}
    grads = {"/".join(map(str, p)): np.asarray(v.get_value(), np.float64) for p, v in nnx.to_flat_state(g)}
    return outs, float(loss), grads


def _compare(padded, packed, batch):
    from parity.train_parts import GRAD_FLOOR

    (o0, l0, g0), (o1, l1, g1) = padded, packed
    assert l1 == pytest.approx(l0, rel=1e-6)
    assert set(o0) == set(o1)
    for g in o0:
        a, b = o0[g], o1[g]
        for k in ("y_hat", "pi", "mem_x_mode", "mem_glo_y_hat"):
            np.testing.assert_allclose(b[k], a[k], atol=1e-5, rtol=0, err_msg=f"frame {g} {k}")
        real = batch["x_key_valid"][g][:, 1:, None, None]
        np.testing.assert_allclose(b["y_hat_others"] * real, a["y_hat_others"] * real, atol=1e-5,
                                   rtol=0, err_msg=f"frame {g} y_hat_others")
        valid = np.concatenate([batch["x_key_valid"][g], batch["lane_key_valid"][g]], 1)[..., None]
        np.testing.assert_allclose(b["mem_x_encoder"] * valid, a["mem_x_encoder"] * valid,
                                   atol=1e-5, rtol=0, err_msg=f"frame {g} memory (real tokens)")
        np.testing.assert_array_equal(b["mem_x_valid"], a["mem_x_valid"])
    total = float(np.sqrt(sum(np.sum(v * v) for v in g0.values())))
    assert set(g0) == set(g1)
    for k in g0:
        scale = max(float(np.linalg.norm(g0[k])), GRAD_FLOOR * total)
        err = float(np.abs(g1[k] - g0[k]).max()) / scale
        assert err <= 1e-4, f"grad {k}: {err:.3g} of its norm"


def test_presets_pack_by_default():
    """Every preset with a frozen block packs, except the two narrow ones whose block is too
    small for packing to pay for its compile time (docs/PERFORMANCE.md)."""
    from pmcore.config import list_presets

    for name in list_presets():
        cfg = load_config(name)
        if cfg.llm.enabled:
            assert cfg.llm.pack_tokens is (name not in ("tiny", "demo")), name


# pmjax's packed block is checked against its reference block in tests/test_fast_paths.py
# (values and input gradients at every packed size) and its model-level taps against pmtorch's
# packed model in tests/test_parity_check.py: the whole-model jax comparison (two train-clip
# compiles, about 2 min of CPU on 2 cores) re-proves those and runs under PM_FULL=1.
@pytest.mark.parametrize("twin", ["torch", pytest.param("jax", marks=pytest.mark.heavy)])
def test_packed_is_the_padded_model(twin):
    padded, packed = _cfg(False), _cfg(True)
    batch = _batch(padded)
    run = _run_torch if twin == "torch" else _run_jax
    _compare(run(padded, batch), run(packed, batch), batch)


@pytest.mark.heavy
@pytest.mark.parametrize("twin", ["torch", "jax"])
def test_packed_is_the_padded_model_full_size(twin):
    """pangumotion at full width (hidden 1536) with a random std-0.02 Pangu-shaped block."""
    sets = ['llm.weights="random"', "llm.allow_random=true"]
    padded = load_config("pangumotion", NO_DROP + sets + ["llm.pack_tokens=false"])
    packed = load_config("pangumotion", NO_DROP + sets + ["llm.pack_tokens=true"])
    batch = _batch(padded, wide=True)
    run = _run_torch if twin == "torch" else _run_jax
    _compare(run(padded, batch), run(packed, batch), batch)
