"""Lightning DataModules over sets of flights: the batching shared by simulated and real data."""

from __future__ import annotations

import hashlib
import json
import logging
import math
import warnings
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from datamodules.flights import Flight, GridFlights, OutlierFence, position_stats
from datamodules.loaders import LoadReport, load_flights, time_scale
from datamodules.simulator import BallSimulator
from datamodules.windows import Augmentation, WindowSampler
from tvae.forecaster import DataSpec

log = logging.getLogger(__name__)

MAX_STEPS = 20_000  # grid steps of a window: 20 s at 1 kHz; more is no ball flight's


class _RandomWindows(IterableDataset):
    """One epoch of freshly sampled training batches: this process's and worker's share of it.

    Batch j of epoch e is drawn from a generator seeded by (seed, e, j) alone, so an epoch is
    the same windows however many processes and DataLoader workers share it (and a run is
    reproducible on any number of them). Process `rank` of `world_size` takes batches rank,
    rank + world_size, ... -- as many as every other process, since DDP processes step
    together -- and worker k of K takes every K-th of those, which the DataLoader's round-robin
    over its workers puts back in order. `len()` is the number of batches of this process.
    """

    def __init__(
        self, sampler: WindowSampler, n_batches: int, batch_size: int, seed: int,
        epoch: Callable[[], int], rank: int = 0, world_size: int = 1,
    ) -> None:
        n_steps = n_batches // world_size
        if n_steps < 1:
            raise ValueError(
                f"an epoch of {n_batches} batches of {batch_size} windows cannot give each of "
                f"{world_size} processes one: windows_per_epoch must be at least batch_size x "
                f"processes ({batch_size * world_size})"
            )
        self.sampler, self.batch_size, self.seed, self.epoch = sampler, batch_size, seed, epoch
        self.batch_ids = range(rank, n_steps * world_size, world_size)

    def __iter__(self) -> Iterator[dict[str, torch.Tensor]]:
        # Workers are forked per epoch (persistent_workers off), so each reads the current epoch.
        worker = get_worker_info()
        ids = self.batch_ids if worker is None else self.batch_ids[worker.id::worker.num_workers]
        epoch = self.epoch()
        n_flights = len(self.sampler.flights)
        for j in ids:
            seed = np.random.SeedSequence((self.seed, epoch, j)).generate_state(1, np.uint64)
            gen = torch.Generator().manual_seed(int(seed[0]))
            idx = torch.randint(n_flights, (self.batch_size,), generator=gen)
            yield self.sampler.sample(idx, gen)

    def __len__(self) -> int:
        return len(self.batch_ids)


class _EvalBatches(IterableDataset):
    """This process's share of fixed evaluation windows, in batches of at most `max_size`.

    Window i goes to process i % world_size: no padding (unlike Lightning's DistributedSampler),
    so every window is scored exactly once. Each process gets the same number of batches,
    because DDP broadcasts the model's buffers at every forward of a validation during fit: a
    process with one batch more would wait for the others forever. (At least one: the metrics
    are reduced over all processes at the epoch's end.)
    """

    def __init__(
        self, batch: dict[str, torch.Tensor], split: str, rank: int = 0, world_size: int = 1,
        max_size: int = 256,
    ) -> None:
        n = len(batch["cut"])
        if n < world_size:
            raise ValueError(f"{n} {split} windows cannot be shared by {world_size} processes: "
                             "each needs at least one (more flights or fewer devices)")
        n_batches = math.ceil(math.ceil(n / world_size) / max_size)
        own = torch.arange(rank, n, world_size)
        # "window": each window's index among all processes' (its draws: ForecastModule)
        self.batches = [{**{k: v[rows] for k, v in batch.items()}, "window": rows}
                        for rows in torch.tensor_split(own, n_batches)]

    def __iter__(self) -> Iterator[dict[str, torch.Tensor]]:
        return iter(self.batches)

    def __len__(self) -> int:
        return len(self.batches)


