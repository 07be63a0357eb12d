"""Training any forecaster with Lightning: the loss, validation and test metrics, the optimiser.

One LightningModule serves every kind: the forecaster (`tvae.forecaster`) provides the loss and
the samples; gradient-free forecasters (physics) are fitted directly (`fit_directly`) and then
scored by the same validation and test steps.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import lightning as L
import numpy as np
import torch
from lightning.pytorch.strategies import Strategy

from tvae.checkpoint import FORMAT_KEY, FORMAT_VERSION
from tvae.finetune import Pretrained, with_scaling
from tvae.forecaster import build_forecaster
from tvae.streams import trajectory_seeds

# Validation: mean future error at these steps ahead of the last given observation.
VAL_HORIZONS = (1, 10, 50, 100, 150)
TEST_GIVEN = (10, 30, 50, 100)


# samples of the predicted mean in validation's errors (val/err_*): drawn every epoch, so fewer
# than evaluation's n_samples (the mean of 16 is off by a quarter of the samples' spread, the same
# draws every epoch: a fixed seed per batch)
VAL_SAMPLES = 16


class ForecastModule(L.LightningModule):
    """Trains (or fits) one forecaster and scores it on validation and test windows.

    kind, config: the forecaster (`tvae.forecaster.KINDS`) and its config fields; `data` (the
    DataModule's `DataSpec.as_dict()`) completes the config. optimizer, scheduler: Hydra
    partials taking the parameters / the optimizer (the scheduler reduces on val/loss);
    needed only for gradient training. val_given: grid steps given for val/err_*.
    init_from, refit_scaling, tracking_uri: start from a trained model (`tvae.finetune`); its
    weights are loaded when fitting starts, unless the run resumes from its own checkpoint,
    which holds every weight and the scaling (`resume_fine_tuning`).

    Logged every validation epoch: val/loss (and its terms), val/err_mean (mean Euclidean error
    of the predicted mean over all observed future steps given the first `val_given` steps, in
    metres) and val/err_h{h} (error h steps after the last given one). Under DDP these are the
    means over the windows (or scored steps) of every process, the same on each of them.
    """

    def __init__(
        self,
        kind: str,
        config: Mapping[str, Any],
        data: Mapping[str, Any] | None = None,
        optimizer: Callable[..., torch.optim.Optimizer] | None = None,
        scheduler: Callable[..., Any] | None = None,
        val_given: int = 30,
        init_from: str | None = None,
        refit_scaling: bool = False,
        tracking_uri: str | None = None,
    ) -> None:
        super().__init__()
        self.forecaster = build_forecaster(kind, {**(data or {}), **config})
        self.pretrained = Pretrained.of(self.forecaster, init_from, refit_scaling, tracking_uri)
        if isinstance(val_given, bool) or not isinstance(val_given, int) or val_given < 1:
            raise ValueError(f"val_given must be a positive integer, got {val_given!r}")
        n_steps = self.forecaster.config.n_steps
        if val_given >= n_steps:  # (validation would find it after the first epoch)
            raise ValueError(f"val_given = {val_given} (n_given) must be smaller than the "
                             f"model's horizon of {n_steps} grid steps: nothing would be left "
                             f"to forecast")
        self.kind = kind
        self.optimizer_factory, self.scheduler_factory = optimizer, scheduler
        # primitives only: checkpoints load with weights_only=True, without Hydra
        self.save_hyperparameters({"kind": kind, "config": self.forecaster.config.to_dict(),
                                   "val_given": val_given})

    @property
    def model_name(self) -> str:
        """The kind, with named variants told apart (run names, tags): tvae_ci, physics_paper."""
        variant = self.forecaster.config.variant
        return f"{self.kind}_{variant}" if variant else self.kind

    @property
    def trainable(self) -> bool:
        return any(p.requires_grad for p in self.parameters())

    def setup(self, stage: str) -> None:
        """Fine-tuning: the trained weights replace the fresh ones before the first step."""
        if stage == "fit" and self.pretrained is not None:
            self.forecaster = self.pretrained.load(self.kind, self.forecaster)
            self.hparams["config"] = self.forecaster.config.to_dict()

    def resume_fine_tuning(self, ckpt: dict[str, Any]) -> None:
        """A fine-tuning run resumed from its checkpoint `ckpt`: that holds every weight, and
        the scaling the run trains with, so the pre-trained model is not read again (its file
        may be gone)."""
        self.forecaster = build_forecaster(self.kind, with_scaling(
            self.forecaster.config.to_dict(), ckpt["hyper_parameters"]["config"]))
        self.hparams["config"] = self.forecaster.config.to_dict()
        self.pretrained = None

    def fit_directly(self, flights: Sequence[tuple[np.ndarray, np.ndarray]]) -> None:
        """Estimate a gradient-free forecaster from training flights (times, positions)."""
        self.forecaster = self.forecaster.fit(flights)
        self.hparams["config"] = self.forecaster.config.to_dict()

    # --- training loop --------------------------------------------------------------------------
    def training_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> torch.Tensor:
        terms = self.forecaster.loss_terms(batch)
        if not torch.isfinite(terms["loss"]):
            raise FloatingPointError(f"training loss is {terms['loss'].item()} at step "
                                     f"{self.global_step}; lower the learning rate?")
        size = len(batch["cut"])
        for name, value in terms.items():
            # under DDP: the mean over every process's windows (Lightning sums value x
            # batch_size and batch_size over processes at the epoch's end)
            self.log(f"train/{name}", value, batch_size=size, on_step=False, on_epoch=True,
                     prog_bar=name == "loss", sync_dist=True)
        return terms["loss"]

    def on_train_epoch_end(self) -> None:
        self._log_global("train/lr", self.optimizers().param_groups[0]["lr"])

    def on_validation_epoch_start(self) -> None:
        self._means = _EpochMeans()

    def validation_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> None:
        size = len(batch["cut"])
        for name, value in self.forecaster.loss_terms(batch).items():
            self._means.add(f"val/{name}", value.float() * size, size)
        given = self.hparams.val_given
        err, future = self.prediction_errors(batch, given, "validation")
        self._add_mean("val/err_mean", err, future)
        for h in VAL_HORIZONS:
            step = given + h - 1
            if step < err.shape[1]:
                self._add_mean(f"val/err_h{h}", err[:, step], future[:, step])

    def on_validation_epoch_end(self) -> None:
        logged = self._log_means(prog_bar=("val/loss", "val/err_mean"))
        if "val/err_mean" not in logged and not self.trainer.sanity_checking:
            raise ValueError(
                f"no validation flight has an observation after its first val_given = "
                f"{self.hparams.val_given} steps, so val/err_* cannot be scored: give longer "
                "flights or a smaller n_given")

    def on_test_epoch_start(self) -> None:
        self._means = _EpochMeans()

    def test_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> None:
        for n in TEST_GIVEN:
            if n < batch["mask"].shape[1]:
                err, future = self.prediction_errors(batch, n, "test")
                self._add_mean(f"test/err_given{n}", err, future)

    def on_test_epoch_end(self) -> None:
        self._log_means()

    def prediction_errors(
        self, batch: dict[str, torch.Tensor], n_given: int, stream: str, seed: int = 0,
        n_samples: int = VAL_SAMPLES,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Euclidean error of the predicted mean (B, T) given the first `n_given` steps, and the
        mask of observed future steps where it counts."""
        values, mask = batch["values"], batch["mask"]
        steps = torch.arange(mask.shape[1], device=mask.device)
        given = mask & (steps < n_given)
        # each window its own draws, from its index among all the windows (batch["window"]):
        # the same every epoch (common random numbers, for the best checkpoint) and whatever
        # the batches and processes (seeds from the batch had made windows share draws)
        gens = [torch.Generator(device=values.device).manual_seed(s)
                for s in trajectory_seeds(seed, batch["window"].tolist(), stream)]
        mean = self.forecaster.sample(values, given, n_samples, gens).mean(0)  # (B, T, D)
        err = torch.linalg.vector_norm(mean - values, dim=-1)
        return err, mask & (steps >= n_given)

    def _add_mean(self, name: str, err: torch.Tensor, where: torch.Tensor) -> None:
        """Count `err` where `where` holds into the epoch's mean `name` (also when nothing
        does: every process must hold the same metrics to reduce them together)."""
        self._means.add(name, torch.where(where, err.float(), 0.0).sum(), where.sum())

    def _log_means(self, prog_bar: Sequence[str] = ()) -> dict[str, torch.Tensor]:
        means = self._means.reduce(self.trainer.strategy)
        for name, value in means.items():
            self._log_global(name, value, prog_bar=name in prog_bar)
        return means

    def _log_global(self, name: str, value: torch.Tensor | float, **kw: Any) -> None:
        """Log a value that is already the same on every process. `sync_dist` says so to
        Lightning, which then reduces it once more: "max" of equal values is exact, a mean
        could round."""
        self.log(name, value, sync_dist=True, reduce_fx="max", **kw)

    # --- optimisation ---------------------------------------------------------------------------
    def configure_optimizers(self) -> dict:
        if self.optimizer_factory is None:
            raise ValueError(f"training a {self.kind} model needs model.optimizer (a Hydra "
                             "partial of a torch optimizer)")
        opt = self.optimizer_factory(self.parameters())
        if self.scheduler_factory is None:
            return {"optimizer": opt}
        sched = self.scheduler_factory(opt)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "monitor": "val/loss"}}

    # --- checkpoint -----------------------------------------------------------------------------
    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        checkpoint[FORMAT_KEY] = {"version": FORMAT_VERSION, "kind": self.kind}
        # lets `tvae-train ckpt_path=...` continue the same MLflow run
        checkpoint["mlflow_run_id"] = getattr(self.logger, "run_id", None)


class _EpochMeans:
    """Sums and counts of the means logged at the end of an evaluation epoch.

    Each process adds its own windows; `reduce` adds up the sums and counts of all processes
    in one all-reduce, so a mean weighs every window (or scored step) once, whichever process
    scored it, and every process gets the same values: the checkpoint and early-stopping
    callbacks of all processes decide alike.
    """

    def __init__(self) -> None:
        self.totals: dict[str, torch.Tensor] = {}

    def add(self, name: str, total: torch.Tensor, count: torch.Tensor | int) -> None:
        """Add a float32 sum of `count` values (summed in float32: bfloat16 would round)."""
        pair = torch.stack([total, torch.as_tensor(count, dtype=total.dtype, device=total.device)])
        self.totals[name] = self.totals[name] + pair if name in self.totals else pair

    def reduce(self, strategy: Strategy) -> dict[str, torch.Tensor]:
        """Global mean of each metric that some process could score (count > 0)."""
        names = sorted(self.totals)
        if not names:
            return {}
        sums = strategy.reduce(torch.stack([self.totals[n] for n in names]), reduce_op="sum")
        return {name: total / count for name, (total, count) in zip(names, sums, strict=True)
                if count > 0}
