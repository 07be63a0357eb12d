"""tvae: real-time probabilistic trajectory forecasting with the Trajectory VAE."""

from tvae.predictor import Forecast, Predictor, load_predictor

__all__ = ["Forecast", "Predictor", "load_predictor"]
__version__ = "0.1.0"
