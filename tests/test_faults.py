"""Training under faults: a run killed with SIGKILL, found stale and resumed; checkpoint writes
that fail; a resume that cannot work. Nothing is lost and nothing fails silently: the MLflow
run always ends with its true status, and a checkpoint on disk is always a whole one.
(Bad recorded data: test_data_faults.py; bad prediction input: test_predictor.py.)"""

import errno
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import mlflow
import pytest
import torch

from tests.conftest import TINY
from tests.helpers import only_run
from tvae import runs, tracking
from tvae.checkpoint import read_checkpoint
from tvae.checkpointing import CheckpointWriteError, save_atomically
from tvae.train import train

REPO = Path(__file__).resolve().parent.parent


def _val_loss_steps(client: mlflow.MlflowClient, run_id: str) -> list[tuple[int, float]]:
    history = client.get_metric_history(run_id, "val/loss")
    return sorted((m.step, m.value) for m in history)


def _start_killable_run(root: Path, marker: Path) -> subprocess.Popen:
    """`tvae-train` in a child process that pauses in the middle of epoch 2 (epochs 0 and 1
    trained, validated and checkpointed) and says so by writing `marker`."""
    command = [sys.executable, "-m", "tvae.train", *TINY, "trainer.max_epochs=4", "test=false",
               f"paths.root_dir={root}", f"hydra.run.dir={root}/killed",
               "+callbacks.pause._target_=tests.helpers.PauseAtEpoch", "+callbacks.pause.epoch=2",
               f"+callbacks.pause.marker={marker}"]
    with (root / "child.log").open("w") as log:  # run from the checkout: tests.helpers imports
        return subprocess.Popen(command, cwd=REPO, stdout=log, stderr=subprocess.STDOUT)


def _wait_for(marker: Path, child: subprocess.Popen, root: Path, timeout_s: float = 300) -> None:
    deadline = time.monotonic() + timeout_s
    while not marker.exists():
        if child.poll() is not None or time.monotonic() > deadline:
            child.kill()
            pytest.fail("the training process ended or never reached its pause:\n"
                        + (root / "child.log").read_text()[-3000:])
        time.sleep(0.1)


def test_a_killed_run_is_marked_killed_and_resumes_in_place_keeping_its_best(make_cfg, tmp_path,
                                                                              capsys):
    marker = tmp_path / "paused"
    child = _start_killable_run(tmp_path, marker)
    _wait_for(marker, child, tmp_path)
    child.send_signal(signal.SIGKILL)
    assert child.wait(timeout=60) == -signal.SIGKILL

    client, run = only_run(tmp_path)
    run_id = run.info.run_id
    assert run.info.status == "RUNNING"  # nobody could say otherwise
    heartbeat = float(run.data.tags["heartbeat"])
    before_kill = _val_loss_steps(client, run_id)
    assert len(before_kill) == 2  # epochs 0 and 1

    assert runs.find_stale(client, older_than_s=3600) == []  # it beat just now
    uri = f"sqlite:///{tmp_path}/mlruns/mlflow.db"
    assert runs.main(["stale", "--older-than", "0", "--tracking-uri", uri]) == 0
    out, err = capsys.readouterr()
    assert run_id in out and "with --older-than 0 a live run may be listed" in err
    assert client.get_run(run_id).info.status == "RUNNING"  # listing alone changes nothing
    assert runs.main(["stale", "--older-than", "0", "--mark", "--tracking-uri", uri]) == 0
    killed = client.get_run(run_id).info
    assert killed.status == "KILLED" and killed.end_time == int(heartbeat * 1000)
    assert runs.find_stale(client, older_than_s=0) == []

    folder = tmp_path / "killed" / "checkpoints"
    probe = tmp_path / "status_while_training"
    metrics = train(make_cfg(*TINY, "trainer.max_epochs=4", f"ckpt_path={folder}/last.ckpt",
                            "+callbacks.probe._target_=tests.helpers.WriteRunStatus",
                            f"+callbacks.probe.path={probe}"))
    client, run = only_run(tmp_path)  # the same run, continued
    assert run.info.run_id == run_id and run.info.status == "FINISHED"
    assert probe.read_text().split() == ["RUNNING"] * 3  # epochs 2 and 3, the test
    assert "error" not in run.data.tags
    history = _val_loss_steps(client, run_id)
    steps = [step for step, _ in history]
    assert history[:2] == before_kill and len(set(steps)) == len(steps) == 4  # epochs 0-3, once
    # the resumed run went on in the killed run's folder, and best.ckpt is the best of all 4
    assert not (tmp_path / "run" / "checkpoints").exists()
    best_epoch = min(range(4), key=lambda e: history[e][1])
    assert metrics["best/val/loss"] == pytest.approx(history[best_epoch][1])
    assert read_checkpoint(folder / "best.ckpt")["epoch"] == best_epoch
    assert run.data.tags["best_checkpoint"] == str(folder / "best.ckpt")
    assert read_checkpoint(folder / "last.ckpt")["epoch"] == 3
    assert sorted(p.name for p in folder.iterdir()) == ["best.ckpt", "last.ckpt"]


