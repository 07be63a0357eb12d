"""Plain nn.Module networks; the LightningModules in `tvae.models` train them."""

from tvae.nets.tvae import TrajectoryVAE

__all__ = ["TrajectoryVAE"]
