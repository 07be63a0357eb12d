"""Distributed training (trainer=ddp): one real run in 2 CPU processes (gloo), checked against
the single-process data and metrics, and against what must exist only once."""

from __future__ import annotations

import hashlib
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import lightning as L
import mlflow
import pytest
import torch
from torch.utils.data import DataLoader

from datamodules.flight_datamodule import _EvalBatches, _RandomWindows
from tests.conftest import TINY, compose_config
from tvae.checkpoint import read_checkpoint
from tvae.config import instantiate

REPO = Path(__file__).resolve().parents[1]
# 5 validation flights: the two processes score 3 and 2, so a mean that ignored the counts (or
# padded the split with a repeated flight) would differ from the single-process one; each
# process draws its training windows in 2 DataLoader workers
DDP_RUN = (*TINY, "data.n_train=50", "data.num_workers=2", "trainer=ddp",
           "trainer.accelerator=cpu", "trainer.devices=2")


def fingerprints(batch: dict[str, torch.Tensor]) -> list[str]:
    """One short digest per training window (its values and cut): equal windows, equal ids."""
    return [hashlib.blake2b(v.numpy().tobytes() + c.numpy().tobytes(), digest_size=8).hexdigest()
            for v, c in zip(batch["values"].cpu(), batch["cut"].cpu(), strict=True)]


class WindowLog(L.Callback):
    """Writes the fingerprints of the training windows this process trained on, per epoch, to
    `folder`/rank<global rank>.json (plugged in by the config, so it runs in every process)."""

    def __init__(self, folder: str) -> None:
        self.folder = Path(folder)
        self.seen: dict[int, list[str]] = {}

    def on_train_batch_start(self, trainer: L.Trainer, pl_module: L.LightningModule,
                             batch: dict[str, torch.Tensor], batch_idx: int) -> None:
        self.seen.setdefault(trainer.current_epoch, []).extend(fingerprints(batch))

    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self.folder.mkdir(parents=True, exist_ok=True)
        (self.folder / f"rank{trainer.global_rank}.json").write_text(json.dumps(self.seen))


@pytest.fixture(scope="module")
def ddp_run(tmp_path_factory) -> Path:
    """`tvae-train trainer=ddp` with 2 CPU processes through Lightning's own launcher."""
    root = tmp_path_factory.mktemp("ddp")
    command = [sys.executable, "-m", "tvae.train", *DDP_RUN, f"hydra.run.dir={root / 'run'}",
               "+callbacks.window_log._target_=tests.test_ddp.WindowLog",
               f"+callbacks.window_log.folder={root / 'windows'}"]
    env = {**os.environ, "TVAE_ROOT": str(root)}
    env.pop("MLFLOW_TRACKING_URI", None)
    done = subprocess.run(command, cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=150)  # a hung collective fails the test
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return root


def test_processes_train_on_their_own_batches_of_the_single_process_epoch(ddp_run, tmp_path):
    """Rank r trains on batches r, r + 2, ... of the epoch one process would draw (through its
    two workers, in order): together the whole epoch, no batch twice. (Windows are drawn with
    replacement, so two draws can hold the same window by chance: the batches are compared in
    order, not as sets of windows.)"""
    ranks = [json.loads((ddp_run / "windows" / f"rank{r}.json").read_text()) for r in (0, 1)]
    dm = instantiate(compose_config(tmp_path, list(DDP_RUN)), "data")
    dm.setup("fit")
    for epoch in (0, 1):
        single = [fingerprints(batch) for batch in _RandomWindows(
            dm.train_sampler, dm.n_batches, dm.batch_size, dm.seed, lambda e=epoch: e)]
        assert len(single) == 4
        for rank, seen in enumerate(ranks):
            assert seen[str(epoch)] == [w for batch in single[rank::2] for w in batch]
        assert ranks[0][str(epoch)] != ranks[1][str(epoch)]


def test_one_mlflow_run_one_set_of_checkpoints_one_value_everywhere(ddp_run):
    client = mlflow.MlflowClient(f"sqlite:///{ddp_run}/mlruns/mlflow.db")
    experiment = client.get_experiment_by_name("train")
    (run,) = client.search_runs([experiment.experiment_id])
    assert run.info.status == "FINISHED"
    assert {"val/loss", "val/err_mean", "test/err_given30"} <= set(run.data.metrics)
    checkpoints = ddp_run / "run" / "checkpoints"
    assert sorted(p.name for p in checkpoints.iterdir()) == ["best.ckpt", "last.ckpt"]
    artifacts = client.list_artifacts(run.info.run_id, "checkpoints")
    assert sorted(Path(a.path).name for a in artifacts) == ["best.ckpt", "last.ckpt"]
    # what `main` returns to a sweep, in each process: the one global best val/loss
    logs = [ddp_run / "run" / name for name in ("train.log", "train_ddp_process_1.log")]
    returned = [float(re.search(r"val/loss = (\S+)", p.read_text()).group(1)) for p in logs]
    assert returned == [run.data.metrics["best/val/loss"]] * 2


def test_validation_metrics_equal_the_single_process_ones(ddp_run, tmp_path):
    """The last checkpoint was saved right after the last validation, whose metrics were logged
    by rank 0. They equal one process's validation of all 5 flights: val/kl (closed form), and
    val/err_mean too, a Monte-Carlo estimate whose draws follow each window's index among all
    (seeds from the batch had given rank 1's windows rank 0's draws); it is the mean of the
    ranks' shares (3 and 2 flights) weighted by scored steps, not the plain mean of the two."""
    cfg = compose_config(tmp_path, list(DDP_RUN))
    dm = instantiate(cfg, "data")
    dm.setup("fit")
    assert len(dm.val_flights) == 5
    model = instantiate(cfg, "model", data=dm.spec.as_dict())
    model.load_state_dict(read_checkpoint(ddp_run / "run" / "checkpoints" / "last.ckpt")
                          ["state_dict"])
    trainer = L.Trainer(accelerator="cpu", devices=1, logger=False, enable_progress_bar=False,
                        enable_model_summary=False)
    (single,) = trainer.validate(model, datamodule=dm, verbose=False)
    shares = [trainer.validate(model, verbose=False, dataloaders=DataLoader(
        _EvalBatches(dm.val_batch, "validation", rank, 2), batch_size=None))[0]["val/err_mean"]
        for rank in (0, 1)]
    future = dm.val_batch["mask"] & (torch.arange(dm.n_steps) >= model.hparams.val_given)
    counts = [int(future[rank::2].sum()) for rank in (0, 1)]
    weighted = sum(m * c for m, c in zip(shares, counts, strict=True)) / sum(counts)
    assert weighted == pytest.approx(single["val/err_mean"], rel=1e-5)
    assert weighted != pytest.approx(sum(shares) / 2, rel=1e-3)  # the weights matter here

    client = mlflow.MlflowClient(f"sqlite:///{ddp_run}/mlruns/mlflow.db")
    (run,) = client.search_runs([client.get_experiment_by_name("train").experiment_id])

    def logged(name: str) -> float:
        return max(client.get_metric_history(run.info.run_id, name), key=lambda m: m.step).value

    assert logged("val/kl") == pytest.approx(single["val/kl"], rel=1e-5)
    assert logged("val/err_mean") == pytest.approx(single["val/err_mean"], rel=1e-5)
