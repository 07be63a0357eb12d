"""Scoring predictors on held-out flights, the paper's way, through `Predictor` only.

Every metric compares the forecast for the observed future of each flight given its first n
observations: Euclidean error of the predicted mean, Gaussian log-likelihood of each observed
position under N(mean, cov + sensor noise), and calibration (coverage of 1σ / 2σ regions).
"""

from __future__ import annotations

import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from tvae.forecast import Forecast
from tvae.predictor import Predictor
from tvae.streams import trajectory_seeds

# Nominal coverage of a calibrated Gaussian: per-axis ±kσ intervals and 3-D Mahalanobis balls.
NOMINAL = {"axis_1sigma": 0.6827, "axis_2sigma": 0.9545, "ball_1sigma": 0.1987,
           "ball_2sigma": 0.7385}


@dataclass
class FutureScores:
    """Per future observation of every flight, given n observations (ragged → flat arrays)."""

    step: np.ndarray  # (M,) grid steps ahead of the last given observation, 1 = next
    error: np.ndarray  # (M,) Euclidean error of the mean (data units)
    loglik: np.ndarray  # (M,) log N(y | mean, cov + noise)
    mahalanobis2: np.ndarray  # (M,) squared Mahalanobis distance under cov + noise
    z: np.ndarray  # (M, D) per-axis standardised residuals


def score_forecast(forecast: Forecast, truth: np.ndarray, last_given: float,
                   dt: float) -> FutureScores:
    """Scores of one forecast against the observed positions `truth` (K, D) at its times,
    each `step` grid steps of `dt` after the last given observation's time `last_given` (a
    time on that observation's step counts as the next one)."""
    resid = truth - forecast.mean  # (K, D)
    cov = forecast.measurement_cov  # (K, D, D)
    try:
        chol = np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        raise ValueError("the forecast's covariance (sample spread + sensor noise) is not "
                         "positive definite at some time: samples without spread and a zero "
                         "sensor noise have no likelihood") from None
    white = np.linalg.solve(chol, resid[..., None])[..., 0]  # (K, D)
    maha2 = (white**2).sum(-1)
    logdet = 2 * np.log(np.diagonal(chol, axis1=1, axis2=2)).sum(-1)
    dim = truth.shape[1]
    loglik = -0.5 * (maha2 + logdet + dim * np.log(2 * np.pi))
    z = resid / np.sqrt(np.diagonal(cov, axis1=1, axis2=2))
    step = np.maximum(np.rint((forecast.times - last_given) / dt), 1).astype(np.int64)
    return FutureScores(step, np.linalg.norm(resid, axis=1), loglik, maha2, z)


def concat(scores: Sequence[FutureScores]) -> FutureScores:
    return FutureScores(*(np.concatenate([getattr(s, f) for s in scores])
                          for f in ("step", "error", "loglik", "mahalanobis2", "z")))


def coverage(scores: FutureScores) -> dict[str, float]:
    """Fraction of future observations inside the 1σ / 2σ regions (see NOMINAL)."""
    return {
        "axis_1sigma": float((np.abs(scores.z) <= 1).mean()),
        "axis_2sigma": float((np.abs(scores.z) <= 2).mean()),
        "ball_1sigma": float((scores.mahalanobis2 <= 1).mean()),
        "ball_2sigma": float((scores.mahalanobis2 <= 4).mean()),
    }


def usable_flights(flights: Sequence[tuple[np.ndarray, np.ndarray]], horizon: float,
                   n_given: int) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """The flights (by index) with more than `n_given` finite observations inside the horizon
    from their first one, cut to those observations; ValueError if there are none. Repeated
    time stamps stay: the grid averages them."""
    usable = {}
    for i, (times, pos) in enumerate(flights):
        keep = np.isfinite(pos).all(axis=1)
        times, pos = times[keep], pos[keep]
        if len(times) == 0:
            continue
        inside = times <= times[0] + horizon
        if np.count_nonzero(inside) > n_given:
            usable[i] = (times[inside], pos[inside])
    if not usable:
        raise ValueError(f"no flight has more than n = {n_given} observations inside the horizon")
    return usable


