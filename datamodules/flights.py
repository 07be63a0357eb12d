"""Flights as recorded (ragged, timed) and as padded grids ready for batching."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from tvae.grid import grid_span, to_grid


@dataclass(frozen=True)
class Flight:
    """One recorded trajectory: time stamps (N,) in seconds and positions (N, D) in metres.

    Time stamps must be finite and non-decreasing (repeats are allowed and averaged on the grid);
    NaN positions are missing observations.
    """

    times: np.ndarray
    positions: np.ndarray

    def __post_init__(self) -> None:
        times = np.asarray(self.times, dtype=np.float64)
        positions = np.asarray(self.positions, dtype=np.float64)
        if times.ndim != 1 or len(times) == 0:
            raise ValueError(f"flight times must be a non-empty 1-D array, got shape {times.shape}")
        if positions.ndim != 2 or positions.shape[0] != len(times):
            raise ValueError(
                f"flight positions must be (N, D) with N = {len(times)} time stamps, "
                f"got shape {positions.shape}"
            )
        if not np.isfinite(times).all():
            raise ValueError("flight times must be finite")
        if np.any(np.diff(times) < 0):
            raise ValueError("flight times must be non-decreasing")
        object.__setattr__(self, "times", times)
        object.__setattr__(self, "positions", positions)

    @property
    def dim(self) -> int:
        return self.positions.shape[1]


@dataclass(frozen=True)
class GridFlights:
    """Flights on the grid, padded to a common length: the tensors that batches are cut from.

    values (F, L, D) metres, zero where unobserved; mask (F, L) bool; spans (F,) steps covered.
    """

    values: torch.Tensor
    mask: torch.Tensor
    spans: torch.Tensor
    dt: float

    @classmethod
    def from_flights(cls, flights: list[Flight], dt: float, min_length: int) -> GridFlights:
        if not flights:
            raise ValueError("no flights to put on the grid")
        spans = np.array([grid_span(f.times, dt) for f in flights])
        length = max(int(spans.max()), min_length)
        dim = flights[0].dim
        values = np.zeros((len(flights), length, dim))
        mask = np.zeros((len(flights), length), dtype=bool)
        for i, f in enumerate(flights):
            values[i], mask[i] = to_grid(f.times, f.positions, f.times[0], dt, length)
        return cls(
            torch.from_numpy(values).float(),
            torch.from_numpy(mask),
            torch.from_numpy(spans),
            dt,
        )

    def __len__(self) -> int:
        return self.values.shape[0]

    @property
    def dim(self) -> int:
        return self.values.shape[2]


def position_stats(flights: list[Flight]) -> dict[str, np.ndarray]:
    """Per-axis mean, std, min and max over every observed position (for scaling, outliers)."""
    pos = np.concatenate([f.positions for f in flights])
    pos = pos[np.isfinite(pos).all(axis=1)]
    if len(pos) < 2:
        raise ValueError("need at least two observed positions to fit the standardisation")
    std = pos.std(axis=0)
    return {
        "mean": pos.mean(axis=0),
        "std": np.where(std > 1e-8, std, 1.0),
        "min": pos.min(axis=0),
        "max": pos.max(axis=0),
    }


@dataclass(frozen=True)
class OutlierFence:
    """Per-axis bounds median ± k·MAD of training positions: a position outside them on any axis
    is a gross recording error (a 1e6 m glitch), not a ball.

    Median and MAD rather than mean and std, because the outliers sought cannot move them. An
    axis without spread (MAD 0) is not fenced: there is no scale to judge it by.
    """

    low: np.ndarray
    high: np.ndarray

    @classmethod
    def fit(cls, flights: list[Flight], k: float) -> OutlierFence:
        if not k > 0:
            raise ValueError(f"the outlier fence needs k > 0 MADs, got {k}")
        if not flights:
            raise ValueError("no training flights to fit the outlier fence on (the data set "
                             "needs at least 2 training flights and 1 test flight)")
        pos = np.concatenate([f.positions for f in flights])
        pos = pos[np.isfinite(pos).all(axis=1)]
        if not len(pos):
            raise ValueError("no observed position to fit the outlier fence on")
        median = np.median(pos, axis=0)
        mad = np.median(np.abs(pos - median), axis=0)
        width = np.where(mad > 0, k * mad, np.inf)
        return cls(median - width, median + width)

    def outside(self, positions: np.ndarray) -> np.ndarray:
        """(N,) bool: observed positions outside the fence on some axis."""
        return ((positions < self.low) | (positions > self.high)).any(axis=1)

    def remove(self, flights: list[Flight]) -> tuple[list[Flight], int]:
        """The flights with positions outside the fence made missing, and how many were."""
        cleaned, count = [], 0
        for f in flights:
            out = self.outside(f.positions)
            if out.any():
                f = Flight(f.times, np.where(out[:, None], np.nan, f.positions))
                count += int(out.sum())
            cleaned.append(f)
        return cleaned, count
