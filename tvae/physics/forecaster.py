"""Physics baseline forecaster: initial state from a polynomial fit, then the ball ODE.

Follows the same forecaster protocol as the networks (`tvae.forecaster`), with no
trainable weights. Shapes: B trajectories, S samples, T grid steps, D = 3.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from tvae.forecaster import ForecasterConfig, TooFewObservationsError, sampled_steps
from tvae.nets.common import gaussian_nll
from tvae.physics.ball import BallPhysics
from tvae.physics.fit import (
    design_posterior,
    draw_coefficients,
    fit_ball_physics,
    powers,
)
from tvae.streams import Seeded, numpy_stream

# the integrator's default step (s): ~2e-5 m from the step-by-step solution at 100 and 180 Hz
# (RK4 with quintic Hermite interpolation between steps, see `BallPhysics.integrate`)
INTEGRATION_STEP = 0.08
# an observation farther than this (m), or than 10 noise stds, from the fitted polynomial is an
# outlier: 10 stds of the default 1 cm noise, several times what drag adds to a quadratic over
# 30 observations
OUTLIER_GATE = 0.1
# heights this close above the table (m) may be a bounce's: a 40 mm ball's centre touches at
# table_z, and a 1 cm-noisy height there reads up to a few cm
BOUNCE_BAND = 0.05


@dataclass(frozen=True)
class PhysicsConfig(ForecasterConfig):
    """Ball-model parameters (estimated from the training flights when `fit_parameters`) and
    the initial-state fit.

    window: "recent" fits the last `n_fit` given observations since a bounce seen among them;
        "first" the first `n_fit` (the paper's baseline).
    state_at: "middle" draws the state at the middle of the fit window; "start" at its first
        observation (the paper's).
    """

    drag: float = 0.15
    bounce: tuple[float, ...] = (0.9, 0.9, 0.9)
    table_z: float = 0.0
    max_bounces: int = 1
    fit_parameters: bool = True
    n_fit: int = 30
    degree: int = 2
    prior_var: float = 100.0
    noise_std: float = 0.01
    integration_stride: int = 0  # grid steps per RK4 step; 0: the nearest INTEGRATION_STEP
    window: str = "recent"
    state_at: str = "middle"

    @property
    def variant(self) -> str | None:
        return "paper" if (self.window, self.state_at) == ("first", "start") else None

    def validate(self) -> None:
        if self.dim != 3:
            raise ValueError(f"the physics model needs 3-D positions (x, y, z), got D = "
                             f"{self.dim}")
        if self.degree < 1 or self.n_fit < self.degree + 1:
            raise ValueError(f"need degree >= 1 and n_fit >= degree + 1, got {self.degree}, "
                             f"{self.n_fit}")
        if not self.prior_var > 0 or not self.noise_std > 0:
            raise ValueError(f"prior_var and noise_std must be > 0, got {self.prior_var}, "
                             f"{self.noise_std}")
        if self.integration_stride < 0:
            raise ValueError(f"integration_stride must be >= 1, or 0 for the default step of "
                             f"{INTEGRATION_STEP} s, got {self.integration_stride}")
        if self.window not in ("recent", "first") or self.state_at not in ("middle", "start"):
            raise ValueError(f"window must be 'recent' or 'first' and state_at 'middle' or "
                             f"'start', got {self.window!r}, {self.state_at!r}")
        self.physics()  # checks drag, bounce, table_z, max_bounces

    def physics(self) -> BallPhysics:
        return BallPhysics(drag=self.drag, bounce=self.bounce, table_z=self.table_z,
                           max_bounces=self.max_bounces)


class PhysicsForecaster(nn.Module):
    """Fits a degree-`degree` polynomial per axis (Bayesian: prior variance `prior_var`, noise
    `noise_std`) to the last `n_fit` given observations since the last bounce among them,
    draws states at the middle of that window from the posterior and integrates each with the
    ball model (no spin: it is not estimated) from there to the horizon; steps before the
    middle are the sampled polynomials. Observations farther than OUTLIER_GATE (or 10
    `noise_std`) from the fitted polynomial are dropped one at a time, the farthest first, and
    the fit redone (at most a quarter of the window).

    Those two defaults differ from the paper's baseline (`window="first", state_at="start"`:
    the first n observations, state at their start): the state at the window's middle has a
    several times smaller velocity variance than at its ends, and fitting the most recent
    observations lets more observations help. The integrator steps `integration_stride` grid
    steps at a time, by default those nearest INTEGRATION_STEP (quintic Hermite in between:
    ~2e-5 m from the step-by-step solution, for a fourteenth of the Python loop at 180 Hz).

    No weights: its parameters are estimated by least squares (`fit`), not by gradients.
    """

    Config = PhysicsConfig

    def __init__(self, config: PhysicsConfig) -> None:
        super().__init__()
        self.config = config
        self.physics = config.physics()
        self.n_steps, self.dt = config.n_steps, config.dt
        self.n_fit, self.degree = config.n_fit, config.degree
        self.prior_var, self.noise_std = config.prior_var, config.noise_std
        self.stride = config.integration_stride or max(1, round(INTEGRATION_STEP / self.dt))
        self.window, self.state_at = config.window, config.state_at
        self._rng = numpy_stream()  # for unseeded draws (`tvae.streams`)
        # made once: the predictor reads it on every call; not a buffer, so that it stays a
        # CPU float32 tensor (the model computes on the CPU in numpy whatever it is moved to)
        self._noise_var = torch.full((3,), self.noise_std**2)

    def fit(self, flights: Sequence[tuple[np.ndarray, np.ndarray]]) -> PhysicsForecaster:
        """A forecaster with drag, bounce factors and table height estimated from `flights`
        (times (N,), positions (N, 3)); itself when `fit_parameters` is off."""
        if not self.config.fit_parameters:
            return self
        fitted = fit_ball_physics(flights, max_bounces=self.config.max_bounces)
        return PhysicsForecaster(dataclasses.replace(
            self.config, drag=fitted.drag, bounce=fitted.bounce, table_z=fitted.table_z,
            fit_parameters=False))

    @property
    def noise_var(self) -> torch.Tensor:
        return self._noise_var

    def loss_terms(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Predictive NLL of the observed future after each window's cut (diagonal Gaussian of
        the samples plus the sensor noise), per trajectory. A cut before the fit's minimum
        (degree + 1 steps) is moved to it, so that every window is scored (from there on);
        windows with fewer observations than that even so are left out."""
        values, mask = batch["values"], batch["mask"]
        cut = torch.clamp(batch["cut"], min=self.min_observations)
        steps = torch.arange(mask.shape[1], device=mask.device)
        given = mask & (steps < cut[:, None])
        usable = given.sum(1) >= self.min_observations
        values, mask, given, cut = values[usable], mask[usable], given[usable], cut[usable]
        # seeded: the score (the physics run's val/loss, its checkpoint's) repeats run to run
        samples = self.sample(values, given, 16, torch.Generator().manual_seed(0))
        var = samples.var(0) + self.noise_std**2  # (B, T, D)
        future = mask & (steps >= cut[:, None])
        nll = gaussian_nll(samples.mean(0), values, torch.log(var), future).mean()
        return {"loss": nll, "nll": nll}

    @property
    def min_observations(self) -> int:
        return self.degree + 1

    def fit_window(self, idx: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, int]:
        """Grid steps to fit and the number of bounces before them (0 or 1): the first n_fit
        given ones (window "first", taken as before any bounce), or the last n_fit after a
        bounce seen among them (window "recent", `_contact`). The points next to the contact
        are left out; with too few points after it, the points before it are used."""
        if self.window == "first":
            return idx[: self.n_fit], 0
        contact = self._contact(z)
        if contact is not None:
            k, rose = contact
            after = idx[k + 2:]
            if rose and len(after) >= max(self.min_observations, 5):
                return after[-self.n_fit:], 1
            idx = idx[: max(k - 1, self.min_observations)]
        return idx[-self.n_fit:], 0

    def _contact(self, z: np.ndarray) -> tuple[int, bool] | None:
        """Where a bounce is or may be among heights z (N,): the index of its lowest observed
        point and whether the ball was seen rising from it; None where the ball did not come
        down near the table.

        Heights are first taken as running medians of three (one outlier is no bounce). The
        ball comes down into the band BOUNCE_BAND above the table; the lowest point of its
        first stay there (until three heights in a row are above the band), or the lowest
        height next to it (a median flattens the minimum), is the candidate,
        if the ball came down to it by more than 3 noise stds, and the bounce is seen once
        the ball rose from it by as much: a noisy height above the band while still descending
        is no bounce, and a ball that bounced but is still inside the band is one."""
        band = self.physics.table_z + BOUNCE_BAND
        if len(z) < 5 or not z.min() < band:  # (a median is never below the minimum)
            return None
        a, b, c = np.r_[z[0], z[:-1]], z, np.r_[z[1:], z[-1]]  # each height and its neighbours
        smooth = np.maximum(np.minimum(a, b), np.minimum(np.maximum(a, b), c))  # their median
        near = np.flatnonzero(smooth < band)
        if not len(near):
            return None
        start = int(near[0])
        above = smooth[start:] >= band
        left = np.flatnonzero(above[:-2] & above[1:-1] & above[2:])
        end = start + int(left[0]) if len(left) else len(z)
        k = start + int(np.argmin(smooth[start:end]))
        k += int(np.argmin(z[max(k - 1, 0):k + 2])) - (k > 0)  # the lowest height next to it
        margin = 3 * self.noise_std
        if k < 2 or smooth[:k].max() - smooth[k] <= margin:
            return None
        return k, bool(k < len(z) - 2 and smooth[k + 1:].max() - smooth[k] > margin)

    def sample(self, values: torch.Tensor, mask: torch.Tensor, n_samples: int,
               generator: Seeded | None = None,
               n_steps: int | None = None) -> torch.Tensor:
        """(B, T, 3) + (B, T) → (S, B, n_steps or T, 3) in data units: the ball flies only as
        far as asked. Seeded, every trajectory's posterior draws start from the same seed, or
        from its own with one generator per trajectory (see `Forecaster.sample`)."""
        fit = self._posteriors(values, mask)
        seeds = _numpy_seeds(generator, len(values))
        coefs = []
        for mean, chol, seed in zip(fit.mean, fit.chol, seeds, strict=True):
            rng = self._rng.get() if seed is None else np.random.default_rng(seed)
            coefs.append(draw_coefficients(mean, chol, n_samples, rng))  # (S, k+1, 3)
        out = self._fly(np.stack(coefs, axis=1), fit, n_steps, np.float32)  # (S, B, T', 3)
        return torch.from_numpy(out).to(values.device)

    def mean_path(self, values: torch.Tensor, mask: torch.Tensor,
                  n_steps: int | None = None) -> np.ndarray:
        """(B, T, 3) + (B, T) → (B, n_steps or T, 3) float64 data units: the trajectory of the
        posterior mean state, the model's point forecast (without drawing samples)."""
        fit = self._posteriors(values, mask)
        return self._fly(fit.mean[None], fit, n_steps)[0]

    def _posteriors(self, values: torch.Tensor, mask: torch.Tensor) -> _Posteriors:
        """Per trajectory, the polynomial posterior of its fit window (ValueError when it has
        fewer observations than the fit needs: TooFewObservationsError)."""
        vals, msk = values.detach().double().cpu().numpy(), mask.cpu().numpy()
        batch, T = msk.shape
        starts = np.empty(batch, dtype=np.int64)
        bounced = np.zeros(batch, dtype=np.int64)
        means = np.empty((batch, self.degree + 1, 3))
        chols = np.empty((batch, self.degree + 1, self.degree + 1))
        gate2 = max(OUTLIER_GATE, 10 * self.noise_std) ** 2
        for b in range(batch):
            idx = np.flatnonzero(msk[b])
            if len(idx) < self.min_observations:
                raise TooFewObservationsError(
                    f"the physics model needs at least {self.min_observations} observations "
                    f"(polynomial degree {self.degree} + 1), got {len(idx)}"
                )
            idx, bounced[b] = self.fit_window(idx, vals[b, idx, 2])
            for _ in range(len(idx) // 4 + 1):  # outliers out, the farthest first
                starts[b] = idx[len(idx) // 2] if self.state_at == "middle" else idx[0]
                phi = powers((idx - starts[b]) * self.dt, self.degree)  # (N, k+1)
                y = vals[b, idx]
                means[b], chols[b] = design_posterior(phi, y, self.prior_var, self.noise_std)
                miss = y - phi @ means[b]
                miss2 = np.einsum("nd,nd->n", miss, miss)  # squared distances
                worst = int(np.argmax(miss2))
                if miss2[worst] <= gate2 or len(idx) <= self.min_observations:
                    break
                idx = np.delete(idx, worst)
        return _Posteriors(means, chols, starts, bounced, T)

    def _fly(self, coef: np.ndarray, fit: _Posteriors, n_steps: int | None = None,
             dtype: type[np.floating] = np.float64) -> np.ndarray:
        """Polynomial coefficients (S, B, k+1, 3) of states at the fit's starts → the first
        n_steps (default all T) grid steps (S, B, n_steps, 3) in `dtype` (rounded from float64
        as it is copied in): the ball model from each start on, the polynomial itself before
        it. The steps are those of the whole grid's flight, bit for bit."""
        n_samples, batch = coef.shape[:2]
        T, starts = fit.n_steps, fit.starts
        n = sampled_steps(n_steps, T)
        grid_t = np.arange(T) * self.dt
        span = max(n - int(starts.min()), 0)
        flown = self.physics.integrate(coef[:, :, 0], coef[:, :, 1], span, self.dt,
                                       self.stride, fit.bounced)  # (S, B, span, 3)
        out = np.empty((n_samples, batch, n, 3), dtype)
        with np.errstate(over="ignore"):  # a diverging flight is inf: the caller says so
            for b in range(batch):
                s = int(starts[b])
                if s < n:
                    out[:, b, s:] = flown[:, b, : n - s]
                if s > 0:  # before the state, the sampled polynomial: (s, k+1) @ (S, k+1, 3)
                    # (all s steps, then the first n: the whole grid's products, bit for bit)
                    before = powers(grid_t[:s] - grid_t[s], self.degree) @ coef[:, b]
                    out[:, b, :s] = before[:, :n]
        return out


def _numpy_seeds(generator: Seeded | None, batch: int) -> list[int | None]:
    """A numpy seed per trajectory drawn from torch's generator(s) (None: unseeded): one for
    all trajectories from one generator, each its own from one generator per trajectory."""
    def draw(g: torch.Generator) -> int:
        return int(torch.randint(2**62, (1,), generator=g, device=g.device))

    if generator is None:
        return [None] * batch
    if isinstance(generator, torch.Generator):
        return [draw(generator)] * batch
    if len(generator) != batch:
        raise ValueError(f"need one generator per trajectory, got {len(generator)} for {batch}")
    return [draw(g) for g in generator]


@dataclass(frozen=True)
class _Posteriors:
    """The polynomial posteriors of a batch: mean (B, k+1, 3) and Cholesky factor
    (B, k+1, k+1) of each trajectory's coefficients, the grid step of its state (B,), the
    bounces before it (B,), and the grid's length T."""

    mean: np.ndarray
    chol: np.ndarray
    starts: np.ndarray
    bounced: np.ndarray
    n_steps: int
