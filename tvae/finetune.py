"""Starting training from a trained model (`model.init_from`): pre-train, then fine-tune.

The new forecaster must be the checkpoint's network — same kind, grid and sizes — so that every
weight has its place; anything else is an error that lists every difference. The weights were
learned on inputs standardised by the checkpoint's scaling, so that scaling is kept, provided
the new data's statistics are close to it (`LOC_TOLERANCE`, `SCALE_TOLERANCE`): data in other
units or another frame would otherwise be fed silently to a network that never saw anything
like it. With `refit_scaling` the standardisation is fitted to the new data instead (the first
layers then have to adapt during fine-tuning).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from tvae.anchor import FIELDS as ANCHOR_FIELDS
from tvae.checkpoint import FORMAT_KEY, read_checkpoint
from tvae.forecaster import build_forecaster

log = logging.getLogger(__name__)

# The kept scaling must suit the new data: per axis, its mean within LOC_TOLERANCE of the
# checkpoint's stds of the checkpoint's mean, its std within a factor SCALE_TOLERANCE. Loose
# enough for a few dozen flights (their spread is noisy, and narrower than a randomised
# simulation's), tight enough to catch other units or another frame.
LOC_TOLERANCE = 3.0
SCALE_TOLERANCE = 5.0
SCALING = ("loc", "scale")
# prediction settings, not the network: a calibrated checkpoint's latent temperature and an
# anchored one's physics anchor are not carried over (the fine-tuned model takes its configured
# ones and is calibrated and anchored anew)
NOT_COMPARED = ("latent_temperature", *ANCHOR_FIELDS)


@dataclass(frozen=True)
class Pretrained:
    """Where a fine-tuning run's weights come from: a checkpoint path or an MLflow run id (in
    `tracking_uri`). `ForecastModule` loads them when fitting starts, so that building a
    model from a config needs no file."""

    ref: str
    refit_scaling: bool = False
    tracking_uri: str | None = None

    @staticmethod
    def of(forecaster: torch.nn.Module, init_from: str | None, refit_scaling: bool = False,
           tracking_uri: str | None = None) -> Pretrained | None:
        """None without init_from; ValueError for a forecaster without weights (fitted
        directly), before anything is read."""
        if init_from is None:
            return None
        if not any(p.requires_grad for p in forecaster.parameters()):
            raise ValueError(f"model.init_from: a {type(forecaster).__name__} has no weights "
                             "to start from; it is fitted directly")
        return Pretrained(str(init_from), refit_scaling, tracking_uri)

    def load(self, kind: str, fresh: torch.nn.Module) -> torch.nn.Module:
        """`fresh` (built for the new data) with the checkpoint's weights, and its scaling
        unless refit_scaling; ValueError listing every difference if they do not fit."""
        from tvae.eval import resolve_model  # the one resolver of model references

        path, _ = resolve_model(self.ref, self.tracking_uri)
        ckpt = read_checkpoint(path)
        source_kind, source = ckpt[FORMAT_KEY]["kind"], ckpt["hyper_parameters"]["config"]
        target = fresh.config.to_dict()
        differences = ([f"kind: {source_kind} (checkpoint) vs {kind}"] if source_kind != kind
                       else _field_differences(source, target))
        if not self.refit_scaling:
            differences += _scaling_differences(source, target)
        if differences:
            raise ValueError(
                f"model.init_from={self.ref}: the checkpoint {path} does not fit this model: "
                + "; ".join(differences) + ". Use the checkpoint's model settings "
                "(model.config.*, data.horizon, data.rate_hz), or model.refit_scaling=true for "
                "data whose statistics differ.")
        forecaster = fresh if self.refit_scaling else build_forecaster(
            kind, with_scaling(target, source))
        state = {k.removeprefix("forecaster."): v for k, v in ckpt["state_dict"].items()
                 if k.startswith("forecaster.")}
        if self.refit_scaling:  # the new data's standardisation, the checkpoint's weights
            state.update({k: v for k, v in forecaster.state_dict().items()
                          if k.startswith("scaler.")})
        forecaster.load_state_dict(state)
        log.info("model starts from %s (%s scaling)", path,
                 "the new data's" if self.refit_scaling else "the checkpoint's")
        return forecaster


def with_scaling(config: Mapping[str, Any], source: Mapping[str, Any]) -> dict[str, Any]:
    """`config` with the standardisation of `source` (a checkpoint's config): what a
    fine-tuned model trains with unless refit_scaling."""
    return {**config, **{k: source[k] for k in SCALING}}


def _field_differences(source: Mapping[str, Any], target: Mapping[str, Any]) -> list[str]:
    """'field: checkpoint value vs new value' for every config field but the scaling."""
    fields = sorted((set(source) | set(target)) - set(SCALING) - set(NOT_COMPARED))
    return [f"{k}: {source.get(k)} (checkpoint) vs {target.get(k)}" for k in fields
            if source.get(k) != target.get(k)]


def _scaling_differences(source: Mapping[str, Any], target: Mapping[str, Any]) -> list[str]:
    """Axes whose new mean or std are far from the checkpoint's standardisation."""
    loc, scale = np.asarray(source["loc"]), np.asarray(source["scale"])
    new_loc, new_scale = np.asarray(target["loc"]), np.asarray(target["scale"])
    if loc.shape != new_loc.shape:
        return []  # already reported as a dim difference
    far = ((np.abs(new_loc - loc) > LOC_TOLERANCE * scale)
           | (new_scale > SCALE_TOLERANCE * scale) | (new_scale < scale / SCALE_TOLERANCE))
    return [f"scaling of axis {d}: mean {new_loc[d]:.3g} / std {new_scale[d]:.3g} in this data "
            f"vs {loc[d]:.3g} / {scale[d]:.3g} in the checkpoint" for d in np.flatnonzero(far)]
