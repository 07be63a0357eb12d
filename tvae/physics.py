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
        samples). Returns (..., n_steps, 3). Each output step takes `substeps` velocity-Verlet
        steps; a bounce is resolved inside the sub-step by reflecting z about the plane.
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
        acc = self._acceleration(vel, g)
        for step in range(n_steps):
            out[:, step] = pos
            for _ in range(substeps):
                # velocity Verlet with the drag evaluated at the half-step velocity
                vel_half = vel + 0.5 * h * acc
                pos = pos + h * vel_half
                acc = self._acceleration(vel_half, g)
                vel = vel_half + 0.5 * h * acc
                hit = (pos[:, 2] < self.table_z) & (vel[:, 2] < 0) & (bounces < self.max_bounces)
                if hit.any():
                    pos[hit, 2] = 2 * self.table_z - pos[hit, 2]
                    vel[hit, 2] = -vel[hit, 2]
                    vel[hit] *= bounce
                    bounces[hit] += 1
                    acc[hit] = self._acceleration(vel[hit], g)
        return out.reshape(*batch, n_steps, 3)

    def _acceleration(self, vel: np.ndarray, g: np.ndarray) -> np.ndarray:
        speed = np.sqrt(np.einsum("ij,ij->i", vel, vel))[:, None]
        return g - self.drag * speed * vel
