"""MLflow bookkeeping of a training run: config, checkpoints, figures, heartbeat, final status."""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import lightning as L
from lightning.pytorch.callbacks import Callback, ModelCheckpoint
from lightning.pytorch.loggers import MLFlowLogger
from omegaconf import DictConfig, OmegaConf

from tvae.locks import sqlite_creation_lock
from tvae.runs import HEARTBEAT_S, HEARTBEAT_TAG

if TYPE_CHECKING:
    from mlflow.entities import Run

log = logging.getLogger(__name__)
ERROR_TAG = "error"  # why a FAILED or KILLED run ended


class CheckpointUploadError(RuntimeError):
    """Training ended but the checkpoints did not reach the MLflow run; they are on disk."""


def prepare_store(tracking_uri: str) -> None:
    """Create (or migrate) an MLflow store before use, so that concurrent processes starting on
    a fresh sqlite store (sweep workers) do not race on its schema."""
    import mlflow

    with sqlite_creation_lock(tracking_uri):
        mlflow.MlflowClient(tracking_uri).search_experiments(max_results=1)


def flatten(tree: Any, prefix: str = "") -> dict[str, str]:
    """Nested config → {"a/b/c": "value"} with every leaf as a string."""
    if isinstance(tree, dict):
        out: dict[str, str] = {}
        for k, v in tree.items():
            out.update(flatten(v, f"{prefix}{k}/"))
        return out
    return {prefix.rstrip("/"): str(tree)}


class RunRecord:
    """Writes to the MLflow run behind a Lightning MLFlowLogger (a no-op without one).

    A new run is live from the start. A continued one (`continued`: resumed from a checkpoint,
    or `logger.mlflow.run_id` given) goes live only when training (or testing) starts, after
    Lightning has restored the checkpoint (`Heartbeat` calls `go_live`): a resume that fails
    before that leaves the run's status as it was.
    """

    def __init__(self, logger: MLFlowLogger | None, continued: bool = False) -> None:
        self.logger = logger
        self._prior: Run | None = None  # the continued run, before this process touched it
        if logger is not None and continued:
            self._prior = logger.experiment.get_run(logger.run_id)
        self.live = self._prior is None
        if logger is not None and self.live:
            self.beat()

    @property
    def run_id(self) -> str | None:
        return self.logger.run_id if self.logger is not None else None

    def beat(self) -> None:
        """The run's heartbeat tag = now: the process behind it is alive."""
        if self.logger is not None:
            # whole seconds, rounded down: a beat never lies in the future (rounding to the
            # nearest second could, and then `stale --older-than 0` missed a run just killed)
            self.logger.experiment.set_tag(self.run_id, HEARTBEAT_TAG, str(int(time.time())))

    def go_live(self) -> None:
        """Training or testing starts: the run is RUNNING, whatever it was (a continued run may
        have been FINISHED, FAILED or KILLED, and loses the error of that end; Lightning's
        logger marks the run FINISHED at the end of every fit, validate and test)."""
        if self.logger is None:
            return
        client = self.logger.experiment
        client.update_run(self.run_id, "RUNNING")
        if not self.live and ERROR_TAG in self._prior.data.tags:
            client.delete_tag(self.run_id, ERROR_TAG)
        self.live = True
        self.beat()

    def log_config(self, cfg: DictConfig) -> None:
        """Resolved config as params (new runs only: MLflow params are immutable) and as YAML."""
        if self.logger is None:
            return
        own = OmegaConf.masked_copy(cfg, [k for k in cfg if k != "hydra"])
        container = OmegaConf.to_container(own, resolve=True)
        continued = self._prior is not None
        if not continued:
            self.logger.log_hyperparams(flatten(container))
        name = "config_resumed.yaml" if continued else "config.yaml"
        self.logger.experiment.log_text(self.run_id, OmegaConf.to_yaml(container), name)

    def log_checkpoints(self, ckpt: ModelCheckpoint | None) -> None:
        """Best and last checkpoint files as artifacts; the best one's local path as a tag. Only
        files that exist count: a checkpoint that failed to save is named nowhere."""
        if self.logger is None or ckpt is None:
            return
        client = self.logger.experiment
        best, existing = ckpt.best_model_path, _checkpoint_files(ckpt)
        if best in existing:
            client.set_tag(self.run_id, "best_checkpoint", str(Path(best).resolve()))
        for path in existing:
            client.log_artifact(self.run_id, path, "checkpoints")

    def log_split(self, split: dict, paths: list[Path]) -> None:
        """The data split as split.json at each of `paths` (the run folder, its checkpoint
        folder) and in the run."""
        import json

        for path in paths:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(split, indent=1))
        if self.logger is not None:
            self.logger.experiment.log_artifact(self.run_id, str(paths[0]))

    def log_load_summary(self, summary: dict[str, Any]) -> None:
        """What the data load read, repaired and dropped: load_summary.json, and its top-level
        numbers as data/* metrics (to compare and search runs by)."""
        if self.logger is None:
            return
        client = self.logger.experiment
        client.log_dict(self.run_id, summary, "load_summary.json")
        for key, value in summary.items():
            if isinstance(value, int | float) and not isinstance(value, bool):
                client.log_metric(self.run_id, f"data/{key}", value)

    def log_figure(self, figure: Any, name: str) -> None:
        if self.logger is not None:
            self.logger.experiment.log_figure(self.run_id, figure, name)

    def set_tags(self, tags: dict[str, Any]) -> None:
        if self.logger is not None:
            for k, v in tags.items():
                self.logger.experiment.set_tag(self.run_id, k, str(v))

    def close(self, ckpt: ModelCheckpoint | None, error: BaseException | None) -> None:
        """Upload the checkpoints (they stay on disk either way) and set the run's true status:
        FINISHED; FAILED, or KILLED when interrupted, with the error as a tag. A failed upload
        fails the run too, and after a run that went well raises CheckpointUploadError. A
        continued run that never went live (its resume failed, or nothing was left to train)
        gets back the status and end time it had."""
        if self.logger is None:
            return
        client = self.logger.experiment
        if not self.live:
            prior = self._prior.info
            try:
                if prior.end_time:
                    client.set_terminated(self.run_id, prior.status, end_time=prior.end_time)
                else:
                    client.update_run(self.run_id, prior.status)
            except Exception as exc:  # a store that is down: the run's own error goes on
                log.warning("MLflow run %s could not get back its status %s: %s", self.run_id,
                            prior.status, exc)
            return
        upload = self._upload_checkpoints(ckpt)
        if error is None and upload is None:
            client.set_terminated(self.run_id, "FINISHED")
            return
        reason = "; ".join(f"{type(e).__name__}: {e}" for e in (error, upload) if e)[:2000]
        # Lightning turns Ctrl-C into SystemExit(1); SIGTERM is a SystemExit too
        killed = isinstance(error, KeyboardInterrupt | SystemExit)
        try:
            client.set_tag(self.run_id, ERROR_TAG, f"interrupted ({reason})" if killed else reason)
            client.set_terminated(self.run_id, "KILLED" if killed else "FAILED")
        except Exception as exc:  # a store that is down: the error that propagates must
            # still be the run's own (the caller re-raises it), or the upload's, naming the files
            log.warning("MLflow run %s could not be ended %s: %s", self.run_id,
                        "KILLED" if killed else "FAILED", exc)
        if error is None:  # the run itself went well: its caller must still hear of this
            raise upload

    def _upload_checkpoints(self, ckpt: ModelCheckpoint | None) -> CheckpointUploadError | None:
        """`log_checkpoints`; a store that refuses them (full, down, no permission) is the
        error returned, naming the files, which stay on disk."""
        try:
            self.log_checkpoints(ckpt)
        except Exception as exc:
            files = _checkpoint_files(ckpt) if ckpt else []
            upload = CheckpointUploadError(
                f"the checkpoints could not be uploaded to MLflow run {self.run_id} "
                f"({type(exc).__name__}: {exc}); they are on disk: {', '.join(files)}")
            upload.__cause__ = exc
            return upload
        return None


