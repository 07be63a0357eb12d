"""What every forecaster is: a frozen config it is built from, and one sampling protocol.

A forecaster (the TVAE, the LSTM baseline, the physics baseline) is an `nn.Module` built from
its config dataclass alone. The config is stored in checkpoints as a plain dict, so the
network, the LightningModule that trains it and the predictor all rebuild it without Hydra.

    forecaster = build_forecaster("tvae", config_dict)
    samples = forecaster.sample(values, mask, n_samples, generator)   # (S, B, T, D)
"""

from __future__ import annotations

import dataclasses
import importlib
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, Protocol, get_args, get_origin, get_type_hints

import numpy as np
import torch

from tvae.streams import Seeded

# kind → (module, class); imported on first use so that loading one kind needs only its code
KINDS: dict[str, tuple[str, str]] = {
    "tvae": ("tvae.nets.tvae", "TrajectoryVAE"),
    "lstm": ("tvae.nets.lstm", "RecurrentForecaster"),
    "physics": ("tvae.physics.forecaster", "PhysicsForecaster"),
}


@dataclass(frozen=True)
class DataSpec:
    """What a forecaster must know about its data: the grid and the standardisation."""

    n_steps: int
    dim: int
    dt: float
    loc: tuple[float, ...]
    scale: tuple[float, ...]

    def as_dict(self) -> dict[str, Any]:
        return _primitive(dataclasses.asdict(self))

    def check_model_grid(self, n_steps: int, dt: float, dim: int) -> None:
        """ValueError unless a model's grid (n_steps of dt, D = dim) is this data's: a model
        scored or fitted on another grid reads every time at the wrong step."""
        if (self.n_steps, self.dim) != (n_steps, dim) or \
                not math.isclose(self.dt, dt, rel_tol=1e-6):
            raise ValueError(f"the data ({self.n_steps} steps of {self.dt:.4g} s, D = "
                             f"{self.dim}) is not the model's ({n_steps} steps of {dt:.4g} s, "
                             f"D = {dim}): give the data it was trained on (data=real, "
                             "data.horizon, data.rate_hz)")


class RecordedFlight(Protocol):
    times: np.ndarray  # (N,) seconds, non-decreasing
    positions: np.ndarray  # (N, D) metres, NaN rows = missing


class FlightData(Protocol):
    """What training and evaluation take from a data module (`datamodules.FlightDataModule`
    is the implementation): the grid and scaling, the flights of each split, their ids."""

    name: str
    train_flights: Sequence[RecordedFlight]
    val_flights: Sequence[RecordedFlight]
    test_flights: Sequence[RecordedFlight]

    @property
    def spec(self) -> DataSpec: ...

    def split(self) -> dict[str, Any] | None:
        """Flight ids per split, for data whose flights have ids (saved with the run)."""
        ...

    def load_summary(self) -> dict[str, Any] | None:
        """What loading read, repaired and dropped (recorded data), else None."""
        ...


def flight_arrays(data: FlightData, split: str) -> list[tuple[np.ndarray, np.ndarray]]:
    """(times, positions) of each flight of a split ("train", "val", "test"): what the
    physics fit, the calibration, the anchor and the scoring take."""
    return [(f.times, f.positions) for f in getattr(data, f"{split}_flights")]


@dataclass(frozen=True)
class ForecasterConfig:
    """Base of the forecaster configs: the data description, then each kind's own fields.

    Every field is checked against its annotation when the config is made (ints stay ints,
    lists become tuples), so a hand-edited checkpoint or a bad override names its bad key.
    """

    n_steps: int
    dim: int
    dt: float
    loc: tuple[float, ...]
    scale: tuple[float, ...]

    def __post_init__(self) -> None:
        for name, hint in get_type_hints(type(self)).items():
            if name in {f.name for f in dataclasses.fields(self)}:
                object.__setattr__(self, name, _coerce(name, getattr(self, name), hint))
        if self.n_steps < 2 or self.dim < 1 or not self.dt > 0:
            raise ValueError(f"need n_steps >= 2, dim >= 1 and dt > 0, got {self.n_steps}, "
                             f"{self.dim}, {self.dt}")
        if len(self.loc) != self.dim or len(self.scale) != self.dim:
            raise ValueError(f"loc and scale need dim = {self.dim} entries, got {self.loc} and "
                             f"{self.scale}")
        if not all(s > 0 for s in self.scale):
            raise ValueError(f"scale must be > 0 on every axis, got {self.scale}")
        self.validate()

    def validate(self) -> None:
        """Checks of a kind's own fields (ValueError naming the field)."""

    @property
    def variant(self) -> str | None:
        """A named variant of the kind (run names, tags: "tvae_ci", "physics_paper")."""
        return None

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> ForecasterConfig:
        """The config from a plain dict (a checkpoint's or a Hydra config's); unknown or
        missing keys are an error that lists them."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - names)
        if unknown:
            raise ValueError(f"{cls.__name__} has no field(s) {unknown}; known: {sorted(names)}")
        required = {f.name for f in dataclasses.fields(cls)
                    if f.default is dataclasses.MISSING
                    and f.default_factory is dataclasses.MISSING}
        missing = sorted(required - set(values))
        if missing:
            raise ValueError(f"{cls.__name__} needs field(s) {missing}")
        return cls(**values)

    def to_dict(self) -> dict[str, Any]:
        """Primitives only (tuples as lists): what checkpoints store."""
        return _primitive(dataclasses.asdict(self))

    def data_spec(self) -> DataSpec:
        return DataSpec(self.n_steps, self.dim, self.dt, self.loc, self.scale)


class TooFewObservationsError(ValueError):
    """A query with fewer given observations than the model predicts from
    (`Forecaster.min_observations`): the query's limit, not a fault of the model or data."""


