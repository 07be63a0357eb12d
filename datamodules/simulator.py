"""Simulated table tennis ball flights: the paper's simulation (Sec. V-A) by default, with
spin and domain randomisation on request.

Launch states are drawn from Gaussians, integrated with `tvae.physics` for all flights at
once, sampled at a fixed rate and observed with Gaussian position noise. For domain
randomisation every parameter (the ball model's drag, Magnus coefficient, bounce factors,
friction and table height; spin, the launch Gaussians' means and spreads, sample rate,
duration, noise, dropped frames) is a fixed value or a `Uniform` range drawn per flight: in a
config `[low, high]`, or `[[low_x, low_y, low_z], [high_x, high_y, high_z]]` for a per-axis
one. A fraction of the flights can be turned around to fly the other way.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from datamodules.flights import Flight
from tvae.physics.ball import BallPhysics, integrate_flights


@dataclass(frozen=True)
class Uniform:
    """A parameter drawn per flight uniformly in [low, high] (per axis for a vector one)."""

    low: float | tuple[float, ...]
    high: float | tuple[float, ...]

    def __post_init__(self) -> None:
        low, high = np.asarray(self.low, dtype=np.float64), np.asarray(self.high, dtype=np.float64)
        if low.shape != high.shape or not (np.isfinite(low).all() and np.isfinite(high).all()):
            raise ValueError(f"a range needs finite low and high of one shape, got {self}")
        if (low > high).any():
            raise ValueError(f"a range needs low <= high, got {self}")

    def draw(self, rng: np.random.Generator, n: int) -> np.ndarray:
        low = np.asarray(self.low, dtype=np.float64)
        return rng.uniform(low, np.asarray(self.high, dtype=np.float64), size=(n, *low.shape))


Param = float | tuple[float, ...] | Uniform


@dataclass(frozen=True)
class BallSimulator:
    """Defaults are the paper's: drag 0.15, bounce 0.9, one bounce, table at z = 0, 180 Hz,
    1 cm noise, x0 ~ N((0, 0, 0.3), diag(0.5, 1, 0.01)²), v0 ~ N((-1.4, 4.5, 2.3), I), no
    spin, no dropped frames.

    physics: a BallPhysics, or a mapping of (some of) its fields, each fixed or a range; once
        built, the mapping of every field to its fixed value or `Uniform`.
    pos_mean, pos_std, vel_mean, vel_std: the launch Gaussians (world frame); a range draws
        each flight's mean (with std 0: launches uniform in a box) or spread.
    spin: angular velocity (rad/s) about the flight's own axes (top, side, drill) — topspin
        about ẑ × d (d the horizontal launch direction; > 0 dips), sidespin about ẑ (> 0
        curves left), drill about d — so spin means the same in both directions.
    drop_rate: fraction of frames missing at random (the first frame is always kept, so each
        flight starts at its launch).
    reverse_fraction: flights turned by 180° about the vertical line through `reverse_about`
        (x, y): launched from the other end, flying the other way.
    Launch positions are world coordinates: drawing the table height moves only the table.
    """

    physics: BallPhysics | Mapping[str, Any] = BallPhysics()
    rate_hz: Param = 180.0
    duration: Param = 1.2
    noise_std: Param = 0.01
    drop_rate: Param = 0.0
    pos_mean: Param = (0.0, 0.0, 0.3)
    pos_std: Param = (0.5, 1.0, 0.01)
    vel_mean: Param = (-1.4, 4.5, 2.3)
    vel_std: Param = (1.0, 1.0, 1.0)
    spin: Param = (0.0, 0.0, 0.0)
    reverse_fraction: float = 0.0
    reverse_about: Sequence[float] = (0.0, 0.0)
    _fixed_physics: BallPhysics | None = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        physics = self.physics
        if isinstance(physics, BallPhysics):
            physics = dataclasses.asdict(physics)
        names = [f.name for f in dataclasses.fields(BallPhysics)]
        unknown = sorted(set(physics) - set(names))
        if unknown:
            raise ValueError(f"physics has no parameter(s) {unknown}; known: {names}")
        defaults = dataclasses.asdict(BallPhysics())
        values = {name: physics.get(name, defaults[name]) for name in names}
        for name in names:
            if name != "max_bounces":  # an integer: fixed (BallPhysics checks it)
                shape = (3,) if name == "bounce" else ()
                values[name] = _param(f"physics.{name}", values[name], shape)
        for bound in ("low", "high"):  # BallPhysics checks every parameter at both ends
            BallPhysics(**{k: getattr(v, bound) if isinstance(v, Uniform) else v
                           for k, v in values.items()})
        object.__setattr__(self, "physics", values)
        fixed = not any(isinstance(v, Uniform) for v in values.values())
        object.__setattr__(self, "_fixed_physics", BallPhysics(**values) if fixed else None)
        for name, low, high, shape in (
            ("rate_hz", 0.0, np.inf, ()), ("duration", 0.0, np.inf, ()),
            ("noise_std", 0.0, np.inf, ()), ("drop_rate", 0.0, 1.0, ()),
            ("spin", -np.inf, np.inf, (3,)), ("pos_mean", -np.inf, np.inf, (3,)),
            ("pos_std", 0.0, np.inf, (3,)), ("vel_mean", -np.inf, np.inf, (3,)),
            ("vel_std", 0.0, np.inf, (3,)),
        ):
            value = _param(name, getattr(self, name), shape)
            _check_range(name, value, low, high, open_low=name in ("rate_hz", "duration"),
                         open_high=name == "drop_rate")
            object.__setattr__(self, name, value)
        if round(_lower(self.duration) * _lower(self.rate_hz)) < 2:  # the shortest flight
            raise ValueError(f"duration × rate_hz must give a flight at least 2 frames, got "
                             f"duration {self.duration} s at rate_hz {self.rate_hz}")
        about = np.asarray(self.reverse_about, dtype=np.float64)
        if about.shape != (2,) or not np.isfinite(about).all():
            raise ValueError(f"reverse_about must be 2 finite numbers (x, y), got "
                             f"{self.reverse_about}")
        object.__setattr__(self, "reverse_about", _item(about))
        if not 0.0 <= self.reverse_fraction <= 1.0:
            raise ValueError(f"reverse_fraction must be in [0, 1], got {self.reverse_fraction}")

    @property
    def n_steps(self) -> int:
        """Frames per flight, one every 1 / rate_hz for `duration` seconds (before dropped
        frames; the most a flight can have when rate or duration is drawn per flight)."""
        return int(round(_upper(self.duration) * _upper(self.rate_hz)))

    def draw_parameters(self, n_flights: int, seed: int) -> FlightParameters:
        """What `simulate(n_flights, seed)` draws for each flight besides its launch state."""
        rng = np.random.default_rng(_streams(seed)[0])
        if self._fixed_physics is not None:
            physics = (self._fixed_physics,)
        else:
            drawn = {name: value.draw(rng, n_flights) for name, value in self.physics.items()
                     if isinstance(value, Uniform)}
            physics = tuple(BallPhysics(**{**self.physics, **{k: _item(v[i])
                                                            for k, v in drawn.items()}})
                            for i in range(n_flights))
        return FlightParameters(
            physics=physics,
            rate_hz=_draw(self.rate_hz, rng, n_flights),
            duration=_draw(self.duration, rng, n_flights),
            spin=_draw(self.spin, rng, n_flights),
            turned=(rng.random(n_flights) < self.reverse_fraction if self.reverse_fraction > 0
                    else np.zeros(n_flights, dtype=bool)),
            noise_std=_draw(self.noise_std, rng, n_flights),
            drop_rate=_draw(self.drop_rate, rng, n_flights),
            pos_mean=_draw(self.pos_mean, rng, n_flights),
            pos_std=_draw(self.pos_std, rng, n_flights),
            vel_mean=_draw(self.vel_mean, rng, n_flights),
            vel_std=_draw(self.vel_std, rng, n_flights),
        )

    def simulate(self, n_flights: int, seed: int) -> list[Flight]:
        """`n_flights` noisy flights; the same seed gives the same flights.

        Launch states and noise come from one random stream, the drawn parameters and dropped
        frames from others: drawing a parameter from a range leaves the launch states and noise
        of the same seed as they were.
        """
        if n_flights < 0:
            raise ValueError(f"n_flights must be >= 0, got {n_flights}")
        drawn = self.draw_parameters(n_flights, seed)
        rng = np.random.default_rng(seed)
        pos0 = rng.normal(drawn.pos_mean, drawn.pos_std, size=(n_flights, 3))
        vel0 = rng.normal(drawn.vel_mean, drawn.vel_std, size=(n_flights, 3))
        turned = drawn.turned
        pos0[turned, :2] = 2 * np.asarray(self.reverse_about) - pos0[turned, :2]
        vel0[turned, :2] *= -1
        spin = _world_spin(np.broadcast_to(drawn.spin, (n_flights, 3)), vel0)
        dt = 1.0 / drawn.rate_hz
        clean = integrate_flights(drawn.physics, pos0, vel0, self.n_steps, dt, spin)
        scale = np.reshape(drawn.noise_std, (-1, 1, 1))
        noisy = clean + rng.normal(0.0, scale, size=clean.shape)
        drops = np.random.default_rng(_streams(seed)[1])
        lengths = np.round(drawn.duration * drawn.rate_hz).astype(np.int64)
        per_flight = (np.broadcast_to(v, (n_flights,)) for v in (lengths, dt, drawn.drop_rate))
        flights = []
        for positions, length, step, drop in zip(noisy, *per_flight, strict=True):
            keep = np.ones(length, dtype=bool)
            if drop > 0:
                keep[1:] = drops.random(length - 1) >= drop
            flights.append(Flight((np.arange(length) * step)[keep], positions[:length][keep]))
        return flights


@dataclass(frozen=True)
class FlightParameters:
    """What the simulator drew for N flights besides their launch states: each array has
    shape () where the parameter is fixed, (N, ...) where it is drawn per flight."""

    physics: tuple[BallPhysics, ...]  # one for all flights, or one per flight
    rate_hz: np.ndarray
    duration: np.ndarray
    spin: np.ndarray  # rad/s about (top, side, drill)
    turned: np.ndarray  # (N,) bool: turned by 180° to fly the other way
    noise_std: np.ndarray
    drop_rate: np.ndarray
    pos_mean: np.ndarray  # the launch Gaussians: a range puts each flight's mean or spread
    pos_std: np.ndarray
    vel_mean: np.ndarray
    vel_std: np.ndarray


def _streams(seed: int) -> list[np.random.SeedSequence]:
    """Seeds of the drawn parameters and of the dropped frames, independent of the launch
    states' default_rng(seed)."""
    return np.random.SeedSequence(seed).spawn(2)