class FlightDataModule(L.LightningDataModule):
    """Splits flights into train / validation / test and serves windows of the horizon.

    Subclasses provide `name`, the data's dimension D and `load_flights()`. Validation is
    `val_fraction` of the training flights, chosen by `seed`; its windows start at the flight's
    beginning and are cut at seeded random points, the same every epoch. Test windows start at
    the beginning and are uncut.

    Under DDP `batch_size` is per process (the step's global batch is batch_size x processes)
    and `windows_per_epoch` the epoch's total over all processes, in whole steps; every window
    of validation and test is scored by exactly one process. `num_workers` DataLoader workers
    draw the training windows (0: the training process itself).
    """

    name = "flights"

    def __init__(
        self,
        dim: int,
        horizon: float = 1.2,
        rate_hz: float = 180.0,
        batch_size: int = 128,
        windows_per_epoch: int = 4096,
        val_fraction: float = 0.1,
        missing_rate: float = 0.0,
        outlier_rate: float = 0.0,
        rotation_deg: float = 0.0,
        translation: Sequence[float] = (),
        seed: int = 0,
        num_workers: int = 0,
    ) -> None:
        super().__init__()
        for name, value in (("batch_size", batch_size), ("windows_per_epoch", windows_per_epoch),
                            ("seed", seed), ("num_workers", num_workers)):
            if isinstance(value, bool) or not isinstance(value, int):
                raise TypeError(f"data.{name} must be an integer, got {value!r}")
        for name, value in (("horizon", horizon), ("rate_hz", rate_hz),
                            ("val_fraction", val_fraction), ("missing_rate", missing_rate),
                            ("outlier_rate", outlier_rate), ("rotation_deg", rotation_deg)):
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise TypeError(f"data.{name} must be a number, got {value!r}")
        if isinstance(translation, str) or not isinstance(translation, Sequence) or \
                not all(isinstance(t, int | float) and not isinstance(t, bool)
                        for t in translation):
            raise TypeError(f"data.translation must be a list of numbers (m per axis), got "
                            f"{translation!r}")
        if not horizon > 0 or not rate_hz > 0:
            raise ValueError(f"horizon and rate_hz must be > 0, got {horizon}, {rate_hz}")
        if seed < 0:  # (numpy's SeedSequence refuses it, naming no setting)
            raise ValueError(f"data.seed must be >= 0, got {seed}")
        if batch_size < 1 or windows_per_epoch < batch_size:
            raise ValueError(
                f"need batch_size >= 1 and windows_per_epoch >= batch_size, got {batch_size}, "
                f"{windows_per_epoch}"
            )
        if not 0.0 < val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in (0, 1), got {val_fraction}")
        self.dim = dim
        self.rate_hz = rate_hz
        self.dt = 1.0 / rate_hz
        self.n_steps = int(round(horizon * rate_hz))
        if not 2 <= self.n_steps <= MAX_STEPS:  # (rate_hz=1e9 had asked numpy for TiBs)
            raise ValueError(f"horizon × rate_hz = {horizon} s × {rate_hz:g} Hz gives a grid of "
                             f"{self.n_steps} steps: it needs 2 to {MAX_STEPS} (is rate_hz in "
                             f"Hz and horizon in seconds?)")
        self.batch_size = batch_size
        self.n_batches = windows_per_epoch // batch_size
        self.val_fraction = val_fraction
        self.seed = seed
        self.num_workers = num_workers
        self.aug_args = dict(
            missing_rate=float(missing_rate), outlier_rate=float(outlier_rate),
            rotation_deg=float(rotation_deg), translation=tuple(float(t) for t in translation),
        )
        # Augmentation checks its ranges and per-axis lengths now, so that a bad config fails
        # before any data is made.
        Augmentation(**self.aug_args).check_dim(dim)
        self.train_flights: list[Flight] = []
        self.val_flights: list[Flight] = []
        self.test_flights: list[Flight] = []

    def load_flights(self) -> tuple[list[Flight], list[Flight]]:
        """(training flights incl. validation, test flights)."""
        raise NotImplementedError

    def split(self) -> dict[str, list[str]] | None:
        """Flight ids of each split, for data whose flights have ids (saved with the run)."""
        return None

    def load_summary(self) -> dict | None:
        """What was read from a file, repaired and dropped (logged with the run); None for
        data that is not read from a file."""
        return None

    def setup(self, stage: str | None = None) -> None:
        if self.train_flights:
            return
        train_val, test = self.load_flights()
        n_val = max(1, int(round(self.val_fraction * len(train_val))))
        if len(train_val) - n_val < 1 or not test:
            raise ValueError(
                f"{self.name}: need at least 2 training flights and 1 test flight, got "
                f"{len(train_val)} and {len(test)}"
                + (f", of which val_fraction={self.val_fraction} takes {n_val} for validation"
                   if len(train_val) >= 2 and test else ""))
        dims = {f.dim for f in train_val + test}
        if dims != {self.dim}:
            raise ValueError(f"{self.name}: flights have dimensions {sorted(dims)}, expected "
                             f"D = {self.dim}")
        order = np.random.default_rng(self.seed).permutation(len(train_val))
        self.val_index, self.train_index = order[:n_val], order[n_val:]
        self.val_flights = [train_val[i] for i in self.val_index]
        self.train_flights = [train_val[i] for i in self.train_index]
        self.test_flights = test
        self.stats = position_stats(self.train_flights)
        aug = Augmentation(
            **self.aug_args,
            outlier_low=tuple(self.stats["min"].tolist()),
            outlier_high=tuple(self.stats["max"].tolist()),
        )
        self.train_sampler = self._sampler(self.train_flights, aug)
        gen = torch.Generator().manual_seed(self.seed)
        val = self._sampler(self.val_flights, Augmentation())
        self.val_batch = val.sample(torch.arange(len(val.flights)), gen, random_start=False,
                                    augment=False)
        test_sampler = self._sampler(self.test_flights, Augmentation())
        self.test_batch = test_sampler.sample(torch.arange(len(test_sampler.flights)), gen,
                                              random_start=False, cut=0, augment=False)
        for split, batch in (("validation", self.val_batch), ("test", self.test_batch)):
            # a window needs a given past and an observed future, else the run would finish
            # without validation or test errors
            if not (batch["mask"].sum(1) >= 2).any():
                raise ValueError(
                    f"{self.name}: no {split} window holds two observed grid steps "
                    f"({self.n_steps} steps of {self.dt:.4g} s), so nothing can be forecast "
                    "and scored: are rate_hz and the time unit right?"
                )

    def _sampler(self, flights: list[Flight], aug: Augmentation) -> WindowSampler:
        return WindowSampler(GridFlights.from_flights(flights, self.dt, self.n_steps),
                             self.n_steps, aug)

    @property
    def spec(self) -> DataSpec:
        """What a model needs to know about the data (saved in its checkpoint)."""
        return DataSpec(n_steps=self.n_steps, dim=self.dim, dt=self.dt,
                        loc=tuple(self.stats["mean"].tolist()),
                        scale=tuple(self.stats["std"].tolist()))

    def _epoch(self) -> int:
        trainer = self.trainer
        return trainer.current_epoch if trainer is not None else 0

    def _process(self) -> tuple[int, int]:
        """(global rank, number of processes) of this process; (0, 1) outside a Trainer."""
        trainer = self.trainer
        return (trainer.global_rank, trainer.world_size) if trainer is not None else (0, 1)

    def train_dataloader(self) -> DataLoader:
        rank, world_size = self._process()
        windows = _RandomWindows(self.train_sampler, self.n_batches, self.batch_size, self.seed,
                                 self._epoch, rank, world_size)
        return DataLoader(windows, batch_size=None, num_workers=self.num_workers)

    def val_dataloader(self) -> DataLoader:
        return DataLoader(_EvalBatches(self.val_batch, "validation", *self._process()),
                          batch_size=None)

    def test_dataloader(self) -> DataLoader:
        return DataLoader(_EvalBatches(self.test_batch, "test", *self._process()),
                          batch_size=None)


