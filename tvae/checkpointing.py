"""Checkpoint files that are complete or absent, never truncated, and whose loss is never silent.

Lightning's own save swallows a `PermissionError` (a read-only checkpoint folder loses every
checkpoint while the run finishes "successfully") and writes in place, so a full disk leaves a
truncated file, later uploaded or loaded as if it were good. `AtomicCheckpointIO` replaces it
for every save of `tvae-train` (ModelCheckpoint's best and last, the fitted physics model).
"""

from __future__ import annotations

import io
import os
import tempfile
from pathlib import Path
from typing import Any

import torch
from lightning.pytorch.callbacks import ModelCheckpoint
from lightning.pytorch.plugins.io import TorchCheckpointIO

_UMASK = os.umask(0)  # read once (it can only be read by setting it), then put back
os.umask(_UMASK)


class CheckpointWriteError(OSError):
    """A checkpoint could not be written; the file at its path, if any, is the previous one."""


def save_atomically(obj: Any, path: str | Path) -> None:
    """`torch.save(obj)` to `path` so that `path` holds either its previous content or all of
    the new one: the bytes go to a temporary file in the same folder (same file system, so the
    rename is atomic), are flushed and fsynced, and the file is renamed over `path`; the folder
    is fsynced so that the rename survives a crash. A failed write removes the temporary file
    and raises `CheckpointWriteError` (same errno) naming the path."""
    path = Path(path)
    try:
        for leftover in path.parent.glob(f".{path.name}.*.tmp"):  # of a write killed mid-way
            leftover.unlink(missing_ok=True)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise _write_error(path, exc) from exc
    try:
        with os.fdopen(fd, "wb") as f:
            os.fchmod(f.fileno(), 0o666 & ~_UMASK)  # as open() would make it, not mkstemp's 0600
            # serialised first: torch's zip writer turns the file's OSError (a full disk) into
            # a RuntimeError that names neither the file nor the cause
            buffer = io.BytesIO()
            torch.save(obj, buffer)
            f.write(buffer.getbuffer())
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as exc:  # also on KeyboardInterrupt: never leave the partial file
        Path(tmp).unlink(missing_ok=True)
        if isinstance(exc, OSError):
            raise _write_error(path, exc) from exc
        raise
    folder = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(folder)
    finally:
        os.close(folder)


def _write_error(path: Path, exc: OSError) -> CheckpointWriteError:
    return CheckpointWriteError(exc.errno, f"could not write checkpoint {path}: "
                                           f"{exc.strerror or exc} (a checkpoint already there "
                                           "is kept unchanged)")


class AtomicCheckpointIO(TorchCheckpointIO):
    """Lightning checkpoint IO (local files) writing through `save_atomically`: a failed save
    fails the run with the error named instead of being logged and ignored."""

    def save_checkpoint(self, checkpoint: dict[str, Any], path: str | os.PathLike,
                        storage_options: Any | None = None) -> None:
        if storage_options is not None:
            raise TypeError(f"{type(self).__name__} takes no storage_options")
        save_atomically(checkpoint, path)


