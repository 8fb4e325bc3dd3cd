"""pmjax.layers.Conv1d (im2col at every stride) against torch's F.conv1d,
values and gradients, at the agent encoder's shapes."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
from flax import nnx

from pmjax.layers import Conv1d


@pytest.mark.parametrize("c_in,c_out,stride,bias,L", [(4, 32, 1, True, 30), (32, 64, 2, False, 30),
                                                       (64, 128, 2, False, 15), (128, 128, 1, True, 8)])
def test_conv1d_matches_torch(c_in, c_out, stride, bias, L):
    conv = Conv1d(c_in, c_out, 3, stride=stride, padding=1, bias=bias, rngs=nnx.Rngs(0))
    x = np.random.default_rng(0).normal(size=(5, L, c_in)).astype(np.float32)
    g = np.random.default_rng(1).normal(size=(5, (L + 2 - 3) // stride + 1, c_out)).astype(np.float32)

    graphdef, state = nnx.split(conv)

    y, vjp = jax.vjp(lambda st, x: nnx.merge(graphdef, st)(x), state, jnp.asarray(x))
    dstate, dx = vjp(jnp.asarray(g))
    kernel, dk = conv.kernel[...], dstate["kernel"][...]

    tw = torch.tensor(np.asarray(kernel).transpose(2, 1, 0), requires_grad=True)   # (O, I, K)
    tx = torch.tensor(x.transpose(0, 2, 1), requires_grad=True)                    # (B, I, L)
    tb = torch.tensor(np.asarray(conv.bias[...])) if bias else None
    ty = torch.nn.functional.conv1d(tx, tw, tb, stride=stride, padding=1)
    ty.backward(torch.tensor(g.transpose(0, 2, 1)))
    np.testing.assert_allclose(np.asarray(y), ty.detach().numpy().transpose(0, 2, 1), atol=1e-5)
    np.testing.assert_allclose(np.asarray(dx), tx.grad.numpy().transpose(0, 2, 1), atol=1e-4)
    np.testing.assert_allclose(np.asarray(dk), tw.grad.numpy().transpose(2, 1, 0), atol=1e-4)
