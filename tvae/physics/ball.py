"""Ball flight physics: gravity, quadratic air drag, the Magnus force of spin, and bounces on
a horizontal table plane.

This is the one implementation of the ball model (Mülling et al. 2011, extended by spin). The
simulator (`datamodules.simulator`) generates data with it and the physics baseline predicts
with it, so on simulated data the baseline is exactly the data-generating model. What a bounce
does to velocity and spin is in `tvae.physics.bounce`.
"""

from __future__ import annotations

import dataclasses
import numbers
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from tvae.physics.bounce import rebound

GRAVITY = 9.8  # m/s², along -z
# k_m ≈ ρ A r / (2 m) = 1.2 · π 0.02² · 0.02 / (2 · 0.0027) ≈ 0.0056 for a 40 mm, 2.7 g ball
# with lift coefficient C_L = r ω / v; measured lift is somewhat lower.
MAGNUS = 0.005


@dataclass(frozen=True)
class BallPhysics:
    """Parameters of the ball model ẍ = -k_d ‖ẋ‖ ẋ + k_m ω × ẋ + g.

    drag: k_d (1/m).
    bounce: per-axis factors applied at contact; bounce[2] is the normal restitution
        (see `tvae.physics.bounce`).
    table_z: height of the table plane (m), where the ball's centre bounces.
    max_bounces: bounces after which the ball passes through the plane (the floor is not modelled).
    magnus: k_m (dimensionless); acts only on a spinning ball.
    friction: Coulomb friction coefficient μ at the table; 0 is the spin-free bounce (spin
        neither needed nor changed).
    radius: ball radius (m): puts the contact point, so spin and slip couple at a bounce.
    """

    drag: float = 0.15
    bounce: tuple[float, float, float] = (0.9, 0.9, 0.9)
    table_z: float = 0.0
    max_bounces: int = 1
    gravity: float = GRAVITY
    magnus: float = MAGNUS
    friction: float = 0.0
    radius: float = 0.02

    def __post_init__(self) -> None:
        for name in ("drag", "magnus", "friction"):
            value = getattr(self, name)
            if not np.isfinite(value) or value < 0:
                raise ValueError(f"{name} must be a finite number >= 0, got {value}")
        if len(self.bounce) != 3 or not all(0 <= b <= 2 for b in self.bounce):
            raise ValueError(f"bounce must be three factors in [0, 2], got {self.bounce}")
        if not np.isfinite(self.table_z) or not np.isfinite(self.gravity):
            raise ValueError(f"table_z and gravity must be finite, got {self.table_z}, "
                             f"{self.gravity}")
        bounces = self.max_bounces
        if not isinstance(bounces, numbers.Real) or int(bounces) != bounces or bounces < 0:
            raise ValueError(f"max_bounces must be an integer >= 0, got {bounces}")
        if not (np.isfinite(self.radius) and self.radius > 0):
            raise ValueError(f"radius must be a finite number > 0, got {self.radius}")
        object.__setattr__(self, "bounce", tuple(float(b) for b in self.bounce))

    def integrate(
        self, pos0: np.ndarray, vel0: np.ndarray, n_steps: int, dt: float, stride: int = 1,
        bounced: np.ndarray | None = None, spin: np.ndarray | None = None,
    ) -> np.ndarray:
        """Positions at times 0, dt, …, (n_steps-1)·dt from initial states.

        pos0, vel0: (..., 3) initial position (m) and velocity (m/s); any batch shape (flights,
        samples). Returns (..., n_steps, 3). The integrator takes Runge-Kutta 4 steps of
        stride·dt; in a step that crosses the plane the ball flies to the contact point,
        bounces and flies the rest of the step. With stride > 1 the positions between steps
        are quintic Hermite interpolants of the step ends' positions, velocities and
        accelerations (piecewise around a bounce): far fewer Python-level steps for ~2e-6 m of
        difference at stride 8 and ~2e-5 m at stride 14 (0.08 s) and 180 Hz. `bounced` (batch
        shape): bounces that already happened before the initial states (default none).
        `spin` (..., 3): initial angular velocity (rad/s), constant in flight (the air's torque
        on it is neglected) and changed by bounces; None or zero skips the Magnus terms.
        """
        return _integrate([self], pos0, vel0, n_steps, dt, stride, bounced, spin)


