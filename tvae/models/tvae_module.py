"""LightningModule that trains a `TrajectoryVAE` on the negative ELBO."""

from __future__ import annotations

from collections.abc import Sequence

import torch

from tvae.models.base import ForecastModule, check_sizes, data_hparams, optimiser_hparams
from tvae.nets.tvae import TrajectoryVAE


class TVAEModule(ForecastModule):
    """TVAE (full, or CI with `conditional_independence=True`), Adam + reduce-on-plateau.

    The first five arguments describe the data and come from the DataModule's `model_kwargs()`.
    """

    kind = "tvae"

    def __init__(
        self,
        n_steps: int,
        dim: int,
        dt: float,
        loc: Sequence[float],
        scale: Sequence[float],
        latent_dim: int = 64,
        encoder_hidden: Sequence[int] = (512, 128),
        decoder_hidden: Sequence[int] = (512, 128),
        decoder_out_hidden: Sequence[int] = (1024,),
        conditional_independence: bool = False,
        lr: float = 1e-3,
        weight_decay: float = 0.0,
        lr_factor: float = 0.8,
        lr_patience: int = 5,
        lr_min: float = 1e-7,
    ) -> None:
        super().__init__()
        if not isinstance(latent_dim, int) or latent_dim < 1:
            raise ValueError(f"latent_dim must be a positive integer, got {latent_dim}")
        self.save_hyperparameters({
            **data_hparams(n_steps, dim, dt, loc, scale),
            "latent_dim": latent_dim,
            "encoder_hidden": check_sizes("encoder_hidden", encoder_hidden),
            "decoder_hidden": check_sizes("decoder_hidden", decoder_hidden),
            "decoder_out_hidden": check_sizes("decoder_out_hidden", decoder_out_hidden),
            "conditional_independence": bool(conditional_independence),
            **optimiser_hparams(lr, weight_decay, lr_factor, lr_patience, lr_min),
        })
        self.net = TrajectoryVAE.from_hparams(dict(self.hparams))

    @property
    def model_name(self) -> str:
        return "tvae_ci" if self.hparams.conditional_independence else "tvae"

    def loss_terms(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        return self.net.loss_terms(batch)

    def sample_grid(self, values: torch.Tensor, mask: torch.Tensor, n_samples: int,
                    generator: torch.Generator | None = None) -> torch.Tensor:
        return self.net.sample(values, mask, n_samples, generator)

