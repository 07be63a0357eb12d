"""Proper scores of sampled forecasts and the small-sample statistics behind honest claims.

A test set of a few dozen flights is small, and the future points of one flight are strongly
correlated, so every headline number is a ratio of per-flight totals (sum of a score over a
flight's scored future points / their count) and its uncertainty comes from resampling whole
flights (`bootstrap_ci`, `paired_ratio_ci`). `kfold_splits` makes every flight a test flight
once for cross-validation.

The energy score (multivariate CRPS) and per-axis CRPS come from `scoringrules`, with its fair
(unbiased) ensemble estimator: a forecast has only tens of samples.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import scoringrules
from scipy import stats

from tvae import metrics
from tvae.metrics import FutureScores, score_forecast
from tvae.predictor import Predictor

AXES = ("x", "y", "z")
# nominal levels of the calibration curve's central intervals
DEFAULT_LEVELS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 0.99)
Totals = tuple[np.ndarray, np.ndarray]  # per-flight sums (F,) and counts (F,) of a score


def measurement_samples(samples: np.ndarray, noise_var: np.ndarray,
                        rng: np.random.Generator) -> np.ndarray:
    """Samples of a future *measurement* (S, K, D): trajectory samples plus sensor noise, so
    that the sample scores judge the same distribution as the log-likelihood does."""
    return samples + rng.standard_normal(samples.shape) * np.sqrt(noise_var)


def energy_score(samples: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Energy score (K,) of samples (S, K, D) against observed points (K, D); lower is better,
    in data units (metres); equals the CRPS for D = 1."""
    return np.asarray(scoringrules.energy_score(truth, np.moveaxis(samples, 0, -2),
                                                estimator="fair"))