@pytest.mark.parametrize(("fault", "first_failing_save"), [
    (PermissionError(errno.EACCES, "Permission denied"), 1),  # a read-only checkpoint folder
    (OSError(errno.ENOSPC, "No space left on device"), 3),  # the disk fills in epoch 1
], ids=["read-only", "disk-full"])
def test_a_failed_checkpoint_write_fails_the_run_and_leaves_no_partial_file(
        make_cfg, tmp_path, monkeypatch, fault, first_failing_save):
    saves = []
    real_save = torch.save

    def failing_save(obj, f, *args, **kwargs):
        saves.append(obj["epoch"])
        if len(saves) < first_failing_save:
            return real_save(obj, f, *args, **kwargs)
        f.write(b"\0" * 4096)  # part of the file made it to disk
        raise fault

    monkeypatch.setattr(torch, "save", failing_save)
    with pytest.raises(CheckpointWriteError, match=r"checkpoints/(best|last)\.ckpt") as caught:
        train(make_cfg(*TINY, "trainer.max_epochs=3", "test=false"))
    assert caught.value.errno == fault.errno and fault.strerror in str(caught.value)
    assert len(saves) == first_failing_save  # the run stopped at the first failed save

    client, run = only_run(tmp_path)
    assert run.info.status == "FAILED"
    assert fault.strerror in run.data.tags["error"]
    folder = tmp_path / "run" / "checkpoints"
    on_disk = sorted(p.name for p in folder.iterdir())  # no temporary or truncated file
    uploaded = {a.path: a.file_size for a in client.list_artifacts(run.info.run_id, "checkpoints")}
    if first_failing_save == 1:  # nothing was ever written: nothing named, nothing uploaded
        assert on_disk == [] and uploaded == {} and "best_checkpoint" not in run.data.tags
        return
    # epoch 0's good checkpoints are kept in place, not replaced by epoch 1's partial ones
    assert on_disk == ["best.ckpt", "last.ckpt"]
    for name in on_disk:
        assert read_checkpoint(folder / name)["epoch"] == 0
        assert uploaded[f"checkpoints/{name}"] == (folder / name).stat().st_size
    assert run.data.tags["best_checkpoint"] == str(folder / "best.ckpt")