def _checkpoint_files(ckpt: ModelCheckpoint) -> list[str]:
    """The best and last checkpoint files that exist. The last one is also looked for where the
    callback writes it: testing on best.ckpt restores the callback's state saved in it, which
    lacks the last path when the best epoch was the first."""
    last = ckpt.last_model_path
    if not last and ckpt.save_last and ckpt.dirpath:
        last = str(Path(ckpt.dirpath) / f"{ckpt.CHECKPOINT_NAME_LAST}{ckpt.FILE_EXTENSION}")
    return [p for p in dict.fromkeys((ckpt.best_model_path, last)) if p and Path(p).is_file()]


class Heartbeat(Callback):
    """Keeps the run's heartbeat tag fresh (at most every `every_s` seconds, from batch ends)
    so that `python -m tvae.runs stale` tells a run whose process died without a word (SIGKILL,
    the OOM killer, a power cut) from a live one. Makes the run live (RUNNING) when training
    starts, i.e. once Lightning has restored everything from a checkpoint, and again when
    testing starts, after Lightning's logger called the run FINISHED at the end of `fit`."""

    def __init__(self, record: RunRecord, every_s: float = HEARTBEAT_S) -> None:
        self.record, self.every_s = record, every_s
        self._last = time.monotonic()

    def _go_live(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self.record.go_live()
        self._last = time.monotonic()

    on_train_start = on_test_start = _go_live

    def _tick(self, *_: Any) -> None:
        if self.record.live and time.monotonic() - self._last >= self.every_s:
            self.record.beat()
            self._last = time.monotonic()

    on_train_batch_end = on_validation_batch_end = on_test_batch_end = _tick