class SimDataModule(FlightDataModule):
    """Flights from `BallSimulator`: `n_train` (incl. validation) and `n_test`, seeded."""

    name = "sim"

    def __init__(
        self, simulator: BallSimulator | None = None, n_train: int = 2000, n_test: int = 200,
        **kwargs,
    ) -> None:
        super().__init__(dim=3, **kwargs)  # the simulator's flights are 3-D
        if any(isinstance(n, bool) or not isinstance(n, int) for n in (n_train, n_test)):
            raise TypeError(f"data.n_train and data.n_test must be integers, got {n_train!r}, "
                            f"{n_test!r}")
        if n_train < 2 or n_test < 1:
            raise ValueError(f"need n_train >= 2 and n_test >= 1, got {n_train}, {n_test}")
        self.simulator = simulator or BallSimulator()
        self.n_train, self.n_test = n_train, n_test

    def load_flights(self) -> tuple[list[Flight], list[Flight]]:
        # distinct seed streams keep the test flights fixed when n_train changes
        train = self.simulator.simulate(self.n_train, seed=self.seed * 2 + 1)
        test = self.simulator.simulate(self.n_test, seed=self.seed * 2 + 2)
        return train, test


class RealDataModule(FlightDataModule):
    """Recorded flights from a file (`datamodules.loaders`), split reproducibly by seed.

    The test flights are `test_fraction` of the flights (by a seeded permutation of their ids),
    or exactly those listed under "test" in `split_file` (a split.json that a run saved).
    `train_fraction` < 1 keeps that fraction of the other flights (training and validation), a
    seeded subset that grows with the fraction (for data-size curves; the test set stays).
    Positions outside median ± `outlier_mad` MADs of the training (and validation) positions,
    per axis, are made missing in every split before the standardisation is fitted (None: off).
    `load_summary()` tells what the load read, repaired and dropped.
    """

    name = "real"

    def __init__(
        self,
        path: str,
        id_column: str = "trajectory",
        time_column: str = "t",
        position_columns: Sequence[str] = ("x", "y", "z"),
        time_unit: str = "s",
        min_observations: int = 10,
        allow_pickle: bool = False,
        outlier_mad: float | None = 20.0,
        test_fraction: float = 0.2,
        split_file: str | None = None,
        train_fraction: float = 1.0,
        **kwargs,
    ) -> None:
        position_columns = tuple(position_columns)
        if not position_columns or len(set(position_columns)) < len(position_columns):
            raise ValueError(f"position_columns must name distinct columns, one per axis, got "
                             f"{list(position_columns)}")
        super().__init__(dim=len(position_columns), **kwargs)
        time_scale(time_unit)  # fails now on an unknown unit, not after training started
        if not 0.0 < test_fraction < 1.0:
            raise ValueError(f"test_fraction must be in (0, 1), got {test_fraction}")
        if not 0.0 < train_fraction <= 1.0:
            raise ValueError(f"train_fraction must be in (0, 1], got {train_fraction}")
        if outlier_mad is not None and not outlier_mad > 0:
            raise ValueError(f"outlier_mad must be > 0 (or null: off), got {outlier_mad}")
        self.path, self.split_file, self.test_fraction = path, split_file, test_fraction
        self.outlier_mad, self.train_fraction = outlier_mad, train_fraction
        self.read_args = dict(id_column=id_column, time_column=time_column,
                              position_columns=position_columns, time_unit=time_unit,
                              min_observations=min_observations, allow_pickle=allow_pickle)
        self.ids: dict[str, list[str]] = {}
        self._summary: dict | None = None
        self._sha256: str | None = None

    def _check_gaps(self, ids: list[str], flights: list[Flight]) -> None:
        """A gap without observations longer than the horizon is no flight's (a stray row, a
        logger's end record): no window holds both sides, and the grid of the whole span
        would pad every flight to it (a row at t = 1e6 s asked numpy for 31 GiB)."""
        horizon = self.n_steps * self.dt
        for i, f in zip(ids, flights, strict=True):
            gaps = np.diff(f.times)
            if len(gaps) and gaps.max() > horizon:
                k = int(np.argmax(gaps))
                raise ValueError(
                    f"{self.path}: flight {i!r} has no observation for {gaps[k]:.4g} s (between "
                    f"t = {f.times[k]:.6g} and {f.times[k + 1]:.6g} s), longer than the horizon "
                    f"of {horizon:.4g} s: a stray row? Drop it, or split the flight there")

    def load_flights(self) -> tuple[list[Flight], list[Flight]]:
        flights, ids, report = load_flights(self.path, **self.read_args)
        report.check_rate(self.rate_hz)
        self._check_gaps(ids, flights)
        if self.split_file:
            test_ids = _read_split(self.split_file, ids)
        else:
            n_test = max(1, int(round(self.test_fraction * len(ids))))
            order = np.random.default_rng(self.seed + 7919).permutation(len(ids))
            test_ids = {ids[i] for i in order[:n_test]}
        train_val = [(i, f) for i, f in zip(ids, flights, strict=True) if i not in test_ids]
        test = [(i, f) for i, f in zip(ids, flights, strict=True) if i in test_ids]
        if self.train_fraction < 1.0:  # nested subsets: a prefix of one seeded permutation
            order = np.random.default_rng(self.seed + 104_729).permutation(len(train_val))
            n_keep = max(2, int(round(self.train_fraction * len(train_val))))
            train_val = [train_val[i] for i in sorted(order[:n_keep])]
        fenced = {"outliers": 0}
        if self.outlier_mad is not None:
            train_val, test, fence = self._remove_outliers(train_val, test)
            fenced = {"outliers": fence["train_val"] + fence["test"], "outlier_fence": fence}
            train_val, test = self._keep_observed([train_val, test], report)
        summary = {**report.summary(), "rate_hz": self.rate_hz, **fenced}
        self.ids = {"train_val": [i for i, _ in train_val], "test": [i for i, _ in test]}
        self._summary = summary
        log.info("%s", _describe(summary))
        return [f for _, f in train_val], [f for _, f in test]

    def _remove_outliers(
        self, train_val: list[tuple[str, Flight]], test: list[tuple[str, Flight]]
    ) -> tuple[list[tuple[str, Flight]], list[tuple[str, Flight]], dict]:
        """Gross outliers of (id, flight) pairs made missing by a fence fitted on the non-test
        flights only, and the fence with its counts."""
        fence = OutlierFence.fit([f for _, f in train_val], self.outlier_mad)
        fenced, n_train_val = fence.remove([f for _, f in train_val])
        train_val = [(i, f) for (i, _), f in zip(train_val, fenced, strict=True)]
        fenced, n_test = fence.remove([f for _, f in test])
        test = [(i, f) for (i, _), f in zip(test, fenced, strict=True)]
        if n_train_val + n_test:
            warnings.warn(
                f"{self.path}: {n_train_val} training/validation and {n_test} test positions "
                f"outside median ± {self.outlier_mad:g} MAD of the training positions (per "
                f"axis: {np.round(fence.low, 3).tolist()} to {np.round(fence.high, 3).tolist()})"
                " made missing (data.outlier_mad)", stacklevel=2)
        return train_val, test, {"mad": self.outlier_mad, "low": _json_bounds(fence.low),
                                 "high": _json_bounds(fence.high), "train_val": n_train_val,
                                 "test": n_test}

    def _keep_observed(self, parts: list[list[tuple[str, Flight]]],
                       report: LoadReport) -> list[list[tuple[str, Flight]]]:
        """Each list of (id, flight) pairs without the flights that the fence left with fewer
        than min_observations observations, dropped from `report` as the loader drops flights
        with too few (a flight of gross outliers only had been kept with none)."""
        need = self.read_args["min_observations"]

        def enough(f: Flight) -> bool:
            return int(np.isfinite(f.positions).all(axis=1).sum()) >= need

        gone = [i for part in parts for i, f in part if not enough(f)]
        if gone:
            report.drop(gone, "flights with too few observations left by the outlier fence "
                              "dropped")
            warnings.warn(f"{self.path}: flights {gone} dropped: fewer than min_observations="
                          f"{need} observations left inside the outlier fence", stacklevel=2)
        return [[(i, f) for i, f in part if enough(f)] for part in parts]

    def split(self) -> dict[str, list[str]] | None:
        train_val = self.ids["train_val"]
        return {"train": [train_val[i] for i in self.train_index],
                "val": [train_val[i] for i in self.val_index], "test": self.ids["test"],
                "source": str(Path(self.path).resolve()), "source_sha256": self._digest(),
                "seed": self.seed}

    def _digest(self) -> str:
        """SHA-256 of the recordings file: the same flights wherever the file lies."""
        if self._sha256 is None:
            digest = hashlib.sha256()
            with open(self.path, "rb") as f:
                for block in iter(lambda: f.read(1 << 20), b""):
                    digest.update(block)
            self._sha256 = digest.hexdigest()
        return self._sha256

    def load_summary(self) -> dict | None:
        return self._summary


