"""pmjax.lane_encoder.LaneEncoder against a NumPy transcription of upstream's PointNet
(UPSTREAM_SPEC B.3): second_conv on concat([broadcast(max_P h), h]), BatchNorm batch statistics
in training, running statistics in eval."""

import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from pmcore.config import load_config
from pmjax.lane_encoder import LaneEncoder


def _np_point_mlp(mlp, x, train):
    w1, b1 = np.asarray(mlp.fc1.kernel[...], np.float64), np.asarray(mlp.fc1.bias[...], np.float64)
    h = x @ w1 + b1
    if train:
        mean, var = h.reshape(-1, h.shape[-1]).mean(0), h.reshape(-1, h.shape[-1]).var(0)
    else:
        mean, var = np.asarray(mlp.norm.mean[...]), np.asarray(mlp.norm.var[...])
    h = (h - mean) / np.sqrt(var + mlp.norm.eps) * np.asarray(mlp.norm.scale[...]) \
        + np.asarray(mlp.norm.bias[...])
    h = np.maximum(h, 0.0)
    return h @ np.asarray(mlp.fc2.kernel[...], np.float64) + np.asarray(mlp.fc2.bias[...])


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
    h = _np_point_mlp(enc.first_conv, x.astype(np.float64), train)
    g = np.broadcast_to(h.max(1, keepdims=True), h.shape)
    want = _np_point_mlp(enc.second_conv, np.concatenate([g, h], -1), train).max(1)
    got = np.asarray(enc(jnp.asarray(x), train=train))
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)
