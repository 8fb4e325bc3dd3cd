"""pmcore.metrics against av2's official metric functions and hand-computed cases."""

import numpy as np
import pytest
from av2.datasets.motion_forecasting.eval.metrics import (compute_ade, compute_brier_fde,
                                                          compute_fde,
                                                          compute_is_missed_prediction)

from pmcore.config import load_config
from pmcore.metrics import (MetricAccumulator, brier_min_fde, brier_min_fde_upstream,
                            forecast_metric_values, forecast_metrics, miss_rate, min_ade, min_fde,
                            softmax)

B, K, F = 40, 6, 60


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(0)
    gt = np.cumsum(rng.normal(size=(B, F, 2)), 1)
    pred = gt[:, None] + rng.normal(scale=rng.uniform(0.5, 8.0, (B, K, 1, 1)), size=(B, K, F, 2))
    logits = rng.normal(size=(B, K)) * 2
    return pred, gt, logits


def _top(logits_b, k):
    return np.argsort(-logits_b, kind="stable")[:k]


@pytest.mark.parametrize("k", [1, 3, 6])
def test_min_ade_fde_match_av2(data, k):
    pred, gt, logits = data
    ade = [compute_ade(pred[b, _top(logits[b], k)], gt[b]).min() for b in range(B)]
    fde = [compute_fde(pred[b, _top(logits[b], k)], gt[b]).min() for b in range(B)]
    np.testing.assert_allclose(min_ade(pred, gt, logits, k), ade, atol=1e-6)
    np.testing.assert_allclose(min_fde(pred, gt, logits, k), fde, atol=1e-6)
    # probabilities rank the modes like their logits
    np.testing.assert_allclose(min_ade(pred, gt, softmax(logits), k), ade, atol=1e-6)


@pytest.mark.parametrize("k", [1, 6])
def test_miss_rate_matches_av2(data, k):
    pred, gt, logits = data
    for thr in (2.0, 5.0):
        want = [compute_is_missed_prediction(pred[b, _top(logits[b], k)], gt[b], thr).all()
                for b in range(B)]
        got = miss_rate(pred, gt, logits, thr, k)
        np.testing.assert_array_equal(got, np.array(want, float))
        assert 0 < got.mean() < 1  # the random data has hits and misses
    # upstream: all K modes, order irrelevant
    all_modes = [compute_is_missed_prediction(pred[b], gt[b], 2.0).all() for b in range(B)]
    np.testing.assert_array_equal(miss_rate(pred, gt, logits, 2.0), np.array(all_modes, float))


@pytest.mark.parametrize("k", [3, 6])
def test_brier_min_fde_official_and_upstream(data, k):
    pred, gt, logits = data
    p = softmax(logits)
    want, want_up = [], []
    for b in range(B):
        idx = _top(logits[b], k)
        fde = compute_fde(pred[b, idx], gt[b])
        brier = compute_brier_fde(pred[b, idx], gt[b], p[b, idx])
        want.append(brier[fde.argmin()])
        want_up.append(brier.min())
    got = brier_min_fde(pred, gt, logits, k)
    got_up = brier_min_fde_upstream(pred, gt, logits, k)
    np.testing.assert_allclose(got, want, atol=1e-6)
    np.testing.assert_allclose(got_up, want_up, atol=1e-6)
    assert (got_up <= got + 1e-12).all() and (got_up < got - 1e-3).any()
    np.testing.assert_allclose(brier_min_fde(pred, gt, None, k, probs=p), want, atol=1e-6)


def test_hand_computed_two_modes():
    gt = np.zeros((1, 2, 2))
    gt[0, :, 0] = [1.0, 2.0]
    pred = np.zeros((1, 2, 2, 2))
    pred[0, 0, :, 0] = [1.0, 5.0]       # errors 0, 3 -> ADE 1.5, FDE 3
    pred[0, 1, :, 0] = [3.0, 3.0]       # errors 2, 1 -> ADE 1.5, FDE 1
    logits = np.log([[0.8, 0.2]])       # mode 0 first
    assert min_fde(pred, gt, logits, 1)[0] == pytest.approx(3.0)
    assert min_fde(pred, gt, logits, 2)[0] == pytest.approx(1.0)
    assert min_ade(pred, gt, logits, 1)[0] == pytest.approx(1.5)
    assert miss_rate(pred, gt, logits, 2.0, 1)[0] == 1.0 and miss_rate(pred, gt, logits, 2.0)[0] == 0
    assert brier_min_fde(pred, gt, logits, 2)[0] == pytest.approx(1.0 + 0.8 ** 2)
    assert brier_min_fde_upstream(pred, gt, logits, 2)[0] == pytest.approx(min(3 + .04, 1 + .64))


def test_forecast_metrics_keys_and_accumulator(data):
    pred, gt, logits = data
    ev = load_config("pangumotion").eval
    m = forecast_metrics(pred, logits, gt, ev)
    assert set(m) == {"minADE1", "minFDE1", "minADE6", "minFDE6", "MR6", "brier_minFDE6",
                      "brier_minFDE6_upstream"}
    assert m["minADE6"] == pytest.approx(min_ade(pred, gt, logits, 6).mean())
    assert m["MR6"] == pytest.approx(miss_rate(pred, gt, logits, 2.0).mean())
    a, b = MetricAccumulator(), MetricAccumulator()
    a.update(pred[:13], logits[:13], gt[:13], ev)
    b.update(pred[13:], logits[13:], gt[13:], ev)
    names, arr = b.state()
    merged = a.merge(MetricAccumulator.from_state(names, arr)).compute()
    assert merged.keys() == m.keys()
    for k in m:
        assert merged[k] == pytest.approx(m[k], abs=1e-12)
    assert a.counts["minADE1"] == B
    vals = forecast_metric_values(pred, logits, gt, ev)
    assert all(v.shape == (B,) for v in vals.values())


def test_bad_shapes_are_rejected(data):
    pred, gt, logits = data
    with pytest.raises(ValueError, match=r"\(B, K, F, 2\)"):
        min_ade(pred[:, :, :10], gt, logits, 6)


def test_nan_prediction_is_a_miss(data):
    """A scene whose modes are NaN misses (it must never count as a hit in MR)."""
    pred, gt, logits = data
    bad = pred.copy()
    bad[0] = np.nan
    good = miss_rate(pred, gt, logits, 2.0)
    got = miss_rate(bad, gt, logits, 2.0)
    assert got[0] == 1.0
    np.testing.assert_array_equal(got[1:], good[1:])