def crps(samples: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """CRPS per axis (K, D) of samples (S, K, D) against observed points (K, D)."""
    return np.asarray(scoringrules.crps_ensemble(truth, np.moveaxis(samples, 0, -1),
                                                 estimator="fair"))


def central_coverage(z: np.ndarray, levels: Sequence[float] = DEFAULT_LEVELS) -> np.ndarray:
    """Fraction of per-axis standardised residuals z (M, D) inside the central interval of
    each nominal level: the calibration curve (on the diagonal when calibrated, below it when
    over-confident)."""
    half_width = stats.norm.ppf(0.5 + 0.5 * np.asarray(levels, dtype=float))
    return (np.abs(z).reshape(-1)[:, None] <= half_width).mean(0)


def bootstrap_ci(sums: np.ndarray, counts: np.ndarray, level: float = 0.9,
                 n_resamples: int = 2000, seed: int = 0) -> tuple[float, float]:
    """Interval for the ratio sum(sums) / sum(counts) (per-flight totals (F,)), resampling
    the scored flights (count > 0; the others add nothing to the ratio, and a resample of
    them only would be 0/0): BCa, or the percentile interval where BCa is undefined (a
    statistic that is the same on every resample)."""
    sums, counts = np.asarray(sums, float), np.asarray(counts, float)
    scored = counts > 0
    return _bootstrap((sums[scored], counts[scored]), _ratio, level, n_resamples, seed)


def paired_ratio_ci(a: Totals, b: Totals, level: float = 0.9, n_resamples: int = 2000,
                    seed: int = 0) -> tuple[float, float]:
    """Interval for (ratio of model a) / (ratio of model b), both scored on the same flights
    (same order): the flights are resampled together, so their shared difficulty cancels."""
    data = tuple(np.asarray(x, float) for x in (*a, *b))
    if len({len(x) for x in data}) != 1:
        raise ValueError("a paired comparison needs both models scored on the same flights")
    scored = (data[1] > 0) & (data[3] > 0)  # flights both models scored (see bootstrap_ci)
    return _bootstrap(tuple(x[scored] for x in data),
                      lambda sa, ca, sb, cb, axis: _ratio(sa, ca, axis) / _ratio(sb, cb, axis),
                      level, n_resamples, seed)


def _ratio(sums: np.ndarray, counts: np.ndarray, axis: int = -1) -> np.ndarray:
    return sums.sum(axis) / counts.sum(axis)


def _bootstrap(data: tuple[np.ndarray, ...], statistic: Callable[..., np.ndarray], level: float,
               n_resamples: int, seed: int) -> tuple[float, float]:
    if not 0 < level < 1:
        raise ValueError(f"the confidence level must be in (0, 1), got {level}")
    if len(data[0]) < 2:
        raise ValueError(f"bootstrapping needs at least 2 scored flights, got "
                         f"{len(data[0])}")
    for method in ("BCa", "percentile"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # scipy warns where BCa is undefined; we fall back
            ci = stats.bootstrap(data, statistic, paired=True, vectorized=True,
                                 confidence_level=level, n_resamples=n_resamples,
                                 method=method, rng=np.random.default_rng(seed)
                                 ).confidence_interval
        if np.isfinite([ci.low, ci.high]).all():
            break
    return float(ci.low), float(ci.high)


@dataclass
class FlightScores:
    """Every flight's forecast of its observed future given its first `n_given` observations,
    scored; entries are None for flights too short to have a future after n_given."""

    n_given: int
    future: list[FutureScores | None]
    energy: list[np.ndarray | None]  # (M_f,) per scored future point
    crps: list[np.ndarray | None]  # (M_f, D)
    # (M_f,) the grid step of the model's window (0: the flight's first observation) of each
    # scored point: where the horizon ends does not depend on dropped frames or the camera rate
    window_step: list[np.ndarray | None]

    PER_FLIGHT = ("future", "energy", "crps", "window_step")

    @staticmethod
    def empty(n_given: int, n_flights: int) -> FlightScores:
        """No flight scored (all too short for n_given)."""
        return FlightScores(n_given, *([None] * n_flights for _ in FlightScores.PER_FLIGHT))

    def scored(self) -> list[int]:
        """Indices of the flights that were scored."""
        return [i for i, s in enumerate(self.future) if s is not None]

    def totals(self, n_steps: int | None = None, last_steps: int = 10) -> dict[str, Totals]:
        """Per-flight totals of every score (flights not scored count 0): error, loglik,
        energy, crps_<axis>, the coverage indicators, and with `n_steps` (the model's window)
        the error over its last `last_steps` grid steps (error_end)."""
        out: dict[str, Totals] = {}

        def add(name: str, per_flight: Sequence[np.ndarray | None]) -> None:
            sums = np.array([0.0 if v is None else float(v.sum()) for v in per_flight])
            counts = np.array([0.0 if v is None else float(v.size) for v in per_flight])
            out[name] = (sums, counts)

        def each(score: Callable[[FutureScores], np.ndarray]) -> list[np.ndarray | None]:
            return [None if s is None else score(s) for s in self.future]

        add("error", each(lambda s: s.error))
        add("loglik", each(lambda s: s.loglik))
        add("energy", self.energy)
        dim = next(c.shape[1] for c in self.crps if c is not None)
        for d in range(dim):
            add(f"crps_{AXES[d] if d < len(AXES) else d}",
                [None if c is None else c[:, d] for c in self.crps])
        for k in (1, 2):
            add(f"axis_{k}sigma", each(lambda s, k=k: np.abs(s.z) <= k))
            add(f"ball_{k}sigma", each(lambda s, k=k: s.mahalanobis2 <= k * k))
        if n_steps is not None:
            add("error_end", [None if s is None else s.error[w >= n_steps - last_steps]
                              for s, w in zip(self.future, self.window_step, strict=True)])
        return out


def score_flights(predictor: Predictor, flights: Sequence[tuple[np.ndarray, np.ndarray]],
                  n_given: int, n_samples: int, seed: int = 0,
                  batch_size: int = 64) -> FlightScores:
    """Predict each flight's observed future inside the horizon from its first `n_given`
    finite observations and score it, per flight."""
    queries = metrics.usable_flights(flights, predictor.horizon, n_given)
    out = FlightScores.empty(n_given, len(flights))
    for i, f, truth, last in metrics.forecast_usable(predictor, queries, n_given, n_samples,
                                                     seed, batch_size):
        draws = measurement_samples(f.samples, f.noise_var, np.random.default_rng([seed, i]))
        out.future[i] = score_forecast(f, truth, last, predictor.dt)
        out.energy[i], out.crps[i] = energy_score(draws, truth), crps(draws, truth)
        out.window_step[i] = np.rint((f.times - queries[i][0][0]) / predictor.dt)
    return out


def kfold_splits(ids: Sequence[str], k: int, seed: int = 0) -> list[list[str]]:
    """The test flights of each of k folds: a seeded permutation of `ids` cut into k parts of
    near-equal size, disjoint, every flight in exactly one."""
    ids = list(ids)
    if len(set(ids)) != len(ids):
        raise ValueError("flight ids must be distinct for k-fold splits")
    if isinstance(k, bool) or not isinstance(k, int) or not 2 <= k <= len(ids):
        raise ValueError(f"folds must be an integer in [2, number of flights = {len(ids)}], "
                         f"got {k!r}")
    order = np.random.default_rng(seed).permutation(len(ids))
    return [[ids[i] for i in part] for part in np.array_split(order, k)]