class Forecaster(Protocol):
    """The protocol every forecaster module follows (TVAE, LSTM, physics)."""

    Config: ClassVar[type[ForecasterConfig]]
    config: ForecasterConfig
    min_observations: int  # fewest given observations it can predict from

    def sample(self, values: torch.Tensor, mask: torch.Tensor, n_samples: int,
               generator: Seeded | None = None,
               n_steps: int | None = None) -> torch.Tensor:
        """Trajectories given the past on the grid: (B, T, D) metres + (B, T) mask →
        (S, B, T, D) metres, or only their first `n_steps` ≤ T steps (S, B, n_steps, D), equal to
        those of the whole grid: recursive models stop there. With one `generator`, every
        trajectory of the batch gets the same random draws (common random numbers); with one
        generator per trajectory (a sequence), each its own, those its generator gives a
        batch of one. Seeded, a trajectory's samples depend on its generator's state and that
        trajectory only, not on the rest of the batch (`tvae.streams.batch_normal`)."""
        ...

    def loss_terms(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """The training loss ("loss") and its terms on a batch of windows."""
        ...

    @property
    def noise_var(self) -> torch.Tensor:
        """Sensor-noise variance per axis (D,), in metres squared."""
        ...


def sampled_steps(n_steps: Any, total: int) -> int:
    """How many steps `Forecaster.sample` returns for its `n_steps` (checked) on a grid of
    `total`: all when None."""
    if n_steps is None:
        return total
    if isinstance(n_steps, bool) or not isinstance(n_steps, int | np.integer) or \
            not 1 <= n_steps <= total:
        raise ValueError(f"n_steps must be an integer in 1..{total} (the grid's steps), got "
                         f"{n_steps!r}")
    return int(n_steps)


def forecaster_class(kind: str) -> type:
    if kind not in KINDS:
        raise ValueError(f"unknown model kind {kind!r} (known: {', '.join(KINDS)})")
    module, name = KINDS[kind]
    return getattr(importlib.import_module(module), name)


def build_forecaster(kind: str, config: Mapping[str, Any],
                     state: Mapping[str, torch.Tensor] | None = None) -> torch.nn.Module:
    """The forecaster of `kind` from its config as a plain dict, with the weights `state` (its
    state dict) when given."""
    cls = forecaster_class(kind)
    forecaster = cls(cls.Config.from_dict(config))
    if state is not None:
        forecaster.load_state_dict(state)
    return forecaster


def _coerce(name: str, value: Any, hint: Any) -> Any:
    """`value` as the annotated type, or TypeError naming the field."""
    if get_origin(hint) is tuple:
        if not isinstance(value, list | tuple):
            raise TypeError(f"{name} must be a list, got {type(value).__name__} {value!r}")
        item = get_args(hint)[0]
        return tuple(_coerce(f"{name}[{i}]", v, item) for i, v in enumerate(value))
    ok = {
        bool: isinstance(value, bool),
        int: isinstance(value, int) and not isinstance(value, bool),
        float: isinstance(value, int | float) and not isinstance(value, bool),
        str: isinstance(value, str),
    }.get(hint)
    if ok is None:
        raise TypeError(f"{name}: unsupported config annotation {hint!r}")
    if not ok:
        raise TypeError(f"{name} must be {hint.__name__}, got {type(value).__name__} {value!r}")
    return float(value) if hint is float else value


def _primitive(tree: Any) -> Any:
    if isinstance(tree, dict):
        return {k: _primitive(v) for k, v in tree.items()}
    if isinstance(tree, list | tuple):
        return [_primitive(v) for v in tree]
    return tree
