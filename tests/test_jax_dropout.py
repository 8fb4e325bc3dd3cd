"""pmjax.layers.keep_mask / dropout / drop_path: the counter-based masks keep dropout's
statistics (keep rate, independence across entries and keys) and its scaling and gradient."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pmjax.layers import drop_path, dropout, keep_mask

N = 1 << 20


def _sigmas(count, n, prob):
    return abs(count - n * prob) / np.sqrt(n * prob * (1 - prob))


@pytest.mark.parametrize("impl", ["threefry2x32", "rbg"])
@pytest.mark.parametrize("p", [0.1, 0.2, 0.5])
def test_keep_rate_and_independence(impl, p):
    k1, k2 = jax.random.split(jax.random.key(3, impl=impl))
    a = np.asarray(keep_mask((N,), p, k1))
    b = np.asarray(keep_mask((N,), p, k2))
    q = 1.0 - p
    assert _sigmas(a.sum(), N, q) < 5, a.mean()
    # neighbouring entries and two split keys: joint keep rate (1 - p)^2
    assert _sigmas((a[1:] & a[:-1]).sum(), N - 1, q * q) < 6
    assert _sigmas((a & b).sum(), N, q * q) < 6
    # same key, same mask; a 2-D shape is the flat mask reshaped
    np.testing.assert_array_equal(a.reshape(1024, 1024), keep_mask((1024, 1024), p, k1))
    # stride correlations (rows of a (B, S, D) tensor): entries D apart
    for d in (2, 32, 128):
        assert _sigmas((a[d:] & a[:-d]).sum(), N - d, q * q) < 6, d


def test_raw_uint32_key_and_edge_rates():
    raw = jnp.asarray([0, 7], jnp.uint32)
    m = keep_mask((4096,), 0.25, raw)
    assert 0.70 < float(m.mean()) < 0.80
    assert bool(keep_mask((4096,), 0.0, raw).all())
    assert not bool(keep_mask((4096,), 1.0, raw).any())


def test_dropout_scale_and_gradient():
    key = jax.random.key(0)
    x = jnp.full((256, 512), 3.0)
    y = dropout(x, 0.2, key)
    vals = set(np.unique(np.asarray(y)).round(5).tolist())
    assert vals <= {0.0, round(3.0 / 0.8, 5)}
    assert abs(float(y.mean()) - 3.0) < 0.05
    keep = np.asarray(keep_mask(x.shape, 0.2, key))
    np.testing.assert_array_equal(np.asarray(y) != 0, keep)
    g = jax.grad(lambda x: dropout(x, 0.2, key).sum())(x)
    np.testing.assert_allclose(np.asarray(g), keep / 0.8, rtol=1e-6)
    assert dropout(x, 0.2, None) is x and dropout(x, 0.0, key) is x
    assert not bool(dropout(x, 1.0, key).any())


def test_drop_path_is_per_sample():
    x = jnp.ones((4096, 3, 5))
    y = np.asarray(drop_path(x, 0.3, jax.random.key(1)))
    per = y.reshape(4096, -1)
    assert (per.min(1) == per.max(1)).all()           # a whole sample is kept or dropped
    kept = per[:, 0] > 0
    assert _sigmas(kept.sum(), 4096, 0.7) < 5
    np.testing.assert_allclose(per[kept], 1 / 0.7, rtol=1e-6)


@pytest.mark.parametrize("impl", ["threefry2x32", "rbg"])
def test_split_key_children_are_independent(impl):
    """split_key's salted children and split_key_array's seeds (no threefry): deterministic,
    siblings, nested grandchildren and array seeds give masks with the keep rate and pairwise
    joint rate q^2, and neither lowers to a while loop."""
    from pmjax.prng import split_key, split_key_array

    parent = jax.random.key(11, impl=impl)
    kids = split_key(parent, 4)
    grand = split_key(kids[0], 2) + split_key(kids[1], 2)
    rows = split_key_array(parent, 3)
    assert rows.shape == (3, 2) and len({tuple(r) for r in np.asarray(rows).tolist()}) == 3
    keys = kids + grand + [rows[0], rows[1]] + split_key(rows[2], 2) + [parent]
    p, q = 0.2, 0.8
    masks = [np.asarray(keep_mask((N,), p, k)) for k in keys]
    np.testing.assert_array_equal(masks[2], np.asarray(keep_mask((N,), p, split_key(parent, 4)[2])))
    for i, a in enumerate(masks):
        assert _sigmas(a.sum(), N, q) < 5
        for b in masks[i + 1:]:
            assert _sigmas((a & b).sum(), N, q * q) < 6
    f = lambda k: (keep_mask((8,), p, split_key(split_key(k, 3)[1], 2)[0]), split_key_array(k, 4))
    assert "while" not in jax.jit(f).lower(parent).as_text()
    assert split_key(None, 3) == [None, None, None] and split_key_array(None, 2) is None
