"""The answer to a query: sampled trajectories at the asked times, with lazy summaries.

Like GluonTS's `SampleForecast`, a `Forecast` is its samples; every summary (mean, covariance,
quantiles, hitting-plane crossings) is computed from them on first access, so a caller that
reads only the mean pays for nothing else.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

AXES = ("x", "y", "z")


@dataclass(frozen=True)
class Crossing:
    """Where and when sampled trajectories first reach the plane `position[axis] = value`.

    times (S,) and positions (S, D) per sample, NaN for samples that do not cross within the
    forecast's times. The summaries are over the crossing samples only: NaN when fewer than one
    (mean) or two (variance, covariance) cross.
    """

    axis: int
    value: float
    direction: int  # +1: crossing with the coordinate increasing, -1: decreasing
    times: np.ndarray  # (S,) seconds
    positions: np.ndarray  # (S, D)

    @cached_property
    def _hit(self) -> np.ndarray:
        return np.isfinite(self.times)

    @property
    def probability(self) -> float:
        """Fraction of the samples that cross within the predicted times."""
        return float(self._hit.mean())

    @property
    def time_mean(self) -> float:
        return float(self.times[self._hit].mean()) if self._hit.any() else np.nan

    @property
    def time_var(self) -> float:
        return float(self.times[self._hit].var(ddof=1)) if self._hit.sum() > 1 else np.nan

    @property
    def position_mean(self) -> np.ndarray:
        """(D,) mean crossing point."""
        if not self._hit.any():
            return np.full(self.positions.shape[1], np.nan)
        return self.positions[self._hit].mean(0)

    @property
    def position_cov(self) -> np.ndarray:
        """(D, D) covariance of the crossing point."""
        dim = self.positions.shape[1]
        if self._hit.sum() < 2:
            return np.full((dim, dim), np.nan)
        return np.cov(self.positions[self._hit], rowvar=False).reshape(dim, dim)


class Forecast:
    """Predictive distribution of the positions at `times` (K,), given by `samples` (S, K, D).

    The moments describe uncertainty about the trajectory itself; `noise_var` (D,) is the
    sensor noise the model learned, and `measurement_cov` the covariance of a future
    *measurement*. Samples are float32 (the network's precision); summaries are float32 too,
    except where noted. `samples` is kept as it is, not copied, and made read-only (the
    cached summaries must not go stale: do not write to its memory through another view).
    """

    def __init__(self, times: np.ndarray, samples: np.ndarray, noise_var: np.ndarray) -> None:
        self.times = np.array(times, dtype=np.float64)  # a copy: callers may reuse theirs
        if self.times.ndim != 1 or len(self.times) == 0:
            raise ValueError(f"times must be a non-empty 1-D array (K,), got shape "
                             f"{self.times.shape}")
        k = len(self.times)
        if not isinstance(samples, np.ndarray) or samples.dtype.kind != "f" or \
                samples.ndim != 3 or samples.shape[1] != k or len(samples) < 2:
            raise ValueError(f"samples must be a float array (S >= 2, K = {k}, D), got "
                             f"{getattr(samples, 'dtype', type(samples).__name__)} of shape "
                             f"{np.shape(samples)}")
        self.samples = samples
        self.noise_var = np.array(noise_var, dtype=np.float64)
        if self.noise_var.shape != samples.shape[2:]:
            raise ValueError(f"noise_var must have one variance per axis "
                             f"({samples.shape[2]},), got shape {self.noise_var.shape}")
        if not all(0 <= v < math.inf for v in self.noise_var.tolist()):  # (D floats: fast)
            raise ValueError(f"noise_var must be finite variances >= 0, got "
                             f"{self.noise_var.tolist()}")
        for arr in (self.times, self.samples, self.noise_var):
            _frozen(arr)  # cached summaries must not go stale

    def __repr__(self) -> str:
        s, k, d = self.samples.shape
        return f"Forecast({s} samples, {k} times in [{self.times[0]:.4f}, " \
               f"{self.times[-1]:.4f}] s, D = {d})"

    @cached_property
    def mean(self) -> np.ndarray:
        """(K, D) sample mean."""
        return _frozen(self.samples.mean(0))

    @cached_property
    def cov(self) -> np.ndarray:
        """(K, D, D) sample covariance (S - 1 in the denominator), one batched product."""
        centred = (self.samples - self.mean).transpose(1, 0, 2)  # (K, S, D)
        return _frozen(centred.transpose(0, 2, 1) @ centred / (len(self.samples) - 1))

    @cached_property
    def std(self) -> np.ndarray:
        """(K, D) per-axis standard deviation of the trajectory."""
        return _frozen(np.sqrt(np.diagonal(self.cov, axis1=1, axis2=2)))

    @cached_property
    def measurement_cov(self) -> np.ndarray:
        """(K, D, D) float64 covariance of a future measurement: cov + diag(noise_var)."""
        return _frozen(self.cov + np.diag(self.noise_var))

    def quantile(self, q: float | np.ndarray) -> np.ndarray:
        """Empirical per-axis quantile(s) of the samples: (K, D), or (Q, K, D) for Q levels."""
        q_arr = np.asarray(q)
        if q_arr.dtype.kind not in "iuf" or not np.all((q_arr >= 0) & (q_arr <= 1)):
            raise ValueError(f"quantile levels must be numbers in [0, 1], got {q!r}")
        return np.quantile(self.samples, q_arr.astype(np.float64), axis=0).astype(np.float32)

    def interval(self, level: float) -> tuple[np.ndarray, np.ndarray]:
        """Central interval holding `level` of the samples per axis: (low, high), each (K, D)."""
        if not _is_real(level) or not 0 < level < 1:
            raise ValueError(f"interval level must be one number in (0, 1), got {level!r}")
        low, high = self.quantile([(1 - level) / 2, (1 + level) / 2])
        return low, high

    def crossing(self, axis: int | str, value: float, direction: int | None = None) -> Crossing:
        """First crossing of the plane `position[axis] = value` by each sample.

        A sample crosses between consecutive times (in time order, whatever the order of the
        forecast's times) when it is strictly on the near side at the first and on or beyond
        the plane at the next; time and position are linearly interpolated there. A sample
        on the plane at the first time reaches it there. Non-finite samples (a forecast built
        by hand) do not cross where they are not finite.
        `direction` +1 / -1 asks for crossings with the coordinate increasing / decreasing;
        by default it is the direction of travel of the mean (of the finite samples) from the
        first predicted time to the last.
        """
        n, _, dim = self.samples.shape
        a = AXES.index(axis) if isinstance(axis, str) and axis in AXES[:dim] else axis
        if isinstance(a, bool) or not isinstance(a, int | np.integer) or not 0 <= a < dim:
            raise ValueError(f"axis must be one of {list(AXES[:dim])} or an index < {dim}, "
                             f"got {axis!r}")
        if not _is_real(value) or not np.isfinite(value):
            raise ValueError(f"value must be one finite number (the plane's coordinate), got "
                             f"{value!r}")
        t, samples = self.times, self.samples
        if len(t) > 1 and not (t[1:] >= t[:-1]).all():  # crossings follow time, not the query
            order = np.argsort(t, kind="stable")
            t, samples = t[order], samples[:, order]
        if direction is None:
            ends = samples[:, [0, -1], a].astype(np.float64)  # (S, 2)
            finite = np.isfinite(ends)
            count = finite.sum(0)
            if not count.all():
                raise ValueError("the direction of travel is unknown: no sample is finite at "
                                 "the first or the last predicted time; give direction=+1 or "
                                 "-1")
            first, last = np.where(finite, ends, 0.0).sum(0) / count
            direction = 1 if last >= first else -1
        if isinstance(direction, bool) or not isinstance(direction, int | np.integer) or \
                direction not in (1, -1):
            raise ValueError(f"direction must be +1, -1 or None, got {direction!r}")
        direction = int(direction)
        side = direction * (samples[:, :, a].astype(np.float64) - value)  # (S, K)
        crosses = (side[:, :-1] < 0) & (side[:, 1:] >= 0)  # (S, K-1)
        times, positions = np.full(n, np.nan), np.full((n, dim), np.nan)
        on = side[:, 0] == 0  # on the plane at the first time
        times[on], positions[on] = t[0], samples[on, 0]
        s = np.flatnonzero(crosses.any(1) & ~on)
        if len(s):
            k = crosses[s].argmax(1)  # first crossing step of each crossing sample
            frac = side[s, k] / (side[s, k] - side[s, k + 1])  # in (0, 1]
            times[s] = t[k] + frac * (t[k + 1] - t[k])
            before, after = samples[s, k], samples[s, k + 1]  # (n_hit, D)
            positions[s] = before + frac[:, None] * (after - before)
        return Crossing(int(a), float(value), direction, times, positions)


def _frozen(a: np.ndarray) -> np.ndarray:
    """A cached summary, read-only: the later ones are computed from it."""
    a.flags.writeable = False
    return a


def _is_real(x: object) -> bool:
    """One real number (not a bool, a string or an array)."""
    return isinstance(x, int | float | np.integer | np.floating) and not isinstance(x, bool)