@pytest.mark.parametrize("server_down", [False, True])
def test_a_failed_checkpoint_upload_fails_the_run_and_keeps_the_files(make_cfg, tmp_path,
                                                                      monkeypatch, server_down):
    """The artifact store refuses the checkpoints at the end of a run that trained well (full,
    unwritable): the run must not end FINISHED without them, and the caller must hear where
    the files are; also when the store refuses everything from then on (a server down)."""
    real_log_artifact = mlflow.MlflowClient.log_artifact
    down = []

    def refusing(self, run_id, local_path, artifact_path=None):
        if artifact_path == "checkpoints":
            down.append(server_down)
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_log_artifact(self, run_id, local_path, artifact_path)

    def unreachable_after_the_upload(real):
        def call(self, *args, **kwargs):
            if any(down):
                raise ConnectionError("the MLflow server does not answer")
            return real(self, *args, **kwargs)
        return call

    for name in ("set_tag", "set_terminated"):
        monkeypatch.setattr(mlflow.MlflowClient, name,
                            unreachable_after_the_upload(getattr(mlflow.MlflowClient, name)))
    monkeypatch.setattr(mlflow.MlflowClient, "log_artifact", refusing)
    with pytest.raises(tracking.CheckpointUploadError, match="No space left on device") as caught:
        train(make_cfg(*TINY, "trainer.max_epochs=1", "test=false"))
    folder = tmp_path / "run" / "checkpoints"
    assert f"they are on disk: {folder / 'best.ckpt'}, {folder / 'last.ckpt'}" in str(
        caught.value)
    assert read_checkpoint(folder / "best.ckpt")["epoch"] == 0  # whole, where it says
    monkeypatch.undo()
    client, run = only_run(tmp_path)
    if server_down:  # nothing more reached it: the run is as Lightning left it
        assert run.info.status == "FINISHED" and "error" not in run.data.tags
        return
    assert run.info.status == "FAILED"
    assert "could not be uploaded" in run.data.tags["error"]
    assert run.data.tags["best_checkpoint"] == str(folder / "best.ckpt")
    assert client.list_artifacts(run.info.run_id, "checkpoints") == []


def test_an_interrupted_run_is_killed_not_failed(make_cfg, tmp_path):
    sigint = signal.getsignal(signal.SIGINT)  # Lightning ignores Ctrl-C once it has seen one
    try:
        with pytest.raises(SystemExit):
            train(make_cfg(*TINY, "trainer.max_epochs=3", "+callbacks.stop.epoch=0",
                           "+callbacks.stop.interrupt=true",
                           "+callbacks.stop._target_=tests.helpers.FailAtEpoch"))
    finally:
        signal.signal(signal.SIGINT, sigint)
    _, run = only_run(tmp_path)
    assert run.info.status == "KILLED"
    assert run.data.tags["error"].startswith("interrupted (SystemExit")


def test_a_run_stopped_by_sigterm_is_killed_and_exits_143(make_cfg, tmp_path):
    """Lightning turns SIGTERM into a SystemExit without a code, so the process exited 0 and a
    scheduler (or a sweep's slot) read a preempted run as a success."""
    sigterm = signal.getsignal(signal.SIGTERM)
    try:
        with pytest.raises(SystemExit) as stopped:
            train(make_cfg(*TINY, "trainer.max_epochs=3", "+callbacks.term.epoch=0",
                           "+callbacks.term._target_=tests.helpers.TerminateAtEpoch"))
    finally:
        signal.signal(signal.SIGTERM, sigterm)
    assert stopped.value.code == 128 + signal.SIGTERM
    _, run = only_run(tmp_path)
    assert run.info.status == "KILLED"
    assert run.data.tags["error"].startswith("interrupted (SIGTERMException")


def test_a_resume_that_cannot_work_is_a_clear_error_and_leaves_the_run_as_it_was(make_cfg,
                                                                                   tmp_path):
    train(make_cfg(*TINY, "model.config.latent_dim=16", "test=false"))
    client, before = only_run(tmp_path)
    run_id = before.info.run_id
    last = tmp_path / "run" / "checkpoints" / "last.ckpt"

    def unchanged() -> None:
        _, after = only_run(tmp_path)
        assert (after.info.status, after.info.end_time) == ("FINISHED", before.info.end_time)
        assert after.data.tags == before.data.tags
        assert len(client.get_metric_history(run_id, "val/loss")) == 2

    # another model: named key by key, before anything is loaded or logged
    with pytest.raises(ValueError, match=r"config\.latent_dim: 16 → 8") as caught:
        train(make_cfg(*TINY, "model.config.latent_dim=8", f"ckpt_path={last}"))
    assert "config.encoder_hidden" not in str(caught.value)  # only what differs
    unchanged()
    artifacts = {a.path for a in client.list_artifacts(run_id)}
    assert "config_resumed.yaml" not in artifacts

    # the right model, but a checkpoint without the optimiser's state: Lightning cannot
    # restore the training, and the run it would have continued keeps its FINISHED status
    weights_only = tmp_path / "weights_only.ckpt"
    ckpt = torch.load(last, weights_only=True)
    del ckpt["optimizer_states"]
    torch.save(ckpt, weights_only)
    with pytest.raises(KeyError, match="only the model"):
        train(make_cfg(*TINY, "model.config.latent_dim=16", f"ckpt_path={weights_only}"))
    unchanged()


