"""The physics baseline behind the same training path: `tvae-train model=physics`.

Nothing is learned by gradient descent. At the start of fitting, the drag coefficient, bounce
factors and table height are estimated from the training flights (if `fit_parameters`), then one
validation pass scores the model and the checkpoint stores the parameters as hyperparameters.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from tvae.models.base import ForecastModule
from tvae.nets.physics import PhysicsForecaster
from tvae.physics_fit import fit_ball_physics


class PhysicsModule(ForecastModule):
    kind = "physics"
    model_name = "physics"

    def __init__(
        self,
        n_steps: int,
        dim: int,
        dt: float,
        loc: Sequence[float],
        scale: Sequence[float],
        drag: float = 0.15,
        bounce: Sequence[float] = (0.9, 0.9, 0.9),
        table_z: float = 0.0,
        max_bounces: int = 1,
        fit_parameters: bool = True,
        n_fit: int = 30,
        degree: int = 2,
        prior_var: float = 100.0,
        noise_std: float = 0.01,
        integration_stride: int = 8,
    ) -> None:
        super().__init__()
        if dim != 3:
            raise ValueError(f"the physics model needs 3-D positions (x, y, z), data has D = {dim}")
        self.automatic_optimization = False
        self.save_hyperparameters(
            {
                "n_steps": int(n_steps), "dim": 3, "dt": float(dt),
                "drag": float(drag), "bounce": [float(b) for b in bounce],
                "table_z": float(table_z), "max_bounces": int(max_bounces),
                "fit_parameters": bool(fit_parameters), "n_fit": int(n_fit),
                "degree": int(degree), "prior_var": float(prior_var),
                "noise_std": float(noise_std), "integration_stride": int(integration_stride),
            }
        )
        self.forecaster = PhysicsForecaster.from_hparams(dict(self.hparams))
        # a parameter for Lightning to place and "optimise"; it carries nothing
        self._device_anchor = torch.nn.Parameter(torch.zeros(()), requires_grad=False)

    def on_fit_start(self) -> None:
        if not self.hparams.fit_parameters:
            return
        flights = self.trainer.datamodule.train_flights
        fitted = fit_ball_physics([(f.times, f.positions) for f in flights],
                                  max_bounces=self.hparams.max_bounces)
        self.hparams.update(drag=fitted.drag, bounce=list(fitted.bounce),
                            table_z=fitted.table_z, fit_parameters=False)
        self.forecaster = PhysicsForecaster.from_hparams(dict(self.hparams))

    def configure_optimizers(self) -> torch.optim.Optimizer:
        # a no-op step per epoch: Lightning only checkpoints when the global step advances
        return torch.optim.SGD([self._device_anchor], lr=0.0)

    def training_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> None:
        self.optimizers().step()

    def on_train_epoch_end(self) -> None:
        """Log the parameters in use (fitted or configured)."""
        hp = self.hparams
        self.log_dict({"fit/drag": hp.drag, "fit/table_z": hp.table_z,
                       **{f"fit/bounce_{a}": b for a, b in zip("xyz", hp.bounce, strict=True)}})

    def loss_terms(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Predictive NLL of the observed future after each window's cut (diagonal Gaussian of
        the samples, plus the assumed sensor noise), per trajectory."""
        values, mask = batch["values"], batch["mask"]
        cut = torch.clamp(batch["cut"], min=self.forecaster.min_observations)
        steps = torch.arange(mask.shape[1], device=mask.device)
        given = mask & (steps < cut[:, None])
        usable = given.sum(1) >= self.forecaster.min_observations
        values, mask, given, cut = values[usable], mask[usable], given[usable], cut[usable]
        samples = self.forecaster.sample(values, given, 16)
        var = samples.var(0) + self.hparams.noise_std**2  # (B, T, D)
        sq = (values - samples.mean(0)) ** 2 / var
        per_step = 0.5 * (sq + torch.log(var) + math.log(2 * math.pi)).sum(-1)
        future = mask & (steps >= cut[:, None])
        nll = (per_step * future).sum(-1).mean()
        return {"loss": nll, "nll": nll}

    def sample_grid(self, values: torch.Tensor, mask: torch.Tensor, n_samples: int,
                    generator: torch.Generator | None = None) -> torch.Tensor:
        return self.forecaster.sample(values, mask, n_samples, generator)

