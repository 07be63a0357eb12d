"""Data for tvae: the ball-flight simulator, flight loaders and Lightning DataModules."""

from datamodules.flight_datamodule import FlightDataModule, RealDataModule, SimDataModule
from datamodules.flights import Flight

__all__ = ["Flight", "FlightDataModule", "RealDataModule", "SimDataModule"]