def integrate_flights(
    physics: Sequence[BallPhysics], pos0: np.ndarray, vel0: np.ndarray, n_steps: int,
    dt: float | np.ndarray, spin: np.ndarray | None = None,
) -> np.ndarray:
    """`BallPhysics.integrate` for N flights that may each have their own parameters and
    time step, in one vectorised loop: physics is one BallPhysics for all flights or one per
    flight, dt a float or (N,). pos0, vel0, spin: (N, 3). Returns (N, n_steps, 3)."""
    if len(physics) not in (1, np.shape(pos0)[0]):
        raise ValueError(f"need one BallPhysics for all flights or one per flight, got "
                         f"{len(physics)} for {np.shape(pos0)[0]} flights")
    return _integrate(physics, pos0, vel0, n_steps, dt, 1, None, spin)


@dataclass(frozen=True)
class _Rows:
    """The model's parameters per integrated row (flight or sample), so that one loop
    integrates rows that each have their own physics. Leading dimension N, or 1 for
    parameters all rows share (broadcast: as fast as scalars)."""

    drag: np.ndarray  # (N, 1)
    magnus: np.ndarray  # (N, 1)
    g: np.ndarray  # (N, 3) acceleration of gravity
    bounce: np.ndarray  # (N, 3)
    table_z: np.ndarray  # (N,)
    max_bounces: np.ndarray  # (N,)
    friction: np.ndarray  # (N,)
    radius: np.ndarray  # (N,)

    @classmethod
    def of(cls, physics: Sequence[BallPhysics]) -> _Rows:
        """Rows from one BallPhysics per row, or from one for all rows."""
        return cls(
            drag=np.array([[p.drag] for p in physics], dtype=np.float64),
            magnus=np.array([[p.magnus] for p in physics], dtype=np.float64),
            g=np.array([[0.0, 0.0, -p.gravity] for p in physics], dtype=np.float64),
            bounce=np.array([p.bounce for p in physics], dtype=np.float64),
            table_z=np.array([p.table_z for p in physics], dtype=np.float64),
            max_bounces=np.array([p.max_bounces for p in physics], dtype=np.int64),
            friction=np.array([p.friction for p in physics], dtype=np.float64),
            radius=np.array([p.radius for p in physics], dtype=np.float64),
        )

    def take(self, rows: np.ndarray) -> _Rows:
        return _Rows(*(_take(getattr(self, f.name), rows) for f in dataclasses.fields(self)))

    def lift(self, spin: np.ndarray | None) -> np.ndarray | None:
        """k_m ω per row, or None when nothing spins (the Magnus terms are then skipped)."""
        if spin is None or not self.magnus.any() or not spin.any():
            return None
        return self.magnus * spin


