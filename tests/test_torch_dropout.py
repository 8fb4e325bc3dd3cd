"""pmtorch.layers.dropout / keep_mask: the cheap CPU dropout keeps F.dropout's semantics."""

import math

import pytest
import torch

from pmtorch.layers import dropout, keep_mask


@pytest.mark.parametrize("p", [0.2, 0.5, 0.05])
def test_keep_fraction_per_lane(p):
    """Each entry is dropped with probability p, in every 16-bit lane of the 64-bit draws
    (a lane using the always-zero top bit of int64 random_() would keep 100 % or 50 %)."""
    torch.manual_seed(0)
    n = 1 << 20
    keep = keep_mask((n,), p).float()
    sd = math.sqrt(p * (1 - p) / (n // 4))
    lanes = keep.view(-1, 4).mean(0)
    assert torch.all((lanes - (1 - p)).abs() < 5 * sd), lanes
    # neighbouring entries independent: P(both kept) = (1-p)^2
    both = (keep[0::2] * keep[1::2]).mean()
    assert abs(float(both) - (1 - p) ** 2) < 5 * math.sqrt((1 - p) ** 2 / (n // 2))


def test_dropout_values_scale_and_gradient():
    torch.manual_seed(1)
    x = torch.randn(64, 33, 17, requires_grad=True)
    y = dropout(x, 0.2, True)
    kept = y != 0
    torch.testing.assert_close(y[kept], x[kept] / 0.8)
    assert 0.75 < kept.float().mean() < 0.85
    g = torch.randn_like(x)
    y.backward(g)
    torch.testing.assert_close(x.grad, torch.where(kept, g / 0.8, 0.0))
    # identity when not training or p == 0; all zero at p = 1
    assert dropout(x, 0.2, False) is x and dropout(x, 0.0, True) is x
    assert torch.count_nonzero(dropout(x, 1.0, True)) == 0


def test_reproducible_under_manual_seed_and_fresh_per_call():
    x = torch.ones(1000)
    torch.manual_seed(7)
    a, b = dropout(x, 0.3, True), dropout(x, 0.3, True)
    torch.manual_seed(7)
    assert torch.equal(a, dropout(x, 0.3, True))
    assert not torch.equal(a, b)


def test_expected_value_preserved():
    torch.manual_seed(2)
    x = torch.full((1 << 18,), 3.0)
    assert abs(float(dropout(x, 0.4, True).mean()) - 3.0) < 0.03


def test_consecutive_masks_independent():
    """Each call seeds its own generator from torch's: two consecutive masks (and a mask
    against itself shifted by one word) are independent, P(both kept) = (1-p)^2."""
    torch.manual_seed(3)
    n, p = 1 << 20, 0.3
    a, b = keep_mask((n,), p).float(), keep_mask((n,), p).float()
    tol = 5 * math.sqrt((1 - p) ** 2 / n)
    assert abs(float((a * b).mean()) - (1 - p) ** 2) < tol
    assert abs(float((a[4:] * a[:-4]).mean()) - (1 - p) ** 2) < tol
