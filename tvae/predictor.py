"""Downstream prediction: "given these timed observations, where will the ball be at these times?"

    p = tvae.load_predictor("best.ckpt")          # or an exported "model.onnx"
    f = p.predict(times, obs, pred_times, n_samples=30)
    f.mean (K, D), f.cov (K, D, D), f.samples (S, K, D)

Plain Python on top of torch: no Hydra, no Lightning. Every model kind gives samples of
trajectories on its time grid; this module checks the query (`tvae.query`), puts it on the grid
and interpolates the samples at the requested times (linearly between grid steps). Models that
sample from latent noise (the TVAE, in torch or ONNX Runtime) decode only the grid steps the
query needs; the recursive ones (LSTM, ball flight) stop after the last of them.

Reproducibility: with `seed`, a trajectory's samples depend on the seed and that trajectory
only, so `predict_batch(..., seed=s)[i]` equals `predict(..., seed=s)` for trajectory i (to
float32 rounding: a batch's products may round differently), and with one seed per trajectory
`predict_batch(..., seed=[s_0, s_1, ...])[i]` equals `predict(..., seed=s_i)`: each trajectory
its own draws, as evaluation gives every flight (`tvae.streams.trajectory_seeds`).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from tvae.checkpoint import FORMAT_KEY, read_checkpoint
from tvae.forecast import Forecast
from tvae.forecaster import build_forecaster
from tvae.query import MAX_SEED, GridQuery, QueryChecker, check_count, check_seed
from tvae.streams import batch_normal, torch_stream

if TYPE_CHECKING:
    from tvae.streaming import Session

def _one_thread_after_fork() -> None:
    """torch's CPU thread pool (OpenMP) does not survive a fork: once the parent has run a
    parallel operation, a forked child's first one hangs for good (plain torch does too),
    and so does asking the child for more threads. A child computes on one thread, which
    works (and is what each of N forked workers should use anyway); for more, start workers
    with the spawn method."""
    torch.set_num_threads(1)


os.register_at_fork(after_in_child=_one_thread_after_fork)

MAX_DRAWS = 2**16  # n_samples × trajectories per call: bounds memory at ~0.2 GB for T = 216
# n_samples × prediction times (of all trajectories) per call: the answer's samples, ~0.2 GB
# for D = 3 (times may repeat, so this is not bounded by the grid)
MAX_POSITIONS = 2**24


class Predictor:
    """Answers queries for one trained forecaster of any kind (`tvae.forecaster.KINDS`).

    Times are seconds on any clock. The trajectory starts at `t_start` (default: the first
    observation time) and the model covers `horizon` seconds from there; prediction times
    outside [t_start, t_start + horizon] raise ValueError, as do observations that fall on no
    grid step of it (more than half a step outside: each goes to its nearest step).
    One predictor serves one thread at a time (it keeps a random stream and weight caches):
    load one per thread.
    """

    def __init__(self, forecaster: Any, kind: str, dtype: torch.dtype = torch.float32,
                 live: bool = False) -> None:
        """Wraps a built forecaster (see `load_predictor` for checkpoints and ONNX files);
        `dtype`: that of the TVAE's decoder layers after the first. The weights are read once, at
        the first prediction; `live`: read them at every prediction (a module in training)."""
        self.kind = kind
        self.dtype = dtype
        self.live = live
        self._sampler: Any = None
        self.forecaster = forecaster
        self.device = torch.device("cpu")  # ONNX Runtime, and modules without tensors
        if isinstance(forecaster, torch.nn.Module):
            forecaster.eval()
            tensor = next(iter([*forecaster.buffers(), *forecaster.parameters()]), None)
            self.device = self.device if tensor is None else tensor.device
        self.config = forecaster.config
        self.n_steps: int = self.config.n_steps
        self.dim: int = self.config.dim
        self.dt: float = self.config.dt
        self.checker = QueryChecker(self.config)
        # unseeded calls continue one stream (`tvae.streams`); seeded calls restart their own
        self._fresh = torch_stream(self.device)
        self._seeded = torch.Generator(device=self.device)

    @property
    def horizon(self) -> float:
        """Seconds from the trajectory start to the last grid step."""
        return self.checker.horizon

    def predict(
        self,
        times: Any,
        obs: Any,
        pred_times: Any,
        n_samples: int = 30,
        t_start: float | None = None,
        seed: int | None = None,
    ) -> Forecast:
        """Predict one trajectory. obs rows with NaN are missing observations; zero observations
        (times of shape (0,)) ask for the prior over flights and then need `t_start`."""
        n_samples = self.check_samples(n_samples, 1)
        return self.forecast([self.checker.query(times, obs, pred_times, t_start)], n_samples,
                             check_seed(seed))[0]

    def predict_batch(
        self,
        times: Sequence[Any],
        obs: Sequence[Any],
        pred_times: Sequence[Any],
        n_samples: int = 30,
        t_start: Sequence[float | None] | None = None,
        seed: int | Sequence[int] | None = None,
    ) -> list[Forecast]:
        """Predict many trajectories in one forward pass; arguments are per-trajectory lists.
        `seed`: one for all trajectories (each gets the same draws), or one per trajectory."""
        for name, arg in (("times", times), ("obs", obs), ("pred_times", pred_times),
                          ("t_start", [] if t_start is None else t_start)):
            if isinstance(arg, str | bytes) or not hasattr(arg, "__len__") or \
                    getattr(arg, "ndim", 1) == 0:
                raise TypeError(f"predict_batch takes {name} as one entry per trajectory (a "
                                f"list), got {type(arg).__name__}")
        if not (len(times) == len(obs) == len(pred_times)):
            raise ValueError(
                f"times, obs and pred_times must have one entry per trajectory, got "
                f"{len(times)}, {len(obs)}, {len(pred_times)}"
            )
        if len(times) == 0:
            raise ValueError("predict_batch needs at least one trajectory")
        n_samples = self.check_samples(n_samples, len(times))
        starts = [None] * len(times) if t_start is None else list(t_start)
        if len(starts) != len(times):
            raise ValueError(f"t_start has {len(starts)} entries for {len(times)} trajectories")
        queries = [
            self.checker.query(t, y, q, s, f"trajectory {i}: " if len(times) > 1 else "")
            for i, (t, y, q, s) in enumerate(zip(times, obs, pred_times, starts, strict=True))
        ]
        return self.forecast(queries, n_samples, _batch_seed(seed, len(queries)))

    def session(self, t_start: float) -> Session:
        """A streaming session for one trajectory starting at `t_start` (`tvae.streaming`)."""
        from tvae.streaming import Session

        return Session(self, t_start)

    # --- sampling --------------------------------------------------------------------------------
    def forecast(self, queries: list[GridQuery], n_samples: int,
                 seed: int | tuple[int, ...] | None,
                 pre: tuple[Any, torch.Tensor] | None = None) -> list[Forecast]:
        """Forecasts for checked queries: sample the needed grid steps, interpolate, check.
        `seed`: checked, one for all queries or one per query (`predict_batch`). `pre`: a
        streaming session's TVAE sampler and the first-layer pre-activations it computed with
        it (the rest of the path must be that sampler's too)."""
        positions = n_samples * sum(len(q.pred_times) for q in queries)
        if positions > MAX_POSITIONS:
            raise ValueError(f"n_samples = {n_samples} at {positions // n_samples} prediction "
                             f"times is {positions} sampled positions, over the limit of "
                             f"{MAX_POSITIONS} per call: ask for fewer samples or times, or "
                             f"split the call")
        steps, span = _read_steps(queries)
        values = np.array([q.values for q in queries], dtype=np.float32)  # (B, T, D)
        mask = np.array([q.mask for q in queries])  # (B, T)
        with torch.inference_mode():
            sampler = self.sampler() if pre is None else pre[0]
            grid = self._sample(sampler, torch.from_numpy(values).to(self.device),
                                torch.from_numpy(mask).to(self.device), steps, n_samples, seed,
                                span, pre)
        grid = grid.cpu().numpy()
        if not np.isfinite(grid.sum()):  # one reduction: NaN/inf propagate
            raise ValueError("the model's prediction is not finite for this input (are the "
                             "observations far outside what it was trained on?)")
        noise = self.forecaster.noise_var.detach().cpu().numpy() if sampler is None else \
            sampler.noise_var
        return [Forecast(q.pred_times, _interpolate(grid[:, b], steps, q), noise)
                for b, q in enumerate(queries)]

    def sampler(self) -> Any:
        """The latent-noise sampling path (`TVAESampler`, or the ONNX model), else None."""
        f = self.forecaster
        if not hasattr(f, "sampler"):
            return None
        if self._sampler is None or self.live:
            self._sampler = f.sampler(self.dtype)
        return self._sampler

    def _sample(self, sampler: Any, values: torch.Tensor, mask: torch.Tensor,
                steps: np.ndarray, n_samples: int, seed: int | tuple[int, ...] | None,
                span: tuple[int, int] | None = None,
                pre: tuple[Any, torch.Tensor] | None = None) -> torch.Tensor:
        """(B, T, D) metres + (B, T) mask → samples (S, B, R, D) metres at grid `steps` (R,).

        Latent-noise models get their standard-normal draws here (and their physics anchor's
        blend, `tvae.anchor`), other kinds draw their own; seeded with one seed, every
        trajectory gets the same draws, with one seed per trajectory each its own, so that a
        trajectory's samples do not depend on the batch.
        """
        if seed is None:
            gen = None
        elif isinstance(seed, int):
            gen = self._seeded.manual_seed(seed)
        else:  # the generators are drawn from later, one each: not one re-seeded object
            gen = [torch.Generator(device=self.device).manual_seed(s) for s in seed]
        if sampler is not None:
            eps = batch_normal((n_samples, len(values), sampler.latent_dim), gen, self.device,
                               self._fresh.get())
            if pre is not None:
                out = sampler.sample_latents(sampler.summarise(pre[1]), eps, steps)
            else:
                out = sampler.sample_steps(values, mask, eps, steps, span)
            anchor = getattr(self.forecaster, "anchor", None)
            return out if anchor is None else anchor.apply(out, values, mask, steps)
        # only up to the last step asked for: recursive models (LSTM, ball flight) stop there
        grid = self.forecaster.sample(values, mask, n_samples, gen, int(steps[-1]) + 1)
        if steps[-1] - steps[0] + 1 == len(steps):  # a block of steps: a view, not a gather
            return grid[:, :, int(steps[0]): int(steps[-1]) + 1]
        return grid[:, :, torch.from_numpy(steps).to(self.device)]

    def check_samples(self, n_samples: Any, batch: int) -> int:
        n = check_count("n_samples", n_samples, minimum=2)
        if n * batch > MAX_DRAWS:
            raise ValueError(
                f"n_samples = {n} for {batch} trajectories is {n * batch} draws, over the "
                f"limit of {MAX_DRAWS} per call: ask for fewer samples or split the batch"
            )
        return n


def _batch_seed(seed: Any, batch: int) -> int | tuple[int, ...] | None:
    """predict_batch's `seed`, checked: None, one seed, or one per trajectory."""
    if np.ndim(seed) == 0:  # (None too)
        return check_seed(seed)
    seeds = tuple(check_count(f"seed[{i}]", s, 0, MAX_SEED) for i, s in enumerate(seed))
    if len(seeds) != batch:
        raise ValueError(f"seed has {len(seeds)} entries for {batch} trajectories: give one "
                         f"seed, or one per trajectory")
    return seeds


def _read_steps(queries: list[GridQuery]) -> tuple[np.ndarray, tuple[int, int]]:
    """The sorted distinct grid steps (R,) that the queries read, and the span [lo, hi) of
    their observed steps."""
    if len(queries) == 1:
        return queries[0].read_steps, queries[0].span
    steps = np.unique(np.concatenate([q.read_steps for q in queries]))
    return steps, (min(q.span[0] for q in queries), max(q.span[1] for q in queries))


def _interpolate(grid: np.ndarray, steps: np.ndarray, q: GridQuery) -> np.ndarray:
    """(S, R, D) samples at grid `steps` → (S, K, D) float32 at the query's times."""
    if not q.frac.any():
        if steps is q.step or np.array_equal(steps, q.step):
            return grid  # the asked times are exactly the decoded steps
        return grid[:, np.searchsorted(steps, q.step)]
    before = grid[:, np.searchsorted(steps, q.step)]
    after = grid[:, np.searchsorted(steps, np.where(q.frac > 0, q.step + 1, q.step))]
    return before + q.frac.astype(np.float32)[None, :, None] * (after - before)


_COMPUTE_DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16}


