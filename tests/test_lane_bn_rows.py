"""Which lane rows the lane encoder's BatchNorm counts (model.lane_bn_rows), in both twins.

"upstream": the slots below the frame's batch maximum of lanes, so that padding a batch further
(data.lane_bucket) changes neither the loss nor the statistics; "real": the real lanes only.
"""

import dataclasses

import numpy as np
import pytest
import torch

from pmcore.config import ConfigError, load_config
from pmcore.masks import lane_bn_mask
from pmjax.testing import random_batch
from small_trees import ONE_FRAME

LANE_FIELDS = ("lane_positions", "lane_centers", "lane_angles", "lane_valid", "lane_key_valid")


def test_mask_rule_on_numpy_jax_and_torch():
    import jax.numpy as jnp

    key = np.zeros((3, 7), bool)
    key[0, :2] = True
    key[1, :4] = True          # the batch maximum: 4 slots
    key[2, [0, 2]] = True      # a gap: slot 2 is real, slot 1 padding
    want = np.zeros((3, 7), bool)
    want[:, :4] = True
    for arr, back in ((key, np.asarray), (jnp.asarray(key), np.asarray),
                      (torch.from_numpy(key), lambda t: t.numpy())):
        np.testing.assert_array_equal(back(lane_bn_mask(arr, "upstream")), want)
        np.testing.assert_array_equal(back(lane_bn_mask(arr, "real")), key)
    assert not lane_bn_mask(np.zeros((2, 5), bool)).any()      # a frame without lanes
    with pytest.raises(ValueError, match="'padded'"):
        lane_bn_mask(key, "padded")
    with pytest.raises(ConfigError, match="model.lane_bn_rows"):
        load_config("tiny", ['model.lane_bn_rows="all"'])


def _pad_lanes(batch: dict, extra: int) -> dict:
    """The batch with `extra` more all-zero padding lanes (what a larger lane_bucket makes)."""
    out = dict(batch)
    for k in LANE_FIELDS:
        v = batch[k]
        pad = [(0, 0)] * v.ndim
        pad[2] = (0, extra)
        out[k] = np.pad(v, pad)
    return out


def _encoder_inputs(rng, n=12, P=5):
    x = rng.normal(size=(n, P, 3)).astype(np.float32)
    x[8:] = 0.0                                          # four all-zero (padding) lanes
    w = np.ones(n, np.float32)
    w[[3, 10, 11]] = 0.0                                 # a real lane and two padding lanes left out
    return x, w


