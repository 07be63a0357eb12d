"""Streaming: one observation at a time at camera rate, a prediction whenever asked.

    s = p.session(t_start=t0)
    s.observe(t, xyz)                        # NaN row = a missed frame
    f = s.predict(pred_times, n_samples=30)  # = p.predict(times so far, obs so far, ...)

For the TVAE the first Linear of the encoder and of the past branch is a sum over grid steps of
W_t [x_t, m_t], so the session keeps those pre-activations and updates one step's term per
observation: an observation costs the same however many came before it, and a prediction
runs only the layers after the first. Other models keep the observations and predict from all.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from tvae.forecast import Forecast
from tvae.grid import grid_index
from tvae.query import GridQuery, as_array, check_seed

if TYPE_CHECKING:
    from tvae.predictor import Predictor


class Session:
    """Observations of one trajectory that starts at `t_start`, arriving in time order."""

    def __init__(self, predictor: Predictor, t_start: float) -> None:
        self.predictor = predictor
        checker = predictor.checker
        # t_start checked as predict() checks it: a query with no observations yet
        self.t_start = checker.observations(np.empty(0), np.empty((0, checker.dim)), t_start,
                                            "")[0]
        self.times: list[float] = []
        self.obs: list[np.ndarray] = []
        self._sampler = predictor.sampler()
        self._incremental = hasattr(self._sampler, "step_term")
        n, dim = checker.n_steps, checker.dim
        self._sums = np.zeros((n, dim))  # per grid step: sum and count of its observations
        self._counts = np.zeros(n, dtype=np.int64)
        if self._incremental:
            self._pre = self._sampler.b_in.clone()[None]  # (1, H): first-layer pre-activations

    def observe(self, t: float, xyz: Any) -> None:
        """Add one observation (D,) at time t, not before the previous one (NaN = missing).
        A rejected observation leaves the session as it was."""
        checker = self.predictor.checker
        t, xyz = as_array(t, "t"), as_array(xyz, "xyz")
        if t.size != 1 or xyz.ndim > 2 or (xyz.ndim == 2 and len(xyz) != 1):
            raise ValueError(f"observe takes one observation: a time and a position (D,), got "
                             f"times of shape {t.shape} and positions of shape {xyz.shape}")
        _, t_arr, y = checker.observations(t.reshape(1), np.atleast_2d(xyz), self.t_start, "")
        t = float(t_arr[0])
        if self.times and t < self.times[-1]:
            raise ValueError(f"observation at t = {t:.6f} s comes before the previous one at "
                             f"{self.times[-1]:.6f} s: a session takes them in time order")
        self.times.append(t)
        self.obs.append(y[0])
        if not np.isfinite(y[0]).all():
            return  # a missing observation changes nothing on the grid
        step = int(grid_index(t_arr, self.t_start, checker.dt)[0])  # in the grid: checked
        old = self._sums[step] / self._counts[step] if self._counts[step] else None
        self._sums[step] += y[0]
        self._counts[step] += 1
        if self._incremental:
            self._update(step, old, self._sums[step] / self._counts[step])

    def _update(self, step: int, old: np.ndarray | None, new: np.ndarray) -> None:
        """Replace grid step `step`'s term (its mean moved from `old` to `new`, in metres)."""
        sampler, device = self._sampler, self._pre.device
        with torch.inference_mode():
            self._pre += sampler.step_term(step, torch.from_numpy(new).to(device, torch.float32))
            if old is not None:
                self._pre -= sampler.step_term(step,
                                               torch.from_numpy(old).to(device, torch.float32))

    def predict(self, pred_times: Any, n_samples: int = 30, seed: int | None = None) -> Forecast:
        """The forecast from the observations so far, equal to `predictor.predict` on them."""
        p = self.predictor
        if not self._incremental:
            return p.predict(np.array(self.times), np.array(self.obs).reshape(-1, p.dim),
                             pred_times, n_samples, t_start=self.t_start, seed=seed)
        n_samples = p.check_samples(n_samples, 1)
        mask = self._counts > 0
        values = np.zeros_like(self._sums)
        values[mask] = self._sums[mask] / self._counts[mask, None]
        query = GridQuery(self.t_start, values, mask,
                          *p.checker.positions(pred_times, self.t_start, ""))
        return p.forecast([query], n_samples, check_seed(seed),
                          pre=(self._sampler, self._pre))[0]
