"""pmjax.layers.Linear (item 23: the product on rows) against nnx.Linear and a NumPy
reference: outputs, input and parameter gradients, for 1-D to 4-D inputs; same leaves."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from pmjax.layers import Linear, linear


@pytest.mark.parametrize("shape", [(5,), (7, 5), (3, 4, 5), (2, 3, 4, 5)])
def test_linear_on_rows_equals_last_axis_product(shape):
    rng = np.random.default_rng(0)
    x = rng.normal(size=shape).astype(np.float32)
    dy = rng.normal(size=shape[:-1] + (6,)).astype(np.float32)
    lin = linear(5, 6, init="torch", rngs=nnx.Rngs(0))
    assert isinstance(lin, Linear)
    ref = nnx.Linear(5, 6, rngs=nnx.Rngs(1))
    nnx.update(ref, nnx.state(lin))
    assert jax.tree.structure(nnx.state(ref)) == jax.tree.structure(nnx.state(lin))

    k, b = np.asarray(lin.kernel[...], np.float64), np.asarray(lin.bias[...], np.float64)
    want = x.astype(np.float64) @ k + b
    got = np.asarray(lin(jnp.asarray(x)))
    assert got.shape == shape[:-1] + (6,)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)

    def grads(m):
        g, s = nnx.split(m)
        f = lambda s, x: jnp.sum(nnx.merge(g, s)(x) * dy)
        return jax.grad(f, argnums=(0, 1))(s, jnp.asarray(x))

    (gs, gx), (rs, rx) = grads(lin), grads(ref)
    rows, drows = x.reshape(-1, 5).astype(np.float64), dy.reshape(-1, 6).astype(np.float64)
    np.testing.assert_allclose(gs["kernel"][...], rows.T @ drows, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(gs["bias"][...], drows.sum(0), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(gx, (drows @ k.T).reshape(x.shape), rtol=1e-5, atol=1e-5)
    for a, r in zip(jax.tree.leaves((gs, gx)), jax.tree.leaves((rs, rx))):
        np.testing.assert_allclose(a, r, rtol=1e-6, atol=1e-6)
