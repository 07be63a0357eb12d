"""Mapping timed observations onto the model's fixed time grid.

A trajectory is represented on a grid of step `dt` starting at its first time stamp: values
(n_steps, D) with zeros where nothing was observed, and a boolean mask (n_steps,). Time stamps
are real numbers and need not be regular: each observation goes to the nearest grid step, and
several observations landing on one step (repeated time stamps, a camera faster than the grid)
are averaged. NaN rows are missing observations and are skipped.
"""

from __future__ import annotations

import numpy as np


def grid_index(times: np.ndarray, t_start: float, dt: float) -> np.ndarray:
    """Nearest grid step of each time (int64), counting from `t_start`."""
    return np.rint((np.asarray(times, dtype=np.float64) - t_start) / dt).astype(np.int64)


def to_grid(
    times: np.ndarray, values: np.ndarray, t_start: float, dt: float, n_steps: int
) -> tuple[np.ndarray, np.ndarray]:
    """Put observations on a grid of `n_steps` steps of `dt` from `t_start`.

    times: (N,) seconds; values: (N, D), NaN rows = missing. Observations outside the grid are
    dropped; callers that must not drop data check the range first.
    Returns values (n_steps, D) float64 and mask (n_steps,) bool.
    """
    values = np.asarray(values, dtype=np.float64)
    dim = values.shape[1]
    idx = grid_index(times, t_start, dt)
    keep = (idx >= 0) & (idx < n_steps) & np.isfinite(values).all(axis=1)
    idx, values = idx[keep], values[keep]
    sums = np.zeros((n_steps, dim))
    if len(idx) and (idx[1:] > idx[:-1]).all():  # the common case: one observation per step
        mask = np.zeros(n_steps, dtype=bool)
        mask[idx] = True
        sums[idx] = values
        return sums, mask
    counts = np.bincount(idx, minlength=n_steps)
    np.add.at(sums, idx, values)
    mask = counts > 0
    sums[mask] /= counts[mask, None]
    return sums, mask


def grid_span(times: np.ndarray, dt: float) -> int:
    """Number of grid steps a flight's observations cover, from its first time stamp."""
    return int(grid_index(times[-1:], times[0], dt)[0]) + 1
