"""Sweeps end to end on tiny trials: pruning, a killed worker, failures, PostgreSQL workers.

Sweeps run in this process where they can (`tvae-train -m` through its Hydra main): an
interpreter start costs ~15 s. Subprocesses are used where a test needs another process: a
worker to kill, a second worker, slots (n_jobs > 1) that start jobs as processes.
"""

from __future__ import annotations

import os
import shlex
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import mlflow
import optuna
import pytest
import yaml
from hydra.core.global_hydra import GlobalHydra
from omegaconf import OmegaConf
from optuna.trial import TrialState

from tests.conftest import TINY, compose_config
from tests.postgres import postgres_server
from tvae.sweep_job import prediction_flops
from tvae.sweeps import STATES, retrain_command, summary
from tvae.tracking import prepare_store
from tvae.train import main

REPO = Path(__file__).resolve().parents[1]
TEST_SWEEPS = f"hydra.searchpath=[file://{REPO}/tests/conf]"
JOB = [*TINY, "test=false"]
# a killed worker's trial is stale 3 s after its last heartbeat
FAST_HEARTBEAT = ["hydra.sweeper.heartbeat_interval=1", "hydra.sweeper.grace_period=3"]
LEARNS = {"model.optimizer.lr": 3e-3, "model.optimizer.weight_decay": 0.0}
HOPELESS = {"model.optimizer.lr": 1e-12, "model.optimizer.weight_decay": 0.0}


def sweep_here(monkeypatch: pytest.MonkeyPatch, root: Path, *args: str) -> None:
    """`tvae-train -m <args>` in this process, writing under root."""
    monkeypatch.setenv("TVAE_ROOT", str(root))
    monkeypatch.setattr(sys, "argv", ["tvae-train", "-m", *args])
    GlobalHydra.instance().clear()
    main()


def sweep_process(root: Path, *args: str) -> subprocess.Popen:
    """`python -m tvae.train -m <args>` as a process (in its own session, to be killed whole)."""
    return subprocess.Popen([sys.executable, "-m", "tvae.train", "-m", *args], cwd=REPO,
                            env={**os.environ, "TVAE_ROOT": str(root)}, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            start_new_session=True)


def wait_for(condition: Callable[[], Any], timeout: float, what: str) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.5)
    raise TimeoutError(f"waited {timeout} s for {what}")


@pytest.fixture(scope="session")
def mlflow_uri(tmp_path_factory) -> str:
    """One MLflow store for the sweep tests (creating one takes seconds); each test logs to
    experiments of its own (task_name)."""
    uri = f"sqlite:///{tmp_path_factory.mktemp('sweeps_mlflow')}/mlflow.db"
    prepare_store(uri)
    return uri


def job(mlflow_uri: str, task_name: str) -> list[str]:
    """The overrides of a tiny job logging to the shared store, experiment `task_name`."""
    return [*JOB, f"logger.mlflow.tracking_uri={mlflow_uri}", f"task_name={task_name}"]


def runs_by_trial(mlflow_uri: str, experiment: str) -> dict[int, Any]:
    """The MLflow runs of a sweep by their trial tag; no two runs may share one."""
    client = mlflow.MlflowClient(mlflow_uri)
    runs = client.search_runs([client.get_experiment_by_name(experiment).experiment_id])
    by_trial = {int(r.data.tags["trial"]): r for r in runs}
    assert len(by_trial) == len(runs), "two MLflow runs carry the same trial tag"
    return by_trial


def check_runs(trials: list[optuna.trial.FrozenTrial], runs: dict[int, Any]) -> None:
    """Every trial that trained has its own MLflow run saying how it ended; every complete one
    also its own checkpoint."""
    status = {TrialState.COMPLETE: "FINISHED", TrialState.PRUNED: "KILLED",
              TrialState.FAIL: "FAILED"}
    complete = [t for t in trials if t.state == TrialState.COMPLETE]
    for t in trials:
        if t.state not in status or t.number not in runs:
            continue
        run = runs[t.number]
        assert t.user_attrs["mlflow_run_id"] == run.info.run_id
        assert run.info.status == status[t.state], (t.number, t.state)
        assert run.data.tags["sweep_state"] == STATES[t.state]
    assert all(t.number in runs for t in complete)
    assert len({t.user_attrs["mlflow_run_id"] for t in complete}) == len(complete)
    checkpoints = {t.user_attrs["checkpoint"] for t in complete}
    assert len(checkpoints) == len(complete) and all(Path(c).is_file() for c in checkpoints)


