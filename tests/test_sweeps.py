"""Optuna sweeps as Hydra multiruns: trials in MLflow, resume, failures, concurrent workers."""

import os
import subprocess
import sys
from pathlib import Path

import mlflow
import optuna
import pytest

REPO = Path(__file__).resolve().parents[1]
TINY = ["debug=tiny", "test=false", "data.n_train=30", "data.n_test=4"]


def _sweep(root: Path, *args: str, background: bool = False):
    cmd = [sys.executable, "-m", "tvae.train", "-m", *args, *TINY,
           f"hydra.sweeper.storage=sqlite:///{root}/optuna.db"]
    env = {**os.environ, "TVAE_ROOT": str(root)}
    if background:
        return subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True)
    out = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    return out.stdout + out.stderr


def _study(root: Path, name: str) -> optuna.Study:
    return optuna.load_study(study_name=name, storage=f"sqlite:///{root}/optuna.db")


def _runs(root: Path, experiment: str):
    client = mlflow.MlflowClient(f"sqlite:///{root}/mlruns/mlflow.db")
    return client.search_runs([client.get_experiment_by_name(experiment).experiment_id])


def test_a_sweep_logs_every_trial_and_resumes_the_same_study(tmp_path):
    out = _sweep(tmp_path, "hparams_search=tvae_sizes", "hydra.sweeper.n_trials=2")
    study = _study(tmp_path, "tvae_sizes")
    assert [t.state.name for t in study.trials] == ["COMPLETE", "COMPLETE"]
    runs = {r.data.tags["trial"]: r for r in _runs(tmp_path, "sweep_tvae_sizes")}
    assert set(runs) == {"0", "1"}
    for t in study.trials:
        run = runs[str(t.number)]
        assert run.info.status == "FINISHED" and run.data.tags["study"] == "tvae_sizes"
        assert t.user_attrs["mlflow_run_id"] == run.info.run_id
        assert Path(t.user_attrs["checkpoint"]).is_file()
        assert run.data.params["model/latent_dim"] == str(t.params["model.latent_dim"])
        assert t.value == pytest.approx(run.data.metrics["val/loss"], rel=0.5)
    assert "sweep summary" in out and "best checkpoint:" in out and "tvae-eval ckpt=" in out
    # run again: the same study goes on
    _sweep(tmp_path, "hparams_search=tvae_sizes", "hydra.sweeper.n_trials=1")
    assert len(_study(tmp_path, "tvae_sizes").trials) == 3


def test_a_failing_trial_is_recorded_and_the_sweep_goes_on(tmp_path):
    _sweep(tmp_path, "hparams_search=failing", "hydra.searchpath=[file://tests/conf]")
    trials = _study(tmp_path, "failing").trials
    assert len(trials) == 4  # the sweep went on after the failures
    expected = {0: ("FAIL", "FAILED"), 99: ("COMPLETE", "FINISHED")}
    status = {r.data.tags["trial"]: r.info.status for r in _runs(tmp_path, "sweep_failing")}
    assert {t.params["callbacks.boom.epoch"] for t in trials} == {0, 99}
    for t in trials:
        state, run_status = expected[t.params["callbacks.boom.epoch"]]
        assert t.state.name == state and status[str(t.number)] == run_status


def test_the_failure_budget_stops_a_sweep(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "tvae.train", "-m", "hparams_search=failing",
         "hydra.searchpath=[file://tests/conf]", "sweep_max_failure_rate=0.0", *TINY,
         f"hydra.sweeper.storage=sqlite:///{tmp_path}/optuna.db"],
        cwd=REPO, env={**os.environ, "TVAE_ROOT": str(tmp_path)}, capture_output=True, text=True)
    assert proc.returncode != 0
    assert "sweep stopped" in proc.stdout + proc.stderr


def test_two_workers_share_one_sqlite_study(tmp_path):
    workers = [
        _sweep(tmp_path, "hparams_search=lstm_sizes", "hydra.sweeper.n_trials=2",
               f"hydra.sweeper.sampler.seed={seed}", f"hydra.sweep.dir={tmp_path}/w{seed}",
               background=True)
        for seed in (1, 2)
    ]
    for w in workers:
        out, _ = w.communicate(timeout=600)
        assert w.returncode == 0, out[-3000:]
    trials = _study(tmp_path, "lstm_sizes").trials
    assert sorted(t.number for t in trials) == [0, 1, 2, 3]
    assert all(t.state.name == "COMPLETE" for t in trials)
    assert len({t.user_attrs["mlflow_run_id"] for t in trials}) == 4
