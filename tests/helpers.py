"""Callbacks the tests plug into real configs; the MLflow run a test's training made; the
prediction error of a predictor on flights."""

import os
import signal
import time
from pathlib import Path
from typing import Any

import lightning as L
import mlflow
import numpy as np


def only_run(root: Path) -> tuple[mlflow.MlflowClient, mlflow.entities.Run]:
    """The store under `root` (paths.root_dir) and its one training run."""
    client = mlflow.MlflowClient(tracking_uri=f"sqlite:///{root}/mlruns/mlflow.db")
    found = client.search_runs([client.get_experiment_by_name("train").experiment_id])
    assert len(found) == 1
    return client, found[0]


class FailAtEpoch(L.Callback):
    """Raises at the end of the given training epoch: a crash in the middle of a run, or with
    `interrupt`, the KeyboardInterrupt of Ctrl-C."""

    def __init__(self, epoch: int, interrupt: bool = False) -> None:
        self.epoch, self.interrupt = epoch, interrupt

    def on_train_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.current_epoch == self.epoch:
            raise (KeyboardInterrupt if self.interrupt else RuntimeError)(
                f"deliberate failure at epoch {self.epoch}")


class TerminateAtEpoch(L.Callback):
    """Sends this process SIGTERM (what a scheduler preempting the job does) at the end of the
    given training epoch."""

    def __init__(self, epoch: int) -> None:
        self.epoch = epoch

    def on_train_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.current_epoch == self.epoch:
            os.kill(os.getpid(), signal.SIGTERM)


class PauseAtEpoch(L.Callback):
    """In the middle of the given epoch (its first batch trained, the previous epoch's
    checkpoints written) writes `marker` and waits to be killed: a fault test kills the process
    at that known point instead of after a guessed delay. Raises if nobody does."""

    def __init__(self, epoch: int, marker: str, timeout_s: float = 300.0) -> None:
        self.epoch, self.marker, self.timeout_s = epoch, Path(marker), timeout_s

    def on_train_batch_start(self, trainer: L.Trainer, pl_module: L.LightningModule,
                             batch: Any, batch_idx: int) -> None:
        if trainer.current_epoch == self.epoch and batch_idx == 1:
            self.marker.touch()
            time.sleep(self.timeout_s)
            raise RuntimeError(f"PauseAtEpoch: not killed within {self.timeout_s} s")


class WriteRunStatus(L.Callback):
    """Appends the MLflow run's status to `path` when each training epoch and the test start:
    what the run looks like from outside while it works."""

    def __init__(self, path: str) -> None:
        self.path = Path(path)

    def _write(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        status = trainer.logger.experiment.get_run(trainer.logger.run_id).info.status
        with self.path.open("a") as f:
            f.write(status + "\n")

    on_train_epoch_start = on_test_epoch_start = _write


def future_errors(predictor: Any, flights: list, n_given: int = 30) -> np.ndarray:
    """Euclidean error of the predicted mean at every future observation of each flight given
    its first `n_given` (flights of one length): (flights, future steps), metres."""
    return np.stack([
        np.linalg.norm(predictor.predict(f.times[:n_given], f.positions[:n_given],
                                         f.times[n_given:], seed=0).mean
                       - f.positions[n_given:], axis=1)
        for f in flights])
