"""Random streams for unseeded predictions (seeded from the OS once, not once per call), the
standard-normal draws of a batch of trajectories, seeded or not (`batch_normal`), and a seed
per trajectory for draws of its own (`trajectory_seeds`).

Seeding a generator from the OS costs more than drawing a small prediction's noise, so
unseeded calls continue one stream. A stream must not be shared by accident, though: a
predictor copied (`copy.deepcopy`, pickle) or inherited by a forked worker would otherwise
draw the very same "random" samples as its original. `FreshStream` reseeds from the OS in
each new process and in each copy.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable, Sequence
from typing import Any, Generic, TypeVar

import numpy as np
import torch

G = TypeVar("G")

# how a batch of trajectories is seeded: one generator for all (the same draws for every
# trajectory), or one per trajectory (each its own draws)
Seeded = torch.Generator | Sequence[torch.Generator]


class FreshStream(Generic[G]):
    """A generator made by `make()` (which seeds it from the OS), made again after a fork and
    in every copy or unpickled instance."""

    def __init__(self, make: Callable[[], G]) -> None:
        self._make = make
        self._pid: int | None = None
        self._gen: G | None = None

    def get(self) -> G:
        if self._pid != os.getpid():
            self._gen, self._pid = self._make(), os.getpid()
        return self._gen

    def __getstate__(self) -> dict[str, Any]:
        return {"_make": self._make, "_pid": None, "_gen": None}

    def __deepcopy__(self, memo: dict) -> FreshStream[G]:
        return FreshStream(self._make)


def numpy_stream() -> FreshStream[np.random.Generator]:
    return FreshStream(np.random.default_rng)


def torch_stream(device: torch.device | str) -> FreshStream[torch.Generator]:
    return FreshStream(functools.partial(_os_seeded_generator, torch.device(device)))


def _os_seeded_generator(device: torch.device) -> torch.Generator:
    gen = torch.Generator(device=device)
    gen.seed()
    return gen


def batch_normal(shape: tuple[int, ...], generator: Seeded | None, device: torch.device,
                 fresh: torch.Generator | None = None) -> torch.Tensor:
    """Standard-normal draws (S, B, ...) for B trajectories: with no generator independent
    ones from `fresh` (None: torch's global generator); with one generator the same (S, 1, ...)
    draws for every trajectory (a seeded batch's common random numbers); with one generator
    per trajectory each trajectory's own, what its generator gives a batch of one. Either
    way a seeded trajectory's draws do not depend on the rest of the batch."""
    n_samples, batch, *tail = shape
    if generator is None:
        return torch.randn(shape, generator=fresh, device=device)
    if isinstance(generator, torch.Generator):
        return torch.randn((n_samples, 1, *tail), generator=generator,
                           device=device).expand(shape)
    if len(generator) != batch:
        raise ValueError(f"need one generator per trajectory, got {len(generator)} for {batch}")
    return torch.cat([torch.randn((n_samples, 1, *tail), generator=g, device=device)
                      for g in generator], dim=1)


# what the draws are for: fitting a calibration or an anchor, validating and scoring never
# share draws, whatever seeds the user gives each
STREAMS = ("evaluation", "validation", "test", "calibration", "anchor")


def trajectory_seeds(seed: int, indices: Sequence[int], stream: str = "evaluation") -> list[int]:
    """A seed per trajectory from a run's seed, the trajectory's index and what the draws are
    for (`STREAMS`), for draws of its own (`Predictor.predict_batch` with one seed each). With
    one seed for a batch every trajectory of it had the same draws, so their Monte-Carlo
    errors did not average out over flights, and a bootstrap over flights left them out:
    evaluation's headline numbers moved by a third to a half of their interval's half-width
    with the seed. The same index, seed and stream give the same draws whatever the batch;
    the index and stream are SeedSequence's spawn key, which no seed below 2**128 can mimic."""
    if stream not in STREAMS:
        raise ValueError(f"stream must be one of {STREAMS}, got {stream!r}")
    key = STREAMS.index(stream)
    return [int(np.random.SeedSequence(seed, spawn_key=(key, int(i)))
                .generate_state(1, np.uint64)[0]) for i in indices]