def _integrate(
    physics: Sequence[BallPhysics], pos0: np.ndarray, vel0: np.ndarray, n_steps: int,
    dt: float | np.ndarray, stride: int, bounced: np.ndarray | None, spin0: np.ndarray | None,
) -> np.ndarray:
    """The integrator behind `BallPhysics.integrate` and `integrate_flights`."""
    pos = np.array(pos0, dtype=np.float64)
    vel = np.array(vel0, dtype=np.float64)
    if pos.shape != vel.shape or pos.shape[-1:] != (3,):
        raise ValueError(f"pos0 and vel0 must both be (..., 3), got {pos.shape}, {vel.shape}")
    if int(stride) != stride or stride < 1:
        raise ValueError(f"stride must be a positive integer, got {stride}")
    batch = pos.shape[:-1]
    pos, vel = pos.reshape(-1, 3), vel.reshape(-1, 3)
    n = pos.shape[0]
    spin = None
    if spin0 is not None:
        spin = np.array(np.broadcast_to(spin0, (*batch, 3)), dtype=np.float64).reshape(-1, 3)
    dt_array = np.asarray(dt, dtype=np.float64)
    if dt_array.shape not in ((), (n,)) or not (np.isfinite(dt_array) & (dt_array > 0)).all():
        raise ValueError(f"dt must be finite and > 0, a number or one per flight, got {dt}")
    # step length: a float when shared (array arithmetic on a per-row column costs ~3x)
    h = stride * float(dt) if dt_array.ndim == 0 else stride * dt_array[:, None]
    rows = _Rows.of(physics)
    lift = rows.lift(spin)
    n_nodes = -(-(n_steps - 1) // stride) + 1
    node_pos = np.empty((n, n_nodes, 3))
    node_vel, node_acc = np.empty_like(node_pos), np.empty_like(node_pos)
    bounces = np.zeros(n, dtype=np.int64)
    if bounced is not None:
        bounces += np.broadcast_to(bounced, batch).reshape(-1)
    lowest_table = float(rows.table_z.max())  # below it some row may have reached its table
    # secant steps placing a contact: two suffice step by step (and keep the simulation what
    # it always was, bit for bit); a strided step needs four for ~1e-6 m
    refinements = 2 if stride == 1 else 4
    contacts = []  # (node, rows, contact fraction, contact position, v and a before, after)
    for j in range(n_nodes):
        acc = _acceleration(vel, rows, lift)
        node_pos[:, j], node_vel[:, j], node_acc[:, j] = pos, vel, acc
        if j == n_nodes - 1:
            break
        new_pos, new_vel = _rk4(pos, vel, h, rows, lift, acc)
        if n and new_pos[:, 2].min() < lowest_table:
            hit = (new_pos[:, 2] < rows.table_z) & (new_vel[:, 2] < 0)
            hit &= bounces < rows.max_bounces
            if hit.any():
                idx = np.flatnonzero(hit)
                new_pos[idx], new_vel[idx], spin_out, contact = _bounce_step(
                    (pos[idx], vel[idx], acc[idx]), new_pos[idx, 2],
                    None if spin is None else spin[idx], _take(h, idx), rows.take(idx),
                    None if lift is None else lift[idx], refinements)
                if spin_out is not None:
                    spin = np.zeros_like(pos) if spin is None else spin
                    spin[idx] = spin_out
                    lift = rows.lift(spin)
                bounces[idx] += 1
                contacts.append((j, idx, *contact))
        pos, vel = new_pos, new_vel
    if stride == 1:
        return node_pos[:, :n_steps].reshape(*batch, n_steps, 3)
    nodes = (node_pos, node_vel, node_acc)
    out = _hermite_grid(nodes, n_steps, stride, np.reshape(h, (-1, 1, 1)))
    for j, idx, *contact in contacts:
        _patch_contact(out, nodes, j, idx, contact, stride, _take(h, idx))
    return out.reshape(*batch, n_steps, 3)


def _take(values: np.ndarray | float, rows: np.ndarray) -> np.ndarray | float:
    """`values[rows]` of a per-row array; shared values (a float, leading dimension 1) as
    they are."""
    return values if np.ndim(values) == 0 or np.shape(values)[0] == 1 else values[rows]


def _bounce_step(
    start: tuple[np.ndarray, ...], free_z: np.ndarray, spin: np.ndarray | None, h: np.ndarray,
    rows: _Rows, lift: np.ndarray | None, refinements: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, tuple[np.ndarray, ...]]:
    """A step of length h (a float or (R, 1)) in which the ball reaches the table: fly to the
    contact (found by linear interpolation of z between the step's start and `free_z`, its
    end height had there been no table, then `refinements` secant steps), bounce, fly the
    rest of it. start: the step's initial position, velocity and acceleration (R, 3).

    Returns the end state, the spin after the bounce and the contact: (fraction of h,
    position, velocity and acceleration before the bounce, and after it)."""
    pos, vel, acc = start
    z0 = pos[:, 2] - rows.table_z
    frac = z0 / (z0 - (free_z - rows.table_z))
    for _ in range(refinements):  # secant steps between the step start and the estimate
        z_f = _rk4(pos, vel, frac[:, None] * h, rows, lift, acc)[0][:, 2] - rows.table_z
        frac = np.clip(frac * z0 / np.where(z0 != z_f, z0 - z_f, 1.0), 0.0, 1.0)
    hc = frac[:, None] * h
    cpos, v_in = _rk4(pos, vel, hc, rows, lift, acc)
    cpos[:, 2] = rows.table_z
    v_out, spin_out = rebound(v_in, spin, rows.bounce, rows.friction, rows.radius)
    lift_out = rows.lift(spin_out)
    end_pos, end_vel = _rk4(cpos, v_out, h - hc, rows, lift_out)
    contact = (frac, cpos, v_in, _acceleration(v_in, rows, lift), v_out,
               _acceleration(v_out, rows, lift_out))
    return end_pos, end_vel, spin_out, contact


def _rk4(
    pos: np.ndarray, vel: np.ndarray, h: np.ndarray, rows: _Rows, lift: np.ndarray | None,
    a1: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """One classical Runge-Kutta step of (ẋ, v̇) = (v, a(v)), h a float or (N, 1); `a1`: the
    acceleration at the start when known. The spin is constant in flight, so k_m ω (`lift`)
    is too."""
    a1 = _acceleration(vel, rows, lift) if a1 is None else a1
    v2 = vel + 0.5 * h * a1
    a2 = _acceleration(v2, rows, lift)
    v3 = vel + 0.5 * h * a2
    a3 = _acceleration(v3, rows, lift)
    v4 = vel + h * a3
    a4 = _acceleration(v4, rows, lift)
    pos = pos + (h / 6) * (vel + 2 * v2 + 2 * v3 + v4)
    vel = vel + (h / 6) * (a1 + 2 * a2 + 2 * a3 + a4)
    return pos, vel


def _acceleration(vel: np.ndarray, rows: _Rows, lift: np.ndarray | None) -> np.ndarray:
    speed = np.sqrt(np.einsum("ij,ij->i", vel, vel))[:, None]
    acc = rows.g - rows.drag * speed * vel
    if lift is not None:  # Magnus: k_m ω × v
        acc += np.stack([lift[:, 1] * vel[:, 2] - lift[:, 2] * vel[:, 1],
                         lift[:, 2] * vel[:, 0] - lift[:, 0] * vel[:, 2],
                         lift[:, 0] * vel[:, 1] - lift[:, 1] * vel[:, 0]], axis=1)
    return acc


def _quintic_basis(u: np.ndarray) -> np.ndarray:
    """Quintic Hermite weights (..., 6) at u ∈ [0, 1] of (p0, L v0, L² a0, p1, L v1, L² a1)."""
    u2 = u * u
    u3 = u2 * u
    u4, u5 = u3 * u, u3 * u2
    return np.stack([1 - 10 * u3 + 15 * u4 - 6 * u5, u - 6 * u3 + 8 * u4 - 3 * u5,
                     0.5 * (u2 - 3 * u3 + 3 * u4 - u5), 10 * u3 - 15 * u4 + 6 * u5,
                     -4 * u3 + 7 * u4 - 3 * u5, 0.5 * (u3 - 2 * u4 + u5)], axis=-1)


def _hermite(start, end, u, length):
    """Positions (..., n, 3) at u (n,) or (..., n) ∈ [0, 1] between states (position,
    velocity, acceleration: each (..., 3)) `length` seconds apart ((...) broadcastable to
    (..., 1)): quintic Hermite, exact for motions of degree ≤ 5 in time, so the strided
    integrator's error between its nodes is O(h⁶)."""
    (p0, v0, a0), (p1, v1, a1) = start, end
    x = np.stack([p0, length * v0, length**2 * a0, p1, length * v1, length**2 * a1], axis=-2)
    return _quintic_basis(u) @ x  # (..., n, 6) @ (..., 6, 3)


def _hermite_grid(nodes, n_steps, stride, h):
    """States (position, velocity, acceleration: each (N, nodes, 3)) every h ((N, 1, 1) or
    (1, 1, 1)) → (N, n_steps, 3) positions every h / stride."""
    start, end = [x[:, :-1] for x in nodes], [x[:, 1:] for x in nodes]
    u = np.arange(stride) / stride
    steps = _hermite(start, end, u, h)  # (N, nodes - 1, stride, 3)
    n, segments, per, _ = steps.shape
    out = np.concatenate([steps.reshape(n, segments * per, 3), nodes[0][:, -1:]], axis=1)
    return out[:, :n_steps]


def _patch_contact(out, nodes, j, rows, contact, stride, h):
    """Re-interpolate the grid points of step j for `rows` (step length h: a float or
    (R, 1)), on each side of their bounce."""
    frac, cpos, v_in, a_in, v_out, a_out = contact
    i = np.arange(j * stride, min((j + 1) * stride, out.shape[1]))
    s = ((i - j * stride) / stride)[None, :]  # (1, n) position in the step
    f = frac[:, None]  # (R, 1)
    before = s < f
    u_in = np.where(before, s / np.maximum(f, 1e-12), 0.0)  # (R, n)
    u_out = np.where(before, 0.0, (s - f) / np.maximum(1 - f, 1e-12))
    first = _hermite([x[rows, j] for x in nodes], (cpos, v_in, a_in), u_in, f * h)
    second = _hermite((cpos, v_out, a_out), [x[rows, j + 1] for x in nodes], u_out,
                      (1 - f) * h)
    out[rows[:, None], i[None, :]] = np.where(before[..., None], first, second)
