"""Estimating the ball model from data: initial states per flight and the physics parameters.

- `polynomial_posterior` (`design_posterior`), `draw_coefficients`: Bayesian polynomial
  regression per axis on a flight's observations (Chen et al. 2015, as in the paper's physics
  baseline) → the local polynomial's posterior and samples of it, hence of (position,
  velocity).
- `fit_ball_physics`: drag coefficient, per-axis bounce factors and table height from a set of
  recorded flights, by least squares on local polynomial fits (no optimiser, numpy only).
  It ignores spin: the Magnus force and the bounce's friction are not fitted (the model it
  returns has friction 0), so on spinning flights the per-axis bounce factors and the drag
  absorb what spin does on average.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from tvae.physics.ball import GRAVITY, BallPhysics


def polynomial_posterior(
    t: np.ndarray, y: np.ndarray, t_eval: float, degree: int, prior_var: float,
    noise_std: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Posterior of polynomial coefficients in powers of (t - t_eval), per axis.

    t (N,), y (N, D): observations. Prior: coefficients ~ N(0, prior_var·I); likelihood:
    y ~ N(poly(t), noise_std²). Returns the mean (k+1, D) (position at t_eval is [0],
    velocity [1]) and the Cholesky factor (k+1, k+1) of the covariance every axis shares.
    """
    return design_posterior(powers(t - t_eval, degree), y, prior_var, noise_std)


def design_posterior(phi: np.ndarray, y: np.ndarray, prior_var: float,
                     noise_std: float) -> tuple[np.ndarray, np.ndarray]:
    """`polynomial_posterior` from its design matrix phi (N, k+1) (`powers`), for callers
    that reuse it (the forecaster's outlier residuals)."""
    precision = phi.T @ phi / noise_std**2
    precision.flat[:: len(precision) + 1] += 1 / prior_var  # + I / prior_var
    cov = np.linalg.inv(precision)
    mean = cov @ (phi.T @ y) / noise_std**2  # (k+1, D)
    return mean, np.linalg.cholesky(cov)  # (it reads the lower triangle only)


def powers(tau: np.ndarray, degree: int) -> np.ndarray:
    """(...,) times from the expansion point → (..., k+1) their powers 0 … k: the design
    matrix of a polynomial in them."""
    return tau[..., None] ** np.arange(degree + 1)


def draw_coefficients(mean: np.ndarray, chol: np.ndarray, n_samples: int,
                      rng: np.random.Generator) -> np.ndarray:
    """(S, k+1, D) draws from a `polynomial_posterior`'s mean (k+1, D) and factor."""
    eps = rng.standard_normal((n_samples, *mean.shape))
    return mean[None] + chol @ eps  # (k+1, k+1) @ (S, k+1, D)


def _local_quadratics(t: np.ndarray, y: np.ndarray, width: int) -> tuple[np.ndarray, ...]:
    """Quadratic least-squares fits on sliding windows of `width` samples.

    Returns the window centres' times (W,), positions, velocities, accelerations (W, D).
    """
    tw = np.lib.stride_tricks.sliding_window_view(t, width)  # (W, w)
    yw = np.lib.stride_tricks.sliding_window_view(y, width, axis=0)  # (W, D, w)
    centre = tw[:, width // 2]
    tau = tw - centre[:, None]
    phi = powers(tau, 2)  # (W, w, 3)
    gram = np.einsum("wik,wil->wkl", phi, phi)
    rhs = np.einsum("wik,wdi->wkd", phi, yw)
    coef = np.linalg.solve(gram, rhs)  # (W, 3, D)
    return centre, coef[:, 0], coef[:, 1], 2 * coef[:, 2]


def _first_bounce(vz: np.ndarray) -> int | None:
    """Index of the first sign change of vz from falling to rising."""
    flips = np.flatnonzero((vz[:-1] < 0) & (vz[1:] >= 0))
    return int(flips[0]) + 1 if len(flips) else None


def fit_ball_physics(
    flights: Sequence[tuple[np.ndarray, np.ndarray]],
    width: int = 15,
    side: int = 30,
    max_bounces: int = 1,
) -> BallPhysics:
    """Least-squares drag, bounce factors and table height from flights (times (N,), pos (N, 3)).

    Drag: ẍ - g = -k ‖ẋ‖ ẋ on local quadratic fits away from bounces. Bounce: quadratic fits of
    `side` samples on each side of the first bounce, velocities extrapolated to where the two
    fits meet; factors by least squares over flights, the table height as their median.
    """
    g = np.array([0.0, 0.0, -GRAVITY])
    drag_num = drag_den = 0.0
    before, after, heights = [], [], []
    for times, pos in flights:
        keep = np.isfinite(pos).all(axis=1)
        times, pos = times[keep], pos[keep]
        if len(times) < max(width, 2 * side + 5):
            continue
        _, _, vel, acc = _local_quadratics(times, pos, width)
        b = _first_bounce(vel[:, 2])
        ok = np.ones(len(vel), dtype=bool)
        if b is not None:
            ok[max(b - width, 0): b + width] = False
        drive = np.linalg.norm(vel, axis=1, keepdims=True) * vel  # ‖v‖ v
        drag_num -= float(((acc - g) * drive)[ok].sum())
        drag_den += float((drive * drive)[ok].sum())
        if b is None:
            continue
        contact = b + width // 2  # window index → sample index of the window centre
        lo, hi = contact - 2 - side, contact + 2 + side
        if lo < 0 or hi > len(times):
            continue
        fit = _bounce_velocities(times[lo: contact - 2], pos[lo: contact - 2],
                                 times[contact + 2: hi], pos[contact + 2: hi])
        if fit is not None:
            before.append(fit[0])
            after.append(fit[1])
            heights.append(fit[2])
    if drag_den == 0 or not heights:
        raise ValueError(
            f"cannot fit the ball model: need flights of at least {2 * side + 5} observations "
            "with a visible bounce"
        )
    vb, va = np.array(before), np.array(after)
    factors = (va * vb).sum(0) / (vb * vb).sum(0)
    factors[2] = -factors[2]
    return BallPhysics(
        drag=max(drag_num / drag_den, 0.0),
        bounce=tuple(float(np.clip(f, 0.0, 2.0)) for f in factors),
        table_z=float(np.median(heights)),
        max_bounces=max_bounces,
    )


def _bounce_velocities(t1, y1, t2, y2) -> tuple[np.ndarray, np.ndarray, float] | None:
    """Quadratic fits before (t1, y1) and after (t2, y2) a bounce: velocities and height at the
    time where their z components meet."""
    t_ref = 0.5 * (t1[-1] + t2[0])
    c1 = np.polynomial.polynomial.polyfit(t1 - t_ref, y1, 2)  # (3, D)
    c2 = np.polynomial.polynomial.polyfit(t2 - t_ref, y2, 2)
    roots = np.roots((c1[:, 2] - c2[:, 2])[::-1])
    roots = roots[np.isreal(roots)].real
    gap = 0.5 * (t2[0] - t1[-1])
    roots = roots[np.abs(roots) <= gap + 1e-9]
    if len(roots) == 0:
        return None
    tc = roots[np.argmin(np.abs(roots))]
    velocity = lambda c: c[1] + 2 * c[2] * tc  # noqa: E731
    height = float(c1[0, 2] + c1[1, 2] * tc + c1[2, 2] * tc**2)
    return velocity(c1), velocity(c2), height