def test_an_atomic_save_replaces_a_file_whole_or_not_at_all(tmp_path, monkeypatch):
    path = tmp_path / "last.ckpt"
    leftover = tmp_path / ".last.ckpt.k1ll3d.tmp"  # a write killed mid-way, earlier
    leftover.write_bytes(b"\0" * 100)
    save_atomically({"epoch": 0}, path)
    assert torch.load(path) == {"epoch": 0}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last.ckpt"]

    def interrupted_save(obj, f, *args, **kwargs):
        f.write(b"\0" * 100)
        raise KeyboardInterrupt

    monkeypatch.setattr(torch, "save", interrupted_save)
    with pytest.raises(KeyboardInterrupt):
        save_atomically({"epoch": 1}, path)
    monkeypatch.undo()
    assert torch.load(path) == {"epoch": 0}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last.ckpt"]


class _FillsUp:
    """A file on a disk with `room` bytes left: writes beyond them fail as the disk does."""

    def __init__(self, file, room: int) -> None:
        self.file, self.room = file, room

    def write(self, data) -> int:
        data = memoryview(data).cast("B")
        n = min(len(data), self.room)
        self.file.write(data[:n])
        self.room -= n
        if n < len(data):
            raise OSError(errno.ENOSPC, "No space left on device")
        return n

    def __getattr__(self, name: str):
        return getattr(self.file, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.file.close()


def test_a_disk_that_fills_mid_write_is_named_and_keeps_the_previous_file(tmp_path,
                                                                            monkeypatch):
    """torch.save's zip writer had turned the disk's OSError into 'RuntimeError: [enforce fail
    at inline_container.cc] unexpected pos', naming neither the file nor the cause."""
    import os

    path = tmp_path / "last.ckpt"
    save_atomically({"epoch": 0}, path)
    real_fdopen = os.fdopen
    monkeypatch.setattr(os, "fdopen", lambda fd, mode: _FillsUp(real_fdopen(fd, mode), 4096))
    with pytest.raises(CheckpointWriteError, match=rf"could not write checkpoint "
                                                   rf"{re.escape(str(path))}: No space left "
                                                   rf"on device") as caught:
        save_atomically({"epoch": 1, "w": torch.zeros(100_000)}, path)
    monkeypatch.undo()
    assert caught.value.errno == errno.ENOSPC
    assert torch.load(path) == {"epoch": 0}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last.ckpt"]


def test_a_fitted_model_has_no_training_to_resume(make_cfg, tmp_path):
    (tmp_path / "any.ckpt").write_bytes(b"")
    with pytest.raises(ValueError, match="physics model is fitted in one go"):
        train(make_cfg(*TINY, "model=physics", f"ckpt_path={tmp_path}/any.ckpt"))


def test_last_ckpt_is_the_last_epoch_even_when_it_is_not_the_best(make_cfg, tmp_path):
    """Lightning 2.6 rewrites last.ckpt only on epochs that saved a best one; monitoring the
    epoch number (mode min) nothing improves after the first epoch, and a resume must still
    start after the last one (not repeat and log twice every epoch of a plateau).
    Checkpoints are readable by others as the umask allows, not mkstemp's 0600."""
    import os

    cfg = make_cfg(*TINY, "logger=none", "test=false", "trainer.max_epochs=3",
                   "callbacks.model_checkpoint.monitor=epoch",
                   "callbacks.early_stopping.monitor=val/loss",
                   "callbacks.early_stopping.patience=10")
    train(cfg)
    folder = Path(cfg.paths.output_dir) / "checkpoints"
    last = torch.load(folder / "last.ckpt", weights_only=True)
    best = torch.load(folder / "best.ckpt", weights_only=True)
    assert last["epoch"] == 2 and best["epoch"] == 0  # epochs counted from 0
    umask = os.umask(0)
    os.umask(umask)
    assert (folder / "last.ckpt").stat().st_mode & 0o777 == 0o666 & ~umask


def test_a_run_resumed_in_a_moved_folder_keeps_its_best_and_its_last(make_cfg, tmp_path):
    """The checkpoints name the folder they were written in; after the run folder moved
    (another disk, a copy to another machine) Lightning alone forgot the best score, so the
    next epoch replaced best.ckpt however bad, and wrote last-v1.ckpt. Monitoring the epoch
    number (mode min), epoch 0 stays the best."""
    first = make_cfg(*TINY, "logger=none", "test=false", "trainer.max_epochs=2",
                     "callbacks.model_checkpoint.monitor=epoch",
                     "callbacks.early_stopping.monitor=val/loss",
                     "callbacks.early_stopping.patience=10")
    train(first)
    moved = tmp_path / "elsewhere"
    Path(first.paths.output_dir).rename(moved)
    folder = moved / "checkpoints"
    resumed = make_cfg(*TINY, "logger=none", "test=false", "trainer.max_epochs=4",
                       "callbacks.model_checkpoint.monitor=epoch",
                       "callbacks.early_stopping.monitor=val/loss",
                       "callbacks.early_stopping.patience=10", f"ckpt_path={folder}/last.ckpt")
    metrics = train(resumed)
    assert sorted(p.name for p in folder.iterdir()) == ["best.ckpt", "last.ckpt"]
    assert read_checkpoint(folder / "best.ckpt")["epoch"] == 0
    assert read_checkpoint(folder / "last.ckpt")["epoch"] == 3
    assert metrics["best/epoch"] == 0


def test_a_checkpoint_from_another_mlflow_store_resumes_in_a_new_run(make_cfg, tmp_path):
    """A checkpoint names the MLflow run that wrote it; resumed against a store without that
    run (another machine's), training goes on in a new run that says where it came from."""
    train(make_cfg(*TINY, "test=false"))
    _, first = only_run(tmp_path)
    folder = tmp_path / "run" / "checkpoints"
    other = f"sqlite:///{tmp_path}/other/mlflow.db"
    (tmp_path / "other").mkdir()
    with pytest.raises(ValueError, match=r"logger.mlflow.run_id=0123456789abcdef0123456789abcdef:"
                                         r" no such run in the MLflow store sqlite:///"):
        train(make_cfg(*TINY, "test=false", "trainer.max_epochs=3", f"ckpt_path={folder}/last.ckpt",
                       f"logger.mlflow.tracking_uri={other}",
                       "logger.mlflow.run_id=0123456789abcdef0123456789abcdef"))
    train(make_cfg(*TINY, "test=false", "trainer.max_epochs=3", f"ckpt_path={folder}/last.ckpt",
                   f"logger.mlflow.tracking_uri={other}"))
    client = mlflow.MlflowClient(other)
    (run,) = client.search_runs([client.get_experiment_by_name("train").experiment_id])
    assert run.info.status == "FINISHED" and run.info.run_id != first.info.run_id
    assert run.data.tags["resumed_from_run"] == first.info.run_id
    first_client, _ = only_run(tmp_path)
    assert len(_val_loss_steps(first_client, first.info.run_id)) == 2  # epochs 0 and 1 there,
    assert len(_val_loss_steps(client, run.info.run_id)) == 1  # epoch 2 here: resumed


def test_a_moved_state_is_read_in_the_new_folder_only_for_its_own_best_checkpoint(tmp_path):
    from tvae.checkpointing import _as_of_folder

    old, new = tmp_path / "old", tmp_path / "new"
    new.mkdir()
    state = {"dirpath": str(old), "best_model_path": str(old / "best.ckpt"),
             "best_model_score": torch.tensor(0.5), "last_model_path": str(old / "last.ckpt"),
             "kth_best_model_path": str(old / "best.ckpt"),
             "best_k_models": {str(old / "best.ckpt"): torch.tensor(0.5)}}

    def best_file(path: str, score: float) -> None:
        torch.save({"callbacks": {"ModelCheckpoint{}": {"best_model_path": path,
                                                        "best_model_score": torch.tensor(score)}}},
                   new / "best.ckpt")

    assert _as_of_folder(state, old, new) is state  # no best.ckpt in the new folder
    best_file(str(old / "best.ckpt"), 0.7)  # a worse best.ckpt there: another run's
    assert _as_of_folder(state, old, new) is state
    best_file(str(old / "best.ckpt"), 0.3)  # a better one: written after the state (killed
    assert _as_of_folder(state, old, new)["dirpath"] == str(new)  # before last.ckpt), moved
    best_file(str(old / "best.ckpt"), 0.5)  # the state's own best, moved
    moved = _as_of_folder(state, old, new)
    assert moved["dirpath"] == str(new) and moved["best_model_path"] == str(new / "best.ckpt")
    assert moved["last_model_path"] == str(new / "last.ckpt")
    assert list(moved["best_k_models"]) == [str(new / "best.ckpt")]
    elsewhere = {**state, "best_model_path": str(tmp_path / "a" / "best.ckpt")}
    assert _as_of_folder(elsewhere, old, new) is elsewhere  # its best was never in `old`
    # moved twice: best.ckpt still names the folder it was written in, before `old`
    best_file(str(tmp_path / "first" / "best.ckpt"), 0.5)
    assert _as_of_folder(state, old, new)["best_model_path"] == str(new / "best.ckpt")
    # the run resumed is known: a best.ckpt of another run, even with that score, is not its
    assert _as_of_folder(state, old, new, run_id="run-a") is state
    torch.save({**torch.load(new / "best.ckpt", weights_only=True), "mlflow_run_id": "run-a"},
               new / "best.ckpt")
    assert _as_of_folder(state, old, new, run_id="run-a")["dirpath"] == str(new)


def test_a_failed_resume_keeps_its_own_error_when_the_store_is_down(caplog):
    """A continued run that never went live gets its old status back; with the MLflow server
    down that fails too, and must not replace the error that ended the resume."""
    from types import SimpleNamespace

    class DownStore:
        def get_run(self, run_id):
            return SimpleNamespace(info=SimpleNamespace(status="FINISHED", end_time=5),
                                   data=SimpleNamespace(tags={}))

        def set_terminated(self, *args, **kwargs):
            raise ConnectionError("the MLflow server does not answer")

        update_run = set_terminated

    record = tracking.RunRecord(SimpleNamespace(experiment=DownStore(), run_id="r"),
                                continued=True)
    with caplog.at_level("WARNING"):
        record.close(None, ValueError("the resume failed"))  # returns: the caller re-raises
    assert "could not get back its status FINISHED" in caplog.text


def test_a_run_killed_between_its_best_and_last_checkpoints_keeps_that_best(make_cfg, tmp_path):
    """A new best epoch writes best.ckpt, then last.ckpt: a kill between the two leaves a
    best.ckpt one epoch newer than the last.ckpt the run resumes from, whose state names the
    best score before it, so Lightning alone let the re-run epoch replace best.ckpt even when
    it scored worse than the one on disk. Monitoring the epoch number (mode max), every epoch
    is a new best and the re-run epoch 1 scores the same as the killed one: no better, so
    best.ckpt must stay the file it is."""
    import shutil

    common = (*TINY, "logger=none", "test=false", "callbacks.model_checkpoint.monitor=epoch",
              "callbacks.model_checkpoint.mode=max", "callbacks.early_stopping.monitor=val/loss",
              "callbacks.early_stopping.mode=min", "callbacks.early_stopping.patience=10")
    first = make_cfg(*common, "trainer.max_epochs=1")
    train(first)
    folder = Path(first.paths.output_dir) / "checkpoints"
    shutil.copy(folder / "last.ckpt", tmp_path / "last_of_epoch_0.ckpt")
    train(make_cfg(*common, "trainer.max_epochs=2", f"ckpt_path={folder}/last.ckpt"))
    assert read_checkpoint(folder / "best.ckpt")["epoch"] == 1
    # killed after epoch 1's best.ckpt, before its last.ckpt
    shutil.copy(tmp_path / "last_of_epoch_0.ckpt", folder / "last.ckpt")
    best_file = (folder / "best.ckpt").stat().st_ino  # an atomic save is a new file

    metrics = train(make_cfg(*common, "trainer.max_epochs=2", f"ckpt_path={folder}/last.ckpt"))
    assert metrics["best/epoch"] == 1.0
    assert (folder / "best.ckpt").stat().st_ino == best_file  # not replaced by the re-run
    assert read_checkpoint(folder / "last.ckpt")["epoch"] == 1


def test_a_newer_best_checkpoint_is_taken_only_when_it_is_better_and_of_the_same_run(tmp_path):
    from tvae.checkpointing import _with_newer_best

    best = tmp_path / "best.ckpt"
    state = {"dirpath": str(tmp_path), "best_model_path": str(best),
             "best_model_score": torch.tensor(0.5), "kth_best_model_path": str(best),
             "kth_value": torch.tensor(0.5), "best_k_models": {str(best): torch.tensor(0.5)}}

    def best_file(score: float, **extra) -> None:
        torch.save({"callbacks": {"ModelCheckpoint{}": {"best_model_path": str(best),
                                                        "best_model_score": torch.tensor(score)}},
                    **extra}, best)

    assert _with_newer_best(state, None, "min") is state  # no file
    best.write_bytes(b"\0" * 64)
    assert _with_newer_best(state, None, "min") is state  # not a whole checkpoint
    best_file(0.5)
    assert _with_newer_best(state, None, "min") is state  # the state's own best
    best_file(0.7)
    assert _with_newer_best(state, None, "min") is state  # worse: the state's stands
    assert float(_with_newer_best(state, None, "max")["best_model_score"]) == pytest.approx(0.7)
    best_file(0.3, mlflow_run_id="run-b")
    assert _with_newer_best(state, "run-a", "min") is state  # another run's
    newer = _with_newer_best(state, "run-b", "min")
    assert float(newer["best_model_score"]) == float(newer["kth_value"]) == pytest.approx(0.3)
    assert newer["kth_best_model_path"] == str(best)
    top = {k: float(v) for k, v in newer["best_k_models"].items()}
    assert top == {str(best): pytest.approx(0.3)}


@pytest.mark.parametrize("argv, message", [
    (["--older-than", "-5"], r"--older-than must be a finite number of seconds >= 0, got -5"),
    (["--older-than", "inf"], r"--older-than must be a finite number of seconds >= 0, got inf"),
    (["--tracking-uri", "http://127.0.0.1:1"],
     r"the MLflow store http://127.0.0.1:1 cannot be read: .*Connection refused"),
    (["--tracking-uri", "sqlite:///{tmp}/text.db"],
     r"the MLflow store sqlite:///.*text.db cannot be read: .*file is not a database"),
])
def test_the_stale_runs_command_names_a_bad_setting_or_store_in_one_line(argv, message, capsys,
                                                                        monkeypatch, tmp_path):
    """A negative age would call every live run stale (and --mark kill it); a store that
    cannot be reached, or a file that is no database, had ended in a traceback."""
    monkeypatch.setenv("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "0")
    (tmp_path / "text.db").write_text("not a database\n")
    with pytest.raises(SystemExit) as stopped:
        runs.main(["stale", *(a.format(tmp=tmp_path) for a in argv)])
    assert stopped.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert re.fullmatch(rf"python -m tvae\.runs: error: {message}.*", err[-1])


def test_a_run_whose_heartbeat_tag_is_no_number_is_judged_by_its_start(tmp_path, caplog):
    """One hand-edited tag had failed the whole listing ('could not convert string')."""
    client = mlflow.MlflowClient(f"sqlite:///{tmp_path}/mlflow.db")
    experiment = client.create_experiment("train")
    edited, quiet = (client.create_run(experiment).info for _ in range(2))
    client.set_tag(edited.run_id, runs.HEARTBEAT_TAG, "not-a-number")
    client.set_tag(quiet.run_id, runs.HEARTBEAT_TAG, "1000.0")  # long ago
    with caplog.at_level("WARNING", logger="tvae.runs"):
        found = {r.run_id: r.last_seen for r in runs.find_stale(client, older_than_s=3600)}
    assert found == {quiet.run_id: 1000.0}  # the edited one started just now
    assert f"run {edited.run_id}: its heartbeat tag 'not-a-number' is not a unix time" in \
        caplog.text
    later = edited.start_time / 1000 + 7200
    found = {r.run_id: r.last_seen for r in runs.find_stale(client, 3600, now=later)}
    assert found == {quiet.run_id: 1000.0, edited.run_id: edited.start_time / 1000}


def test_a_state_of_another_folder_names_no_best_checkpoint_of_this_run(tmp_path):
    """Only last.ckpt copied to a new folder: its state names the old folder's best.ckpt,
    which Lightning kept as the best path, so a resume that failed before its first epoch
    tagged and uploaded that file (another folder's, maybe another run's) as its best."""
    from tvae.checkpointing import BestAndLastCheckpoint

    old, new = tmp_path / "old", tmp_path / "new"
    old.mkdir()
    torch.save({"callbacks": {}}, old / "best.ckpt")
    state = {"dirpath": str(old), "best_model_path": str(old / "best.ckpt"),
             "best_model_score": torch.tensor(0.5), "last_model_path": str(old / "last.ckpt"),
             "kth_best_model_path": str(old / "best.ckpt"), "kth_value": torch.tensor(0.5),
             "best_k_models": {str(old / "best.ckpt"): torch.tensor(0.5)}, "monitor": "val/loss"}
    callback = BestAndLastCheckpoint(dirpath=str(new), filename="best", monitor="val/loss")
    with pytest.warns(UserWarning, match="dirpath has changed"):
        callback.load_state_dict(state)
    assert callback.best_model_path == "" and callback.best_model_score is None
    same = BestAndLastCheckpoint(dirpath=str(old), filename="best", monitor="val/loss")
    same.load_state_dict(state)  # its own folder: everything restored
    assert same.best_model_path == str(old / "best.ckpt") and float(same.best_model_score) == 0.5
    ancient = BestAndLastCheckpoint(dirpath=str(old), filename="best", monitor="val/loss")
    ancient.load_state_dict({k: v for k, v in state.items() if k != "dirpath"})  # as Lightning
    assert ancient.best_model_path == str(old / "best.ckpt")  # reads it: of this folder


def test_a_moved_folder_killed_between_its_best_and_last_keeps_the_newer_best(tmp_path):
    """Moved, and killed between best.ckpt and last.ckpt: the better best.ckpt in the new
    folder is the state's own newer one, its score the best so far (the state had been left
    of the old folder, and Lightning dropped the score: the next epoch replaced best.ckpt)."""
    from tvae.checkpointing import BestAndLastCheckpoint

    old, new = tmp_path / "old", tmp_path / "new"
    new.mkdir()
    torch.save({"mlflow_run_id": "run-a", "callbacks": {"ModelCheckpoint{}": {
        "best_model_path": str(old / "best.ckpt"), "best_model_score": torch.tensor(0.3)}}},
        new / "best.ckpt")
    state = {"dirpath": str(old), "best_model_path": str(old / "best.ckpt"),
             "best_model_score": torch.tensor(0.5), "last_model_path": str(old / "last.ckpt"),
             "kth_best_model_path": str(old / "best.ckpt"), "kth_value": torch.tensor(0.5),
             "best_k_models": {str(old / "best.ckpt"): torch.tensor(0.5)}, "monitor": "val/loss"}
    callback = BestAndLastCheckpoint(dirpath=str(new), filename="best", monitor="val/loss")
    callback.resumed_run = "run-a"
    callback.load_state_dict(state)
    assert callback.best_model_path == str(new / "best.ckpt")
    assert float(callback.best_model_score) == pytest.approx(0.3)
    assert callback.last_model_path == str(new / "last.ckpt")
