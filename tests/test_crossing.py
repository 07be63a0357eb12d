"""Forecast summaries: quantiles, intervals, and hitting-plane crossings on known trajectories."""

import numpy as np
import pytest

from tvae.forecast import Forecast


def _lines(times, start, velocity):
    """Samples moving on straight lines: start, velocity (S, D) → (S, K, D)."""
    return (start[:, None] + velocity[:, None] * times[None, :, None]).astype(np.float32)


def test_straight_lines_cross_where_and_when_expected():
    rng = np.random.default_rng(0)
    times = np.linspace(0.0, 1.0, 101)
    start = np.c_[rng.normal(0, 0.1, 200), rng.normal(-1.0, 0.05, 200), np.full(200, 0.3)]
    vel = np.c_[rng.normal(0.5, 0.1, 200), rng.normal(4.0, 0.3, 200), np.zeros(200)]
    f = Forecast(times, _lines(times, start, vel), np.full(3, 1e-4))
    c = f.crossing("y", 0.3)
    t_true = (0.3 - start[:, 1]) / vel[:, 1]  # all within [0, 1]
    x_true = start + vel * t_true[:, None]
    assert c.direction == 1 and c.probability == 1.0
    np.testing.assert_allclose(c.times, t_true, atol=1e-5)  # linear motion: exact
    np.testing.assert_allclose(c.positions, x_true, atol=1e-5)
    assert c.time_mean == pytest.approx(t_true.mean(), abs=1e-5)
    assert c.time_var == pytest.approx(t_true.var(ddof=1), rel=1e-3)
    np.testing.assert_allclose(c.position_mean, x_true.mean(0), atol=1e-5)
    np.testing.assert_allclose(c.position_cov, np.cov(x_true.T), atol=1e-6)
    np.testing.assert_allclose(c.positions[:, 1], 0.3, atol=1e-6)


def test_first_crossing_in_the_direction_of_travel():
    """A ball thrown up crosses z = 0.5 going up, then coming down: the mean travels down
    over these times, so by default the downward crossing is the one reported."""
    times = np.linspace(0.0, 1.2, 217)
    vz = np.array([3.0, 3.2, 3.4])
    z = 0.3 + vz[:, None] * times - 4.905 * times**2
    samples = np.stack([np.zeros_like(z), times[None].repeat(3, 0), z], -1).astype(np.float32)
    f = Forecast(times, samples, np.zeros(3))
    down = f.crossing(2, 0.5)
    root = (vz + np.sqrt(vz**2 - 4 * 4.905 * 0.2)) / (2 * 4.905)  # the later root
    assert down.direction == -1
    np.testing.assert_allclose(down.times, root, atol=1e-4)  # chord error ~ g dt² / 8
    up = f.crossing("z", 0.5, direction=1)
    np.testing.assert_allclose(up.times, (vz - np.sqrt(vz**2 - 4 * 4.905 * 0.2)) / (2 * 4.905),
                               atol=1e-4)


def test_samples_that_never_cross():
    times = np.linspace(0.0, 1.0, 11)
    start = np.array([[0.0, 0.0, 0.0], [0.0, 0.5, 0.0], [0.0, 2.0, 0.0], [0.0, -5.0, 0.0]])
    vel = np.array([[0.0, 1.0, 0.0], [0.0, 1.0, 0.0], [0.0, 1.0, 0.0], [0.0, 1.0, 0.0]])
    f = Forecast(times, _lines(times, start, vel), np.zeros(3))
    c = f.crossing("y", 1.0)  # sample 2 starts beyond the plane, sample 3 never gets there
    assert c.probability == 0.5
    assert np.isnan(c.times[2:]).all() and np.isfinite(c.times[:2]).all()
    none = f.crossing("y", 10.0)
    assert none.probability == 0.0 and np.isnan(none.time_mean) and np.isnan(none.time_var)
    assert np.isnan(none.position_mean).all() and np.isnan(none.position_cov).all()
    one = f.crossing("y", 1.49)  # only sample 1 (0.5 → 1.5) crosses
    assert one.probability == 0.25 and np.isfinite(one.time_mean) and np.isnan(one.time_var)
    with pytest.raises(ValueError, match="axis must be one of"):
        f.crossing("w", 1.0)
    with pytest.raises(ValueError, match="direction"):
        f.crossing("y", 1.0, direction=0)


def test_a_sample_on_the_plane_at_the_first_time_reaches_it_there():
    times = np.linspace(0.0, 1.0, 11)
    start = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 0.0], [0.0, 2.0, 0.0]])  # on, before, past
    f = Forecast(times, _lines(times, start, np.tile([0.0, 1.0, 0.0], (3, 1))), np.zeros(3))
    c = f.crossing("y", 1.0)
    assert c.probability == pytest.approx(2 / 3)
    np.testing.assert_allclose(c.times[:2], [0.0, 1.0], atol=1e-6)
    assert np.isnan(c.times[2])
    np.testing.assert_allclose(c.positions[0], start[0])


