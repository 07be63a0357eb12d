"""Anchoring a TVAE's forecast to the ball model's: their means blended by the number of given
observations, with weights fitted on validation flights.

On recorded flights the TVAE and the fitted ball model fail in different places: the physics
fit is poor from a few observations far ahead, the TVAE's decoder cannot match the precision
of a ball model fitted to a hundred observations over the short rest of a flight, and their
errors are weakly correlated in between. An anchored TVAE keeps its samples' spread around
their mean and moves that mean, per trajectory with n given observations, to

    w(n) · mean(TVAE samples) + (1 − w(n)) · physics point forecast,

the physics forecast being the ball model flown from its polynomial fit's posterior mean
state (`PhysicsForecaster.mean_path`). w is given at knots of n (linear in between, the end
knots' weights beyond them; 1, the TVAE alone, below the fit's minimum of observations), each
knot's weight the least-squares blend of the validation flights' future positions, in [0, 1].
The ball model's drag, bounce factors and table height are fitted on the training flights. Like
the temperature (`tvae.calibration`) it is post-hoc: a few numbers of the checkpoint's config,
fitted after training and before the temperature, which is then calibrated for the blend.

    tvae-train ... anchor.enabled=true       # after training, into best.ckpt (experiment=real_mpi)
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from tvae import metrics
from tvae.checkpoint import read_checkpoint
from tvae.physics.forecaster import PhysicsConfig, PhysicsForecaster
from tvae.predictor import Predictor, build_predictor

log = logging.getLogger(__name__)

Flights = Sequence[tuple[np.ndarray, np.ndarray]]
# the TVAE config's fields that hold the anchor; no knots: not anchored
FIELDS = ("anchor_given", "anchor_weight", "anchor_drag", "anchor_bounce", "anchor_table_z")
UNANCHORED = {"anchor_given": [], "anchor_weight": []}
GIVEN = (10, 20, 30, 50, 75, 100)  # default knots (conf/anchor/default.yaml has the same)


class AnchorError(ValueError):
    """The anchor cannot be fitted: wrong model kind, no ball model, no usable flights."""


@dataclass(frozen=True, eq=False)
class PhysicsAnchor:
    """The ball model and the TVAE's weight at knots of the number of given observations."""

    physics: PhysicsForecaster
    given: np.ndarray  # (K,) increasing numbers of given observations
    weight: np.ndarray  # (K,) the TVAE's weight there, in [0, 1]

    @staticmethod
    def of(config: Any) -> PhysicsAnchor | None:
        """The anchor a TVAE config describes (its `anchor_*` fields), None without knots."""
        if not config.anchor_given:
            return None
        physics = PhysicsForecaster(PhysicsConfig(
            n_steps=config.n_steps, dim=config.dim, dt=config.dt, loc=config.loc,
            scale=config.scale, drag=config.anchor_drag, bounce=config.anchor_bounce,
            table_z=config.anchor_table_z, fit_parameters=False))
        return PhysicsAnchor(physics, np.array(config.anchor_given, dtype=np.float64),
                             np.array(config.anchor_weight, dtype=np.float64))

    def weights(self, n_given: np.ndarray) -> np.ndarray:
        """The TVAE's weight (B,) for trajectories with n_given (B,) observations (observed
        grid steps: observations that share a step count once)."""
        w = np.interp(n_given, self.given, self.weight)
        return np.where(n_given >= self.physics.min_observations, w, 1.0)

    def apply(self, samples: torch.Tensor, values: torch.Tensor, mask: torch.Tensor,
              steps: np.ndarray | None = None) -> torch.Tensor:
        """TVAE samples (S, B, R, D) at grid `steps` (R,) (None: the whole grid) of the
        trajectories given by values (B, T, D) and mask (B, T) → the same samples, each
        trajectory's moved so that their mean is the blend."""
        w = self.weights(mask.sum(1).cpu().numpy())
        rows = np.flatnonzero(w < 1)
        if not len(rows):
            return samples
        idx = torch.from_numpy(rows).to(samples.device)
        # (b, T', D) float64: the ball flies only to the last step asked for
        path = self.physics.mean_path(values[idx], mask[idx],
                                      None if steps is None else int(steps[-1]) + 1)
        target = path if steps is None else path[:, steps]  # (b, R, D)
        # in float64 on the CPU, trajectory by trajectory: the same bits whatever the batch
        part = samples.index_select(1, idx).cpu().double().numpy()  # (S, b, R, D)
        moved = part + ((1 - w[rows])[:, None, None] * (target - part.mean(0)))[None]
        return samples.index_copy(1, idx, torch.from_numpy(moved).to(samples.device,
                                                                      samples.dtype))


