"""Training and evaluation batches: windows of the horizon's length, cut into past and future.

A batch is a dict of tensors in metres (the models standardise internally):
    values     (B, T, D)  the window's observations, zero where unobserved
    mask       (B, T)     which steps of the window were observed
    inputs     (B, T, D)  what the model is given: values, with outliers injected, zero elsewhere
    input_mask (B, T)     which steps are given: observed, before the cut, not dropped
    cut        (B,)       number of leading steps that form the past
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from datamodules.flights import GridFlights


@dataclass(frozen=True)
class Augmentation:
    """Corruption of the given past (missing frames, outliers) and rigid motion of the window.

    Outliers are uniform in [outlier_low, outlier_high] per axis (the data's range); rotation is
    about the vertical axis through the window's mean observed point, uniform in ±rotation_deg;
    translation is uniform in ±translation (m, per axis).
    """

    missing_rate: float = 0.0
    outlier_rate: float = 0.0
    outlier_low: tuple[float, ...] = ()
    outlier_high: tuple[float, ...] = ()
    rotation_deg: float = 0.0
    translation: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        for name in ("missing_rate", "outlier_rate"):
            rate = getattr(self, name)
            if not 0.0 <= rate < 1.0:
                raise ValueError(f"{name} must be in [0, 1), got {rate}")
        if self.outlier_rate > 0 and len(self.outlier_low) != len(self.outlier_high):
            raise ValueError("outlier_low and outlier_high must have one entry per dimension")
        if not 0.0 <= self.rotation_deg <= 180.0:
            raise ValueError(f"rotation_deg must be in [0, 180], got {self.rotation_deg}")
        if not all(0 <= t < math.inf for t in self.translation):  # (NaN compares False)
            raise ValueError(f"translation ranges must be finite and >= 0, got "
                             f"{self.translation}")

    def moves(self) -> bool:
        return self.rotation_deg > 0 or any(t > 0 for t in self.translation)

    def check_dim(self, dim: int) -> None:
        """Per-axis settings must have one entry per axis of the data: a shorter list would be
        broadcast silently or fail deep inside training."""
        if self.outlier_low and len(self.outlier_low) != dim:  # set from the data at setup
            raise ValueError(f"outlier ranges have {len(self.outlier_low)} entries, data has "
                             f"D = {dim}")
        if self.translation and len(self.translation) != dim:
            raise ValueError(f"translation has {len(self.translation)} entries: it needs one per "
                             f"position axis (D = {dim}) or none")
        if self.moves() and dim != 3:
            raise ValueError(f"rotation/translation augmentation needs 3-D positions, data has "
                             f"D = {dim}")


class WindowSampler:
    """Cuts random windows and cut points from grid flights, vectorised over the batch."""

    def __init__(self, flights: GridFlights, n_steps: int, augmentation: Augmentation) -> None:
        if n_steps < 2:
            raise ValueError(f"the horizon must have at least 2 steps, got {n_steps}")
        self.flights = flights
        self.n_steps = n_steps
        self.aug = augmentation
        self.aug.check_dim(flights.dim)

    def sample(
        self,
        idx: torch.Tensor,
        generator: torch.Generator,
        random_start: bool = True,
        cut: int | None = None,
        augment: bool = True,
    ) -> dict[str, torch.Tensor]:
        """Windows of flights `idx`: random start (else 0), cut at random (else at `cut`)."""
        spans = self.flights.spans[idx]
        batch = len(idx)
        T = self.n_steps
        if random_start:
            room = (spans - T).clamp(min=0) + 1
            start = (torch.rand(batch, generator=generator) * room).long()
        else:
            start = torch.zeros(batch, dtype=torch.long)
        steps = start[:, None] + torch.arange(T)  # (B, T)
        values = self.flights.values[idx[:, None], steps]  # (B, T, D)
        mask = self.flights.mask[idx[:, None], steps]  # (B, T)
        if cut is None:
            usable = torch.minimum(spans - start, torch.tensor(T))
            cuts = (torch.rand(batch, generator=generator) * usable).long()
        else:
            cuts = torch.full((batch,), cut, dtype=torch.long)
        if augment and self.aug.moves():
            values = self._move(values, mask, generator)
        input_mask = mask & (torch.arange(T) < cuts[:, None])
        inputs = values.clone()
        if augment and self.aug.missing_rate > 0:
            keep = torch.rand(batch, T, generator=generator) >= self.aug.missing_rate
            input_mask &= keep
        if augment and self.aug.outlier_rate > 0:
            hit = input_mask & (torch.rand(batch, T, generator=generator) < self.aug.outlier_rate)
            low = torch.tensor(self.aug.outlier_low, dtype=values.dtype)
            high = torch.tensor(self.aug.outlier_high, dtype=values.dtype)
            noise = low + (high - low) * torch.rand(values.shape, generator=generator)
            inputs = torch.where(hit[..., None], noise, inputs)
        inputs = inputs * input_mask[..., None]
        return {
            "values": values * mask[..., None],
            "mask": mask,
            "inputs": inputs,
            "input_mask": input_mask,
            "cut": cuts,
        }

    def _move(
        self, values: torch.Tensor, mask: torch.Tensor, generator: torch.Generator
    ) -> torch.Tensor:
        """Rotate each window about z through its mean observed point, then translate it."""
        batch = values.shape[0]
        weight = mask[..., None].float()
        centre = (values * weight).sum(1) / weight.sum(1).clamp(min=1)  # (B, 3)
        angle = (2 * torch.rand(batch, generator=generator) - 1) * math.radians(
            self.aug.rotation_deg
        )
        cos, sin = torch.cos(angle), torch.sin(angle)
        rel = values - centre[:, None]
        x = cos[:, None] * rel[..., 0] - sin[:, None] * rel[..., 1]
        y = sin[:, None] * rel[..., 0] + cos[:, None] * rel[..., 1]
        moved = torch.stack([x, y, rel[..., 2]], dim=-1) + centre[:, None]
        if self.aug.translation:
            span = torch.tensor(self.aug.translation, dtype=values.dtype)
            moved = moved + (2 * torch.rand(batch, 1, 3, generator=generator) - 1) * span
        return moved