def test_non_finite_samples_neither_cross_nor_turn_the_direction():
    """A forecast built by hand with NaN samples: the direction of travel is that of the finite
    samples' mean (a NaN in the plain mean would compare False and turn it round), a NaN
    sample does not cross where it is NaN, and with no finite sample at an end the direction
    must be given."""
    times = np.linspace(0.0, 1.0, 11)
    samples = _lines(times, np.zeros((4, 3)), np.tile([0.0, 1.0, 0.0], (4, 1)))
    samples[0, -1, 1] = np.nan  # crosses y = 0.45 before its NaN
    samples[1, :, 1] = np.nan  # never finite
    c = Forecast(times, samples, np.zeros(3)).crossing("y", 0.45)
    assert c.direction == 1 and c.probability == 0.75 and np.isnan(c.times[1])
    np.testing.assert_allclose(c.times[[0, 2, 3]], 0.45, atol=1e-6)
    samples = samples.copy()  # (the Forecast made its samples read-only)
    samples[:, -1, 1] = np.nan
    f = Forecast(times, samples, np.zeros(3))
    with pytest.raises(ValueError, match="direction of travel is unknown.*give direction"):
        f.crossing("y", 0.45)
    assert f.crossing("y", 0.45, direction=1).probability == 0.75


def test_quantiles_intervals_and_lazy_moments():
    rng = np.random.default_rng(1)
    samples = rng.normal(size=(4001, 5, 3)).astype(np.float32)
    times = np.arange(5) * 0.1
    f = Forecast(times, samples, np.full(3, 0.25))
    times[0] = 99.0  # the caller's array is not the forecast's
    assert f.times[0] == 0.0 and not f.samples.flags.writeable
    assert "mean" not in vars(f)  # nothing computed before it is asked for
    np.testing.assert_allclose(f.quantile(0.5), np.median(samples, 0))
    low, high = f.interval(0.9)
    inside = ((samples >= low) & (samples <= high)).mean()
    assert inside == pytest.approx(0.9, abs=0.002)
    np.testing.assert_allclose(f.std, samples.std(0, ddof=1), rtol=1e-4)
    np.testing.assert_allclose(f.measurement_cov - f.cov, np.broadcast_to(np.eye(3) * 0.25,
                                                                        (5, 3, 3)), atol=1e-7)
    assert f.quantile([0.1, 0.9]).shape == (2, 5, 3)
    with pytest.raises(ValueError, match="quantile levels"):
        f.quantile(1.5)
    with pytest.raises(ValueError, match="interval level"):
        f.interval(1.0)
    # the cached summaries are read-only too: cov and std are computed from the mean
    assert not any(a.flags.writeable for a in (f.mean, f.cov, f.std, f.measurement_cov))


def test_unsorted_forecast_times_cross_in_time_order():
    """`predict` accepts unsorted prediction times; a crossing follows time, not the order
    in which the times were asked for (the default direction too)."""
    rng = np.random.default_rng(2)
    times = np.linspace(0.0, 1.0, 51)
    start = np.c_[np.zeros(20), rng.normal(2.0, 0.05, 20), np.zeros(20)]
    vel = np.c_[np.zeros(20), rng.normal(-3.0, 0.2, 20), np.zeros(20)]
    samples = _lines(times, start, vel)
    order = rng.permutation(len(times))
    sorted_ = Forecast(times, samples, np.zeros(3)).crossing("y", 0.5)
    shuffled = Forecast(times[order], samples[:, order], np.zeros(3)).crossing("y", 0.5)
    assert shuffled.direction == sorted_.direction == -1
    np.testing.assert_array_equal(shuffled.times, sorted_.times)
    np.testing.assert_array_equal(shuffled.positions, sorted_.positions)
    np.testing.assert_allclose(sorted_.times, (0.5 - start[:, 1]) / vel[:, 1], atol=1e-5)


def test_bad_forecast_arguments_name_the_problem():
    times = np.linspace(0.0, 1.0, 11)
    samples = _lines(times, np.zeros((4, 3)), np.ones((4, 3)))
    f = Forecast(times, samples, np.zeros(3))
    for bad, match in [({"axis": True}, "axis"), ({"direction": True}, "direction"),
                       ({"direction": 1.0}, "direction"), ({"value": "0.5"}, "value"),
                       ({"value": np.nan}, "value"), ({"value": [0.5]}, "value")]:
        with pytest.raises(ValueError, match=match):
            f.crossing(**{"axis": "y", "value": 0.5, **bad})
    assert type(f.crossing("y", 0.5, direction=np.int64(1)).direction) is int
    for level in (np.array([0.5]), "0.5", True, np.nan):
        with pytest.raises(ValueError, match="interval level"):
            f.interval(level)
    with pytest.raises(ValueError, match="quantile levels"):
        f.quantile("0.5")
    assert f.quantile(0.5).dtype == np.float32 and f.interval(0.5)[0].dtype == np.float32
    with pytest.raises(ValueError, match="times must be a non-empty 1-D"):
        Forecast(0.5, samples[:, :1], np.zeros(3))
    with pytest.raises(ValueError, match="times must be a non-empty 1-D"):
        Forecast(np.empty(0), samples[:, :0], np.zeros(3))
    with pytest.raises(ValueError, match="samples must be a float array"):
        Forecast(times, samples.tolist(), np.zeros(3))
    with pytest.raises(ValueError, match=r"noise_var must have one variance per axis \(3,\)"):
        Forecast(times, samples, np.zeros(2))
    for bad in ([-5.0, 0.0, 0.0], [np.nan, 0.0, 0.0]):  # (had given a negative / NaN covariance)
        with pytest.raises(ValueError, match="noise_var must be finite variances >= 0"):
            Forecast(times, samples, bad)
