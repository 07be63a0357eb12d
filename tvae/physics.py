"""Ball flight physics: gravity, quadratic air drag and bounces on a horizontal table plane.

This is the one implementation of the ball model (Mülling et al. 2011, no spin). The simulator
(`datamodules.simulator`) generates data with it and the physics baseline predicts with it, so
on simulated data the baseline is exactly the data-generating model.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

GRAVITY = 9.8  # m/s², along -z


@dataclass(frozen=True)
class BallPhysics:
    """Parameters of the ball model.

    drag: coefficient k_d of ẍ = -k_d ‖ẋ‖ ẋ + g (1/m).
    bounce: per-axis factors applied to the velocity after its z component is reversed.
    table_z: height of the table plane (m).
    max_bounces: bounces after which the ball passes through the plane (the floor is not modelled).
    """

    drag: float = 0.15
    bounce: tuple[float, float, float] = (0.9, 0.9, 0.9)
    table_z: float = 0.0
    max_bounces: int = 1
    gravity: float = field(default=GRAVITY)

    def __post_init__(self) -> None:
        if not np.isfinite(self.drag) or self.drag < 0:
            raise ValueError(f"drag must be a finite number >= 0, got {self.drag}")
        if len(self.bounce) != 3 or not all(0 <= b <= 2 for b in self.bounce):
            raise ValueError(f"bounce must be three factors in [0, 2], got {self.bounce}")
        if not np.isfinite(self.table_z):
            raise ValueError(f"table_z must be finite, got {self.table_z}")
        if int(self.max_bounces) != self.max_bounces or self.max_bounces < 0:
            raise ValueError(f"max_bounces must be an integer >= 0, got {self.max_bounces}")
        object.__setattr__(self, "bounce", tuple(float(b) for b in self.bounce))

    def integrate(
        self, pos0: np.ndarray, vel0: np.ndarray, n_steps: int, dt: float, substeps: int = 1
    ) -> np.ndarray:
        """Positions at times 0, dt, …, (n_steps-1)·dt from initial states.

        pos0, vel0: (..., 3) initial position (m) and velocity (m/s); any batch shape (flights,
        samples). Returns (..., n_steps, 3). Each output step takes `substeps` Runge-Kutta 4
        steps; in a step that crosses the plane the ball flies to the contact point, bounces
        (vz reversed, then the velocity scaled per axis) and flies the rest of the step.
        """
        pos = np.array(pos0, dtype=np.float64)
        vel = np.array(vel0, dtype=np.float64)
        if pos.shape != vel.shape or pos.shape[-1:] != (3,):
            raise ValueError(f"pos0 and vel0 must both be (..., 3), got {pos.shape}, {vel.shape}")
        batch = pos.shape[:-1]
        pos, vel = pos.reshape(-1, 3), vel.reshape(-1, 3)
        out = np.empty((pos.shape[0], n_steps, 3))
        bounces = np.zeros(pos.shape[0], dtype=np.int64)
        bounce = np.asarray(self.bounce)
        h = dt / substeps
        g = np.array([0.0, 0.0, -self.gravity])
        for step in range(n_steps):
            out[:, step] = pos
            for _ in range(substeps):
                new_pos, new_vel = self._rk4(pos, vel, h, g)
                hit = (new_pos[:, 2] < self.table_z) & (new_vel[:, 2] < 0)
                hit &= bounces < self.max_bounces
                if hit.any():
                    new_pos[hit], new_vel[hit] = self._bounce_step(pos[hit], vel[hit], h, g,
                                                                   bounce)
                    bounces[hit] += 1
                pos, vel = new_pos, new_vel
        return out.reshape(*batch, n_steps, 3)

    def _bounce_step(
        self, pos: np.ndarray, vel: np.ndarray, h: float, g: np.ndarray, bounce: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """A step of length h in which the ball reaches the table: fly to the contact (found by
        linear interpolation of z, refined once), bounce, fly the rest of the step."""
        z0 = pos[:, 2] - self.table_z
        end, _ = self._rk4(pos, vel, h, g)
        frac = np.clip(z0 / (z0 - (end[:, 2] - self.table_z)), 0.0, 1.0)
        mid, _ = self._rk4(pos, vel, frac[:, None] * h, g)
        # one secant refinement between the start and the first estimate
        z_mid = mid[:, 2] - self.table_z
        frac = np.clip(frac * z0 / np.where(z0 - z_mid != 0, z0 - z_mid, 1.0), 0.0, 1.0)
        hc = frac[:, None] * h
        cpos, cvel = self._rk4(pos, vel, hc, g)
        cpos[:, 2] = self.table_z
        cvel[:, 2] = -cvel[:, 2]
        cvel = cvel * bounce
        return self._rk4(cpos, cvel, h - hc, g)

    def _rk4(
        self, pos: np.ndarray, vel: np.ndarray, h: float, g: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """One classical Runge-Kutta step of (ẋ, v̇) = (v, a(v)); h a float or an (N, 1) array."""
        a1 = self._acceleration(vel, g)
        v2 = vel + 0.5 * h * a1
        a2 = self._acceleration(v2, g)
        v3 = vel + 0.5 * h * a2
        a3 = self._acceleration(v3, g)
        v4 = vel + h * a3
        a4 = self._acceleration(v4, g)
        pos = pos + (h / 6) * (vel + 2 * v2 + 2 * v3 + v4)
        vel = vel + (h / 6) * (a1 + 2 * a2 + 2 * a3 + a4)
        return pos, vel

    def _acceleration(self, vel: np.ndarray, g: np.ndarray) -> np.ndarray:
        speed = np.sqrt(np.einsum("ij,ij->i", vel, vel))[:, None]
        return g - self.drag * speed * vel
