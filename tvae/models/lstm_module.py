"""LightningModule that trains the recursive LSTM baseline with teacher forcing."""

from __future__ import annotations

from collections.abc import Sequence

import torch

from tvae.models.base import ForecastModule, data_hparams, optimiser_hparams
from tvae.nets.lstm import RecurrentForecaster


class LSTMModule(ForecastModule):
    """Next-step Gaussian NLL on the grid (missing steps masked out), Adam + reduce-on-plateau."""

    kind = "lstm"
    model_name = "lstm"

    def __init__(
        self,
        n_steps: int,
        dim: int,
        dt: float,
        loc: Sequence[float],
        scale: Sequence[float],
        hidden_size: int = 128,
        num_layers: int = 1,
        lr: float = 3e-3,
        weight_decay: float = 0.0,
        lr_factor: float = 0.8,
        lr_patience: int = 5,
        lr_min: float = 1e-7,
    ) -> None:
        super().__init__()
        for name, value in (("hidden_size", hidden_size), ("num_layers", num_layers)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        self.save_hyperparameters({
            **data_hparams(n_steps, dim, dt, loc, scale),
            "hidden_size": hidden_size, "num_layers": num_layers,
            **optimiser_hparams(lr, weight_decay, lr_factor, lr_patience, lr_min),
        })
        self.net = RecurrentForecaster.from_hparams(dict(self.hparams))

    def loss_terms(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        return self.net.loss_terms(batch)

    def sample_grid(self, values: torch.Tensor, mask: torch.Tensor, n_samples: int,
                    generator: torch.Generator | None = None) -> torch.Tensor:
        return self.net.sample(values, mask, n_samples, generator)