def test_a_killed_worker_a_rerun_with_pruning_and_the_retrain_command(
        tmp_path, monkeypatch, mlflow_uri):
    storage = f"sqlite:///{tmp_path}/optuna.db"
    args = ["hparams_search=hopeless", TEST_SWEEPS, *job(mlflow_uri, "sweep_killed"),
            f"hydra.sweeper.storage={storage}",
            *FAST_HEARTBEAT]
    # the worker's first job waits in its second epoch (the first one's checkpoint written) to
    # be killed there
    paused = tmp_path / "paused"
    worker = sweep_process(tmp_path, *args, f"hydra.sweep.dir={tmp_path}/killed",
                           "+callbacks.pause._target_=tests.helpers.PauseAtEpoch",
                           "+callbacks.pause.epoch=1", f"+callbacks.pause.marker={paused}")

    def training() -> optuna.trial.FrozenTrial | None:  # trial 0 once its job trains
        try:
            trials = optuna.load_study(study_name="hopeless", storage=storage).trials
        except KeyError:  # no study yet
            return None
        return next((t for t in trials if "mlflow_run_id" in t.user_attrs), None)

    try:
        wait_for(paused.exists, 180, "the worker's first trial to train")
        killed = wait_for(training, 30, "the training trial to record its MLflow run")
    finally:
        os.killpg(worker.pid, signal.SIGKILL)
        worker.communicate()
    time.sleep(5)  # past the grace period (sqlite's clock counts whole seconds)
    study = optuna.load_study(study_name="hopeless", storage=storage)
    assert study.trials[killed.number].state == TrialState.RUNNING
    study.enqueue_trial(LEARNS)  # what a user queued: one that learns, one that cannot
    study.enqueue_trial(HOPELESS)

    sweep_here(monkeypatch, tmp_path, *args, "hydra.sweeper.n_trials=4",
               "hydra.sweeper.max_retries=1", f"hydra.sweep.dir={tmp_path}/rerun")

    trials = optuna.load_study(study_name="hopeless", storage=storage).trials
    assert len(trials) == 5
    assert trials[killed.number].state == TrialState.FAIL  # stale: marked by the rerun
    assert trials[1].state == TrialState.COMPLETE and trials[2].state == TrialState.PRUNED
    assert all(t.state in (TrialState.COMPLETE, TrialState.PRUNED) for t in trials[1:])
    # trial 3 retried the killed one: the same parameters, resumed from its last checkpoint
    # in its MLflow run, which logged each epoch once
    retry = trials[3]
    assert retry.params == killed.params and retry.system_attrs["retry_history"] == [0]
    assert retry.user_attrs["last_checkpoint"] == killed.user_attrs["last_checkpoint"]
    assert Path(killed.user_attrs["last_checkpoint"]).parent == tmp_path / "killed/0/checkpoints"
    assert trials[4].params != killed.params  # the rerun's own draw replays nothing
    runs = runs_by_trial(mlflow_uri, "sweep_killed")
    check_runs(trials, runs)
    run = runs[retry.number]
    assert run.info.run_id == killed.user_attrs["mlflow_run_id"] == retry.user_attrs[
        "mlflow_run_id"]
    assert run.data.tags["resumes_trial"] == str(killed.number)
    history = mlflow.MlflowClient(mlflow_uri).get_metric_history(run.info.run_id, "val/loss")
    assert len(history) == 2 and len({m.step for m in history}) == 2  # epochs 0 and 1
    # no other trial got the killed trial's run
    assert killed.user_attrs["mlflow_run_id"] not in {
        t.user_attrs["mlflow_run_id"] for t in trials if t.number not in (0, 3)}

    # the summary's retrain command composes the best trial's resolved config
    best = optuna.load_study(study_name="hopeless", storage=storage).best_trial
    command = shlex.split(retrain_command(best))
    assert command[0] == "tvae-train" and "hydra.mode=RUN" in command
    client = mlflow.MlflowClient(mlflow_uri)
    logged = yaml.safe_load(Path(client.download_artifacts(
        best.user_attrs["mlflow_run_id"], "config.yaml", str(tmp_path))).read_text())
    assert logged.pop("sweep_trial") == best.number
    assert logged["tags"] == {"study": "hopeless", "trial": best.number}
    logged["tags"] = {}
    cfg = compose_config(tmp_path, command[1:])
    cfg.paths.output_dir = logged["paths"]["output_dir"]  # where it writes is the run's own
    own = OmegaConf.masked_copy(cfg, [k for k in cfg if k != "hydra"])
    assert OmegaConf.to_container(own, resolve=True) == logged
    # and its evaluate command composes tvae-eval's config with the data the trial trained on
    # (debug=tiny's batch size included, which no command-line override names)
    line = next(x for x in summary(optuna.load_study(study_name="hopeless", storage=storage))
                .splitlines() if x.strip().startswith("evaluate:"))
    command = shlex.split(line.split(":", 1)[1])
    assert command[:2] == ["tvae-eval", f"ckpt={best.user_attrs['checkpoint']}"]
    assert "data.batch_size=16" in command
    evaluated = compose_config(tmp_path, command[2:], config_name="eval")
    assert OmegaConf.to_container(evaluated.data, resolve=True) == logged["data"]


