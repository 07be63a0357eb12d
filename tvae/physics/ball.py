"""Ball flight physics: gravity, quadratic air drag, the Magnus force of spin, and bounces on
a horizontal table plane.

This is the one implementation of the ball model (Mülling et al. 2011, extended by spin). The
simulator (`datamodules.simulator`) generates data with it and the physics baseline predicts
with it, so on simulated data with the simulator's parameters (`fit_parameters=False`) the
baseline is the data-generating model but for spin, which it does not estimate; parameters
fitted from flights (`tvae.physics.fit`, polynomial fits under drag) are biased by a few per
cent. What a bounce does to velocity and spin is in `tvae.physics.bounce`; one bounce per
integration step is resolved, so a ball left rebounding by less than a step (coming to rest
with many bounces allowed) ends below the table.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import numbers
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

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
        if not np.isfinite(self.table_z):
            raise ValueError(f"table_z must be finite, got {self.table_z}")
        if not (np.isfinite(self.gravity) and self.gravity >= 0):
            raise ValueError(f"gravity must be a finite number >= 0 (m/s², it pulls along "
                             f"-z), got {self.gravity}")
        bounces = self.max_bounces
        if not isinstance(bounces, numbers.Real) or int(bounces) != bounces or bounces < 0:
            raise ValueError(f"max_bounces must be an integer >= 0, got {bounces}")
        if not (np.isfinite(self.radius) and self.radius > 0):
            raise ValueError(f"radius must be a finite number > 0, got {self.radius}")
        # plain numbers: hashable (the integrator caches rows per model) and printable
        object.__setattr__(self, "bounce", tuple(float(b) for b in self.bounce))
        for name in ("drag", "table_z", "gravity", "magnus", "friction", "radius"):
            object.__setattr__(self, name, float(getattr(self, name)))
        object.__setattr__(self, "max_bounces", int(bounces))

    def integrate(
        self, pos0: np.ndarray, vel0: np.ndarray, n_steps: int, dt: float, stride: int = 1,
        bounced: ArrayLike | None = None, spin: np.ndarray | None = None,
    ) -> np.ndarray:
        """Positions at times 0, dt, …, (n_steps-1)·dt from initial states.

        pos0, vel0: (..., 3) initial position (m) and velocity (m/s); any batch shape (flights,
        samples). Returns (..., n_steps, 3). The integrator takes Runge-Kutta 4 steps of
        stride·dt; in a step that crosses the plane the ball flies to the contact point,
        bounces and flies the rest of the step. With stride > 1 the positions between steps
        are quintic Hermite interpolants of the step ends' positions, velocities and
        accelerations (piecewise around a bounce): far fewer Python-level steps for ~2e-6 m of
        difference at stride 8 and ~2e-5 m at stride 14 (0.08 s) and 180 Hz. `bounced`:
        bounces that already happened before the initial states, integer counts >= 0 (or
        bools) broadcastable to the batch shape (default none).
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
    parameters all rows share (`_Field` broadcasts those it uses at every step once)."""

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

    @staticmethod
    @functools.lru_cache(maxsize=16)
    def shared(physics: BallPhysics) -> _Rows:
        """Rows that all share `physics`, made once (read-only): a predictor integrates with
        the same model call after call."""
        rows = _Rows.of([physics])
        for f in dataclasses.fields(rows):
            getattr(rows, f.name).flags.writeable = False
        return rows

    def take(self, rows: np.ndarray) -> _Rows:
        if len(self.drag) == 1:  # shared by all rows
            return self
        return _Rows(*(getattr(self, f.name)[rows] for f in dataclasses.fields(self)))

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
    n = math.prod(batch)
    spin = None
    if spin0 is not None:
        spin = np.array(np.broadcast_to(spin0, (*batch, 3)), dtype=np.float64).reshape(-1, 3)
    dt_array = np.asarray(dt, dtype=np.float64)
    if dt_array.ndim == 0:
        good_dt = 0 < float(dt_array) < math.inf
    else:
        good_dt = dt_array.shape == (n,) and bool((np.isfinite(dt_array) & (dt_array > 0)).all())
    if not good_dt:
        raise ValueError(f"dt must be finite and > 0, a number or one per flight, got {dt}")
    # step length: a float when shared, else (N, 1) per row
    h = stride * float(dt) if dt_array.ndim == 0 else stride * dt_array[:, None]
    rows = _Rows.shared(physics[0]) if len(physics) == 1 else _Rows.of(physics)
    field = _Field(rows, n, rows.lift(spin))
    n_nodes = max(-(-(n_steps - 1) // stride) + 1, 1)  # the start, even for no steps
    nodes = np.empty((n_nodes, 3, n, 3))  # (node, position | velocity | acceleration, N, 3)
    nodes[0, 0], nodes[0, 1] = pos.reshape(-1, 3), vel.reshape(-1, 3)
    bounces = _bounce_counts(bounced, batch)
    may_bounce = bounces < rows.max_bounces  # (N,) rows with a bounce left
    any_may = bool(may_bounce.any())
    lowest_table = float(rows.table_z.max())  # below it some row may have reached its table
    stages = _Stages(n).set_length(h)
    contacts = []  # (node, rows, contact fraction, contact position, v and a before, after)
    for j in range(n_nodes):
        node = nodes[j]
        field(node[1], node[2])
        if j == n_nodes - 1:
            break
        new = _rk4(node, field, stages, out=nodes[j + 1, :2])
        if any_may and new[0, :, 2].min() < lowest_table:
            hit = (new[0, :, 2] < rows.table_z) & (new[1, :, 2] < 0) & may_bounce
            if hit.any():
                idx = np.flatnonzero(hit)
                new[:, idx], spin_out, contact = _bounce_step(
                    node[:, idx], new[:, idx], None if spin is None else spin[idx],
                    _take(h, idx), rows.take(idx), stride > 1)
                if spin_out is not None:
                    spin = np.zeros((n, 3)) if spin is None else spin
                    spin[idx] = spin_out
                    field = _Field(rows, n, rows.lift(spin))
                bounces[idx] += 1
                may_bounce = bounces < rows.max_bounces
                any_may = bool(may_bounce.any())
                contacts.append((j, idx, *contact))
    if stride == 1:
        # a copy: a view would keep every node's velocity and acceleration alive with it
        out = np.ascontiguousarray(nodes[:n_steps, 0].transpose(1, 0, 2))
    else:
        out = _hermite_grid(nodes, n_steps, stride, h)
        for j, idx, *contact in contacts:
            _patch_contact(out, nodes, j, idx, contact, stride, _take(h, idx))
    return out.reshape(*batch, n_steps, 3)


def _bounce_counts(bounced: ArrayLike | None, batch: tuple[int, ...]) -> np.ndarray:
    """`bounced` (broadcastable to the batch shape; None: none) → (N,) int64, checked."""
    counts = np.zeros(batch, dtype=np.int64)
    if bounced is None:
        return counts.reshape(-1)
    bounced = np.asarray(bounced)
    fits = bounced.dtype.kind in "biu"
    if fits:
        try:  # broadcastable to the batch shape itself (assignment alone would broadcast more)
            fits = np.broadcast_shapes(bounced.shape, batch) == batch
        except ValueError:
            fits = False
    if fits:
        counts[...] = bounced
    if not fits or (counts < 0).any():  # negative, or a uint64 past int64 wrapped around
        raise ValueError(f"bounced must be counts >= 0 (integers) broadcastable to the batch "
                         f"shape {batch}, got {bounced.dtype} of shape {bounced.shape}")
    return counts.reshape(-1)


def _take(values: np.ndarray | float, rows: np.ndarray) -> np.ndarray | float:
    """`values[rows]` of a per-row array; shared values (a float, leading dimension 1) as
    they are."""
    return values if np.ndim(values) == 0 or np.shape(values)[0] == 1 else values[rows]


def _bounce_step(
    start: np.ndarray, free: np.ndarray, spin: np.ndarray | None, h: np.ndarray | float,
    rows: _Rows, strided: bool,
) -> tuple[np.ndarray, np.ndarray | None, tuple[np.ndarray, ...]]:
    """A step of length h (a float or (R, 1)) in which the ball reaches the table: fly to the
    contact, bounce, fly the rest of it. start: the step's initial position, velocity and
    acceleration (3, R, 3); free: its end position and velocity had there been no table
    (2, R, 3). The contact's place in the step is the root of the free flight's height: found
    by two secant steps step by step (the simulation's bits since it was first written), and
    for a strided step on its quintic Hermite interpolant (`_hermite_root`), then on the
    flight's Taylor expansion about that root, where each secant step would cost an RK4 step.

    Returns the end position and velocity (2, R, 3), the spin after the bounce and the
    contact: (fraction of h, position, velocity and acceleration before the bounce, and
    after it)."""
    n = start.shape[1]
    field, stages = _Field(rows, n, rows.lift(spin)), _Stages(n)
    z0, z1 = start[0, :, 2] - rows.table_z, free[0, :, 2] - rows.table_z
    if strided:
        frac = _hermite_root(z0, z1, start, free[1], field(free[1]), np.reshape(h, -1))
    else:
        frac = z0 / (z0 - z1)
        for _ in range(2):  # secant steps between the step start and the estimate
            stages.set_length(frac[:, None] * h)
            z_f = _rk4(start, field, stages)[0, :, 2] - rows.table_z
            frac = np.minimum(np.maximum(frac * z0 / np.where(z0 != z_f, z0 - z_f, 1.0), 0.0),
                              1.0)
    hc = frac[:, None] * h
    cpos, v_in = _rk4(start, field, stages.set_length(hc))
    a_in = field(v_in)
    if strided:  # the interpolant's root is up to ~1e-4 s off the flight's: move to the root
        # of the flight's quadratic Taylor expansion about it (two fixed-point steps, ~1e-13 s
        # off for such a shift) and the contact state along that expansion
        fall = np.where(v_in[:, 2] < 0, v_in[:, 2], -np.inf)  # no move where not falling
        drop = rows.table_z - cpos[:, 2]  # (R,) height to the table
        shift = drop / fall
        shift = (drop - 0.5 * a_in[:, 2] * shift * shift) / fall
        moved = np.minimum(np.maximum(frac + shift / np.reshape(h, -1), 0.0), 1.0)
        shift = (moved - frac)[:, None] * h  # (R, 1)
        cpos += (v_in + 0.5 * shift * a_in) * shift
        v_in += a_in * shift
        a_in = field(v_in)
        frac, hc = moved, hc + shift
    cpos[:, 2] = rows.table_z
    after = np.empty_like(start)  # the state just after the bounce: (3, R, 3)
    after[0] = cpos
    after[1], spin_out = rebound(v_in, spin, rows.bounce, rows.friction, rows.radius)
    field_out = field if spin_out is None else _Field(rows, n, rows.lift(spin_out))
    field_out(after[1], after[2])
    end = _rk4(after, field_out, stages.set_length(h - hc))
    contact = (frac, cpos, v_in, a_in, after[1], after[2])
    return end, spin_out, contact


def _hermite_root(z0: np.ndarray, z1: np.ndarray, start: np.ndarray, v1: np.ndarray,
                  a1: np.ndarray, length: np.ndarray) -> np.ndarray:
    """Where in [0, 1] a step's quintic Hermite interpolant of the height comes down to the
    table, about: heights z0 and z1 (R,) above it at the step's start and end (z1 < 0: the
    flight through the table, falling there), start (3, R, 3) the position, velocity and
    acceleration at the start, v1 and a1 (R, 3) the velocity and acceleration at the end,
    length (R,) the step's seconds. Newton steps from the chord's root, or from the step's
    end where the height rises at the chord's root (a ball still climbing there comes down
    later in the step): typically within ~1e-6 of the step (~1e-3 on the worst hops seen),
    the rest is left to `_bounce_step`'s step on the flight itself."""
    scales = _end_scales(length)  # (3, R): 1, L, L²
    e = np.empty((6, len(z0)))  # the weighed end values, as `_quintic_basis` orders them
    e[0], e[3] = z0, z1
    np.multiply(start[1:, :, 2], scales[1:], e[1:3])
    np.multiply(v1[:, 2], length, e[4])
    np.multiply(a1[:, 2], scales[2], e[5])
    c = _QUINTIC @ e  # (6, R): z(u) = Σ c[k] u^k
    slopes = c[1:] * _DEGREES  # (5, R): dz/du = Σ slopes[k] u^k
    u = np.minimum(np.maximum(z0 / (z0 - z1), 0.0), 1.0)
    powers = np.empty((6, len(z0)))  # 1, u, …, u⁵
    powers[0] = 1.0
    for _ in range(2):
        powers[1] = u
        np.multiply(u, u, powers[2])
        np.multiply(powers[2], u, powers[3])
        np.multiply(powers[2], powers[2], powers[4])
        np.multiply(powers[4], u, powers[5])
        z = (c * powers).sum(0)
        dz = (slopes * powers[:5]).sum(0)
        u = np.minimum(np.maximum(np.where(dz < 0, u - z / np.where(dz < 0, dz, -1.0), 1.0),
                                  0.0), 1.0)
    return u