def _param(name: str, value: Any, shape: tuple[int, ...]) -> Param:
    """A config value of `shape` as fixed (a float or tuple), or a `Uniform` from
    [low, high] (each of `shape`)."""
    if isinstance(value, Uniform):
        ends = [value.low, value.high]
    else:
        try:
            array = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            array = None
        if array is not None and array.shape == shape:
            return _item(array)
        ends = list(array) if array is not None and array.shape == (2, *shape) else None
    if ends is None or any(np.shape(e) != shape for e in ends):
        what = "a number" if not shape else f"{shape[0]} numbers"
        raise ValueError(f"{name} must be {what}, or a range [low, high] of such, got {value}")
    return Uniform(*(_item(np.asarray(e, dtype=np.float64)) for e in ends))


def _check_range(name: str, value: Param, low: float, high: float, open_low: bool,
                 open_high: bool) -> None:
    """ValueError unless `value` (both ends of a range) is finite and in its interval."""
    for end in (value.low, value.high) if isinstance(value, Uniform) else (value,):
        array = np.asarray(end, dtype=np.float64)
        below = array <= low if open_low else array < low
        above = array >= high if open_high else array > high
        if not np.isfinite(array).all() or below.any() or above.any():
            interval = f"{'(' if open_low else '['}{low}, {high}{')' if open_high else ']'}"
            raise ValueError(f"{name} must be in {interval} (both ends of a range), got {value}")