def forecast_usable(
    predictor: Predictor, queries: dict[int, tuple[np.ndarray, np.ndarray]], n_given: int,
    n_samples: int, seed: int = 0, batch_size: int = 64, stream: str = "evaluation",
) -> Iterator[tuple[int, Forecast, np.ndarray, float]]:
    """(index, forecast, observed future, time of the last given observation) of each flight
    of `usable_flights`, given its first `n_given` observations, predicted `batch_size`
    flights at a time, each from its own draws (`tvae.streams.trajectory_seeds`, of `stream`:
    what they are for)."""
    order = list(queries)
    for start in range(0, len(order), batch_size):
        chunk = order[start:start + batch_size]
        forecasts = predictor.predict_batch(
            [queries[i][0][:n_given] for i in chunk], [queries[i][1][:n_given] for i in chunk],
            [queries[i][0][n_given:] for i in chunk], n_samples=n_samples,
            seed=trajectory_seeds(seed, chunk, stream), t_start=[queries[i][0][0] for i in chunk])
        for i, forecast in zip(chunk, forecasts, strict=True):
            yield i, forecast, queries[i][1][n_given:], float(queries[i][0][n_given - 1])


def forecast_flights(
    predictor: Predictor,
    flights: Sequence[tuple[np.ndarray, np.ndarray]],
    n_given: int,
    n_samples: int,
    seed: int = 0,
    batch_size: int = 64,
    missing_rate: float = 0.0,
    outlier_rate: float = 0.0,
    stream: str = "evaluation",
) -> FutureScores:
    """Predict every flight's observed future within the horizon from its first `n_given`
    observations (flights too short for that are skipped) and score it.

    For robustness checks the given observations can be corrupted (the scored future never
    is): each dropped (made missing) with probability `missing_rate`, or replaced by a point
    uniform in the flights' bounding box with probability `outlier_rate`.
    """
    queries = usable_flights(flights, predictor.horizon, n_given)
    if missing_rate or outlier_rate:
        corrupted = _corrupt(list(queries.values()), n_given, missing_rate, outlier_rate, seed)
        queries = dict(zip(queries, corrupted, strict=True))
    return concat([score_forecast(f, truth, last, predictor.dt) for _, f, truth, last in
                   forecast_usable(predictor, queries, n_given, n_samples, seed, batch_size,
                                   stream)])


def usable_lengths(flights: Sequence[tuple[np.ndarray, np.ndarray]], horizon: float) -> list[int]:
    """Observations per flight that evaluation can use: finite, in the horizon."""
    out = []
    for times, pos in flights:
        t = times[np.isfinite(pos).all(axis=1)]
        out.append(int((t <= t[0] + horizon).sum()) if len(t) else 0)
    return out


def _corrupt(queries, n_given, missing_rate, outlier_rate, seed):
    """Copies of the flights with their first n_given observations dropped / replaced."""
    if not (0 <= missing_rate < 1 and 0 <= outlier_rate < 1):
        raise ValueError(f"missing_rate and outlier_rate must be in [0, 1), got {missing_rate}, "
                         f"{outlier_rate}")
    rng = np.random.default_rng(seed + 1)
    every = np.concatenate([p for _, p in queries])
    low, high = every.min(0), every.max(0)
    out = []
    for times, pos in queries:
        pos = pos.copy()
        u = rng.random(n_given)
        outlier = u < outlier_rate
        pos[:n_given][outlier] = rng.uniform(low, high, size=(int(outlier.sum()), pos.shape[1]))
        pos[:n_given][(u >= outlier_rate) & (u < outlier_rate + missing_rate)] = np.nan
        out.append((times, pos))
    return out


def by_step(scores: FutureScores, max_step: int) -> dict[str, np.ndarray]:
    """Mean and std of the error per step ahead (1 … max_step), and the count behind each."""
    steps = np.arange(1, max_step + 1)
    mean, std, count = (np.full(max_step, np.nan) for _ in range(3))
    for i, s in enumerate(steps):
        e = scores.error[scores.step == s]
        count[i] = len(e)
        if len(e):
            mean[i], std[i] = e.mean(), e.std()
    return {"step": steps, "mean": mean, "std": std, "count": count}


def latency_ms(predictor: Predictor, times: np.ndarray, obs: np.ndarray, pred_times: np.ndarray,
               n_samples: int, calls: int) -> dict[str, float]:
    """Median and p99 wall time of single predictions (ms)."""
    for _ in range(min(10, calls)):
        predictor.predict(times, obs, pred_times, n_samples=n_samples)
    out = np.empty(calls)
    for i in range(calls):
        start = time.perf_counter()
        predictor.predict(times, obs, pred_times, n_samples=n_samples)
        out[i] = time.perf_counter() - start
    return {"median": float(np.median(out) * 1e3), "p99": float(np.percentile(out, 99) * 1e3)}
