"""Proper scores against scoringrules and closed forms, bootstrap coverage, k-fold splits."""

import numpy as np
import pytest
import scoringrules
from scipy import stats

from tvae import scoring


def _hand_made():
    """Three samples of two 2-D points, small enough to score by hand."""
    samples = np.array([[[0.0, 0.0], [1.0, 1.0]],
                        [[1.0, 0.0], [1.0, 3.0]],
                        [[0.0, 2.0], [2.0, 1.0]]])  # (S=3, K=2, D=2)
    truth = np.array([[0.0, 1.0], [1.0, 2.0]])
    return samples, truth


def _fair_energy(samples, y):
    """E|X - y| - 1/(2 S (S-1)) sum_{i != j} |X_i - X_j|, for one point."""
    s = len(samples)
    first = np.mean([np.linalg.norm(x - y) for x in samples])
    spread = sum(np.linalg.norm(a - b) for a in samples for b in samples) / (s * (s - 1))
    return first - 0.5 * spread


def test_energy_score_and_crps_match_the_library_and_the_formula():
    samples, truth = _hand_made()
    es = scoring.energy_score(samples, truth)
    assert es.shape == (2,)
    np.testing.assert_allclose(es, [_fair_energy(samples[:, k], truth[k]) for k in range(2)])
    for k in range(2):  # the library on one point at a time, in its own layout
        np.testing.assert_allclose(
            es[k], scoringrules.energy_score(truth[k], samples[:, k], estimator="fair"))
    c = scoring.crps(samples, truth)
    assert c.shape == (2, 2)
    for k in range(2):
        for d in range(2):
            x, y = samples[:, k, d], truth[k, d]
            np.testing.assert_allclose(c[k, d], scoringrules.crps_ensemble(y, x, estimator="fair"))
            np.testing.assert_allclose(c[k, d], _fair_energy(x[:, None], np.array([y])))


def test_crps_of_a_gaussian_ensemble_is_the_closed_form():
    # an ensemble at the normal's quantiles: no sampling error (the fair estimator is O(S²))
    samples = 0.3 + 2.0 * stats.norm.ppf((np.arange(2000) + 0.5) / 2000)[:, None, None]
    got = scoring.crps(samples, np.array([[1.0]]))[0, 0]
    assert got == pytest.approx(float(scoringrules.crps_normal(1.0, 0.3, 2.0)), rel=2e-3)


def test_a_sharper_correct_forecast_scores_better():
    rng = np.random.default_rng(1)
    truth = rng.normal(size=(200, 3))
    right = truth + rng.normal(scale=0.1, size=(30, 200, 3))
    wide = truth + rng.normal(scale=1.0, size=(30, 200, 3))
    assert scoring.energy_score(right, truth).mean() < scoring.energy_score(wide, truth).mean()


def test_measurement_samples_add_the_sensor_noise():
    rng = np.random.default_rng(2)
    draws = scoring.measurement_samples(np.zeros((20000, 1, 2)), np.array([0.01, 0.04]), rng)
    np.testing.assert_allclose(draws.std(axis=(0, 1)), [0.1, 0.2], rtol=0.02)


def test_central_coverage_of_calibrated_residuals_is_nominal():
    z = np.random.default_rng(3).normal(size=(50000, 3))
    levels = np.array([0.1, 0.5, 0.9, 0.99])
    np.testing.assert_allclose(scoring.central_coverage(z, levels), levels, atol=0.01)
    assert (scoring.central_coverage(2 * z, levels) < levels).all()  # over-confident: below


def test_bootstrap_intervals_cover_the_true_mean_at_about_the_nominal_rate():
    """200 data sets of 40 "flights" with 5-30 points each, true mean 1.5; 90 % intervals."""
    rng = np.random.default_rng(4)
    hits = 0
    for rep in range(200):
        counts = rng.integers(5, 31, size=40).astype(float)
        flight_effect = rng.normal(0, 0.3, size=40)  # points of one flight are correlated
        sums = np.array([rng.normal(1.5 + e, 0.5, size=int(n)).sum()
                         for e, n in zip(flight_effect, counts, strict=True)])
        low, high = scoring.bootstrap_ci(sums, counts, level=0.9, n_resamples=1000, seed=rep)
        assert low <= sums.sum() / counts.sum() <= high
        hits += low <= 1.5 <= high
    assert 0.85 <= hits / 200 <= 0.95


def test_bootstrap_of_a_constant_statistic_is_a_point():
    assert scoring.bootstrap_ci(np.full(10, 3.0), np.full(10, 3.0)) == (1.0, 1.0)
    with pytest.raises(ValueError, match="at least 2 scored flights"):
        scoring.bootstrap_ci(np.ones(1), np.ones(1))
    # unscored flights (count 0) are left out, not resampled into 0/0 intervals of NaN
    sums, counts = np.r_[np.zeros(18), 1.0, 3.0], np.r_[np.zeros(18), 1.0, 1.0]
    low, high = scoring.bootstrap_ci(sums, counts, n_resamples=200)
    assert np.isfinite([low, high]).all() and 1.0 <= low <= high <= 3.0
    assert scoring.bootstrap_ci(sums, counts, n_resamples=200) == \
        scoring.bootstrap_ci(sums[18:], counts[18:], n_resamples=200)
    with pytest.raises(ValueError, match="confidence level"):
        scoring.bootstrap_ci(np.ones(5), np.ones(5), level=90)


def test_paired_ratio_cancels_the_shared_flight_difficulty():
    rng = np.random.default_rng(5)
    difficulty = rng.lognormal(0, 1, size=30)  # flights differ a lot, both models alike
    counts = np.full(30, 10.0)
    a = (0.8 * difficulty * counts * rng.normal(1, 0.01, 30), counts)
    b = (difficulty * counts, counts)
    ratio = a[0].sum() / b[0].sum()
    low, high = scoring.paired_ratio_ci(a, b)
    assert low < ratio < high and high - low < 0.01
    ci_a, ci_b = scoring.bootstrap_ci(*a), scoring.bootstrap_ci(*b)
    assert ci_a[1] > ci_b[0]  # unpaired, the two intervals overlap
    with pytest.raises(ValueError, match="same flights"):
        scoring.paired_ratio_ci(a, (b[0][:5], b[1][:5]))


def test_kfold_splits_are_disjoint_and_cover_every_flight_once():
    ids = [f"flight{i}" for i in range(158)]
    folds = scoring.kfold_splits(ids, 5, seed=0)
    assert len(folds) == 5
    assert sorted(sum(folds, [])) == sorted(ids)  # every flight exactly once
    assert {len(f) for f in folds} <= {31, 32}
    assert folds == scoring.kfold_splits(ids, 5, seed=0)
    assert folds != scoring.kfold_splits(ids, 5, seed=1)
    for bad in (1, 159, 2.5, True):
        with pytest.raises(ValueError, match="folds must be"):
            scoring.kfold_splits(ids, bad)
    with pytest.raises(ValueError, match="distinct"):
        scoring.kfold_splits(["a", "a", "b"], 2)


def test_normal_ppf_levels_are_the_sigma_convention():
    # ±1σ is the 68.27 % central interval: the coverage curve and the ±kσ numbers agree
    z = np.array([[0.99], [1.01]])
    level = 2 * stats.norm.cdf(1.0) - 1
    assert scoring.central_coverage(z, [level - 1e-6]).item() == 0.5
