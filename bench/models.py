"""Default-size models for the benchmarks (weights do not change the timing) and one flight."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from datamodules import SimDataModule
from tvae.checkpoint import FORMAT_KEY, FORMAT_VERSION
from tvae.forecaster import build_forecaster

# tvae_anchored: a physics anchor (`tvae.anchor`) whose weights are all below 1, so that every
# query pays for the ball model's forecast
VARIANTS = {"tvae": ("tvae", {}), "tvae_ci": ("tvae", {"conditional_independence": True}),
            "tvae_anchored": ("tvae", {"anchor_given": [10, 50, 100],
                                       "anchor_weight": [0.5, 0.9, 0.3]}),
            "lstm": ("lstm", {}), "physics": ("physics", {})}


def data_spec() -> dict:
    """The default simulated data's grid and standardisation, as `tvae-train` fits them."""
    dm = SimDataModule(n_train=20, n_test=2)
    dm.setup()
    return dm.spec.as_dict()


def write_checkpoint(name: str, path: Path, spec: dict, seed: int = 0) -> Path:
    """A tvae checkpoint of a default-size `name` model with random weights."""
    kind, extra = VARIANTS[name]
    torch.manual_seed(seed)
    net = build_forecaster(kind, {**spec, **extra})
    torch.save({FORMAT_KEY: {"version": FORMAT_VERSION, "kind": kind},
                "hyper_parameters": {"kind": kind, "config": net.config.to_dict(),
                                     "val_given": 30},
                "state_dict": {f"forecaster.{k}": v for k, v in net.state_dict().items()}}, path)
    return path


def flight(seed: int = 7) -> tuple[np.ndarray, np.ndarray]:
    """One simulated flight: times (N,), positions (N, 3)."""
    return flights(1, seed)[0]


def flights(n: int, seed: int = 7) -> list[tuple[np.ndarray, np.ndarray]]:
    """n different simulated flights, each times (N,), positions (N, 3)."""
    return [(f.times, f.positions)
            for f in SimDataModule(n_train=2, n_test=1).simulator.simulate(n, seed=seed)]


def time_calls(fn, calls: int, warmup: int = 20) -> np.ndarray:
    """Wall time of each of `calls` calls, in ms, after `warmup` untimed ones."""
    return time_interleaved({"fn": fn}, calls, warmup)["fn"]


def time_interleaved(fns: dict, calls: int, warmup: int = 20, block: int = 50
                     ) -> dict[str, np.ndarray]:
    """Wall times (ms) of `calls` calls of each function, taken in turn in blocks of `block`
    consecutive calls: within a block a path runs as in a loop that calls only it (its weights
    stay in cache as far as they fit, as in a control loop); across blocks a machine that slows
    down or speeds up affects every row alike. A block's first call finds the cache holding
    another path's data and shows in the p99."""
    import time

    for _ in range(warmup):
        for fn in fns.values():
            fn()
    out: dict[str, list[float]] = {name: [] for name in fns}
    while len(out[next(iter(fns))]) < calls:
        for name, fn in fns.items():
            times = out[name]
            for _ in range(min(block, calls - len(times))):
                start = time.perf_counter()
                fn()
                times.append(time.perf_counter() - start)
    return {name: np.array(ms) * 1e3 for name, ms in out.items()}
