"""Ball flight physics: gravity, quadratic air drag, the Magnus force of spin, and bounces on
a horizontal table plane.

This is the one implementation of the ball model (Mülling et al. 2011, extended by spin). The
simulator (`datamodules.simulator`) generates data with it and the physics baseline predicts
with it, so on simulated data the baseline is exactly the data-generating model. What a bounce
does to velocity and spin is in `tvae.physics.bounce`.
"""

from __future__ import annotations

import dataclasses
import functools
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
    if int(n_steps) != n_steps or n_steps < 0:
        raise ValueError(f"n_steps must be an integer >= 0, got {n_steps}")
    n_steps = int(n_steps)
    batch = pos.shape[:-1]
    n = int(np.prod(batch))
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
    n_nodes = max(-(-(n_steps - 1) // stride) + 1, 1)  # the start, even for no steps
    nodes = np.empty((n_nodes, 3, n, 3))  # (node, position | velocity | acceleration, N, 3)
    nodes[0, 0], nodes[0, 1] = pos.reshape(-1, 3), vel.reshape(-1, 3)
    bounces = np.zeros(n, dtype=np.int64)
    if bounced is not None:
        bounces += np.broadcast_to(bounced, batch).reshape(-1)
    lowest_table = float(rows.table_z.max())  # below it some row may have reached its table
    # secant steps placing a contact: two suffice step by step (and keep the simulation what
    # it always was, bit for bit); a strided step needs four for ~1e-6 m
    refinements = 2 if stride == 1 else 4
    stages, lengths = _Stages(n), _lengths(h)
    contacts = []  # (node, rows, contact fraction, contact position, v and a before, after)
    for j in range(n_nodes):
        node = nodes[j]
        _acceleration(node[1], rows, lift, node[2], stages.speed)
        if j == n_nodes - 1:
            break
        new = _rk4(node, lengths, rows, lift, stages, out=nodes[j + 1, :2])
        if n and new[0, :, 2].min() < lowest_table:
            hit = (new[0, :, 2] < rows.table_z) & (new[1, :, 2] < 0)
            hit &= bounces < rows.max_bounces
            if hit.any():
                idx = np.flatnonzero(hit)
                new[:, idx], spin_out, contact = _bounce_step(
                    node[:, idx], new[0, idx, 2], None if spin is None else spin[idx],
                    _take(h, idx), rows.take(idx), None if lift is None else lift[idx],
                    refinements)
                if spin_out is not None:
                    spin = np.zeros((n, 3)) if spin is None else spin
                    spin[idx] = spin_out
                    lift = rows.lift(spin)
                bounces[idx] += 1
                contacts.append((j, idx, *contact))
    if stride == 1:
        # a copy: a view would keep every node's velocity and acceleration alive with it
        out = np.ascontiguousarray(nodes[:n_steps, 0].transpose(1, 0, 2))
    else:
        out = _hermite_grid(nodes, n_steps, stride, h)
        for j, idx, *contact in contacts:
            _patch_contact(out, nodes, j, idx, contact, stride, _take(h, idx))
    return out.reshape(*batch, n_steps, 3)


def _take(values: np.ndarray | float, rows: np.ndarray) -> np.ndarray | float:
    """`values[rows]` of a per-row array; shared values (a float, leading dimension 1) as
    they are."""
    return values if np.ndim(values) == 0 or np.shape(values)[0] == 1 else values[rows]


def _bounce_step(
    start: np.ndarray, free_z: np.ndarray, spin: np.ndarray | None, h: np.ndarray | float,
    rows: _Rows, lift: np.ndarray | None, refinements: int,
) -> tuple[np.ndarray, np.ndarray | None, tuple[np.ndarray, ...]]:
    """A step of length h (a float or (R, 1)) in which the ball reaches the table: fly to the
    contact (found by linear interpolation of z between the step's start and `free_z`, its
    end height had there been no table, then `refinements` secant steps), bounce, fly the
    rest of it. start: the step's initial position, velocity and acceleration (3, R, 3).

    Returns the end position and velocity (2, R, 3), the spin after the bounce and the
    contact: (fraction of h, position, velocity and acceleration before the bounce, and
    after it)."""
    stages = _Stages(start.shape[1])
    z0 = start[0, :, 2] - rows.table_z
    frac = z0 / (z0 - (free_z - rows.table_z))
    for _ in range(refinements):  # secant steps between the step start and the estimate
        z_f = _rk4(start, _lengths(frac[:, None] * h), rows, lift, stages)[0, :, 2] - \
            rows.table_z
        frac = np.clip(frac * z0 / np.where(z0 != z_f, z0 - z_f, 1.0), 0.0, 1.0)
    hc = frac[:, None] * h
    cpos, v_in = _rk4(start, _lengths(hc), rows, lift, stages)
    cpos[:, 2] = rows.table_z
    after = np.empty_like(start)  # the state just after the bounce: (3, R, 3)
    after[0] = cpos
    after[1], spin_out = rebound(v_in, spin, rows.bounce, rows.friction, rows.radius)
    lift_out = rows.lift(spin_out)
    _acceleration(after[1], rows, lift_out, after[2], stages.speed)
    end = _rk4(after, _lengths(h - hc), rows, lift_out, stages)
    contact = (frac, cpos, v_in, _acceleration(v_in, rows, lift), after[1], after[2])
    return end, spin_out, contact


class _Stages:
    """Scratch arrays for RK4 steps of N rows, reused step after step: on arrays this small
    numpy's cost is per call, not per element, so the loop writes into them instead of
    allocating."""

    def __init__(self, n: int) -> None:
        self.k = np.empty((3, 2, n, 3))  # stages 2-4: (stage, velocity | acceleration, N, 3)
        self.doubled = np.empty((2, 2, n, 3))  # 2 k[0], 2 k[1]
        self.total = np.empty((2, n, 3))
        self.term = np.empty((n, 3))
        self.speed = _Speed(n)


class _Speed:
    """Scratch for ‖v‖ of N velocities, with its views made once."""

    def __init__(self, n: int) -> None:
        self.squares = np.empty((n, 3))
        self.x2, self.y2, self.z2 = self.squares.T
        self.column = np.empty((n, 1))  # (N, 1)
        self.flat = self.column[:, 0]  # (N,), the same memory


def _lengths(h: np.ndarray | float) -> tuple:
    """A step length h (a float or (N, 1)) with the h / 2 and h / 6 of its RK4 step."""
    return h, 0.5 * h, h / 6


def _rk4(
    start: np.ndarray, lengths: tuple, rows: _Rows, lift: np.ndarray | None, stages: _Stages,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """One classical Runge-Kutta step of (ẋ, v̇) = (v, a(v)) from `start` (3, N, 3):
    position, velocity and acceleration; `lengths` from `_lengths`. The spin is constant in
    flight, so k_m ω (`lift`) is too. Returns the end position and velocity (2, N, 3), in
    `out` when given.

    The arithmetic, in this order, is that of x + h/6 (v1 + 2 v2 + 2 v3 + v4) and
    v + h/6 (a1 + 2 a2 + 2 a3 + a4), v_i+1 = v + c_i h a_i, on both halves of the state at
    once: the simulation's bits depend on it (see the tests)."""
    step, half, sixth = lengths
    k, term, total = stages.k, stages.term, stages.total
    vel, acc = start[1], start[2]
    for i, c in enumerate((half, half, step)):
        np.multiply(acc, c, out=term)
        np.add(vel, term, out=k[i, 0])
        acc = _acceleration(k[i, 0], rows, lift, k[i, 1], stages.speed)
    np.multiply(k[:2], 2, out=stages.doubled)
    np.add(start[1:], stages.doubled[0], out=total)  # (v1, a1) + 2 (v2, a2)
    np.add(total, stages.doubled[1], out=total)
    np.add(total, k[2], out=total)
    np.multiply(total, sixth, out=total)
    return np.add(start[:2], total, out=np.empty_like(total) if out is None else out)


def _acceleration(vel: np.ndarray, rows: _Rows, lift: np.ndarray | None,
                  out: np.ndarray | None = None, speed: _Speed | None = None) -> np.ndarray:
    """g - k_d ‖v‖ v + k_m ω × v at velocities (N, 3), in `out` (N, 3) when given (it must
    not overlap `vel`: the Magnus term reads `vel` after `out` is written).

    ‖v‖² is summed as (x² + z²) + y²: numpy's einsum("ij,ij->i") order, in which the
    simulation was first written (bit for bit, see the tests), in three calls instead of its
    slower one."""
    out = np.empty_like(vel) if out is None else out
    s = _Speed(len(vel)) if speed is None else speed
    np.multiply(vel, vel, out=s.squares)
    np.add(s.x2, s.z2, out=s.flat)
    np.add(s.flat, s.y2, out=s.flat)
    np.sqrt(s.column, out=s.column)
    np.multiply(rows.drag, s.column, out=s.column)
    np.multiply(s.column, vel, out=out)
    np.subtract(rows.g, out, out=out)
    if lift is not None:  # Magnus: k_m ω × v
        out += np.stack([lift[:, 1] * vel[:, 2] - lift[:, 2] * vel[:, 1],
                         lift[:, 2] * vel[:, 0] - lift[:, 0] * vel[:, 2],
                         lift[:, 0] * vel[:, 1] - lift[:, 1] * vel[:, 0]], axis=1)
    return out


def _quintic_basis(u: np.ndarray) -> np.ndarray:
    """Quintic Hermite weights (..., 6) at u ∈ [0, 1] of (p0, L v0, L² a0, p1, L v1, L² a1)."""
    u2 = u * u
    u3 = u2 * u
    u4, u5 = u3 * u, u3 * u2
    return np.stack([1 - 10 * u3 + 15 * u4 - 6 * u5, u - 6 * u3 + 8 * u4 - 3 * u5,
                     0.5 * (u2 - 3 * u3 + 3 * u4 - u5), 10 * u3 - 15 * u4 + 6 * u5,
                     -4 * u3 + 7 * u4 - 3 * u5, 0.5 * (u3 - 2 * u4 + u5)], axis=-1)


def _hermite_coefficients(start, end, length):
    """The quintic Hermite coefficients (..., 6, 3) between states (position, velocity,
    acceleration: each (..., 3)) `length` seconds apart ((...) broadcastable to (..., 1)):
    (p0, L v0, L² a0, p1, L v1, L² a1), for `_quintic_basis` weights. Exact for motions of
    degree ≤ 5 in time, so the strided integrator's error between its nodes is O(h⁶)."""
    (p0, v0, a0), (p1, v1, a1) = start, end
    return np.stack([p0, length * v0, length**2 * a0, p1, length * v1, length**2 * a1],
                    axis=-2)


def _hermite_grid(nodes, n_steps, stride, h):
    """Node states (nodes, position | velocity | acceleration, N, 3) every h (a float or
    (N, 1)) → (N, n_steps, 3) positions every h / stride: `_hermite_coefficients` of every
    step at once, one product per step for all rows."""
    h = np.reshape(h, (-1, 1))
    scale = np.stack([np.ones_like(h), h, h**2])  # (3, N or 1, 1): p, L v, L² a
    segments, n = len(nodes) - 1, nodes.shape[2]
    x = np.empty((segments, 6, n, 3))
    np.multiply(nodes[:-1], scale, out=x[:, :3])
    np.multiply(nodes[1:], scale, out=x[:, 3:])
    steps = _step_basis(stride) @ x.reshape(segments, 6, n * 3)  # (segments, stride, N·3)
    out = np.concatenate([steps.reshape(segments * stride, n, 3), nodes[-1:, 0]])
    return out[:n_steps].transpose(1, 0, 2)


@functools.cache
def _step_basis(stride: int) -> np.ndarray:
    """`_quintic_basis` at the grid points of a step, (stride, 6), read-only."""
    basis = _quintic_basis(np.arange(stride) / stride)
    basis.flags.writeable = False
    return basis


def _patch_contact(out, nodes, j, rows, contact, stride, h):
    """Re-interpolate the grid points of step j for `rows` (step length h: a float or
    (R, 1)), on each side of their bounce."""
    frac, cpos, v_in, a_in, v_out, a_out = contact
    i = np.arange(j * stride, min((j + 1) * stride, out.shape[1]))
    s = ((i - j * stride) / stride)[None, :]  # (1, n) position in the step
    f = frac[:, None]  # (R, 1)
    before = s < f
    # (R, n, 6): the weights at each point's place in its part of the step
    basis = _quintic_basis(np.where(before, s / np.maximum(f, 1e-12),
                                    (s - f) / np.maximum(1 - f, 1e-12)))
    first = basis @ _hermite_coefficients(nodes[j][:, rows], (cpos, v_in, a_in), f * h)
    second = basis @ _hermite_coefficients((cpos, v_out, a_out), nodes[j + 1][:, rows],
                                           (1 - f) * h)
    out[rows[:, None], i[None, :]] = np.where(before[..., None], first, second)
