"""pmjax.agent_encoder.AgentEncoder computes only the FPN steps its last output depends on:
equal to the whole FPN (every lateral map, full interpolations, fpn_conv, last step)."""

import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from pmcore.config import load_config
from pmjax.agent_encoder import AgentEncoder, fpn_suffix_starts, interpolate_linear, level_lengths


def _full_fpn(enc, x):
    x = enc.embed(x)
    outs = []
    for level, norm in zip(enc.levels, enc.norms):
        x, xo = level(x)
        outs.append(norm(xo))
    lat = [conv(o) for conv, o in zip(enc.lateral_convs, outs)]
    for i in range(len(lat) - 1, 0, -1):
        lat[i - 1] = lat[i - 1] + interpolate_linear(lat[i], lat[i - 1].shape[1])
    return enc.fpn_conv(lat[0])[:, -1]


@pytest.mark.parametrize("T", [30, pytest.param(50, marks=pytest.mark.heavy)])  # same code at both
def test_trimmed_fpn_equals_full(T):
    cfg = load_config("tiny")
    enc = AgentEncoder(cfg.model, rngs=nnx.Rngs(0))
    x = jnp.asarray(np.random.default_rng(T).normal(size=(6, T, cfg.model.agent_in_chans)),
                    jnp.float32)
    want = np.asarray(_full_fpn(enc, x))
    got = np.asarray(enc(x))
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_suffix_starts_at_the_paper_lengths():
    # 30 -> 15 -> 8: the last step reads level-0 steps 28, 29, which interpolate level-1
    # steps 13, 14 (src 13.75, 14.25), which interpolate level-2 steps 6, 7
    assert fpn_suffix_starts(level_lengths(30, 3)) == [28, 13, 6]
