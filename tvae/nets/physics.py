"""Physics baseline forecaster: initial state from a polynomial fit, then the ball ODE.

Plays the role the networks play for the learned models (`sample` on the grid), with no
trainable weights. Shapes: B trajectories, S samples, T grid steps, D = 3.
"""

from __future__ import annotations

import numpy as np
import torch

from tvae.physics import BallPhysics
from tvae.physics_fit import posterior_states


class PhysicsForecaster:
    """Fits a degree-`degree` polynomial per axis to the first `n_fit` given observations
    (Bayesian, prior variance `prior_var`, noise `noise_std`), draws initial states at the first
    of them from the posterior and integrates each with `physics` from there to the horizon.
    Steps before that first fitted observation are extrapolated linearly from its state.
    The integrator steps `stride` grid steps at a time (Hermite in between: ~3e-5 m from the
    step-by-step solution at stride 8 and 180 Hz, for an eighth of the Python loop)."""

    def __init__(self, physics: BallPhysics, n_steps: int, dt: float, n_fit: int = 30,
                 degree: int = 2, prior_var: float = 100.0, noise_std: float = 0.01,
                 stride: int = 8) -> None:
        if degree < 1 or n_fit < degree + 1:
            raise ValueError(f"need degree >= 1 and n_fit >= degree + 1, got {degree}, {n_fit}")
        if not prior_var > 0 or not noise_std > 0:
            raise ValueError(f"prior_var and noise_std must be > 0, got {prior_var}, {noise_std}")
        self.physics, self.n_steps, self.dt = physics, n_steps, dt
        self.n_fit, self.degree = n_fit, degree
        self.prior_var, self.noise_std = prior_var, noise_std
        self.stride = stride  # integrator steps of stride·dt (see BallPhysics.integrate)

    @property
    def min_observations(self) -> int:
        return self.degree + 1

    def sample(self, values: torch.Tensor, mask: torch.Tensor, n_samples: int,
               generator: torch.Generator | None = None) -> torch.Tensor:
        """(B, T, 3) + (B, T) → (S, B, T, 3) in data units."""
        seed = None if generator is None else int(torch.randint(
            2**62, (1,), generator=generator, device=generator.device))
        rng = np.random.default_rng(seed)
        vals, msk = values.detach().double().cpu().numpy(), mask.cpu().numpy()
        batch, T = msk.shape
        grid_t = np.arange(T) * self.dt
        starts = np.empty(batch, dtype=np.int64)
        pos0 = np.empty((n_samples, batch, 3))
        vel0 = np.empty((n_samples, batch, 3))
        for b in range(batch):
            idx = np.flatnonzero(msk[b])[: self.n_fit]
            if len(idx) < self.min_observations:
                raise ValueError(
                    f"the physics model needs at least {self.min_observations} observations "
                    f"(polynomial degree {self.degree} + 1), got {len(idx)}"
                )
            starts[b] = idx[0]
            t_fit = grid_t[idx]
            pos0[:, b], vel0[:, b] = posterior_states(
                t_fit, vals[b, idx], t_fit[0], self.degree, self.prior_var, self.noise_std,
                n_samples, rng)
        span = T - int(starts.min())
        flown = self.physics.integrate(pos0, vel0, span, self.dt, self.stride)  # (S, B, span, 3)
        out = np.empty((n_samples, batch, T, 3))
        for b in range(batch):
            s = starts[b]
            out[:, b, s:] = flown[:, b, : T - s]
            if s > 0:  # before the first fitted observation: extrapolate the state backwards
                tau = grid_t[:s] - grid_t[s]
                out[:, b, :s] = pos0[:, b, None] + vel0[:, b, None] * tau[None, :, None]
        return torch.from_numpy(out).to(device=values.device, dtype=torch.float32)