def test_a_study_continued_in_its_sweep_folder_keeps_each_trials_checkpoint(
        tmp_path, monkeypatch, mlflow_uri):
    """Job folders were numbered per invocation: the second sweep trained trial 1 in trial 0's
    folder, whose recorded checkpoint then held trial 1's model. Also: the retrain command
    had kept `${sweep_trial}` (no such key in a single run), and the evaluate command an
    unquoted checkpoint path (a comma in it read as a sweep)."""
    from tvae.checkpoint import read_checkpoint

    storage = f"sqlite:///{tmp_path}/optuna.db"
    study = optuna.create_study(study_name="hopeless", storage=storage)
    study.enqueue_trial(LEARNS)
    study.enqueue_trial(LEARNS)
    for _ in range(2):
        sweep_here(monkeypatch, tmp_path, "hparams_search=hopeless", TEST_SWEEPS,
                   *job(mlflow_uri, "sweep_continued"), f"hydra.sweeper.storage={storage}",
                   "hydra.sweeper.n_trials=1", "data.seed=${sweep_trial}",
                   f"hydra.sweep.dir='{tmp_path}/a,b'")
    trials = optuna.load_study(study_name="hopeless", storage=storage).trials
    assert [t.state for t in trials] == [TrialState.COMPLETE] * 2
    check_runs(trials, runs_by_trial(mlflow_uri, "sweep_continued"))
    for t in trials:  # each in its trial's folder, holding that trial's model
        assert Path(t.user_attrs["checkpoint"]).parent == tmp_path / f"a,b/{t.number}/checkpoints"
        assert read_checkpoint(t.user_attrs["checkpoint"])["mlflow_run_id"] == \
            t.user_attrs["mlflow_run_id"]
    command = shlex.split(retrain_command(trials[1]))
    assert compose_config(tmp_path, command[1:]).data.seed == 1
    text = summary(optuna.load_study(study_name="hopeless", storage=storage))
    line = next(x for x in text.splitlines() if x.strip().startswith("evaluate:"))
    command = shlex.split(line.split(":", 1)[1])
    best = min(trials, key=lambda t: t.value)
    evaluated = compose_config(tmp_path, command[1:], config_name="eval")
    assert evaluated.ckpt == best.user_attrs["checkpoint"]
    assert evaluated.data.seed == best.number