def _draw(value: Param, rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, ...) values drawn per flight from a range; a fixed value as it is (no draw)."""
    return value.draw(rng, n) if isinstance(value, Uniform) else np.asarray(value, np.float64)


def _lower(value: Param) -> float:
    return float(value.low) if isinstance(value, Uniform) else float(value)


def _upper(value: Param) -> float:
    return float(value.high) if isinstance(value, Uniform) else float(value)


def _item(value: np.ndarray) -> float | tuple[float, ...]:
    return float(value) if value.ndim == 0 else tuple(float(v) for v in value)


def _world_spin(local: np.ndarray, vel0: np.ndarray) -> np.ndarray | None:
    """(top, side, drill) spin (N, 3) about each flight's own axes → world-frame ω (N, 3);
    None when nothing spins. A launch with no horizontal velocity takes d = x̂."""
    if not local.any():
        return None
    horizontal = np.linalg.norm(vel0[:, :2], axis=1, keepdims=True)
    d = np.where(horizontal > 0, vel0[:, :2] / np.where(horizontal > 0, horizontal, 1.0),
                 [1.0, 0.0])
    top, side, drill = local[:, :1], local[:, 1:2], local[:, 2:]
    spin = np.zeros_like(local)
    spin[:, :2] = top * np.stack([-d[:, 1], d[:, 0]], axis=1) + drill * d  # ẑ × d, d
    spin[:, 2:] = side
    return spin
