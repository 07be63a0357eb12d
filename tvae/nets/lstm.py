"""LSTM baseline: next-step prediction, trained with teacher forcing, predicting recursively.

Shapes: B trajectories, S samples, T grid steps, D dimensions. Positions in and out in data
units; standardised inside. Step t's input is the observation at t-1 and its mask flag (zeros
with flag 0 when unobserved, and before the first step); its output, added to that input, is
the prediction of step t. Steps up to a trajectory's first observation have no past to be
predicted from: they are neither trained nor predictions (it needs one given observation).
At prediction time the given observations are fed as in training; after the last one the model
feeds back its own prediction plus Gaussian noise at the learned noise scale, one step at a time:
the recursion whose errors accumulate, which is what this baseline is here to show.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from tvae.forecaster import ForecasterConfig, TooFewObservationsError, sampled_steps
from tvae.nets.common import Standardizer, gaussian_nll
from tvae.streams import FreshStream, Seeded, batch_normal, torch_stream

CELL_ROWS = 512  # up to this many rows (samples × trajectories), recursion steps by cells


DIFFERENCE_SPAN = 0.1  # s: a difference input is the standardised displacement over this time


@dataclass(frozen=True)
class LSTMConfig(ForecasterConfig):
    """difference_input: each step also gets the difference of its input from the previous
    one (as a displacement over DIFFERENCE_SPAN, with a flag: both inputs observed). A
    velocity from ~1 cm-noisy absolute positions takes the LSTM many epochs to learn to form;
    given the differences, it filters them. Off for checkpoints saved without it."""

    hidden_size: int = 128
    num_layers: int = 1
    difference_input: bool = False

    def validate(self) -> None:
        for name in ("hidden_size", "num_layers"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be a positive integer, got {getattr(self, name)}")


class RecurrentForecaster(nn.Module):
    Config = LSTMConfig
    min_observations = 1  # it predicts each step from the ones before

    def __init__(self, config: LSTMConfig) -> None:
        super().__init__()
        self.config = config
        self.n_steps, self.dim = config.n_steps, config.dim
        self.scaler = Standardizer(config.dim, config.loc, config.scale)
        self.differences = config.difference_input
        self.diff_gain = DIFFERENCE_SPAN / config.dt
        width = (config.dim + 1) * (2 if self.differences else 1)
        self.lstm = nn.LSTM(width, config.hidden_size, config.num_layers, batch_first=True)
        self.out = nn.Linear(config.hidden_size, config.dim)
        # one-step noise starts at ~5 % of the data's std: a step moves a few per cent of it,
        # and Adam would need thousands of steps to walk the log-variance down from 0
        self.log_noise = nn.Parameter(torch.full((config.dim,), -6.0))
        # unseeded sampling draws from a stream of its own per device (`tvae.streams`), not
        # from torch's global generator: a forked worker or a torch.manual_seed elsewhere
        # would otherwise repeat its "random" samples
        self._streams: dict[torch.device, FreshStream[torch.Generator]] = {}

    def _shifted_inputs(self, values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """(B, T, D), (B, T) → (B, T, F): step t holds observation t-1 and its flag (F = D+1),
        then, with difference inputs, its difference from observation t-2 (F = 2(D+1))."""
        m = mask.to(values.dtype)[..., None]
        x = _delayed(torch.cat([self.scaler.forward(values) * m, m], dim=-1))  # (B, T, D+1)
        return self._with_difference(x, _delayed(x)) if self.differences else x

    def _with_difference(self, x: torch.Tensor, before: torch.Tensor) -> torch.Tensor:
        """Inputs (..., D+1) and the previous step's → (..., 2(D+1)) with their difference."""
        both = x[..., self.dim:] * before[..., self.dim:]  # (..., 1): both observed
        diff = (x[..., :self.dim] - before[..., :self.dim]) * (both * self.diff_gain)
        return torch.cat([x, diff, both], dim=-1)

    def loss_terms(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Teacher-forced Gaussian NLL of every observed step of the window that follows an
        observed one, per trajectory.

        A window's first observation has no past to be predicted from: its error is the spread
        of launch positions (~1 m), not a step's (~1 cm). Scored with the rest, it dominated
        the learned one-step noise (5x too wide: the roll-outs' noise) and the gradients."""
        values, mask = batch["values"], batch["mask"]
        inputs = self._shifted_inputs(values, mask)
        h, _ = self.lstm(inputs)
        y_hat = self._predict(inputs, h)  # (B, T, D), standardised
        follows = mask & (mask.cumsum(1) > 1)  # (B, T): observed, after an observed step
        nll = gaussian_nll(y_hat, self.scaler.forward(values), self.log_noise, follows).mean()
        return {"loss": nll, "nll": nll}

    @torch.no_grad()
    def sample(
        self,
        values: torch.Tensor,
        mask: torch.Tensor,
        n_samples: int,
        generator: Seeded | None = None,
        n_steps: int | None = None,
    ) -> torch.Tensor:
        """(B, T, D) + (B, T) given past → (S, B, T, D) recursive roll-outs in data units, or
        their first `n_steps` steps only (the roll-out stops there; the noise of every step is
        drawn all the same, so the steps equal the whole grid's).

        Up to a trajectory's last given step its inputs are as in training (observations, or
        zeros with flag 0 where missing); after it, each step's sample is the next input.
        Steps whose inputs are all known are run in one LSTM call, the rest one step at a time.
        Seeded, every trajectory gets the same step noise, or its own with one generator per
        trajectory (see `Forecaster.sample`).
        """
        batch, T = mask.shape
        n_out = sampled_steps(n_steps, T)
        if not mask.any(1).all():
            raise TooFewObservationsError("the LSTM needs at least 1 observation: it predicts "
                                          "each step from the ones before")
        steps = torch.arange(T, device=mask.device)
        last = torch.where(mask, steps, -1).max(dim=1).values.repeat(n_samples)  # (S·B,)
        x = self._shifted_inputs(values, mask).repeat(n_samples, 1, 1)  # (S·B, T, F)
        fresh = None
        if generator is None:
            if x.device not in self._streams:
                self._streams[x.device] = torch_stream(x.device)
            fresh = self._streams[x.device].get()
        eps = batch_normal((n_samples, batch, T, self.dim), generator, x.device,
                           fresh).flatten(0, 1)  # (S·B, T, D)
        noise = torch.exp(0.5 * self.log_noise) * eps
        out = torch.empty(x.shape[0], T, self.dim, device=x.device)  # (S·B, T, D)
        known = min(int(last.min()) + 2, T)  # inputs of steps < known need no feedback
        h, state = self.lstm(x[:, :known])
        out[:, :known] = self._predict(x[:, :known], h) + noise[:, :known]
        step = self._stepper(state, len(x))
        width = self.dim + 1
        before = x[:, known - 1, :width]  # the previous step's input (known >= 2)
        for t in range(known, n_out):
            fed = torch.cat([out[:, t - 1], torch.ones_like(out[:, t - 1, :1])], dim=-1)
            inp = torch.where((t - 1 > last)[:, None], fed, x[:, t, :width])  # (S·B, D+1)
            if self.differences:
                inp, before = self._with_difference(inp, before), inp
            out[:, t] = self._predict(inp, step(inp)) + noise[:, t]
        return self.scaler.inverse(out[:, :n_out]).unflatten(0, (n_samples, batch))

    def _stepper(self, state: tuple[torch.Tensor, torch.Tensor], rows: int):
        """One recursion step from the LSTM's (L, N, H) state: input (N, D+1) → the top
        layer's output (N, H), keeping the state. Up to CELL_ROWS rows through the layers as
        LSTMCells sharing the LSTM's parameters (half the cost of a length-1 nn.LSTM call at
        30 rows, 30 × 128 measured); beyond, nn.LSTM, whose fused kernel is then faster."""
        if rows > CELL_ROWS:
            current = [state]

            def lstm_step(inp: torch.Tensor) -> torch.Tensor:
                h, current[0] = self.lstm(inp[:, None], current[0])
                return h[:, 0]
            return lstm_step
        cells = []
        for k in range(self.lstm.num_layers):
            width = self.lstm.input_size if k == 0 else self.lstm.hidden_size
            cell = nn.LSTMCell(width, self.lstm.hidden_size, device="meta")  # no allocation
            for name in ("weight_ih", "weight_hh", "bias_ih", "bias_hh"):
                setattr(cell, name, getattr(self.lstm, f"{name}_l{k}"))
            cells.append(cell)
        layers = [(state[0][k], state[1][k]) for k in range(len(cells))]

        def cell_step(inp: torch.Tensor) -> torch.Tensor:
            top = inp
            for k, cell in enumerate(cells):
                layers[k] = cell(top, layers[k])
                top = layers[k][0]
            return top
        return cell_step

    def _predict(self, inputs: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        """Next position = previous input position + a learned increment (standardised)."""
        return inputs[..., : self.dim] + self.out(h)

    @property
    def noise_var(self) -> torch.Tensor:
        """Learned one-step noise variance per axis (D,), in data units squared."""
        return torch.exp(self.log_noise) * self.scaler.scale**2


def _delayed(x: torch.Tensor) -> torch.Tensor:
    """(B, T, F) → the same one step later: step t holds step t-1, step 0 zeros."""
    return torch.cat([torch.zeros_like(x[:, :1]), x[:, :-1]], dim=1)