def test_a_storage_that_fails_mid_sweep_ends_it_with_the_reason_and_loses_no_run(
        tmp_path, monkeypatch, capsys, mlflow_uri):
    """A full disk under the study database: the job's and then the sweeper's tell() had
    ended in tracebacks whose last line was Optuna's guess ("e.g. exceeding max length")."""
    import sqlalchemy.exc

    storage = f"sqlite:///{tmp_path}/optuna.db"
    optuna.create_study(study_name="hopeless", storage=storage).enqueue_trial(LEARNS)

    def full_disk(self, trial_id, state, values=None):
        if state == TrialState.RUNNING:
            return original(self, trial_id, state, values)
        cause = sqlalchemy.exc.OperationalError("UPDATE trials", {}, Exception(
            "database or disk is full"))
        raise optuna.exceptions.StorageInternalError("An exception is raised during the "
                                                     "commit ... exceeding max length.") \
            from cause

    original = optuna.storages.RDBStorage.set_trial_state_values
    monkeypatch.setattr(optuna.storages.RDBStorage, "set_trial_state_values", full_disk)
    with pytest.raises(SystemExit) as stopped:
        sweep_here(monkeypatch, tmp_path, "hparams_search=hopeless", TEST_SWEEPS,
                   *job(mlflow_uri, "sweep_full_disk"), f"hydra.sweeper.storage={storage}",
                   "hydra.sweeper.n_trials=1", f"hydra.sweep.dir={tmp_path}/sweep")
    monkeypatch.undo()
    err = capsys.readouterr().err
    assert stopped.value.code == 1
    assert f"study storage '{storage}' (hydra.sweeper.storage) failed: (builtins.Exception) " \
           "database or disk is full" in err
    assert "Traceback" not in err and "exceeding max length" not in err
    (trial,) = optuna.load_study(study_name="hopeless", storage=storage).trials
    assert trial.state == TrialState.RUNNING  # stale once its heartbeat stops: retried
    run = runs_by_trial(mlflow_uri, "sweep_full_disk")[0]  # the training is not lost
    assert run.info.run_id == trial.user_attrs["mlflow_run_id"]
    assert (tmp_path / "sweep/0/checkpoints/best.ckpt").is_file()


def test_a_misspelt_objective_stops_the_sweep_after_its_first_trial(tmp_path, monkeypatch,
                                                                      capsys):
    """Every trial had failed the same way until the failure budget was spent."""
    storage = f"sqlite:///{tmp_path}/optuna.db"
    with pytest.raises(SystemExit) as stopped:
        sweep_here(monkeypatch, tmp_path, "hparams_search=hopeless", TEST_SWEEPS, *JOB,
                   "logger=none", "hydra.sweeper.objectives=[val/err_men]",
                   f"hydra.sweeper.storage={storage}", "hydra.sweeper.n_trials=3",
                   "sweep_max_failure_rate=1.0", f"hydra.sweep.dir={tmp_path}/sweep")
    assert stopped.value.code == 1
    assert ("sweep stopped: trial 0 cannot be scored: objective 'val/err_men' is not logged by "
            "validation") in capsys.readouterr().err
    trials = optuna.load_study(study_name="hopeless", storage=storage).trials
    assert [t.state for t in trials] == [TrialState.FAIL]


