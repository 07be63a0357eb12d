"""Building blocks shared by the networks."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn


def mlp(sizes: Sequence[int], final_activation: bool = False) -> nn.Sequential:
    """Dense layers of the given widths with ReLU between them (and after the last if asked)."""
    layers: list[nn.Module] = []
    for i, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        layers.append(nn.Linear(n_in, n_out))
        if i < len(sizes) - 2 or final_activation:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class Standardizer(nn.Module):
    """Per-axis affine scaling fitted on training positions, kept as buffers in the checkpoint."""

    def __init__(
        self, dim: int, loc: Sequence[float] | None = None, scale: Sequence[float] | None = None
    ) -> None:
        super().__init__()
        loc_t = torch.zeros(dim) if loc is None else torch.as_tensor(loc, dtype=torch.float32)
        scale_t = torch.ones(dim) if scale is None else torch.as_tensor(scale, dtype=torch.float32)
        if loc_t.shape != (dim,) or scale_t.shape != (dim,):
            raise ValueError(f"loc and scale must have {dim} entries, got {loc} and {scale}")
        if not torch.isfinite(loc_t).all() or not (scale_t > 0).all():
            raise ValueError(f"loc must be finite and scale > 0, got {loc} and {scale}")
        self.register_buffer("loc", loc_t)
        self.register_buffer("scale", scale_t)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.loc) / self.scale

    def inverse(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.scale + self.loc


def gaussian_nll(
    y_hat: torch.Tensor, y: torch.Tensor, log_var: torch.Tensor, mask: torch.Tensor
) -> torch.Tensor:
    """-log N(y | ŷ, diag(exp(log_var))) summed over observed steps and dims.

    y_hat, y: (..., T, D); log_var: (D,) or broadcastable; mask: (..., T) → (...).
    """
    sq = (y - y_hat) ** 2 * torch.exp(-log_var)
    per_step = 0.5 * (sq + log_var + math.log(2 * math.pi)).sum(-1)  # (..., T)
    return (per_step * mask.to(per_step.dtype)).sum(-1)
