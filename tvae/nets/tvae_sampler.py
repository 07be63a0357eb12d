"""The TVAE's sampling path for prediction: the same functions as `TrajectoryVAE.encode` and
`decode`, with weights laid out once for the fewest, fastest operations.

A prediction for one trajectory is ~10 small matrix products and one large one (the output
layer, 30 samples × 1024 × 3·R); at sub-millisecond budgets the per-operation overhead of
nn.Module calls and layout copies costs as much as the arithmetic. So the sampler keeps:
- the encoder's and the past branch's first layers as one (T·(D+1), H_e + H_p) matrix with
  the standardisation folded in, of which a query reads only the rows of its observed steps
  (the input is zero elsewhere);
- the latent mean and log σ_z (temperature included) as one product;
- the z-independent part of the first decoder layer (past term + bias) computed once per
  trajectory, not once per sample;
- the output layer in the layout that multiplies fastest for its dtype: MKL's (in, out) in
  float32, with the de-standardisation folded in, restricted to the asked grid steps; in
  bfloat16 oneDNN's packed AMX layout, all steps at once (cheaper than a restricted addmm);
  a block of steps in float32 multiplies only the units that are live (non-zero) in some
  sample.
Its tensors are copies (about twice the model's size: the output layer is kept in two layouts),
rebuilt when the model's weights change (`TrajectoryVAE.sampler`).
Shapes: B trajectories, S samples, T grid steps, D dimensions, Z latent size, R decoded steps.
"""

from __future__ import annotations

import math
import warnings
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import nn

if TYPE_CHECKING:
    from tvae.nets.tvae import TrajectoryVAE

LOGVAR_MAX = 20.0  # cap of the latent log-variance when sampling for predictions
# the output layer skips its input's dead units where at most this fraction is live: copying
# a live weight row costs ~1/6 of multiplying it (30 samples, measured on an AVX2 core)
LIVE_FRACTION = 0.75


def _dense(net: nn.Module) -> list[nn.Linear]:
    """The Linear layers of a (nested) nn.Sequential of Linear and ReLU, in order."""
    return [m for m in net.modules() if isinstance(m, nn.Linear)]


def _in_out(layer: nn.Linear, dtype: torch.dtype = torch.float32) -> tuple[torch.Tensor, ...]:
    """(in, out) weight and bias: MKL's float32 GEMM is ~1.4x faster on that layout than on the
    (out, in) one that F.linear passes (measured for 30 × 1024 × 648)."""
    w = layer.weight.detach().t().contiguous().to(dtype)
    return w, None if layer.bias is None else layer.bias.detach().to(dtype, copy=True)