def test_only_validation_objectives_are_watched_and_each_is_checked_at_the_sanity_check(
        tmp_path, monkeypatch, capsys):
    """A single objective that validation does not log by design (a cost) had been watched by
    the pruner and failed every trial; a misspelt validation objective of a two-objective
    study had been found only once the whole trial had trained."""
    storage = f"sqlite:///{tmp_path}/optuna.db"
    sweep_here(monkeypatch, tmp_path, "hparams_search=hopeless", TEST_SWEEPS, *JOB,
               "logger=none", "hydra.sweeper.objectives=[cost/predict_flops]",
               f"hydra.sweeper.storage={storage}", "hydra.sweeper.n_trials=1",
               f"hydra.sweep.dir={tmp_path}/cost")
    (trial,) = optuna.load_study(study_name="hopeless", storage=storage).trials
    assert trial.state == TrialState.COMPLETE
    assert trial.value == prediction_flops(trial.user_attrs["checkpoint"])

    with pytest.raises(SystemExit) as stopped:
        sweep_here(monkeypatch, tmp_path, "hparams_search=tvae_pareto", *JOB, "logger=none",
                   "hydra.sweeper.objectives=[val/err_men,cost/predict_flops]",
                   "hydra.sweeper.study_name=pair", f"hydra.sweeper.storage={storage}",
                   "hydra.sweeper.n_trials=2", "sweep_max_failure_rate=1.0",
                   f"hydra.sweep.dir={tmp_path}/pair")
    assert stopped.value.code == 1
    assert ("trial 0 cannot be scored: objective 'val/err_men' is not logged by validation, "
            "which logs ['val/err_h1'") in capsys.readouterr().err
    (trial,) = optuna.load_study(study_name="pair", storage=storage).trials
    assert trial.state == TrialState.FAIL
    assert not list((tmp_path / "pair").rglob("*.ckpt"))  # stopped before the first epoch ended


def test_a_study_at_its_cap_retries_a_dead_workers_trial_instead_of_counting_it(
        tmp_path, monkeypatch, mlflow_uri):
    """max_trials_total counts RUNNING trials; a dead worker's trial stays RUNNING until a
    sweep fails it, and a sweep that found the study at its cap had stopped before failing
    it: the study stayed a trial short for good, however often it was rerun."""
    storage = f"sqlite:///{tmp_path}/optuna.db"
    study = optuna.create_study(study_name="hopeless", storage=optuna.storages.RDBStorage(
        storage, heartbeat_interval=1, grace_period=3))
    dead = study.ask({"model.optimizer.lr": optuna.distributions.CategoricalDistribution(
        [3e-3, 1e-12])})  # a worker's trial: one heartbeat, then the worker died
    study._storage.record_heartbeat(dead._trial_id)
    time.sleep(5)  # past the grace period (sqlite's clock counts whole seconds)

    sweep_here(monkeypatch, tmp_path, "hparams_search=hopeless", TEST_SWEEPS,
               *job(mlflow_uri, "sweep_capped"), f"hydra.sweeper.storage={storage}",
               *FAST_HEARTBEAT, "hydra.sweeper.n_trials=1", "hydra.sweeper.max_retries=1",
               "hydra.sweeper.max_trials_total=1", f"hydra.sweep.dir={tmp_path}/capped")

    trials = optuna.load_study(study_name="hopeless", storage=storage).trials
    assert [t.state for t in trials] == [TrialState.FAIL, TrialState.COMPLETE]
    assert trials[1].system_attrs["retry_history"] == [0]
    assert trials[1].params["model.optimizer.lr"] == dead.params["model.optimizer.lr"]


def test_failing_trials_are_fail_and_the_sweep_goes_on_within_the_budget(
        tmp_path, monkeypatch, capsys, mlflow_uri):
    storage = f"sqlite:///{tmp_path}/optuna.db"
    study = optuna.create_study(study_name="failing", storage=storage)
    ok, raises, nan_loss = (99, 1e-3), (0, 1e-3), (99, 1e30)
    for boom, lr in (raises, nan_loss, ok):
        study.enqueue_trial({"callbacks.boom.epoch": boom, "model.optimizer.lr": lr})
    args = ["hparams_search=failing", TEST_SWEEPS, *job(mlflow_uri, "sweep_failing"),
            f"hydra.sweeper.storage={storage}"]
    # 2 failures are within sweep_max_failure_rate=0.5 of n_trials=4: the sweep goes on, until
    # the study holds max_trials_total trials that ran (failed ones do not count)
    sweep_here(monkeypatch, tmp_path, *args, "hydra.sweeper.n_trials=4",
               "hydra.sweeper.max_trials_total=1", f"hydra.sweep.dir={tmp_path}/first")
    trials = study.trials
    assert [t.state.name for t in trials] == ["FAIL", "FAIL", "COMPLETE"]
    check_runs(trials, runs_by_trial(mlflow_uri, "sweep_failing"))

    # no failure allowed: the first failing trial stops the sweep, the queued trial never runs
    study.enqueue_trial({"callbacks.boom.epoch": raises[0], "model.optimizer.lr": raises[1]})
    study.enqueue_trial({"callbacks.boom.epoch": ok[0], "model.optimizer.lr": ok[1]})
    with pytest.raises(SystemExit) as stopped:
        sweep_here(monkeypatch, tmp_path, *args, "sweep_max_failure_rate=0.0",
                   f"hydra.sweep.dir={tmp_path}/second")
    assert stopped.value.code == 1
    assert "sweep stopped: 1 of the 1 trials" in capsys.readouterr().err
    assert [t.state.name for t in study.trials[3:]] == ["FAIL", "WAITING"]


