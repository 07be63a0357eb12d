"""Checking a prediction query and placing it on the model's grid.

Every check costs a few vectorised numpy operations; the bounds they use (window, absurdity
limit) are computed once per model. Errors name the bad argument, the trajectory of a batch
and, for observations, the row.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np
import torch

from tvae.forecaster import ForecasterConfig
from tvae.grid import to_grid

MAX_SIGMAS = 100.0  # observations farther than this many training stds from the mean are absurd


@dataclass(frozen=True)
class GridQuery:
    """One checked query: its start, the past on the grid, and where the asked times fall."""

    t_start: float
    values: np.ndarray  # (T, D) metres, zero where unobserved
    mask: np.ndarray  # (T,) bool
    pred_times: np.ndarray  # (K,) seconds
    step: np.ndarray  # (K,) int64 grid step at or before each asked time
    frac: np.ndarray  # (K,) float64 in [0, 1): weight of step + 1

    @cached_property
    def span(self) -> tuple[int, int]:
        """Grid steps [lo, hi) holding every observation ((0, 0) when none)."""
        seen = np.flatnonzero(self.mask)
        return (int(seen[0]), int(seen[-1]) + 1) if len(seen) else (0, 0)

    @cached_property
    def read_steps(self) -> np.ndarray:
        """The sorted distinct grid steps (R,) that interpolating at the asked times reads:
        `step` itself when the times are on distinct increasing steps (the usual query)."""
        step = self.step
        if not self.frac.any() and (step[1:] > step[:-1]).all():
            return step
        return np.unique(np.concatenate([step, step[self.frac > 0] + 1]))


class QueryChecker:
    """Checks for one model's queries (built once per predictor)."""

    def __init__(self, config: ForecasterConfig) -> None:
        self.n_steps, self.dim, self.dt = config.n_steps, config.dim, config.dt
        self.horizon = (self.n_steps - 1) * self.dt
        self.loc = np.asarray(config.loc, dtype=np.float64)
        self.bound = MAX_SIGMAS * np.asarray(config.scale, dtype=np.float64)  # (D,) metres

    def query(self, times: Any, obs: Any, pred_times: Any, t_start: Any = None,
              where: str = "") -> GridQuery:
        """Check one trajectory's query and grid it (repeated time stamps are averaged)."""
        t0, t, y = self.observations(times, obs, t_start, where)
        positions = self.positions(pred_times, t0, where)
        return GridQuery(t0, *to_grid(t, y, t0, self.dt, self.n_steps), *positions)

    def positions(
        self, pred_times: Any, t0: float, where: str
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Checked prediction times (K,), the grid step at or before each and the weight of
        the next step (linear interpolation)."""
        q = self.pred_times(pred_times, t0, where)
        pos = np.minimum(np.maximum((q - t0) / self.dt, 0.0), self.n_steps - 1.0)  # (K,)
        # t0 + k·dt computed in floats lands a hair off step k (a few ulps of t0: at epoch
        # seconds ~1e-4 of a step): that close to a step is on it
        snap = 1e-6 + 8 * float(np.spacing(abs(t0))) / self.dt
        step = np.floor(pos + snap)
        frac = pos - step
        frac = np.where(frac < snap, 0.0, frac)  # [0, 1); 0 on a step (the last one included)
        step = step.astype(np.int64)
        return q, step, frac

    def observations(
        self, times: Any, obs: Any, t_start: Any, where: str
    ) -> tuple[float, np.ndarray, np.ndarray]:
        """(t_start, times (N,), obs (N, D)) as float64 after every check."""
        t = self.as_float_array(times, "times", where)
        y = as_float_array(obs, "obs", where)
        if t.ndim != 1:
            raise ValueError(f"{where}times must be 1-D (N,), got shape {t.shape}")
        if y.ndim != 2 or y.shape != (len(t), self.dim):
            raise ValueError(
                f"{where}obs must have shape (N, D) = ({len(t)}, {self.dim}) to match times and "
                f"the model's D = {self.dim}, got {y.shape}"
            )
        if not _all_finite(t):
            raise ValueError(f"{where}times must be finite (NaN/inf found)")
        self.check_plausible(y, where)
        if len(t) > 1 and not (t[1:] >= t[:-1]).all():
            raise ValueError(f"{where}times must be increasing (sorted; repeated time stamps "
                             f"are allowed and averaged), found a decrease")
        if t_start is None:
            if len(t) == 0:
                raise ValueError(
                    f"{where}with zero observations, give t_start (the trajectory's start time)"
                )
            t0 = float(t[0])
        else:
            t0_arr = self.as_float_array(t_start, "t_start", where)
            if t0_arr.ndim != 0 or not np.isfinite(t0_arr):
                raise ValueError(f"{where}t_start must be one finite number, got {t_start!r}")
            t0 = float(t0_arr)
        resolution = math.ulp(abs(t0) + self.horizon)  # of float64 times in the window
        if resolution > 0.1 * self.dt:
            raise ValueError(f"{where}times around {t0:.4g} s are too large for float64 to "
                             f"resolve the grid: its resolution there is {resolution:.3g} s, "
                             f"coarser than a tenth of the grid step {self.dt:.4g} s; pass "
                             f"times relative to the flight's start")
        # the window is the grid's steps, each holding the times nearest to it: decided by the
        # steps that the first and last times go to (`grid_index`'s rounding, half to even, in
        # Python floats), as bounds in seconds could round across them
        if len(t) and (round((float(t[0]) - t0) / self.dt) < 0 or
                       round((float(t[-1]) - t0) / self.dt) >= self.n_steps):
            raise ValueError(
                f"{where}observation times [{t[0]:.4f}, {t[-1]:.4f}] s fall outside the model's "
                f"window [{t0:.4f}, {t0 + self.horizon:.4f}] s (start + horizon)"
            )
        return t0, t, y

    def check_plausible(self, y: np.ndarray, where: str) -> None:
        """inf in observations (N, D), or values beyond MAX_SIGMAS training stds, are an error
        naming the row (NaN rows are missing observations)."""
        far = np.abs(y - self.loc) > self.bound  # NaN compares False, inf True
        if far.any():
            if np.isinf(y).any():
                raise ValueError(f"{where}obs contains inf; mark missing observations with NaN")
            row = int(np.flatnonzero(far.any(1))[0])
            raise ValueError(
                f"{where}obs[{row}] = {y[row].tolist()} is absurd for this model: beyond "
                f"{MAX_SIGMAS:g} training standard deviations from the training mean, i.e. "
                f"outside {(self.loc - self.bound).round(2).tolist()} .. "
                f"{(self.loc + self.bound).round(2).tolist()} (mark bad points missing with NaN)"
            )

    def pred_times(self, pred_times: Any, t0: float, where: str) -> np.ndarray:
        q = self.as_float_array(pred_times, "pred_times", where)
        if q.ndim != 1 or len(q) == 0:
            raise ValueError(f"{where}pred_times must be a non-empty 1-D array, got {q.shape}")
        if not _all_finite(q):
            raise ValueError(f"{where}pred_times must be finite")
        # tolerance: float rounding of t0 + k·dt (a few ulps of t0), far below a grid step
        eps = 1e-6 * self.dt + 8 * float(np.spacing(abs(t0)))
        lo, hi = q.min(), q.max()
        if lo < t0 - eps or hi > t0 + self.horizon + eps:
            raise ValueError(
                f"{where}pred_times [{lo:.4f}, {hi:.4f}] s fall outside the model's "
                f"window [{t0:.4f}, {t0 + self.horizon:.4f}] s: before the trajectory start or "
                f"past the horizon of {self.horizon:.4f} s"
            )
        return q

    def as_float_array(self, value: Any, name: str, where: str) -> np.ndarray:
        """A time array as float64; low-precision floats that cannot resolve the grid step at
        these magnitudes (float32 epoch seconds: 128 s apart) are an error that says so."""
        arr = as_array(value, name, where)
        if arr.dtype.kind == "f" and arr.dtype.itemsize < 8 and arr.size:
            finite = np.abs(arr[np.isfinite(arr)])
            resolution = float(np.spacing(finite.max())) if finite.size else 0.0
            if resolution > 0.1 * self.dt:
                raise ValueError(
                    f"{where}{name} are {arr.dtype}, which cannot resolve them: at "
                    f"{finite.max():.4g} s its resolution is {resolution:.3g} s, coarser than a "
                    f"tenth of the grid step {self.dt:.4g} s; pass float64 times (or times "
                    f"relative to the flight's start)"
                )
        return as_float_array(arr, name, where)


def _all_finite(x: np.ndarray) -> bool:
    """All entries finite: one sum (NaN/inf propagate) unless it overflows, then per entry."""
    return bool(np.isfinite(x.sum())) or bool(np.isfinite(x).all())


def as_array(value: Any, name: str, where: str = "") -> np.ndarray:
    """`value` as a numpy array: a torch tensor's data (detached, on the CPU), a masked
    array's masked entries NaN (missing observations; as times they fail the finite check)."""
    if isinstance(value, torch.Tensor):  # bfloat16 has no numpy type: float32 holds it
        value = value.detach().cpu()
        value = value.float() if value.dtype == torch.bfloat16 else value
    try:
        if isinstance(value, np.ma.MaskedArray):
            return value.astype(np.float64).filled(np.nan)
        return np.asarray(value)
    except (ValueError, TypeError, RuntimeError) as exc:  # ragged lists, a tensor in a list
        raise ValueError(f"{where}{name} must be an array of numbers of one shape: "
                         f"{str(exc).splitlines()[0]}") from None


def as_float_array(value: Any, name: str, where: str = "") -> np.ndarray:
    arr = as_array(value, name, where)
    if arr.dtype.kind not in "iuf":  # integers, floats
        if arr.dtype.kind == "b":
            raise TypeError(f"{where}{name} must be numbers, got booleans")
        if arr.dtype.kind == "c":
            raise TypeError(f"{where}{name} must be real, got complex values")
        if arr.dtype.kind in "mM":
            raise TypeError(f"{where}{name} must be numbers (seconds), got dtype {arr.dtype}: "
                            f"convert, e.g. (t - t[0]) / np.timedelta64(1, 's')")
        raise TypeError(f"{where}{name} must be numeric, got dtype {arr.dtype}")
    return arr.astype(np.float64, copy=False)


def check_count(name: str, value: Any, minimum: int, maximum: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise TypeError(f"{name} must be an integer, got {type(value).__name__}")
    if value < minimum or (maximum is not None and value > maximum):
        bounds = f">= {minimum}" if maximum is None else f"in [{minimum}, {maximum}]"
        raise ValueError(f"{name} must be {bounds}, got {value}")
    return int(value)


def check_counts(name: str, value: Any, minimum: int = 1) -> list[int]:
    """A non-empty list of integers >= minimum (numbers of given observations, say), sorted
    and distinct: a curve or a fit over them does not depend on how they were written."""
    if isinstance(value, str | bytes) or not isinstance(value, Sequence) or not value:
        raise TypeError(f"{name} must be a non-empty list of integers >= {minimum}, e.g. "
                        f"{name}=[10,30], got {value!r}")
    return sorted({check_count(f"every entry of {name}", n, minimum) for n in value})


MAX_SEED = 2**64 - 1  # the largest seed torch's and numpy's generators take


def check_seed(seed: Any) -> int | None:
    """A seed for torch's and numpy's generators: an integer in [0, MAX_SEED], or None."""
    return None if seed is None else check_count("seed", seed, minimum=0, maximum=MAX_SEED)
