"""Callbacks the tests plug into real configs."""

import lightning as L


class FailAtEpoch(L.Callback):
    """Raises at the end of the given training epoch: a crash in the middle of a run."""

    def __init__(self, epoch: int) -> None:
        self.epoch = epoch

    def on_train_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.current_epoch == self.epoch:
            raise RuntimeError(f"deliberate failure at epoch {self.epoch}")