def test_a_sweep_stopped_by_sigterm_queues_its_trials_retry(tmp_path, monkeypatch, mlflow_uri):
    """A scheduler preempting an in-process sweep (n_jobs=1): SIGTERM reaches the trial's
    training, the process exits 143, the trial is FAIL with its retry queued for the next sweep
    (a SIGKILL would have left it stale, then retried), its MLflow run stays KILLED."""
    storage = f"sqlite:///{tmp_path}/optuna.db"
    sigterm = signal.getsignal(signal.SIGTERM)
    try:
        with pytest.raises(SystemExit) as stopped:
            sweep_here(monkeypatch, tmp_path, "hparams_search=hopeless", TEST_SWEEPS,
                       *job(mlflow_uri, "sweep_sigterm"), f"hydra.sweeper.storage={storage}",
                       "hydra.sweeper.max_retries=1", f"hydra.sweep.dir={tmp_path}/sweep",
                       "+callbacks.term._target_=tests.helpers.TerminateAtEpoch",
                       "+callbacks.term.epoch=0")
    finally:
        signal.signal(signal.SIGTERM, sigterm)
    assert stopped.value.code == 128 + signal.SIGTERM
    dead, retry = optuna.load_study(study_name="hopeless", storage=storage).trials
    assert dead.state == TrialState.FAIL and retry.state == TrialState.WAITING
    assert retry.params == dead.params and retry.system_attrs["retry_history"] == [0]
    run = mlflow.MlflowClient(mlflow_uri).get_run(dead.user_attrs["mlflow_run_id"])
    assert run.info.status == "KILLED"


@pytest.mark.parametrize(("sweep", "message"), [
    ("model=choice(tvae, tvea)", "model=tvea cannot be composed, so no trial would run: In "
                                 "'train': Could not find 'model/tvea'"),
    ("data.missing_rat=interval(0.0, 0.2)", "data.missing_rat=0.0 cannot be composed, so no "
                                            "trial would run: Could not override"),
    ("trainer.max_epochs=range(0, 3)", "trainer.max_epochs=0 cannot be composed, so no trial "
                                       "would run: trainer.max_epochs must be an integer >= 1"),
])
def test_a_sweep_whose_jobs_cannot_be_composed_stops_before_any_trial(
        tmp_path, monkeypatch, capsys, sweep, message):
    storage = tmp_path / "optuna.db"
    with pytest.raises(SystemExit) as stopped:
        sweep_here(monkeypatch, tmp_path, "hparams_search=hopeless", TEST_SWEEPS, *JOB, sweep,
                   f"hydra.sweeper.storage=sqlite:///{storage}",
                   f"hydra.sweep.dir={tmp_path}/sweep")
    err = capsys.readouterr().err
    assert stopped.value.code == 1 and message in err
    assert "Traceback" not in err  # the message alone
    assert not storage.exists()  # no study, no trial, no MLflow run