@dataclass(frozen=True)
class AnchorFit:
    """Fitted anchor fields, and the validation error (mean Euclidean, metres) per knot of
    the TVAE alone, the physics forecast alone and the blend."""

    fields: dict[str, Any]
    errors: dict[str, tuple[float, ...]]
    n_flights: int

    def metrics(self, prefix: str = "anchor/") -> dict[str, float]:
        out = {}
        for i, n in enumerate(self.fields["anchor_given"]):
            out[f"{prefix}weight_given{n}"] = self.fields["anchor_weight"][i]
            out.update({f"{prefix}val_err_{name}_given{n}": err[i]
                        for name, err in self.errors.items()})
        return out

    def describe(self) -> str:
        f = self.fields
        knots = ", ".join(
            f"{n}: w {w:.2f} ({t:.4f} / {p:.4f} → {b:.4f} m)" for n, w, t, p, b in zip(
                f["anchor_given"], f["anchor_weight"], *self.errors.values(), strict=True))
        return (f"physics anchor (drag {f['anchor_drag']:.4g}, bounce "
                f"{[round(b, 3) for b in f['anchor_bounce']]}, table {f['anchor_table_z']:.4f} "
                f"m) on {self.n_flights} validation flights, given n: TVAE weight (validation "
                f"error TVAE / physics → blend): {knots}")


def fit_anchor(config: dict[str, Any], state: dict[str, Any], train_flights: Flights,
               val_flights: Flights, given: Sequence[int] = GIVEN,
               n_samples: int = 30, seed: int = 0) -> AnchorFit:
    """The anchor of a TVAE (config and forecaster state dict; any anchor it has is
    replaced): the ball model fitted on `train_flights`, the weights at `given` on
    `val_flights` (knots no validation flight is long enough for are left out)."""
    if not val_flights:
        raise AnchorError("the physics anchor is fitted on validation flights, and there are none")
    if int(n_samples) < 2:
        raise AnchorError(f"anchor.n_samples must be at least 2, got {n_samples}")
    spec = {k: config[k] for k in ("n_steps", "dim", "dt", "loc", "scale")}
    try:
        ball = PhysicsForecaster(PhysicsConfig(**spec)).fit(train_flights).config
    except ValueError as exc:
        raise AnchorError(f"no ball model to anchor to: {exc}") from None
    fields = {"anchor_drag": ball.drag, "anchor_bounce": list(ball.bounce),
              "anchor_table_z": ball.table_z}

    def predictor(extra: dict[str, Any]) -> Predictor:
        return build_predictor("tvae", {**config, **fields, **extra}, state)

    tvae = predictor(UNANCHORED)
    knots = sorted({int(n) for n in given if int(n) >= ball.degree + 1})
    if not knots:
        raise AnchorError(f"anchor.given needs numbers of given observations of at least "
                          f"{ball.degree + 1} (what the ball model's fit needs), got {list(given)}")
    # a forecast's mean with weight 0 is the physics forecast at its times
    physics = predictor({"anchor_given": knots, "anchor_weight": [0.0] * len(knots)})
    kept, weights, errors = [], [], {"tvae": [], "physics": [], "anchored": []}
    for n in knots:
        try:
            queries = metrics.usable_flights(val_flights, tvae.horizon, n)
        except ValueError:
            continue
        m_tvae, m_phys, truth = ([] for _ in range(3))
        try:
            for (_, f_tvae, y, _), (_, f_phys, _, _) in zip(
                    metrics.forecast_usable(tvae, queries, n, n_samples, seed, stream="anchor"),
                    metrics.forecast_usable(physics, queries, n, n_samples, seed,
                                            stream="anchor"), strict=True):
                m_tvae.append(f_tvae.mean)
                m_phys.append(f_phys.mean)
                truth.append(y)
        except ValueError as exc:  # e.g. a diverged TVAE: the forecast is not finite
            raise AnchorError(f"the validation forecasts given {n} failed: {exc}") from None
        mt, mp, y = (np.concatenate(a).astype(np.float64) for a in (m_tvae, m_phys, truth))
        gap = mt - mp
        denom = float((gap * gap).sum())
        w = float(np.clip(((y - mp) * gap).sum() / denom, 0.0, 1.0)) if denom > 0 else 1.0
        kept.append(n)
        weights.append(w)
        for name, mean in (("tvae", mt), ("physics", mp), ("anchored", mp + w * gap)):
            errors[name].append(float(np.linalg.norm(y - mean, axis=1).mean()))
    if not kept:
        raise AnchorError(f"no validation flight has more than min(given) = {knots[0]} "
                          f"observations inside the horizon: give smaller anchor.given")
    n_flights = len(metrics.usable_flights(val_flights, tvae.horizon, kept[0]))
    fields.update(anchor_given=kept, anchor_weight=weights)
    return AnchorFit(fields, {k: tuple(v) for k, v in errors.items()}, n_flights)


def anchor_checkpoint(ckpt_path: str | Path, out: str | Path | None, train_flights: Flights,
                      val_flights: Flights, given: Sequence[int] = GIVEN,
                      n_samples: int = 30, seed: int = 0) -> AnchorFit:
    """Fit the anchor of the TVAE checkpoint at `ckpt_path` and write the checkpoint with it
    to `out` (atomically; None: write nothing)."""
    from tvae.calibration import CalibrationError, tvae_parts  # these two import Lightning
    from tvae.checkpointing import save_atomically  # and Hydra: not for loading a predictor

    ckpt = read_checkpoint(ckpt_path)
    try:
        config, state = tvae_parts(ckpt, str(ckpt_path), "physics anchor")
    except CalibrationError as exc:
        raise AnchorError(str(exc)) from None
    result = fit_anchor(config, state, train_flights, val_flights, given, n_samples, seed)
    if out is not None:
        ckpt["hyper_parameters"]["config"] = {**config, **result.fields}
        save_atomically(ckpt, out)
    return result