class BestAndLastCheckpoint(ModelCheckpoint):
    """ModelCheckpoint whose last.ckpt is always the last validated epoch's: Lightning 2.6
    rewrites it only on epochs that also saved a top-k checkpoint, so after a plateau a
    killed run resumed epochs back and logged them twice."""

    # the MLflow run of the checkpoint training resumes from (tvae.train sets it): a best.ckpt
    # found in a moved run folder must be that run's
    resumed_run: str | None = None

    @property
    def state_key(self) -> str:
        """ModelCheckpoint's key: checkpoints keep its state under it, and resume either way."""
        return super().state_key.replace(type(self).__qualname__,
                                         ModelCheckpoint.__qualname__, 1)

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Two states that Lightning alone misreads on resume:
        - a run whose folder was moved or copied since names the old folder, and Lightning then
          drops the best score (the next epoch, however bad, replaced best.ckpt) and the last
          path (it wrote last-v1.ckpt). Where the folder this callback writes in holds the best
          checkpoint the state names, the state is read as of that folder;
        - a new best epoch writes best.ckpt, then last.ckpt: a run killed between the two
          resumes from a last.ckpt whose state names an older best score, and a re-run epoch
          worse than the best on disk would replace it. Where the best checkpoint in this
          callback's folder holds a better score (of the resumed MLflow run, where known),
          that score is the best so far (with a fixed best filename, as configured: a
          templated one names each new best file otherwise).
        A state still of another folder keeps no best path either (Lightning keeps that one):
        the file there is not this run's, and would be tagged and uploaded as its best."""
        old = state_dict.get("dirpath", self.dirpath)  # (Lightning reads none as this one)
        if old is not None and self.dirpath is not None and old != self.dirpath:
            state_dict = _as_of_folder(state_dict, Path(old), Path(self.dirpath),
                                       self.resumed_run, self.mode)
        if state_dict.get("dirpath", self.dirpath) == self.dirpath:
            state_dict = _with_newer_best(state_dict, self.resumed_run, self.mode)
        elif self.dirpath is not None:
            state_dict = {**state_dict, "best_model_path": ""}
        super().load_state_dict(state_dict)

    def on_train_epoch_end(self, trainer: Any, pl_module: Any) -> None:
        super().on_train_epoch_end(trainer, pl_module)
        self._save_last_if_missed(trainer, at_epoch_end=True)

    def on_validation_end(self, trainer: Any, pl_module: Any) -> None:
        super().on_validation_end(trainer, pl_module)
        self._save_last_if_missed(trainer, at_epoch_end=False)

    def _save_last_if_missed(self, trainer: Any, at_epoch_end: bool) -> None:
        """last.ckpt now, where this is the hook ModelCheckpoint saves in (it depends on the
        validation interval) and its own save skipped it."""
        if (self.save_last and self._last_global_step_saved != trainer.global_step
                and not self._should_skip_saving_checkpoint(trainer)
                and self._should_save_on_train_epoch_end(trainer) == at_epoch_end):
            self._save_last_checkpoint(trainer, self._monitor_candidates(trainer))


def _as_of_folder(state: dict[str, Any], old: Path, new: Path,
                  run_id: str | None = None, mode: str = "min") -> dict[str, Any]:
    """ModelCheckpoint's `state` with the files it names in folder `old` named in `new`; the
    state unchanged unless its best checkpoint was in `old` and `new` holds that file (the
    same best score in it, or a better one: written after the state, see `_with_newer_best`;
    and written by MLflow run `run_id` where that is known: not another run's best.ckpt)."""
    def moved(path: str | None) -> str | None:
        return str(new / Path(path).name) if path and Path(path).parent == old else path

    best = state.get("best_model_path")
    if not best or Path(best).parent != old:
        return state
    saved, score = _saved_best(new / Path(best).name, run_id), state.get("best_model_score")
    if saved is None or score is None or _better(score, saved, mode):  # (worse: not ours)
        return state
    return {**state, "dirpath": str(new), "best_model_path": moved(best),
            "last_model_path": moved(state.get("last_model_path")),
            "kth_best_model_path": moved(state.get("kth_best_model_path")),
            "best_k_models": {moved(k): v for k, v in (state.get("best_k_models") or {}).items()}}


def _with_newer_best(state: dict[str, Any], run_id: str | None, mode: str) -> dict[str, Any]:
    """`state` with the best score that its best checkpoint holds, where that is better than
    the state's own (the checkpoint was written after the state's)."""
    best, score = state.get("best_model_path"), state.get("best_model_score")
    saved = None if not best or score is None else _saved_best(Path(best), run_id)
    if saved is None or not _better(saved, score, mode):
        return state
    top = {**(state.get("best_k_models") or {}), best: saved}
    kth = max(top, key=lambda k: float(top[k])) if mode == "min" else \
        min(top, key=lambda k: float(top[k]))
    return {**state, "best_model_score": saved, "best_k_models": top,
            "kth_best_model_path": kth, "kth_value": top[kth]}


def _saved_best(path: Path, run_id: str | None) -> Any:
    """The best score that checkpoint `path` names for a file of its own name (its
    ModelCheckpoint state, saved in the folder it was written in, which may since have
    moved), written by MLflow run `run_id` where that is known; None when `path` is no such
    whole checkpoint."""
    if not path.is_file():
        return None
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception:  # not a whole checkpoint: not the one the state names
        return None
    if run_id is not None and ckpt.get("mlflow_run_id") != run_id:
        return None
    for c in ckpt.get("callbacks", {}).values():
        if isinstance(c, dict) and c.get("best_model_score") is not None and \
                Path(str(c.get("best_model_path"))).name == path.name:
            return c["best_model_score"]
    return None


def _better(a: Any, b: Any, mode: str) -> bool:
    """Score `a` strictly better than score `b` under ModelCheckpoint's `mode`."""
    return float(a) < float(b) if mode == "min" else float(a) > float(b)
