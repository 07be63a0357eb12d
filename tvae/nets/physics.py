"""Physics baseline forecaster: initial state from a polynomial fit, then the ball ODE.

Plays the role the networks play for the learned models (`sample` on the grid), with no
trainable weights. Shapes: B trajectories, S samples, T grid steps, D = 3.
"""

from __future__ import annotations

import numpy as np
import torch

from tvae.physics import BallPhysics
from tvae.physics_fit import posterior_coefficients


class PhysicsForecaster:
    """Fits a degree-`degree` polynomial per axis (Bayesian: prior variance `prior_var`, noise
    `noise_std`) to the last `n_fit` given observations since the last bounce among them,
    draws states at the middle of that window from the posterior and integrates each with
    `physics` from there to the horizon; steps before the middle are the sampled polynomials.

    Two choices differ from the paper's baseline (first n observations, state at t = 0): the
    state at the window's middle has a several times smaller velocity variance than at its
    end, and fitting the most recent observations lets more observations help. The integrator
    steps `stride` grid steps at a time (Hermite in between: ~3e-5 m from the step-by-step
    solution at stride 8 and 180 Hz, for an eighth of the Python loop)."""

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

    @classmethod
    def from_hparams(cls, hp: dict) -> PhysicsForecaster:
        """The forecaster described by a checkpoint's hyperparameters (extra keys ignored)."""
        physics = BallPhysics(drag=hp["drag"], bounce=tuple(hp["bounce"]),
                              table_z=hp["table_z"], max_bounces=hp["max_bounces"])
        return cls(physics, hp["n_steps"], hp["dt"], n_fit=hp["n_fit"], degree=hp["degree"],
                   prior_var=hp["prior_var"], noise_std=hp["noise_std"],
                   stride=hp["integration_stride"])

    @property
    def min_observations(self) -> int:
        return self.degree + 1

    def fit_window(self, idx: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, int]:
        """Grid steps to fit (the last n_fit given ones after a bounce seen among them) and
        the number of bounces before them (0 or 1).

        A bounce is seen when the ball comes down within 5 cm of the table and leaves that band
        upwards; its lowest point there is the contact. The points next to the contact are
        left out; with too few points after it, the points before it are used.
        """
        near = z < self.physics.table_z + 0.05
        entries = np.flatnonzero(near[1:] & ~near[:-1]) + 1  # came down into the band
        if len(entries):
            first = int(entries[0])
            left = np.flatnonzero(~near[first:])
            if len(left) and z[first + left[0]] > self.physics.table_z:
                k = first + int(np.argmin(z[first: first + left[0]]))
                after = idx[k + 2:]
                if len(after) >= max(self.min_observations, 5):
                    return after[-self.n_fit:], 1
                idx = idx[: max(k - 1, self.min_observations)]
        return idx[-self.n_fit:], 0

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
        bounced = np.zeros(batch, dtype=np.int64)
        coefs = []
        for b in range(batch):
            idx = np.flatnonzero(msk[b])
            if len(idx) < self.min_observations:
                raise ValueError(
                    f"the physics model needs at least {self.min_observations} observations "
                    f"(polynomial degree {self.degree} + 1), got {len(idx)}"
                )
            idx, bounced[b] = self.fit_window(idx, vals[b, idx, 2])
            starts[b] = idx[len(idx) // 2]
            coefs.append(posterior_coefficients(
                grid_t[idx], vals[b, idx], grid_t[starts[b]], self.degree, self.prior_var,
                self.noise_std, n_samples, rng))  # (S, k+1, 3)
        coef = np.stack(coefs, axis=1)  # (S, B, k+1, 3)
        span = T - int(starts.min())
        flown = self.physics.integrate(coef[:, :, 0], coef[:, :, 1], span, self.dt,
                                       self.stride, bounced)  # (S, B, span, 3)
        out = np.empty((n_samples, batch, T, 3))
        powers = np.arange(self.degree + 1)
        for b in range(batch):
            s = starts[b]
            out[:, b, s:] = flown[:, b, : T - s]
            if s > 0:  # before the state: the sampled polynomial itself
                tau = (grid_t[:s] - grid_t[s])[:, None] ** powers  # (s, k+1)
                out[:, b, :s] = np.einsum("tk,skd->std", tau, coef[:, b])
        return torch.from_numpy(out).to(device=values.device, dtype=torch.float32)
