"""pmjax.lane_encoder.LaneEncoder against a transcription of upstream's PointNet (UPSTREAM_SPEC B.3): second_conv on concat([broadcast(max_P h), h]),
BatchNorm batch statistics in training, running statistics in eval."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from pmcore.config import load_config
from pmjax.lane_encoder import LaneEncoder
from pmjax.layers import BatchNorm


def _reference(enc, x, train, xp=np):
    """Upstream's point-major PointNet: second_conv on concat([broadcast(max_P h), h]), the
    (n, P, C) points as rows throughout, as pmtorch computes it. xp=np: in float64; xp=jnp:
    traceable, for gradients."""
    cast = (lambda v: np.asarray(v, np.float64)) if xp is np else (lambda v: v)

    def mlp(m, h):
        h = h @ cast(m.fc1.kernel[...]) + cast(m.fc1.bias[...])
        if train:
            mean = h.mean((0, 1))
            var = xp.square(h - mean).mean((0, 1))
        else:
            mean, var = cast(m.norm.mean[...]), cast(m.norm.var[...])
        h = (h - mean) / xp.sqrt(var + m.norm.eps) * cast(m.norm.scale[...]) + cast(m.norm.bias[...])
        return xp.maximum(h, 0.0) @ cast(m.fc2.kernel[...]) + cast(m.fc2.bias[...])

    h = mlp(enc.first_conv, x)
    g = xp.broadcast_to(h.max(1, keepdims=True), h.shape)
    return mlp(enc.second_conv, xp.concatenate([g, h], -1)).max(1)


@pytest.mark.parametrize("train", [True, False])
def test_lane_encoder_matches_concat_reference(train):
    cfg = load_config("tiny")
    enc = LaneEncoder(cfg.model, rngs=nnx.Rngs(0))
    # non-trivial BatchNorm state for the eval branch
    for mlp in (enc.first_conv, enc.second_conv):
        d = mlp.norm.mean[...].shape[0]
        mlp.norm.mean[...] = jnp.linspace(-0.5, 0.5, d)
        mlp.norm.var[...] = jnp.linspace(0.5, 2.0, d)
    x = np.random.default_rng(0).normal(size=(12, 20, cfg.model.lane_in_chans)).astype(np.float32)
    want = _reference(enc, x.astype(np.float64), train)
    got = np.asarray(enc(jnp.asarray(x), train=train))
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)


def test_gradients_and_running_stats_match_concat_reference():
    """The encoder's parameter gradients are the concat formulation's, and its BatchNorm
    running statistics follow torch's update rule."""
    cfg = load_config("tiny")
    rng = np.random.default_rng(1)
    x = jnp.asarray(rng.normal(size=(10, 20, cfg.model.lane_in_chans)).astype(np.float32))
    r = jnp.asarray(rng.normal(size=(10, cfg.model.embed_dim)).astype(np.float32))
    enc = LaneEncoder(cfg.model, rngs=nnx.Rngs(3))
    graphdef, params, stats = nnx.split(enc, nnx.Param, nnx.BatchStat)

    def loss(p, f):
        m = nnx.merge(graphdef, p, stats, copy=True)
        return jnp.sum(f(m) * r)

    got = jax.grad(loss)(params, lambda m: m(x, train=True))
    want = jax.grad(loss)(params, lambda m: _reference(m, x, True, jnp))
    for (path, g), w in zip(jax.tree_util.tree_leaves_with_path(got), jax.tree.leaves(want)):
        # atol: the fc1 biases feed a BatchNorm, their gradient is 0 up to rounding
        assert float(jnp.max(jnp.abs(g - w))) <= 1e-4 * float(jnp.max(jnp.abs(w))) + 1e-5, \
            jax.tree_util.keystr(path)

    # running statistics: momentum update with the unbiased variance over all n*P points
    mean0, var0 = np.asarray(enc.first_conv.norm.mean[...]), np.asarray(enc.first_conv.norm.var[...])
    enc(x, train=True)
    h = np.asarray(x, np.float64) @ np.asarray(enc.first_conv.fc1.kernel[...], np.float64) \
        + np.asarray(enc.first_conv.fc1.bias[...], np.float64)
    rows = h.reshape(-1, h.shape[-1])
    m = cfg.model.bn_momentum
    np.testing.assert_allclose(enc.first_conv.norm.mean[...], (1 - m) * mean0 + m * rows.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(enc.first_conv.norm.var[...], (1 - m) * var0 + m * rows.var(0, ddof=1), rtol=1e-5, atol=1e-6)


def test_batchnorm_channel_axis_first_equals_last():
    """BatchNorm.over_axis(axis=0) on (C, ...) is BatchNorm on the transposed (..., C):
    outputs in training and eval, and running statistics."""
    x = jnp.asarray(np.random.default_rng(2).normal(size=(6, 40)).astype(np.float32))
    outs, stats = [], []
    for axis, inp, back in ((0, x, lambda y: y), (-1, x.T, lambda y: y.T)):
        bn = BatchNorm(6, eps=1e-5, momentum=0.1)
        bn.scale[...] = jnp.linspace(0.5, 1.5, 6)
        bn.bias[...] = jnp.linspace(-1.0, 1.0, 6)
        y = back(bn.over_axis(inp, axis, train=True))
        outs.append(y)
        stats.append((np.asarray(bn.mean[...]), np.asarray(bn.var[...])))
        outs.append(back(bn.over_axis(inp, axis, train=False)))
    np.testing.assert_allclose(outs[0], outs[2], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(outs[1], outs[3], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(stats[0][0], stats[1][0], rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(stats[0][1], stats[1][1], rtol=1e-6)
    assert not np.allclose(stats[0][1], 1.0)                            # the update happened