def test_the_pareto_sweep_scores_error_and_prediction_cost(tmp_path, monkeypatch, mlflow_uri):
    storage = f"sqlite:///{tmp_path}/optuna.db"
    small = ["model.config.latent_dim=choice(16)", "sweep.hidden=choice(32, 64)",
             "sweep.hidden_2=choice(16)", "sweep.hidden_out=choice(64)"]  # replace the file's
    # a job config may use the trial's number (composed with it before the first trial too)
    sweep_here(monkeypatch, tmp_path, "hparams_search=tvae_pareto", "seed=${sweep_trial}",
               *job(mlflow_uri, "sweep_pareto"), *small,
               f"hydra.sweeper.storage={storage}", "hydra.sweeper.n_trials=1",
               f"hydra.sweep.dir={tmp_path}/pareto")
    study = optuna.load_study(study_name="tvae_pareto", storage=storage)
    (trial,) = study.trials
    assert trial.state == TrialState.COMPLETE
    assert trial.params["model.config.latent_dim"] == 16 and trial.params["sweep.hidden"] <= 64
    error, flops = trial.values
    assert flops == prediction_flops(trial.user_attrs["checkpoint"])
    run = runs_by_trial(mlflow_uri, "sweep_pareto")[0]
    assert run.data.params["seed"] == "0"
    assert run.data.metrics["cost/predict_flops"] == flops
    assert 0 < error <= run.data.metrics["val/err_mean"]  # the best epoch's
    assert f"trial 0: val/err_mean={error:.6g}, cost/predict_flops={flops:.6g}" in summary(study)


@pytest.fixture
def postgres_url() -> Iterator[str]:
    with postgres_server() as url:
        yield url


def test_the_summary_command_creates_no_schema_on_a_server(postgres_url, capsys):
    import sqlalchemy

    from tvae.sweeps import main as sweeps_main

    sweeps_main(["--storage", postgres_url])
    assert f"no studies in {postgres_url}" in capsys.readouterr().out
    engine = sqlalchemy.create_engine(postgres_url)
    assert sqlalchemy.inspect(engine).get_table_names() == []
    engine.dispose()


def test_two_workers_share_one_postgresql_study(tmp_path, monkeypatch, postgres_url, mlflow_uri):
    """Worker A runs its trials in two slots (processes), worker B in its own process; the
    trials they take from the queue end once each, and B's complete trials let A prune. A finds
    the test sweeps through --config-dir, which its slot processes must be given too."""
    study = optuna.create_study(study_name="hopeless", storage=postgres_url)
    for params in (LEARNS, LEARNS, HOPELESS, HOPELESS):
        study.enqueue_trial(params)
    args = ["hparams_search=hopeless", *job(mlflow_uri, "sweep_postgres"),
            "hydra.sweeper.n_trials=2",
            f"hydra.sweeper.storage='{postgres_url}'"]
    worker_a = sweep_process(tmp_path, f"--config-dir={REPO}/tests/conf", *args,
                             "hydra.sweeper.n_jobs=2", f"hydra.sweep.dir={tmp_path}/a")
    try:
        sweep_here(monkeypatch, tmp_path, TEST_SWEEPS, *args, f"hydra.sweep.dir={tmp_path}/b")
        out, _ = worker_a.communicate(timeout=400)
    finally:
        worker_a.kill()
    assert worker_a.returncode == 0, out[-4000:]

    trials = optuna.load_study(study_name="hopeless", storage=postgres_url).trials
    assert len(trials) == 4
    assert [t.state for t in trials[2:]] == [TrialState.PRUNED] * 2
    assert all(t.state in (TrialState.COMPLETE, TrialState.PRUNED) for t in trials[:2])
    runs = runs_by_trial(mlflow_uri, "sweep_postgres")
    assert sorted(runs) == [0, 1, 2, 3]  # each trial ran exactly once
    check_runs(trials, runs)
    worker = {t.number: "a" if f"hydra.sweep.dir={tmp_path}/a" in t.user_attrs["overrides"]
              else "b" for t in trials}
    for t in trials:  # retrain commands hold the config flag where the sweep had one
        flag = f"--config-dir={REPO}/tests/conf" in t.user_attrs["overrides"]
        assert flag == (worker[t.number] == "a")
    assert sorted(worker.values()) == ["a", "a", "b", "b"]
    pruned = [worker[t.number] for t in trials if t.state == TrialState.PRUNED]
    complete = [worker[t.number] for t in trials if t.state == TrialState.COMPLETE]
    assert any(p != c for p in pruned for c in complete)  # pruned against the other's trials