class _Field:
    """The acceleration g - k_d ‖v‖ v + k_m ω × v of N rows (`lift`: k_m ω per row, None
    when nothing spins), with its scratch arrays. On arrays this small numpy's cost is per
    call, and a call that broadcasts costs about twice one on operands of one shape, so the
    parameters are broadcast to full arrays once."""

    def __init__(self, rows: _Rows, n: int, lift: np.ndarray | None) -> None:
        self.lift = lift
        self.drag, self.g = np.empty((n, 1)), np.empty((n, 3))
        self.drag[...], self.g[...] = rows.drag, rows.g
        self.squares = np.empty((n, 3))
        self.x2, self.y2, self.z2 = self.squares.T
        self.speed = np.empty((n, 1))  # (N, 1)
        self.speed_flat = self.speed[:, 0]  # (N,), the same memory

    def __call__(self, vel: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """At velocities (N, 3), in `out` (N, 3) when given (it must not overlap `vel`: the
        Magnus term reads `vel` after `out` is written).

        ‖v‖² is summed as (x² + z²) + y²: numpy's einsum("ij,ij->i") order, in which the
        simulation was first written (bit for bit, see the tests), in three calls instead of
        its slower one."""
        out = np.empty_like(vel) if out is None else out
        speed, flat = self.speed, self.speed_flat
        np.multiply(vel, vel, self.squares)
        np.add(self.x2, self.z2, flat)
        np.add(flat, self.y2, flat)
        np.sqrt(speed, speed)
        np.multiply(self.drag, speed, speed)
        np.multiply(speed, vel, out)
        np.subtract(self.g, out, out)
        lift = self.lift
        if lift is not None:  # Magnus: k_m ω × v
            out += np.stack([lift[:, 1] * vel[:, 2] - lift[:, 2] * vel[:, 1],
                             lift[:, 2] * vel[:, 0] - lift[:, 0] * vel[:, 2],
                             lift[:, 0] * vel[:, 1] - lift[:, 1] * vel[:, 0]], axis=1)
        return out


class _Stages:
    """Scratch arrays for RK4 steps of N rows, reused step after step, and the step's
    lengths h, h / 2 and h / 6 as full arrays (see `_Field` for why), with their views made
    once."""

    def __init__(self, n: int) -> None:
        self.k = np.empty((3, 2, n, 3))  # stages 2-4: (stage, velocity | acceleration, N, 3)
        self.k_first, self.k_last = self.k[:2], self.k[2]
        self.doubled = np.empty((2, 2, n, 3))  # 2 k[0], 2 k[1]
        self.total = np.empty((2, n, 3))
        self.term = np.empty((n, 3))
        self.step, self.half = np.empty((n, 3)), np.empty((n, 3))
        self.sixth = np.empty((2, n, 3))
        # per stage: the length to its point, where its velocity and acceleration go
        self.plan = tuple((length, self.k[i, 0], self.k[i, 1])
                          for i, length in enumerate((self.half, self.half, self.step)))

    def set_length(self, h: np.ndarray | float) -> _Stages:
        """The step length: a float, or (N, 1) per row."""
        self.step[...] = h
        np.multiply(self.step, 0.5, self.half)
        np.divide(self.step, 6, self.sixth[0])
        self.sixth[1] = self.sixth[0]
        return self


def _rk4(start: np.ndarray, field: _Field, stages: _Stages,
         out: np.ndarray | None = None) -> np.ndarray:
    """One classical Runge-Kutta step of (ẋ, v̇) = (v, a(v)) from `start` (3, N, 3):
    position, velocity and acceleration; the step's length is the one set on `stages`. The
    spin is constant in flight, so `field` is too. Returns the end position and velocity
    (2, N, 3), in `out` when given.

    The arithmetic, in this order, is that of x + h/6 (v1 + 2 v2 + 2 v3 + v4) and
    v + h/6 (a1 + 2 a2 + 2 a3 + a4), v_i+1 = v + c_i h a_i, on both halves of the state at
    once: the simulation's bits depend on it (see the tests)."""
    vel, acc, term = start[1], start[2], stages.term
    for length, k_vel, k_acc in stages.plan:
        np.multiply(acc, length, term)
        np.add(vel, term, k_vel)
        acc = field(k_vel, k_acc)
    doubled, total = stages.doubled, stages.total
    np.add(stages.k_first, stages.k_first, doubled)  # 2 (v2, a2), 2 (v3, a3), exactly
    np.add(start[1:], doubled[0], total)  # (v1, a1) + 2 (v2, a2)
    np.add(total, doubled[1], total)
    np.add(total, stages.k_last, total)
    np.multiply(total, stages.sixth, total)
    return np.add(start[:2], total, np.empty_like(total) if out is None else out)


def _quintic_basis(u: np.ndarray) -> np.ndarray:
    """Quintic Hermite weights (..., 6) at u ∈ [0, 1] of (p0, L v0, L² a0, p1, L v1, L² a1):
    the states at the ends of an interval of L seconds (position, velocity, acceleration),
    scaled by `_end_scales`. Exact for motions of degree ≤ 5 in time, so the strided
    integrator's error between its nodes is O(h⁶). Computed as the powers of u times the
    weights' coefficients (`_QUINTIC`): one product instead of their two dozen terms."""
    x = np.empty((*u.shape, 6))  # 1, u, …, u⁵
    x[..., 0], x[..., 1] = 1.0, u
    np.multiply(u, u, x[..., 2])
    np.multiply(x[..., 2], u, x[..., 3])
    np.multiply(x[..., 2], x[..., 2], x[..., 4])
    np.multiply(x[..., 4], u, x[..., 5])
    return (x.reshape(-1, 6) @ _QUINTIC).reshape(x.shape)


# the quintic Hermite weights' coefficients: row k holds u^k's in the six weights
_QUINTIC = np.array([[1.0, 0.0, 0.0, 0.0, 0.0, 0.0],
                     [0.0, 1.0, 0.0, 0.0, 0.0, 0.0],
                     [0.0, 0.0, 0.5, 0.0, 0.0, 0.0],
                     [-10.0, -6.0, -1.5, 10.0, -4.0, 0.5],
                     [15.0, 8.0, 1.5, -15.0, 7.0, -1.0],
                     [-6.0, -3.0, -0.5, 6.0, -3.0, 0.5]])
_QUINTIC.flags.writeable = False
_DEGREES = np.arange(1.0, 6.0)[:, None]  # (5, 1): d(u^k)/du = k u^(k-1)


def _end_scales(length: np.ndarray) -> np.ndarray:
    """(3, ...): 1, L and L² of interval lengths L (...): a state's (position, velocity,
    acceleration) times them is what `_quintic_basis` weighs."""
    scales = np.empty((3, *length.shape))
    scales[0], scales[1] = 1.0, length
    np.multiply(length, length, scales[2])
    return scales


def _hermite_grid(nodes, n_steps, stride, h):
    """Node states (nodes, position | velocity | acceleration, N, 3) every h (a float or
    (N, 1)) → (N, n_steps, 3) positions every h / stride: the quintic Hermite interpolant of
    every step at once, one product per step for all rows."""
    scale = _end_scales(np.reshape(h, (-1, 1)))  # (3, N or 1, 1)
    segments, n = len(nodes) - 1, nodes.shape[2]
    x = np.empty((segments, 6, n, 3))
    np.multiply(nodes[:-1], scale, out=x[:, :3])
    np.multiply(nodes[1:], scale, out=x[:, 3:])
    out = np.empty((segments * stride + 1, n, 3))
    # (stride, 6) @ (segments, 6, N·3) → (segments, stride, N·3), then the last node
    np.matmul(_step_basis(stride), x.reshape(segments, 6, n * 3),
              out=out[:-1].reshape(segments, stride, n * 3))
    out[-1] = nodes[-1, 0]
    return out[:n_steps].transpose(1, 0, 2)


@functools.cache
def _step_points(stride: int) -> np.ndarray:
    """The grid points' places in a step, (stride,) in [0, 1), read-only."""
    points = np.arange(stride) / stride
    points.flags.writeable = False
    return points


@functools.cache
def _step_basis(stride: int) -> np.ndarray:
    """`_quintic_basis` at the grid points of a step, (stride, 6), read-only."""
    basis = _quintic_basis(_step_points(stride))
    basis.flags.writeable = False
    return basis


def _patch_contact(out, nodes, j, rows, contact, stride, h):
    """Re-interpolate the grid points of step j for `rows` (step length h: a float or
    (R, 1)), on each side of their bounce."""
    frac, cpos, v_in, a_in, v_out, a_out = contact
    first, stop = j * stride, min((j + 1) * stride, out.shape[1])
    s = _step_points(stride)[: stop - first]  # (n,) position in the step
    f = frac[:, None]  # (R, 1)
    before = s < f  # (R, n)
    # the weights at each point's place in its part of the step: (R, n, 6)
    basis = _quintic_basis(np.where(before, s / np.maximum(f, 1e-12),
                                    (s - f) / np.maximum(1 - f, 1e-12)))
    # the states at the ends of both parts, as the nodes hold them: (part, start | end,
    # p | v | a, R, 3); their coefficients in the order `_quintic_basis` weighs them
    r = len(rows)
    ends = np.empty((2, 2, 3, r, 3))
    ends[0, 0], ends[1, 1] = nodes[j][:, rows], nodes[j + 1][:, rows]
    ends[0, 1, 0], ends[0, 1, 1], ends[0, 1, 2] = cpos, v_in, a_in
    ends[1, 0, 0], ends[1, 0, 1], ends[1, 0, 2] = cpos, v_out, a_out
    length = np.empty((2, r, 1))  # (part, R, 1)
    np.multiply(f, h, length[0])
    np.multiply(1 - f, h, length[1])
    scale = _end_scales(length).transpose(1, 0, 2, 3)[:, None]  # (part, 1, 3, R, 1)
    coef = np.empty((2, r, 6, 3))  # (part, R, 6, 3)
    np.multiply(ends, scale, out=coef.reshape(2, r, 2, 3, 3).transpose(0, 2, 3, 1, 4))
    points = basis @ coef  # (R, n, 6) @ (part, R, 6, 3) → (part, R, n, 3)
    out[rows, first:stop] = np.where(before[..., None], points[0], points[1])
