"""The Trajectory Variational Auto-Encoder (Gomez-Gonzalez et al., RA-L 2020), as a plain nn.Module.

Shapes: B trajectories, S samples, T grid steps, D dimensions, Z latent size.
Positions go in and come out in data units (metres); the network standardises internally with
the training set's per-axis mean and std, which it keeps as buffers.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from tvae.forecaster import ForecasterConfig, sampled_steps
from tvae.nets.common import Standardizer, gaussian_nll, mlp
from tvae.nets.tvae_sampler import LOGVAR_MAX, TVAESampler
from tvae.streams import Seeded, batch_normal


@dataclass(frozen=True)
class TVAEConfig(ForecasterConfig):
    """The TVAE's sizes (the paper's defaults) on top of the data description."""

    latent_dim: int = 64
    encoder_hidden: tuple[int, ...] = (512, 128)
    decoder_hidden: tuple[int, ...] = (512, 128)
    decoder_out_hidden: tuple[int, ...] = (1024,)
    conditional_independence: bool = False
    # post-hoc calibration: predictions draw z = μ + τ·σ·ε with τ fitted on validation
    # flights (`tvae.calibration`); 1.0 is the trained model as it is
    latent_temperature: float = 1.0
    # post-hoc physics anchor (`tvae.anchor`): the TVAE's weight `anchor_weight` in the blend
    # of its mean with the ball model's at `anchor_given` observations (no knots: none), the
    # ball model's drag, bounce factors and table height
    anchor_given: tuple[int, ...] = ()
    anchor_weight: tuple[float, ...] = ()
    anchor_drag: float = 0.15
    anchor_bounce: tuple[float, ...] = (0.9, 0.9, 0.9)
    anchor_table_z: float = 0.0

    @property
    def variant(self) -> str | None:
        return "ci" if self.conditional_independence else None

    def validate(self) -> None:
        if self.latent_dim < 1:
            raise ValueError(f"latent_dim must be a positive integer, got {self.latent_dim}")
        for name in ("encoder_hidden", "decoder_hidden", "decoder_out_hidden"):
            sizes = getattr(self, name)
            if not sizes or not all(s > 0 for s in sizes):
                raise ValueError(f"{name} must be a non-empty list of positive integers, "
                                 f"got {list(sizes)}")
        if not 0 < self.latent_temperature < float("inf"):
            raise ValueError(f"latent_temperature must be a positive number, got "
                             f"{self.latent_temperature}")
        given, weight = self.anchor_given, self.anchor_weight
        if len(given) != len(weight) or not all(0 <= w <= 1 for w in weight) or \
                not all(a < b for a, b in zip((0, *given), given, strict=False)):
            raise ValueError(f"anchor_given must be increasing positive numbers of given "
                             f"observations and anchor_weight one weight in [0, 1] for each, "
                             f"got {list(given)} and {list(weight)}")
        if given:  # the ball model's own checks, named as the anchor's
            from tvae.anchor import PhysicsAnchor  # not at import: see TrajectoryVAE

            try:
                PhysicsAnchor.of(self)
            except ValueError as exc:
                raise ValueError(f"physics anchor (anchor_*): {exc}") from None


class TrajectoryVAE(nn.Module):
    """Encoder g(x, x̂) → N(μ_z, σ_z²); decoder f(x, x̂, z) → ŷ for every grid step.

    With `conditional_independence` the decoder sees only z (the paper's "TVAE CI").
    The observation noise Σ_y is diagonal and learned (log-variance in standardised units).
    """

    Config = TVAEConfig
    min_observations = 0  # with no observation it samples the prior over flights

    def __init__(self, config: TVAEConfig) -> None:
        super().__init__()
        self.config = config
        self.n_steps, self.dim, self.latent_dim = config.n_steps, config.dim, config.latent_dim
        self.scaler = Standardizer(config.dim, config.loc, config.scale)
        n_in = config.n_steps * (config.dim + 1)
        self.encoder = mlp([n_in, *config.encoder_hidden], final_activation=True)
        self.enc_mean = nn.Linear(config.encoder_hidden[-1], config.latent_dim)
        self.enc_logvar = nn.Linear(config.encoder_hidden[-1], config.latent_dim)
        width = config.decoder_out_hidden[0]
        # first decoder layer: W [z, past] = W_z z + W_p past, so the past term is computed
        # once per trajectory, not once per sample
        self.z_in = nn.Linear(config.latent_dim, width)
        if config.conditional_independence:
            self.past_net, self.past_in = None, None
        else:
            self.past_net = mlp([n_in, *config.decoder_hidden], final_activation=True)
            self.past_in = nn.Linear(config.decoder_hidden[-1], width, bias=False)
        self.head = nn.Sequential(
            nn.ReLU(), mlp([*config.decoder_out_hidden, config.n_steps * config.dim])
        )
        self.log_noise = nn.Parameter(torch.zeros(config.dim))
        from tvae.anchor import PhysicsAnchor  # here: the anchor's ball model imports tvae.nets

        self.anchor = PhysicsAnchor.of(config)  # None: the TVAE's own mean

    def _flat_input(self, values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """(B, T, D) metres + (B, T) mask → (B, T·(D+1)) standardised, zero where unobserved."""
        m = mask.to(values.dtype)[..., None]  # (B, T, 1)
        x = self.scaler.forward(values) * m
        return torch.cat([x, m], dim=-1).flatten(1)

    def encode(self, values: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """q(z | observations): mean and log-variance, each (B, Z)."""
        h = self.encoder(self._flat_input(values, mask))
        return self.enc_mean(h), self.enc_logvar(h)

    def past_features(self, values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor | None:
        """The decoder's summary of the given past (B, H), or None for the CI variant."""
        if self.past_net is None:
            return None
        return self.past_net(self._flat_input(values, mask))

    def decode(self, z: torch.Tensor, past: torch.Tensor | None) -> torch.Tensor:
        """z (..., B, Z) and past features (B, H) → ŷ (..., B, T, D), standardised units."""
        h = self.z_in(z)  # (..., B, W)
        if past is not None:
            h = h + self.past_in(past)
        return self.head(h).unflatten(-1, (self.n_steps, self.dim))

    # --- prediction ---------------------------------------------------------------------------
    def decode_draws(self, values: torch.Tensor, mask: torch.Tensor,
                     eps: torch.Tensor) -> torch.Tensor:
        """The sampling path in plain module calls, for standard-normal draws eps (S, B, Z):
        (B, T, D) metres + (B, T) mask → (S, B, T, D) metres. What ONNX export traces, and the
        reference that the faster `sampler()` is tested against."""
        mu, logvar = self.encode(values, mask)
        std = torch.exp(0.5 * logvar.clamp(max=LOGVAR_MAX)) * self.config.latent_temperature
        z = mu + std * eps
        return self.scaler.inverse(self.decode(z, self.past_features(values, mask)))

    def sampler(self, dtype: torch.dtype = torch.float32) -> TVAESampler:
        """The sampling path with weights laid out for prediction (`tvae.nets.tvae_sampler`),
        made once and rebuilt when a weight changes (new storage or an in-place update), so
        training and reloading never see a stale copy."""
        params = self.__dict__.get("_param_list")
        if params is None:  # .to() and load_state_dict keep the Parameter objects
            params = self.__dict__["_param_list"] = list(self.parameters())
        tensors = (*params, self.scaler.loc, self.scaler.scale)  # buffers: new after .to()
        try:
            key = (self.config, *((t.data_ptr(), t._version) for t in tensors))
        except RuntimeError:  # inference tensors (built in inference_mode) have no versions
            key = (self.config, *(t.data_ptr() for t in tensors))
        samplers = self.__dict__.setdefault("_samplers", {})  # dtype → (key, sampler)
        if samplers.get(dtype, (None,))[0] != key:
            with torch.no_grad():
                samplers[dtype] = (key, TVAESampler(self, dtype))
        return samplers[dtype][1]

    def __getstate__(self) -> dict:
        """Copies and pickles leave the prediction caches behind (rebuilt on first use)."""
        state = super().__getstate__()
        return {k: v for k, v in state.items() if k not in ("_samplers", "_param_list")}

    def loss_terms(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Negative ELBO per trajectory, averaged over the batch, and its two terms.

        kl  = KL(q(z | whole window) ‖ q(z | given past)), closed form;
        nll = -log N(y | ŷ(past, z), Σ_y) over every observed step of the window, with one
              reparametrised z ~ q(z | whole window).
        """
        mu_q, logvar_q = self.encode(batch["values"], batch["mask"])
        mu_p, logvar_p = self.encode(batch["inputs"], batch["input_mask"])
        z = mu_q + torch.exp(0.5 * logvar_q) * torch.randn_like(mu_q)
        y_hat = self.decode(z, self.past_features(batch["inputs"], batch["input_mask"]))
        kl = gaussian_kl(mu_q, logvar_q, mu_p, logvar_p).mean()
        nll = self.gaussian_nll(y_hat, self.scaler.forward(batch["values"]), batch["mask"]).mean()
        return {"loss": kl + nll, "kl": kl, "nll": nll}

    def gaussian_nll(
        self, y_hat: torch.Tensor, y: torch.Tensor, mask: torch.Tensor
    ) -> torch.Tensor:
        """-log N(y | ŷ, Σ_y) summed over observed steps and dims: (..., T, D) → (...)."""
        return gaussian_nll(y_hat, y, self.log_noise, mask)

    @torch.no_grad()
    def sample(
        self,
        values: torch.Tensor,
        mask: torch.Tensor,
        n_samples: int,
        generator: Seeded | None = None,
        n_steps: int | None = None,
    ) -> torch.Tensor:
        """Trajectories drawn given the past: (B, T, D) + (B, T) → (S, B, T, D) in metres
        (the first `n_steps` steps only when given).

        Encodes the past once, draws S latents and decodes them in one batch; a physics
        anchor then moves each trajectory's samples to the blended mean. Seeded, every
        trajectory gets the same standard-normal draws, or its own with one generator per
        trajectory (see `Forecaster.sample`).
        """
        eps = batch_normal((n_samples, len(values), self.latent_dim), generator, values.device)
        samples = self.sampler().sample_steps(values, mask.bool(), eps)
        if self.anchor is not None:
            samples = self.anchor.apply(samples, values, mask)
        return samples[:, :, :sampled_steps(n_steps, samples.shape[2])]

    @property
    def noise_var(self) -> torch.Tensor:
        """Learned observation-noise variance per axis (D,), in data units squared."""
        return torch.exp(self.log_noise) * self.scaler.scale**2


def gaussian_kl(
    mu_q: torch.Tensor, logvar_q: torch.Tensor, mu_p: torch.Tensor, logvar_p: torch.Tensor
) -> torch.Tensor:
    """KL(N(μ_q, σ_q²) ‖ N(μ_p, σ_p²)) for diagonal Gaussians, summed over the last axis."""
    var_ratio = torch.exp(logvar_q - logvar_p)
    mean_term = (mu_q - mu_p) ** 2 * torch.exp(-logvar_p)
    return 0.5 * (var_ratio + mean_term - 1.0 - (logvar_q - logvar_p)).sum(-1)