def _describe(summary: dict) -> str:
    """One readable line of a load summary."""
    s, d = summary, summary["flight_duration_s"]
    repairs = "; ".join(f"{n} {what}" for what, n in s["repairs"].items()) or "none"
    return (f"{s['path']}: {s['flights_kept']} of {s['flights_read']} flights kept "
            f"({s['flights_repaired']} repaired), {s['rows_kept']} of {s['rows']} rows; "
            f"flights of {d['min']:.3g} to {d['max']:.3g} s, median step {s['median_step_s']:.4g}"
            f" s ({s['rate_found_hz']:.4g} Hz; rate_hz {s['rate_hz']:g}); {s['outliers']} "
            f"outlier positions made missing; repairs: {repairs}")


def _read_split(split_file: str, ids: list[str]) -> set[str]:
    path = Path(split_file)
    if not path.is_file():
        raise FileNotFoundError(f"split_file={split_file}: no such file")
    try:
        test = [str(i) for i in json.loads(path.read_text())["test"]]
    except (ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{split_file}: not a split file with a 'test' list ({exc})") from None
    unknown = sorted(set(test) - set(ids))
    if unknown:
        raise ValueError(f"{split_file}: test flights {unknown[:5]} are not in the data")
    return set(test)


def _json_bounds(bounds: np.ndarray) -> list[float | None]:
    """Fence bounds for JSON: an axis without spread is not fenced (infinite bound → null)."""
    return [float(v) if np.isfinite(v) else None for v in bounds]