def test_lane_encoder_statistics_count_the_weighted_rows_in_both_twins():
    """One train-mode call: running_mean = momentum * (mean of fc1's output over the counted
    rows); with the weights, the statistics of the rows repeated by their weights."""
    import jax.numpy as jnp
    from flax import nnx

    from pmjax.lane_encoder import LaneEncoder as JLane
    from pmtorch.lane_encoder import LaneEncoder as TLane

    cfg = load_config("tiny").model
    x, w = _encoder_inputs(np.random.default_rng(0))
    t = TLane(cfg).train()
    j = JLane(cfg, rngs=nnx.Rngs(0))
    for name in ("first_conv", "second_conv"):
        for part in ("fc1", "fc2"):
            lin = getattr(getattr(t, name), part)
            jl = getattr(getattr(j, name), part)
            jl.kernel[...] = jnp.asarray(lin.weight.detach().numpy().T)
            jl.bias[...] = jnp.asarray(lin.bias.detach().numpy())
    yt = t(torch.from_numpy(x), weight=torch.from_numpy(w))
    yj = j(jnp.asarray(x), train=True, weight=jnp.asarray(w))
    np.testing.assert_allclose(np.asarray(yj), yt.detach().numpy(), atol=2e-5)
    h = x.reshape(-1, 3) @ t.first_conv.fc1.weight.detach().numpy().T + t.first_conv.fc1.bias.detach().numpy()
    keep = np.repeat(w, x.shape[1]).astype(bool)
    m = cfg.bn_momentum
    want_mean = m * h[keep].mean(0)
    want_var = (1 - m) + m * h[keep].var(0, ddof=1)
    np.testing.assert_allclose(t.first_conv.norm.running_mean.numpy(), want_mean, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(t.first_conv.norm.running_var.numpy(), want_var, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(j.first_conv.norm.mean[...]), want_mean, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(np.asarray(j.first_conv.norm.var[...]), want_var, rtol=1e-5)
    # a weight of 2 is the row twice
    w2 = w.copy()
    w2[0] = 2.0
    x_rep = np.concatenate([x, x[:1]])
    w_rep = np.concatenate([w, [1.0]]).astype(np.float32)
    t_a, t_b = TLane(cfg).train(), TLane(cfg).train()
    t_b.load_state_dict(t_a.state_dict())
    ya = t_a(torch.from_numpy(x), weight=torch.from_numpy(w2))
    yb = t_b(torch.from_numpy(x_rep), weight=torch.from_numpy(w_rep))[:len(x)]
    torch.testing.assert_close(ya, yb, rtol=1e-5, atol=1e-5)


def _torch_step(cfg, batch):
    from pmtorch.loss import clip_loss
    from pmtorch.model import build_model

    m = build_model(cfg, seed=0).train()
    arrays = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in batch.items()}
    loss, _ = clip_loss(m, arrays, cfg)
    loss.backward()
    sd = m.state_dict()
    stats = {k: sd[k].numpy().copy() for k in sd if ".norm.running_" in k}
    grad = m.lane_embed.first_conv.fc1.weight.grad.numpy().copy()
    return float(loss), stats, grad


@pytest.mark.parametrize("fast", [True, False], ids=["fast", "reference"])
def test_torch_train_step_independent_of_lane_padding(fast):
    base = load_config("tiny", ["model.dropout=0.0", "model.attn_dropout=0.0", "model.drop_path=0.0",
                                "model.agent_drop_path=0.0", f"model.fast={str(fast).lower()}"])
    batch = random_batch(base, B=2, seed=3)
    batch["lane_key_valid"][:, 0, 12:] = False     # no scene fills the last 4 slots: padding
    batch["lane_valid"][:, 0, 12:] = False
    batch["lane_positions"][:, 0, 12:] = 0.0
    batch["lane_centers"][:, 0, 12:] = 0.0
    results = {}
    for rule in ("upstream", "real"):
        cfg = dataclasses.replace(base, model=dataclasses.replace(base.model, lane_bn_rows=rule))
        a = _torch_step(cfg, batch)
        b = _torch_step(cfg, _pad_lanes(batch, 16))
        c = _torch_step(cfg, {k: (v[:, :, :12] if k in LANE_FIELDS else v) for k, v in batch.items()})
        for other in (b, c):
            assert other[0] == pytest.approx(a[0], rel=1e-6)
            for k in a[1]:
                np.testing.assert_allclose(other[1][k], a[1][k], rtol=1e-5, atol=1e-7, err_msg=k)
            np.testing.assert_allclose(other[2], a[2], rtol=1e-4, atol=1e-6)
        results[rule] = a
    # the two rules differ on this batch: sample 1 has padding lanes below the batch maximum
    assert results["upstream"][0] != pytest.approx(results["real"][0], rel=1e-6)


def test_jax_train_step_independent_of_lane_padding():
    import jax.numpy as jnp
    from flax import nnx

    from parity.check import build_pair, parity_config
    from pmjax.loss import clip_loss

    # one frame, one block per stage: the lane encoder and its BatchNorm rows are all there
    cfg = parity_config(load_config("tiny", list(ONE_FRAME)))
    batch = random_batch(cfg, B=2, seed=3)
    _, j = build_pair(cfg, seed=0)

    @nnx.jit
    def step(model, b):
        loss = clip_loss(model, b, None, train=True)[0]
        return loss, nnx.state(model, nnx.BatchStat)

    def run(b):
        loss, stats = step(nnx.clone(j), {k: jnp.asarray(v) for k, v in b.items()})
        return float(loss), {tuple(p): np.asarray(v.get_value()) for p, v in nnx.to_flat_state(stats)}

    a = run(batch)
    b = run(_pad_lanes(batch, 16))
    assert b[0] == pytest.approx(a[0], rel=1e-6)
    for k in a[1]:
        np.testing.assert_allclose(b[1][k], a[1][k], rtol=1e-5, atol=1e-7, err_msg=str(k))
    # and the pmtorch twin on the same weights gives the same loss
    t_loss = _torch_step(cfg, batch)[0]
    assert a[0] == pytest.approx(t_loss, rel=1e-5)