def predictor_from_module(module: Any) -> Predictor:
    """Predictor of an in-memory `ForecastModule` (its forecaster, not a copy: it sees the
    weights as they are at each prediction)."""
    return Predictor(module.forecaster, module.kind, live=True)


def _strip_prefix(state_dict: dict[str, torch.Tensor], prefix: str) -> dict[str, torch.Tensor]:
    return {k[len(prefix):]: v for k, v in state_dict.items() if k.startswith(prefix)}


def load_predictor(
    path: str | Path, device: str | torch.device = "cpu", dtype: str = "float32"
) -> Predictor:
    """Load any tvae checkpoint, or a TVAE exported by `tvae-export` (*.onnx, run by ONNX
    Runtime on the CPU), into its predictor.

    device: where the network runs (CPU unless asked). dtype: "float32", or "bfloat16" for the
    TVAE's decoder layers after the first (faster on CPUs with AMX or on GPUs; see README for
    the rounding).
    """
    if not isinstance(path, str | Path):
        raise TypeError(f"load_predictor takes a path (str or Path) to a checkpoint or an "
                        f"ONNX export, got {type(path).__name__}")
    if dtype not in _COMPUTE_DTYPES:
        raise ValueError(f"dtype must be one of {sorted(_COMPUTE_DTYPES)}, got {dtype!r}")
    device = check_device(device)
    if Path(path).suffix.lower() == ".onnx":
        from tvae.export import OnnxForecaster

        if dtype != "float32" or device.type != "cpu":
            raise ValueError(f"an ONNX model runs in float32 on the CPU, not {dtype} on "
                             f"{device}")
        return Predictor(OnnxForecaster(path), "tvae")
    ckpt = read_checkpoint(path)
    kind = ckpt[FORMAT_KEY]["kind"]
    bad = [name for name, v in ckpt["state_dict"].items()
           if isinstance(v, torch.Tensor) and v.is_floating_point() and not v.isfinite().all()]
    if bad:  # (its forecasts, or their noise variance, would be NaN)
        raise ValueError(f"{path}: checkpoint holds non-finite (NaN/inf) weights in "
                         f"{', '.join(bad[:4])}{' …' if len(bad) > 4 else ''}: the training that "
                         f"wrote it diverged; load an earlier checkpoint")
    if dtype != "float32" and kind != "tvae":
        raise ValueError(f"dtype={dtype!r} is only available for tvae models, not {kind}")
    try:
        return build_predictor(kind, ckpt["hyper_parameters"]["config"],
                               _strip_prefix(ckpt["state_dict"], "forecaster."), device,
                               _COMPUTE_DTYPES[dtype])
    except (KeyError, RuntimeError, TypeError, ValueError) as exc:
        raise ValueError(f"{path}: checkpoint does not match its {kind} model: {exc}") from None


def check_device(device: Any) -> torch.device:
    """A device that this torch has and that holds data (not "meta"), else a ValueError."""
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise ValueError(f"device must be a torch device such as 'cpu' or 'cuda:0', got "
                         f"{device!r} ({str(exc).splitlines()[0]})") from None
    if dev.type == "meta":
        raise ValueError("device 'meta' holds no data to predict with: use 'cpu' or an "
                         "accelerator")
    if dev.type != "cpu":
        backend = getattr(torch, dev.type, None)
        count = backend.device_count() if hasattr(backend, "device_count") else 0
        if not getattr(backend, "is_available", lambda: False)() or \
                (dev.index or 0) >= count:
            raise ValueError(f"device {str(dev)!r} is not available to this torch "
                             f"({torch.__version__}): {count} {dev.type} device(s) found")
    return dev


def build_predictor(kind: str, config: dict[str, Any], state: dict[str, torch.Tensor],
                    device: str | torch.device = "cpu",
                    dtype: torch.dtype = torch.float32) -> Predictor:
    """The predictor of a `kind` forecaster built from its config (a plain dict) with the
    weights `state` (its state dict)."""
    return Predictor(build_forecaster(kind, config, state).to(device), kind, dtype)