class TVAESampler:
    """Frozen copy of a TrajectoryVAE's sampling path; `dtype` is that of the per-sample layers
    after the first (bfloat16: ~2x faster on CPUs with AMX, 2^-9 relative rounding)."""

    def __init__(self, net: TrajectoryVAE, dtype: torch.dtype = torch.float32) -> None:
        self.n_steps, self.dim, self.latent_dim = net.n_steps, net.dim, net.latent_dim
        self.dtype = dtype
        d, loc, scale = net.dim, net.scaler.loc.detach(), net.scaler.scale.detach()
        enc, past = _dense(net.encoder), None if net.past_net is None else _dense(net.past_net)
        first = [enc[0]] if past is None else [enc[0], past[0]]
        # the standardisation folded into the first layers: W [(x - loc)/scale·m, m] =
        # (W_x / scale) (x·m) + (W_m - W_x·loc/scale) m, so the input is raw metres and mask
        w = torch.cat([m.weight.detach() for m in first]).t()  # (T·(D+1), H)
        w = w.unflatten(0, (net.n_steps, d + 1))  # (T, D+1, H)
        w_x = w[:, :d] / scale[:, None]
        w_m = w[:, d:] - (w_x * loc[:, None]).sum(1, keepdim=True)
        self.w_in = torch.cat([w_x, w_m], 1).flatten(0, 1).contiguous()  # (T·(D+1), H)
        self.b_in = torch.cat([m.bias.detach() for m in first])  # (H,)
        self.split = enc[0].out_features  # columns of the encoder; the rest: the past branch
        self.encoder = [_in_out(m) for m in enc[1:]]
        # mean and log σ_z = ½ log-variance + log τ (the temperature, see TVAEConfig) at once
        log_t = math.log(net.config.latent_temperature)
        stats = torch.cat([net.enc_mean.weight, 0.5 * net.enc_logvar.weight]).detach()
        self.stats = (stats.t().contiguous(), torch.cat(
            [net.enc_mean.bias, 0.5 * net.enc_logvar.bias + log_t]).detach())
        self.log_std_max = 0.5 * LOGVAR_MAX + log_t
        self.past = None if past is None else [_in_out(m) for m in past[1:]]
        self.past_in = None if net.past_in is None else _in_out(net.past_in)[0]
        self.z_in = _in_out(net.z_in)  # float32: its input is narrow, its cost small
        *hidden, out = _dense(net.head)
        self.hidden = [_in_out(m, dtype) for m in hidden]
        # float32: the de-standardisation folded into the output layer (y·scale + loc);
        # bfloat16 keeps standardised outputs (its rounding is relative) and scales in float32
        w_rows, b_out = out.weight.detach(), out.bias.detach()  # (T·D, W), (T·D,)
        self.loc, self.scale = loc.repeat(net.n_steps), scale.repeat(net.n_steps)  # (T·D,)
        self.fold = dtype == torch.float32
        if self.fold:
            w_rows, b_out = w_rows * self.scale[:, None], b_out * self.scale + self.loc
        # a block of steps: float32 multiplies fastest (in, out), bfloat16 (out, in) (its
        # transpose is a view); a few scattered steps: gather whole rows of (out, in)
        self.w_rows = w_rows.to(dtype)
        self.w_out = self.w_rows.t().contiguous() if self.fold else self.w_rows.t()  # (W, T·D)
        self.b_out = b_out.to(dtype)
        self.packed = _packed(self.w_rows, self.b_out) if dtype == torch.bfloat16 else None
        if dtype == torch.bfloat16 and self.packed is None and w_rows.device.type == "cpu":
            warnings.warn("this CPU has no native bfloat16 products (oneDNN finds neither "
                          "AVX-512 BF16 nor AMX): the bfloat16 decoder is emulated, slower "
                          "than float32 here; load the predictor with dtype='float32'",
                          RuntimeWarning, stacklevel=2)
        self.noise_var = net.noise_var.detach().cpu().numpy().astype(np.float64)  # (D,)

    # --- the encoder side: once per trajectory ------------------------------------------------
    def preactivations(self, values: torch.Tensor, mask: torch.Tensor,
                       span: tuple[int, int] | None = None) -> torch.Tensor:
        """(B, T, D) metres + (B, T) bool mask → first-layer pre-activations (B, H_e + H_p).

        Only the weight rows of the observed steps lo..hi-1 are read (the input is zero
        elsewhere); `span` = (lo, hi) when the caller knows it, else it is found from the mask.
        """
        if span is None:
            seen = torch.nonzero(mask.any(0)).flatten().tolist()
            span = (seen[0], seen[-1] + 1) if seen else (0, 0)
        lo, hi = span
        if hi <= lo:  # nothing observed
            return self.b_in.expand(len(values), -1)
        m = mask[:, lo:hi, None].to(values.dtype)  # (B, n, 1)
        flat = torch.cat([values[:, lo:hi] * m, m], dim=-1).flatten(1)  # (B, n·(D+1))
        return torch.addmm(self.b_in, flat, self.w_in[lo * (self.dim + 1):hi * (self.dim + 1)])

    def step_term(self, step: int, x: torch.Tensor) -> torch.Tensor:
        """One observed grid step's term W_t [x_t, 1] (H_e + H_p,) for x (D,) in metres: the
        pre-activations are the bias plus a sum of these, which streaming updates in place."""
        inp = torch.cat([x, x.new_ones(1)])
        return inp @ self.w_in[step * (self.dim + 1):(step + 1) * (self.dim + 1)]

    def summarise(self, pre: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Pre-activations (B, H) → latent mean (B, Z), capped log σ_z (B, Z) (temperature
        included) and the z-independent part of the first decoder layer (B, W).

        The log-variance is capped at LOGVAR_MAX (σ_z ≤ e^10, far beyond trained values) so
        that bounded input gives bounded samples: a ReLU net is piecewise linear, exp is not.
        """
        pre = pre.relu()  # (both branches start with a ReLU)
        h = _layers(pre[:, :self.split], self.encoder)
        stats = torch.addmm(self.stats[1], h, self.stats[0])  # (B, 2Z)
        mu, log_std = stats[:, :self.latent_dim], stats[:, self.latent_dim:]
        log_std = log_std.clamp(max=self.log_std_max)
        if self.past is None:  # TVAE CI: the decoder does not see the past
            return mu, log_std, self.z_in[1][None]
        hp = _layers(pre[:, self.split:], self.past)
        return mu, log_std, torch.addmm(self.z_in[1], hp, self.past_in)

    # --- the decoder side: once per sample ----------------------------------------------------
    def decode(self, z: torch.Tensor, first: torch.Tensor,
               steps: np.ndarray | None = None) -> torch.Tensor:
        """z (S, B, Z) + the first layer's z-independent part (B, W) → (S, B, R, D) metres at
        the sorted distinct grid `steps` (R,) (all T when None).

        Only the output units of those steps are computed: a contiguous slice when the steps
        are dense (the few extra ones are dropped), a gather when they are few and scattered.
        """
        if len(first) == 1:  # one trajectory: the bias add fused into the product
            h = torch.addmm(first, z.flatten(0, 1), self.z_in[0])  # (S·B, W)
        else:
            h = (z @ self.z_in[0]).add_(first).flatten(0, 1)
        h = h.relu_()
        if self.hidden:
            h = _layers(h.to(self.dtype), self.hidden)
        if steps is None:
            y = self._out(h, slice(None))
        else:
            lo, hi, n = int(steps[0]), int(steps[-1]) + 1, len(steps)
            if 2 * n > hi - lo:  # dense
                y = self._out(h, slice(lo * self.dim, hi * self.dim))
                if n < hi - lo:
                    y = y.view(len(h), hi - lo, self.dim)[:, torch.from_numpy(steps - lo)]
            else:
                units = (steps[:, None] * self.dim + np.arange(self.dim)).ravel()
                y = self._out(h, torch.from_numpy(units).to(h.device))
        return y.view(*z.shape[:2], -1, self.dim)  # (S·B, R·D) → (S, B, R, D)

    def _out(self, h: torch.Tensor, units: slice | torch.Tensor) -> torch.Tensor:
        """Output units (S·B, W) → (S·B, units) float32 metres."""
        if isinstance(units, slice) and self.packed is not None:  # every unit, then slice
            y = torch.ops.mkldnn._linear_pointwise(h.to(self.dtype), self.packed, self.b_out,
                                                   "none", [], "")
            return torch.addcmul(self.loc[units], y[:, units], self.scale[units])
        if isinstance(units, slice):  # a block of steps: the dtype's fast product
            y = _addmm_live(self.b_out[units], h.to(self.dtype), self.w_out[:, units])
            return y if self.fold else torch.addcmul(self.loc[units], y, self.scale[units])
        # a few scattered steps: a small float32 product (bfloat16 gains nothing there)
        y = torch.addmm(self.b_out.index_select(0, units).float(), h.float(),
                        self.w_rows.index_select(0, units).float().t())
        if self.fold:
            return y
        return torch.addcmul(self.loc.index_select(0, units), y,
                             self.scale.index_select(0, units))

    def sample_latents(self, summary: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
                       eps: torch.Tensor, steps: np.ndarray | None = None) -> torch.Tensor:
        """Trajectories (S, B, R, D) metres for standard-normal draws eps (S, B, Z)."""
        mu, log_std, first = summary
        return self.decode(torch.addcmul(mu, log_std.exp(), eps), first, steps)

    def sample_steps(self, values: torch.Tensor, mask: torch.Tensor, eps: torch.Tensor,
                     steps: np.ndarray | None = None,
                     span: tuple[int, int] | None = None) -> torch.Tensor:
        """(B, T, D) metres + (B, T) bool mask + eps (S, B, Z) → (S, B, R, D) metres at the
        sorted distinct grid `steps` (R,) int64 (see `preactivations` for `span`)."""
        return self.sample_latents(self.summarise(self.preactivations(values, mask, span)),
                                   eps, steps)


def _packed(weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor | None:
    """A bfloat16 (out, in) weight in oneDNN's blocked layout for its AMX/AVX-512 kernels
    (~1.8x faster than addmm for 30 × 1024 × 648, which re-lays the weight out on every call),
    or None where oneDNN's bfloat16 path is not there (other devices, builds without it, a torch
    whose private operators differ: these are torch.compile's CPU freezing operators, so the
    packed product is tried once here and must equal addmm's)."""
    mkldnn = torch.ops.mkldnn
    try:
        if weight.device.type != "cpu" or not mkldnn._is_mkldnn_bf16_supported():
            return None
        packed = mkldnn._reorder_linear_weight(weight, 30)  # tuned for 30 rows, any is right
        probe = torch.linspace(-1, 1, 2 * weight.shape[1]).view(2, -1).to(weight.dtype)
        got = mkldnn._linear_pointwise(probe, packed, bias, "none", [], "")
        if not torch.equal(got, torch.addmm(bias, probe, weight.t())):
            return None
        return packed
    except (AttributeError, RuntimeError, TypeError):
        return None


def _addmm_live(bias: torch.Tensor, h: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """bias + h @ weight for h (N, W) the output of a ReLU, over its live units only.

    Units that are zero in every row add nothing, and the samples of one trajectory leave
    most units dead: 35-60 % of the default model's 1024 output-layer units are live in 30
    samples (trained model, 10-60 given observations), so the product shrinks by as much
    at the cost of copying the live weight rows. Where more than LIVE_FRACTION of the units
    are live (an untrained model), or off the CPU (finding them would wait on the device),
    it is the plain product. NaN units count as live, so that they reach the output."""
    if h.device.type == "cpu" and h.dtype == torch.float32:
        live = np.flatnonzero(h.detach().numpy().any(0))
        if len(live) <= LIVE_FRACTION * h.shape[1]:
            idx = torch.from_numpy(live)
            return torch.addmm(bias, h.index_select(1, idx), weight.index_select(0, idx))
    return torch.addmm(bias, h, weight)


def _layers(h: torch.Tensor, layers: list[tuple[torch.Tensor, torch.Tensor]]) -> torch.Tensor:
    """Dense layers (weight (in, out), bias), each followed by a ReLU, on h (N, in)."""
    for w, b in layers:
        h = torch.addmm(b, h, w).relu_()
    return h
