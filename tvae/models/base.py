"""What every trained forecaster shares: evaluation metrics, optimisation, checkpoint format."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import lightning as L
import torch

from tvae.checkpoint import FORMAT_KEY, FORMAT_VERSION, check_primitive

# Validation: mean future error given this many observations, and at these steps ahead of it.
VAL_GIVEN = 30
VAL_HORIZONS = (1, 10, 50, 100, 150)
TEST_GIVEN = (10, 30, 50, 100)


class ForecastModule(L.LightningModule):
    """Base LightningModule: subclasses set `kind`, implement `loss_terms` and `sample_grid`.

    Logged every validation epoch: val/loss (and its terms), val/err_mean (mean Euclidean error
    of the predicted mean over all observed future steps given the first VAL_GIVEN steps, in
    data units) and val/err_h{h} (error h steps after the last given one).
    """

    kind = "base"

    def __init__(self) -> None:
        super().__init__()

    # --- to implement ---------------------------------------------------------------------------
    def loss_terms(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        raise NotImplementedError

    def sample_grid(self, values: torch.Tensor, mask: torch.Tensor, n_samples: int,
                    generator: torch.Generator | None = None) -> torch.Tensor:
        """Trajectories given the past on the grid: (B, T, D), (B, T) → (S, B, T, D)."""
        raise NotImplementedError

    # --- training loop --------------------------------------------------------------------------
    def training_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> torch.Tensor:
        terms = self.loss_terms(batch)
        if not torch.isfinite(terms["loss"]):
            raise FloatingPointError(f"training loss is {terms['loss'].item()} at step "
                                     f"{self.global_step}; lower the learning rate?")
        size = len(batch["cut"])
        for name, value in terms.items():
            self.log(f"train/{name}", value, batch_size=size, on_step=False, on_epoch=True,
                     prog_bar=name == "loss")
        return terms["loss"]

    def on_train_epoch_end(self) -> None:
        self.log("train/lr", self.optimizers().param_groups[0]["lr"])

    def validation_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> None:
        size = len(batch["cut"])
        for name, value in self.loss_terms(batch).items():
            self.log(f"val/{name}", value, batch_size=size, prog_bar=name == "loss")
        err, future = self.prediction_errors(batch, VAL_GIVEN, batch_idx)
        self._log_mean("val/err_mean", err, future, prog_bar=True)
        for h in VAL_HORIZONS:
            step = VAL_GIVEN + h - 1
            if step < err.shape[1]:
                self._log_mean(f"val/err_h{h}", err[:, step], future[:, step])

    def test_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> None:
        for n in TEST_GIVEN:
            if n < batch["mask"].shape[1]:
                err, future = self.prediction_errors(batch, n, batch_idx)
                self._log_mean(f"test/err_given{n}", err, future)

    def prediction_errors(
        self, batch: dict[str, torch.Tensor], n_given: int, seed: int, n_samples: int = 16
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Euclidean error of the predicted mean (B, T) given the first `n_given` steps, and the
        mask of observed future steps where it counts."""
        values, mask = batch["values"], batch["mask"]
        steps = torch.arange(mask.shape[1], device=mask.device)
        given = mask & (steps < n_given)
        gen = torch.Generator(device=values.device).manual_seed(seed)
        mean = self.sample_grid(values, given, n_samples, gen).mean(0)  # (B, T, D)
        err = torch.linalg.vector_norm(mean - values, dim=-1)
        return err, mask & (steps >= n_given)

    def _log_mean(self, name: str, err: torch.Tensor, where: torch.Tensor, **kw: Any) -> None:
        count = int(where.sum())
        if count:
            self.log(name, err[where].mean(), batch_size=count, **kw)

    # --- optimisation ---------------------------------------------------------------------------
    def configure_optimizers(self) -> dict:
        hp = self.hparams
        opt = torch.optim.Adam(self.parameters(), lr=hp.lr, weight_decay=hp.weight_decay)
        sched = torch.optim.lr_scheduler.ReduceLROnPlateau(
            opt, factor=hp.lr_factor, patience=hp.lr_patience, min_lr=hp.lr_min
        )
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "monitor": "val/loss"}}

    # --- checkpoint -----------------------------------------------------------------------------
    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        check_primitive(dict(self.hparams), "hyper_parameters")
        checkpoint[FORMAT_KEY] = {"version": FORMAT_VERSION, "kind": self.kind}
        # lets `tvae-train ckpt_path=...` continue the same MLflow run
        checkpoint["mlflow_run_id"] = getattr(self.logger, "run_id", None)


def data_hparams(
    n_steps: int, dim: int, dt: float, loc: Sequence[float], scale: Sequence[float]
) -> dict[str, Any]:
    """The DataModule's description of the data (`model_kwargs()`), as checkpoint primitives."""
    return {"n_steps": int(n_steps), "dim": int(dim), "dt": float(dt),
            "loc": [float(v) for v in loc], "scale": [float(v) for v in scale]}


def optimiser_hparams(
    lr: float, weight_decay: float, lr_factor: float, lr_patience: int, lr_min: float
) -> dict[str, Any]:
    """Checked Adam + reduce-on-plateau settings shared by the trained models."""
    if not lr > 0 or weight_decay < 0 or not 0 < lr_factor < 1 or lr_patience < 0 or lr_min < 0:
        raise ValueError(
            f"bad optimiser settings: lr={lr} (> 0), weight_decay={weight_decay} (>= 0), "
            f"lr_factor={lr_factor} (in (0, 1)), lr_patience={lr_patience} (>= 0), "
            f"lr_min={lr_min} (>= 0)"
        )
    return {"lr": float(lr), "weight_decay": float(weight_decay), "lr_factor": float(lr_factor),
            "lr_patience": int(lr_patience), "lr_min": float(lr_min)}


def check_sizes(name: str, sizes: Sequence[int]) -> list[int]:
    """Layer widths from a config: a non-empty list of positive integers, as a plain list."""
    sizes = list(sizes)
    if not sizes or not all(isinstance(s, int) and s > 0 for s in sizes):
        raise ValueError(f"{name} must be a list of positive integers, got {sizes}")
    return sizes
