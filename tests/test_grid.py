"""Putting timed observations on the grid: regular, irregular, repeated and missing."""

import numpy as np

from tvae.grid import grid_span, to_grid


def test_regular_observations_fill_the_leading_steps():
    dt = 0.01
    times = 5.0 + np.arange(4) * dt  # any clock
    obs = np.arange(12.0).reshape(4, 3)
    values, mask = to_grid(times, obs, 5.0, dt, 10)
    assert values.shape == (10, 3) and mask.shape == (10,)
    np.testing.assert_array_equal(mask, [1, 1, 1, 1, 0, 0, 0, 0, 0, 0])
    np.testing.assert_allclose(values[:4], obs)
    assert (values[4:] == 0).all()


def test_irregular_times_go_to_the_nearest_step_and_leave_gaps():
    dt = 1 / 180
    times = np.array([0.0, 1.1 * dt, 3.9 * dt, 7.02 * dt])  # jitter and dropped frames
    obs = np.ones((4, 2)) * np.arange(1, 5)[:, None]
    values, mask = to_grid(times, obs, 0.0, dt, 9)
    np.testing.assert_array_equal(np.flatnonzero(mask), [0, 1, 4, 7])
    np.testing.assert_allclose(values[[0, 1, 4, 7], 0], [1, 2, 3, 4])


def test_repeated_time_stamps_are_averaged():
    dt = 0.01
    times = np.array([0.0, 0.01, 0.01, 0.02])
    obs = np.array([[0.0], [1.0], [3.0], [4.0]])
    values, mask = to_grid(times, obs, 0.0, dt, 5)
    np.testing.assert_array_equal(mask, [1, 1, 1, 0, 0])
    np.testing.assert_allclose(values[:3, 0], [0.0, 2.0, 4.0])


def test_nan_rows_are_missing_and_out_of_range_rows_are_dropped():
    times = np.array([-0.02, 0.0, 0.01, 0.02, 0.5])
    obs = np.array([[9.0], [1.0], [np.nan], [3.0], [9.0]])
    values, mask = to_grid(times, obs, 0.0, 0.01, 4)
    np.testing.assert_array_equal(mask, [1, 0, 1, 0])
    np.testing.assert_allclose(values[:, 0], [1.0, 0.0, 3.0, 0.0])


def test_grid_span_counts_steps_from_the_first_time():
    assert grid_span(np.array([2.0, 2.01, 2.05]), 0.01) == 6
