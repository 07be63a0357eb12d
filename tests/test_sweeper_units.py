"""The sweeper's parts without training: search space, checks, seeds, summary, cost, CLI."""

from __future__ import annotations

import re
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import mlflow
import optuna
import pytest
import yaml
from hydra.conf import ConfigSourceInfo
from hydra.core.hydra_config import HydraConfig
from hydra.core.override_parser.overrides_parser import OverridesParser
from omegaconf import OmegaConf
from optuna.distributions import CategoricalDistribution, FloatDistribution, IntDistribution
from optuna.trial import TrialState, create_trial

from hydra_plugins.tvae_sweeper.space import SearchSpace
from hydra_plugins.tvae_sweeper.sweeper import (
    SETUP_ATTR,
    TvaeSweeper,
    _compare_setup,
    _killed_by,
    _Processes,
    _signal_name,
    config_arguments,
    over_failure_budget,
)
from tvae.checkpoint import read_checkpoint
from tvae.sweep_job import LAST_CHECKPOINT, SweepTrial, data_arguments, prediction_flops
from tvae.sweeps import (
    Heartbeat,
    StudyConfig,
    SweepError,
    element,
    experimental_ok,
    storage_failure,
    summary,
)
from tvae.sweeps import main as sweeps_main

SEARCHPATH = f"hydra.searchpath=[file://{Path(__file__).resolve().parent}/conf]"


def test_the_search_space_speaks_hydras_sweep_syntax():
    space = SearchSpace.parse(
        {"a": "choice(1, 2, 4)", "b": "range(0, 10, 3)", "c": "interval(0.0, 1.0)",
         "d": "tag(log, interval(1e-5, 1e-1))", "e": "choice(x, y)", "fixed": 7},
        ["e=choice(u, 'true', 'null')", "data=real", "data.path='my file.csv'"])
    assert space.distributions == {
        "a": CategoricalDistribution([1, 2, 4]),
        "b": IntDistribution(0, 9, step=3),
        "c": FloatDistribution(0.0, 1.0),
        "d": FloatDistribution(1e-5, 1e-1, log=True),
        "e": CategoricalDistribution(["u", "true", "null"]),  # the command line wins
    }
    assert space.fixed == ["fixed=7", "data=real", "data.path='my file.csv'"]
    assert space.overrides({"a": 2, "e": "true"}) == [*space.fixed, "a=2", "e='true'"]


@pytest.mark.parametrize("value", [None, True, False, 3, -0.5, 1e30, "tvae", "1", "true",
                                   "null", "a b", "it's", "x=y", "[1]"])
def test_a_value_reads_back_unchanged_as_an_override(value):
    parsed = OverridesParser.create().parse_override(f"k={element(value)}").value()
    assert parsed == value and type(parsed) is type(value)


@pytest.mark.parametrize(("params", "message"), [
    ({"a": "choice([1, 2], [3])"}, "choices must be null, bool, int, float or str"),
    ({"a": "tag(log, range(1, 100, 10))"}, "needs integers with step 1"),
    ({"a": "tag(log, choice(1, 2))"}, r"needs range\(\) or interval\(\)"),
    ({"a": "range(5, 1)"}, "the range is empty"),
    # Optuna's and Python's own refusals had been tracebacks naming no entry
    ({"a": "interval(1.0, 0.5)"}, r"`low <= high` must hold"),
    ({"a": "tag(log, interval(0.0, 1.0))"}, r"`low > 0` must hold for `log=True`"),
    ({"a": "tag(log, range(0, 8))"}, r"`low >= 1` must hold for `log=True`"),
    ({"a": "range(1, 5, 0)"}, "must not be zero"),
])
def test_bad_sweeps_are_refused_naming_the_entry(params, message):
    with pytest.raises(SweepError, match=message) as err:
        SearchSpace.parse(params, [])
    assert "a=" in str(err.value)


@pytest.mark.parametrize("value", [[1, 2], {"x": 1}])
def test_a_params_value_that_is_no_override_is_named(value):
    with pytest.raises(SweepError, match=r"hydra.sweeper.params.a: .* only null, bool, int, "
                                         r"float and str values can be swept"):
        SearchSpace.parse({"a": value}, [])


def _sweeper(**changes) -> TvaeSweeper:
    cfg = OmegaConf.create({
        "study_name": "s", "storage": "sqlite:///:memory:", "direction": "minimize",
        "objectives": ["val/loss"], "n_trials": 2, "n_jobs": 1, "max_trials_total": None,
        "max_failure_rate": 0.5, "heartbeat_interval": 30, "grace_period": 120,
        "max_retries": 0, "mlflow_tracking_uri": None,
        "sampler": {"_target_": "optuna.samplers.RandomSampler", "seed": 3},
        "pruner": {"_target_": "optuna.pruners.MedianPruner"}, "params": {"a": "choice(1, 2)"},
        **changes})
    return TvaeSweeper(**cfg)


@pytest.mark.parametrize(("changes", "message"), [
    ({"direction": ["minimize", "maximize"]}, r"1 objectives \['val/loss'\] for 2 directions"),
    ({"direction": "down"}, "each must be one of"),
    ({"direction": ["minimize", "minimize"], "objectives": ["a", "b"]}, "pruner=none"),
    ({"n_jobs": 0}, "n_jobs must be at least 1"),
    ({"grace_period": 30}, "must exceed heartbeat_interval"),
    # the natural override of a config group's choice as a value: a traceback and a FAIL trial
    ({"sampler": "random"}, r"hydra.sweeper.sampler must be a sampler config, got 'random': "
                            r"choose one as a config group, hydra/sweeper/sampler=random"),
    ({"pruner": "median"}, r"hydra/sweeper/pruner=median"),
])
def test_the_sweeper_refuses_bad_settings(changes, message):
    with pytest.raises(ValueError, match=message):
        _sweeper(**changes)


def test_draws_follow_seed_and_trial_number_so_no_rerun_or_other_worker_replays(tmp_path):
    space = SearchSpace.parse({"x": "interval(0.0, 1.0)"}, [])

    def draws(db: str, sweepers: list[TvaeSweeper]) -> list[float]:
        storage = StudyConfig("s", f"sqlite:///{tmp_path}/{db}.db").open_storage()
        study = optuna.create_study(study_name="s", storage=storage)
        beat = Heartbeat(storage, 1)
        return [sweeper._ask(study, storage, space, beat).params["x"] for sweeper in sweepers]

    first, rerun, other_worker = _sweeper(), _sweeper(), _sweeper()  # all with seed 3
    shared = draws("shared", [first, rerun, other_worker])
    assert len(set(shared)) == 3
    assert draws("again", [_sweeper(), _sweeper()]) == shared[:2]  # reproducible


def test_a_sweeper_killed_while_its_sampler_draws_leaves_a_trial_that_goes_stale(
        tmp_path, monkeypatch):
    """The trial's first heartbeat had come after the draw: a worker killed while its sampler
    drew left a trial never beaten, RUNNING (and counted by max_trials_total) for good."""
    config = StudyConfig("s", f"sqlite:///{tmp_path}/optuna.db", heartbeat_interval=1,
                         grace_period=2)
    storage = config.open_storage()
    study = optuna.create_study(study_name="s", storage=storage)
    space = SearchSpace.parse({"a": "choice(1, 2)"}, [])

    def killed(trial):
        raise SystemExit("killed while drawing")  # nothing after this line runs

    monkeypatch.setattr(SearchSpace, "suggest", lambda self, trial: killed(trial))
    with pytest.raises(SystemExit):
        _sweeper()._ask(study, storage, space, Heartbeat(storage, 1))
    time.sleep(3.5)  # past the grace period (sqlite's clock counts whole seconds)
    with experimental_ok():
        optuna.storages.fail_stale_trials(study)
    assert [t.state for t in study.trials] == [TrialState.FAIL]


def test_a_trial_whose_draw_fails_is_failed_not_left_running(tmp_path):
    """A changed choice() list on a resumed study, or a bad sampler option, fails after the
    trial exists: it must end FAIL (it has no heartbeat, so nothing else would end it)."""
    storage = StudyConfig("s", f"sqlite:///{tmp_path}/optuna.db").open_storage()
    study = optuna.create_study(study_name="s", storage=storage)
    beat = Heartbeat(storage, 1)
    _sweeper()._ask(study, storage, SearchSpace.parse({"a": "choice(1, 2)"}, []), beat)
    study.tell(0, 1.0)
    with pytest.raises(ValueError, match="another search space than this sweep's"):
        _sweeper()._ask(study, storage, SearchSpace.parse({"a": "choice(1, 2, 3)"}, []), beat)
    bad = _sweeper(sampler={"_target_": "optuna.samplers.RandomSampler", "n_startup_trials": 5})
    with pytest.raises(Exception, match="n_startup_trials"):
        bad._ask(study, storage, SearchSpace.parse({"a": "choice(1, 2)"}, []), beat)
    assert [t.state for t in study.trials] == [TrialState.COMPLETE, TrialState.FAIL,
                                               TrialState.FAIL]


def _study_with(directions: list[str], trials: list[dict]) -> optuna.Study:
    study = optuna.create_study(study_name="demo", directions=directions)
    dist = {"a": CategoricalDistribution([1, 2, 3, 4])}
    for t in trials:
        study.add_trial(create_trial(distributions=dist, **t))
    return study


def test_the_summary_counts_states_and_prints_the_pareto_front_with_runs_and_checkpoints():
    def done(a: int, values: list[float]) -> dict:
        return {"params": {"a": a}, "values": values, "user_attrs": {
            "mlflow_run_id": f"run{a}", "checkpoint": f"/c/{a}.ckpt",
            "overrides": ["hparams_search=tvae_pareto", "data=real", f"a={a}",
                          "data.path=/d/f.csv", "+data.x=1", "database=2"]}}

    study = _study_with(["minimize", "minimize"], [
        done(1, [0.1, 9e6]), done(2, [0.2, 1e6]), done(3, [0.3, 5e6]),  # 3 is dominated by 2
        {"params": {"a": 4}, "state": TrialState.FAIL},
        {"params": {"a": 4}, "state": TrialState.PRUNED}])
    study.set_metric_names(["val/err_mean", "cost/predict_flops"])
    text = summary(study)
    assert "5 trials: 3 complete, 1 pruned, 1 failed, 0 running, 0 waiting" in text
    assert "Pareto front of val/err_mean vs cost/predict_flops: 2 trials" in text
    assert "trial 0: val/err_mean=0.1, cost/predict_flops=9e+06" in text and "trial 2" not in text
    assert "MLflow run: run2" in text and "checkpoint: /c/2.ckpt" in text
    assert ("retrain:    tvae-train hparams_search=tvae_pareto data=real a=2 "
            "data.path=/d/f.csv +data.x=1 database=2 hydra.mode=RUN" in text)
    # scored on the data it trained on (another one's grid would be refused)
    assert "evaluate:   tvae-eval ckpt=/c/1.ckpt data=real data.path=/d/f.csv +data.x=1\n" in text


@pytest.mark.parametrize("overrides", [
    ["experiment=real_mpi", "debug=tiny", "data.seed=${sweep_trial}", "+sweep_trial=3",
     "data.translation=[1,2,0]"],
    ["debug=tiny", "data.horizon=0.5", "data.simulator.physics.bounce=[0.8,0.8,0.7]",
     "~data.simulator.spin", "+data.simulator.extra='a b'"],
    [SEARCHPATH, "data=sim_random"],
])
def test_a_jobs_data_arguments_give_tvae_eval_the_same_data(make_cfg, overrides):
    """What an experiment= or debug= overlay sets is no command-line override of the job; a
    sweep's `${sweep_trial}` seed means nothing to tvae-eval (its value does)."""
    job = make_cfg(*overrides)
    given = data_arguments(job, "eval")
    assert given[0] == (SEARCHPATH if SEARCHPATH in overrides else "data=" + job.hydra.runtime
                        .choices.data)
    evaluated = make_cfg(*given, config_name="eval")
    assert OmegaConf.to_container(evaluated.data, resolve=True) == \
        OmegaConf.to_container(job.data, resolve=True)
    assert not any("sweep_trial" in o for o in given)


def test_a_jobs_config_folders_lead_its_data_arguments(make_cfg, tmp_path):
    """`tvae-train --config-dir=<folder>`: a data config there needs the folder at tvae-eval,
    given before the overrides (argparse had refused every override after the flag)."""
    folder = tmp_path / "conf"
    (folder / "data").mkdir(parents=True)
    (folder / "data" / "mine.yaml").write_text("defaults:\n  - sim\n  - _self_\nn_test: 7\n")
    job = make_cfg("debug=tiny")
    OmegaConf.set_readonly(job.hydra, False)
    job.hydra.runtime.config_sources.append(
        ConfigSourceInfo(path=str(folder), schema="file", provider="command-line"))
    HydraConfig.instance().set_config(job)
    given = data_arguments(job, "eval")
    assert given == [f"--config-dir={folder}", "data=sim", "data.batch_size=16",
                     "data.windows_per_epoch=64"]
    study = _study_with(["minimize"], [{"params": {"a": 1}, "values": [0.1], "user_attrs": {
        "checkpoint": "/c/1.ckpt", "data_arguments": [given[0], "data=mine"]}}])
    line = next(x for x in summary(study).splitlines() if "evaluate:" in x)
    command = shlex.split(line.split(":", 1)[1])
    assert command[:3] == ["tvae-eval", f"--config-dir={folder}", "ckpt=/c/1.ckpt"]
    shown = subprocess.run([sys.executable, "-m", "tvae.eval", *command[1:], "--cfg", "job"],
                           capture_output=True, text=True, timeout=120)
    assert shown.returncode == 0, shown.stderr
    assert yaml.safe_load(shown.stdout)["data"]["n_test"] == 7


def test_the_summary_command_names_the_studies_when_one_is_unknown(tmp_path, capsys):
    storage = f"sqlite:///{tmp_path}/optuna.db"
    optuna.create_study(study_name="tvae_sizes", storage=storage)
    with pytest.raises(SystemExit):
        sweeps_main(["tvae_size", "--storage", storage])
    err = capsys.readouterr().err
    assert "no study 'tvae_size' in" in err and "the studies there: tvae_sizes" in err
    sweeps_main(["tvae_sizes", "--storage", storage])
    assert "study 'tvae_sizes': 0 trials" in capsys.readouterr().out


@pytest.mark.parametrize("storage, match", [
    ("bogus://x", "study storage 'bogus://x' cannot be opened: Can't load plugin"),
    ("sqlite:///{tmp}/none.db", "no study database at .*none.db"),
    ("sqlite:///{tmp}/text.db", "cannot be opened: .*file is not a database"),
])
def test_the_summary_command_names_a_storage_it_cannot_read_and_creates_none(
        tmp_path, capsys, storage, match):
    (tmp_path / "text.db").write_text("not a database\n")
    with pytest.raises(SystemExit):
        sweeps_main(["--storage", storage.format(tmp=tmp_path)])
    assert re.search(match, capsys.readouterr().err)
    assert not (tmp_path / "none.db").exists()


def test_the_summary_command_writes_nothing_into_an_empty_database(tmp_path, capsys):
    """Optuna creates its schema on opening a storage: an empty file had been given 13 tables
    by a command that only reads."""
    empty = tmp_path / "empty.db"
    empty.touch()
    sweeps_main(["--storage", f"sqlite:///{empty}"])
    assert f"no studies in sqlite:///{empty}" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        sweeps_main(["tvae_sizes", "--storage", f"sqlite:///{empty}"])
    assert "no study 'tvae_sizes' in" in capsys.readouterr().err
    assert empty.stat().st_size == 0


def test_the_prediction_cost_is_a_deterministic_count_growing_with_the_samples(tiny_run):
    ckpt = str(tiny_run["ckpt"])
    flops = prediction_flops(ckpt)
    assert flops > 0 and prediction_flops(ckpt) == flops
    assert prediction_flops(ckpt, n_samples=60) > flops


@pytest.mark.parametrize(("name", "pruner"), [
    ("tvae_sizes", "MedianPruner"), ("augmentation", "SuccessiveHalvingPruner"),
    ("lstm_sizes", "HyperbandPruner"), ("tvae_pareto", "NopPruner")])
def test_every_sweep_file_composes_to_a_valid_sweeper(make_cfg, name, pruner):
    sweeper_cfg = make_cfg(f"hparams_search={name}").hydra.sweeper
    sweeper = TvaeSweeper(**{k: v for k, v in sweeper_cfg.items() if not k.startswith("_")})
    assert sweeper.study_config.name == name
    assert sweeper_cfg.pruner._target_ == f"optuna.pruners.{pruner}"
    assert SearchSpace.parse(sweeper_cfg.params, []).distributions


def test_the_pareto_sweep_minimises_error_and_cost_over_the_tvae_sizes(make_cfg):
    cfg = make_cfg("hparams_search=tvae_pareto")
    assert list(cfg.hydra.sweeper.objectives) == ["val/err_mean", "cost/predict_flops"]
    assert list(cfg.hydra.sweeper.direction) == ["minimize", "minimize"]
    assert cfg.callbacks.model_checkpoint.monitor == "val/err_mean"
    sizes = make_cfg("hparams_search=tvae_sizes").hydra.sweeper.params
    assert cfg.hydra.sweeper.params == sizes


def test_a_freed_slot_takes_the_next_job_at_once(tmp_path):
    sleeper = [sys.executable, "-c", "import sys, time; time.sleep(float(sys.argv[1][2:]))"]
    slots = _Processes(sleeper, tmp_path, [], n_jobs=2)
    start = time.monotonic()
    slots.start(0, overrides=["s=3"])
    slots.start(1, overrides=["s=0.1"])
    assert slots.wait() == [(1, None)]  # the short job, not a batch of both
    slots.start(2, overrides=["s=0.1"])
    assert slots.wait() == [(2, None)] and time.monotonic() - start < 2.5
    assert slots.wait() == [(0, None)] and time.monotonic() - start >= 3
    assert (tmp_path / "2" / "job.out").is_file()


def test_probes_hold_every_choice_and_both_ends_of_every_range():
    space = SearchSpace.parse({"a": "choice(x, y, z)", "b": "interval(0.5, 2.0)",
                               "c": "range(1, 5)", "d": "choice(7)"}, ["k=1"])
    probes = space.probes()
    assert probes[0] == {"a": "x", "b": 0.5, "c": 1, "d": 7}
    assert len(probes) == 5 and all(p.keys() == probes[0].keys() for p in probes)
    assert {p["a"] for p in probes} == {"x", "y", "z"}
    assert {p["b"] for p in probes} == {0.5, 2.0} and {p["c"] for p in probes} == {1, 4}
    # each probe changes one parameter from the first choices / low ends
    assert all(sum(p[k] != probes[0][k] for k in p) == 1 for p in probes[1:])


def test_job_processes_get_the_sweeps_config_flags_beyond_tvae_trains_own():
    from tvae.config import CONFIG_DIR

    def flags(name: str, sources: list[dict]) -> list[str]:
        return config_arguments(OmegaConf.create({"hydra": {
            "job": {"config_name": name}, "runtime": {"config_sources": sources}}}))

    own = [{"path": "hydra.conf", "schema": "pkg", "provider": "hydra"},
           {"path": CONFIG_DIR, "schema": "file", "provider": "main"},
           {"path": "/x/extra", "schema": "file", "provider": "hydra.searchpath in command-line"}]
    assert flags("train", own) == []  # hydra.searchpath is an override: passed on as one
    assert flags("mine", [*own[:1], {"path": "/y/conf", "schema": "file", "provider": "main"},
                          {"path": "/z/cd", "schema": "file", "provider": "command-line"}]) == [
        "--config-name=mine", "--config-path=/y/conf", "--config-dir=/z/cd"]
    assert flags("train", [{"path": "pkg.conf", "schema": "pkg", "provider": "main"}]) == [
        "--config-path=pkg://pkg.conf"]


def test_a_study_continued_with_another_setup_is_warned_about(caplog):
    study = optuna.create_study(study_name="s")
    params = {"a": "choice(1, 2)"}
    _compare_setup(study, SearchSpace.parse(params, ["data=real", "trainer.max_epochs=20",
                                                     "paths.root_dir=/a"]))
    assert study.user_attrs[SETUP_ATTR] == ["data=real", "trainer.max_epochs=20"]
    with caplog.at_level("WARNING"):  # another machine: where things are may differ
        _compare_setup(study, SearchSpace.parse(params, [
            "trainer.max_epochs=20", "data=real", "paths.root_dir=/b", "data.path=/mnt/x.csv",
            "logger.mlflow.tracking_uri=http://h:5000", "trainer.accelerator=gpu"]))
    assert [r for r in caplog.records if r.levelname == "WARNING"] == []
    with caplog.at_level("WARNING"):
        _compare_setup(study, SearchSpace.parse(params, ["data=sim", "trainer.max_epochs=20"]))
    (record,) = [r for r in caplog.records if r.levelname == "WARNING"]
    assert "ran its trials with the fixed overrides ['data=real'], this sweep has ['data=sim']" \
        in record.getMessage()
    assert study.user_attrs[SETUP_ATTR] == ["data=real", "trainer.max_epochs=20"]  # the first


def _trial_with_run(tmp_path, mlflow_uri: str, **study_settings):
    """A RUNNING trial of a fresh study whose job has an MLflow run in `mlflow_uri`."""
    client = mlflow.MlflowClient(mlflow_uri)
    run_id = client.create_run(client.create_experiment(f"e{time.monotonic_ns()}")).info.run_id
    sweeper = _sweeper(storage=f"sqlite:///{tmp_path}/optuna.db", mlflow_tracking_uri=mlflow_uri,
                       **study_settings)
    storage = sweeper.study_config.open_storage()
    study = optuna.create_study(study_name="s", storage=storage)
    trial = study.ask({"a": CategoricalDistribution([1, 2, 3])})
    trial.set_user_attr("mlflow_run_id", run_id)
    return sweeper, storage, study, client, run_id


def test_a_slot_job_killed_by_a_signal_ends_its_run_failed_and_is_retried(tmp_path, tiny_run):
    """SIGKILL (the OOM killer) leaves a slot job no time to end its trial or MLflow run: the
    sweeper, seeing the signal, does both and queues the retry, as for a stale trial."""
    mlflow_uri = f"sqlite:///{tiny_run['root']}/mlruns/mlflow.db"
    sweeper, storage, study, client, run_id = _trial_with_run(tmp_path, mlflow_uri,
                                                             max_retries=1)
    slots = _Processes([sys.executable, "-c", "import time; time.sleep(60)"], tmp_path, [], 2)
    slots.start(0, overrides=[])
    slots.running[0][0].send_signal(signal.SIGKILL)
    assert slots.wait() == [(0, signal.SIGKILL)]
    assert sweeper._settle(study, storage, 0, signal.SIGKILL) == (TrialState.FAIL, True)
    dead, retry = study.trials
    assert dead.state == TrialState.FAIL
    assert retry.state == TrialState.WAITING and retry.params == dead.params
    assert retry.system_attrs["retry_history"] == [0]
    run = client.get_run(run_id)
    assert run.info.status == "FAILED" and run.data.tags["sweep_state"] == "failed"

    # the retry killed too: max_retries=1 is spent, so no third trial
    assert study.ask().number == 1  # the waiting retry
    assert sweeper._settle(study, storage, 1, signal.SIGKILL) == (TrialState.FAIL, False)
    assert len(study.trials) == 2


def test_the_failure_budget_counts_the_retries_of_killed_jobs_as_trials_on_top():
    """max_failure_rate=0.5 of n_trials=4: two failures are within it, three are not; two
    retries of killed jobs (run on top of the 4) widen the base to 6, so three are within."""
    assert not over_failure_budget(2, 0.5, 4, 0) and over_failure_budget(3, 0.5, 4, 0)
    assert not over_failure_budget(3, 0.5, 4, 2) and over_failure_budget(4, 0.5, 4, 2)
    assert over_failure_budget(1, 0.0, 4, 3)  # no failure allowed: the first stops it


def test_a_job_stopped_by_sigterm_counts_as_killed_and_any_signal_has_a_name():
    assert _killed_by(-signal.SIGKILL) == signal.SIGKILL
    assert _killed_by(128 + signal.SIGTERM) == signal.SIGTERM  # tvae-train's exit after SIGTERM
    assert _killed_by(0) is None and _killed_by(1) is None
    assert _signal_name(signal.SIGKILL) == "SIGKILL" and _signal_name(40) == "signal 40"


@pytest.mark.parametrize(("run_id", "resumes"), [(None, True), ("another-run", False)])
def test_a_retry_resumes_only_from_the_dead_trials_own_checkpoint(tmp_path, tiny_run, run_id,
                                                                  resumes):
    """The recorded last.ckpt may since hold another run's (a study continued in the same
    sweep folder, another machine's file at that path): then the retry starts afresh instead
    of taking over that run's weights and MLflow run."""
    ckpt = str(tiny_run["ckpt"])
    own = read_checkpoint(ckpt)["mlflow_run_id"]
    config = StudyConfig("s", f"sqlite:///{tmp_path}/optuna.db")
    storage = config.open_storage()
    study = optuna.create_study(study_name="s", storage=storage)
    study.add_trial(create_trial(
        state=TrialState.WAITING, params={"a": 1},
        distributions={"a": CategoricalDistribution([1, 2])},
        user_attrs={LAST_CHECKPOINT: ckpt, "mlflow_run_id": run_id or own},
        system_attrs={"failed_trial": 7, "retry_history": [7]}))
    study.ask()  # RUNNING, as the sweeper hands it out
    cfg = OmegaConf.create({"tags": {}, "ckpt_path": None})
    SweepTrial(config, 0, ["val/loss"], optuna.pruners.NopPruner())._resume_retry(cfg)
    assert cfg.ckpt_path == (ckpt if resumes else None)
    assert cfg.tags.get("resumes_trial") == (7 if resumes else None)


def test_a_retry_that_cannot_resume_on_its_split_starts_afresh(tmp_path):
    """With `data.seed=${sweep_trial}` a retry splits the flights otherwise than the dead job
    did: resuming is refused before any run is touched, and the retry trains from the start."""
    from tvae.heldout import SeenFlightsError, SplitChangedError

    config = StudyConfig("s", f"sqlite:///{tmp_path}/optuna.db")
    optuna.create_study(study_name="s", storage=config.open_storage()).ask()
    job = SweepTrial(config, 0, ["val/loss"], optuna.pruners.NopPruner())
    calls = []

    def train(cfg, callbacks):
        calls.append(cfg.ckpt_path)
        if cfg.ckpt_path is not None:
            raise SplitChangedError("ckpt_path=x: the data splits its flights otherwise")
        return "trained"

    def unreadable(cfg, callbacks):  # another held-out error, after the run was touched
        raise SeenFlightsError("split.json of the pre-trained model cannot be read")

    cfg = OmegaConf.create({"tags": {"resumes_trial": 3}, "ckpt_path": "x"})
    assert job._train(cfg, train, None, resumed=True) == "trained"
    assert calls == ["x", None] and "resumes_trial" not in cfg.tags
    with pytest.raises(SeenFlightsError):  # a ckpt_path the job was given: its error stands
        job._train(OmegaConf.create({"tags": {}, "ckpt_path": "x"}), train, None, resumed=False)
    with pytest.raises(SeenFlightsError, match="cannot be read"):  # not retried afresh
        job._train(OmegaConf.create({"tags": {"resumes_trial": 3}, "ckpt_path": "x"}),
                   unreadable, None, resumed=True)


@pytest.mark.parametrize(("status", "after"), [("FINISHED", "FAILED"), ("KILLED", "KILLED")])
def test_a_dead_trials_run_ends_failed_unless_sigterm_ended_it_killed(tmp_path, tiny_run,
                                                                     status, after):
    """Lightning marks a run FINISHED after each fit and test, while the job still had work
    (the post-hoc fits, the upload): a job killed then left a FINISHED run of a FAIL trial."""
    mlflow_uri = f"sqlite:///{tiny_run['root']}/mlruns/mlflow.db"
    sweeper, storage, study, client, run_id = _trial_with_run(tmp_path, mlflow_uri)
    client.set_terminated(run_id, status)
    frozen = study.tell(0, state=TrialState.FAIL)
    sweeper.study_config.dead_trial()(study, frozen, "was killed by SIGKILL")
    assert client.get_run(run_id).info.status == after


def test_a_job_that_exits_without_telling_is_failed_and_not_retried(tmp_path, tiny_run):
    """An exit code (a crash before training, a config error) is no death: retrying would fail
    the same way, and its MLflow run, if any, is the job's own to end."""
    mlflow_uri = f"sqlite:///{tiny_run['root']}/mlruns/mlflow.db"
    sweeper, storage, study, client, run_id = _trial_with_run(tmp_path, mlflow_uri,
                                                             max_retries=1)
    slots = _Processes([sys.executable, "-c", "raise SystemExit(3)"], tmp_path, [], 2)
    slots.start(0, overrides=[])
    assert slots.wait() == [(0, None)]
    assert sweeper._settle(study, storage, 0, None) == (TrialState.FAIL, False)
    assert [t.state for t in study.trials] == [TrialState.FAIL]
    assert client.get_run(run_id).info.status == "RUNNING"


def test_a_stale_trial_ends_its_mlflow_run_and_is_queued_again(tmp_path, tiny_run):
    mlflow_uri = f"sqlite:///{tiny_run['root']}/mlruns/mlflow.db"  # a store that exists
    client = mlflow.MlflowClient(mlflow_uri)
    run_id = client.create_run(client.create_experiment("stale_trial")).info.run_id
    config = StudyConfig("s", f"sqlite:///{tmp_path}/optuna.db", heartbeat_interval=1,
                         grace_period=2, max_retries=1, tracking_uri=mlflow_uri)
    storage = config.open_storage()
    study = optuna.create_study(study_name="s", storage=storage)
    trial = study.ask({"a": CategoricalDistribution([1, 2, 3])})
    trial.set_user_attr("mlflow_run_id", run_id)
    storage.record_heartbeat(config.trial_id(storage, trial.number))
    time.sleep(4)  # no heartbeat since, its job died (sqlite's clock counts whole seconds)
    with experimental_ok():
        optuna.storages.fail_stale_trials(study)
    dead, retry = study.trials
    assert dead.state == TrialState.FAIL
    assert retry.state == TrialState.WAITING and retry.params == dead.params
    run = client.get_run(run_id)
    assert run.info.status == "FAILED" and run.data.tags["sweep_state"] == "failed"


def test_a_stale_trial_whose_run_is_in_another_store_is_still_queued_again(tmp_path):
    """Workers on other machines log to their own MLflow stores: ending the dead trial's run
    fails here, and must not crash this worker or lose the retry."""
    config = StudyConfig("s", f"sqlite:///{tmp_path}/optuna.db", heartbeat_interval=1,
                         grace_period=2, max_retries=1,
                         tracking_uri=f"sqlite:///{tmp_path}/other_mlflow.db")
    storage = config.open_storage()
    study = optuna.create_study(study_name="s", storage=storage)
    trial = study.ask({"a": CategoricalDistribution([1, 2, 3])})
    trial.set_user_attr("mlflow_run_id", "0123456789abcdef")  # not in this store
    storage.record_heartbeat(config.trial_id(storage, trial.number))
    time.sleep(4)
    with experimental_ok():
        optuna.storages.fail_stale_trials(study)
    dead, retry = study.trials
    assert dead.state == TrialState.FAIL and retry.state == TrialState.WAITING


def test_workers_racing_to_create_the_schema_retry_and_other_errors_are_named(monkeypatch):
    """Workers starting together on a new database server collide on the schema: a unique
    row (IntegrityError) or a table (PostgreSQL's "already exists", a ProgrammingError) made
    meanwhile by another is retried; any other error is one line, at once."""
    import sqlalchemy.exc

    import tvae.sweeps as sweeps

    def opening(*errors):
        calls = []

        def storage(*args, **kwargs):
            calls.append(1)
            if len(calls) <= len(errors):
                raise errors[len(calls) - 1]
            return "opened"
        return storage, calls

    race = [sqlalchemy.exc.IntegrityError("insert", {}, Exception("duplicate key")),
            sqlalchemy.exc.ProgrammingError("create", {}, Exception('relation "studies" '
                                                                    "already exists"))]
    monkeypatch.setattr(sweeps.time, "sleep", lambda s: None)
    storage, calls = opening(*race)
    monkeypatch.setattr(sweeps, "RDBStorage", storage)
    assert StudyConfig("s", "postgresql://x@h/db").open_storage() == "opened" and len(calls) == 3
    denied = sqlalchemy.exc.ProgrammingError("create", {}, Exception("permission denied"))
    for errors, tries in (([denied], 1), (race * 5, sweeps.SCHEMA_ATTEMPTS)):
        storage, calls = opening(*errors)
        monkeypatch.setattr(sweeps, "RDBStorage", storage)
        with pytest.raises(ValueError, match=r"study storage 'postgresql://x@h/db' "
                                             r"\(hydra.sweeper.storage\) cannot be opened"):
            StudyConfig("s", "postgresql://x@h/db").open_storage()
        assert len(calls) == tries


@pytest.mark.parametrize("url", ["sqlit:///x.db", "postgres://nobody@localhost/x",
                                 "sqlite:///{tmp}/text.db", "mysql://nobody@localhost/x"])
def test_a_storage_that_cannot_be_opened_is_named(url, tmp_path):
    """A bad URL, a server that is not there, a file that is no database (it had ended in
    sqlalchemy's traceback), a dialect whose driver is not installed (optuna's ImportError)."""
    (tmp_path / "text.db").write_text("not a database\n")
    url = url.format(tmp=tmp_path)
    with pytest.raises(ValueError, match=rf"study storage '{re.escape(url)}' "
                                         r"\(hydra.sweeper.storage\) cannot be opened"):
        StudyConfig("s", url).open_storage()


@pytest.mark.parametrize("url", ["sqlite:///:memory:", "sqlite://", "sqlite:///",
                                 "sqlite:///file:x?mode=memory&uri=true"])
def test_an_in_memory_storage_is_refused_before_any_trial(url):
    """Each job process had opened its own empty in-memory study: every trial failed."""
    with pytest.raises(SweepError, match=r"is an in-memory database, private to each process"):
        StudyConfig("s", url).open_storage()


@pytest.mark.parametrize("where", ["/etc/hostname/o.db", "/proc/o.db"])
def test_a_storage_path_that_cannot_hold_a_database_is_named(where):
    """A file where a folder should be, a folder that takes no files: OSErrors from the
    creation lock had been tracebacks."""
    with pytest.raises(SweepError, match=rf"study storage 'sqlite:///{where}' "
                                         r"\(hydra.sweeper.storage\) cannot be opened"):
        StudyConfig("s", f"sqlite:///{where}").open_storage()


def test_a_sqlite_file_of_other_tables_is_not_written_into(tmp_path, capsys):
    """An MLflow store given as the study storage had got Optuna's tables added to it."""
    import sqlite3

    other = tmp_path / "mlflow.db"
    with sqlite3.connect(other) as db:
        db.execute("CREATE TABLE experiments (id INTEGER)")
    url = f"sqlite:///{other}"
    with pytest.raises(SweepError, match=r"mlflow.db is not an Optuna study database \(it "
                                         r"holds the tables \['experiments'\]\)"):
        StudyConfig("s", url).open_storage()
    with pytest.raises(SystemExit):
        sweeps_main(["--storage", url])
    assert "is not an Optuna study database" in capsys.readouterr().err
    with sqlite3.connect(other) as db:
        assert [r[0] for r in db.execute("SELECT name FROM sqlite_master")] == ["experiments"]
    assert not list(tmp_path.glob("*.lock"))


def test_reading_a_study_takes_no_lock(tmp_path, capsys):
    """The summary command had opened a lock file for writing: on a read-only disk it could
    not read a study."""
    url = f"sqlite:///{tmp_path}/optuna.db"
    optuna.create_study(study_name="s", storage=url)
    sweeps_main(["--storage", url])
    assert capsys.readouterr().out.strip() == "s"
    assert not list(tmp_path.glob("*.lock"))


def test_a_failed_storage_write_is_named_with_the_databases_reason():
    import sqlalchemy.exc

    try:
        try:
            raise sqlalchemy.exc.OperationalError("UPDATE trials", {}, Exception(
                "database or disk is full"))
        except sqlalchemy.exc.OperationalError as cause:
            raise optuna.exceptions.StorageInternalError(
                "An exception is raised during the commit. This typically happens due to "
                "invalid data in the commit, e.g. exceeding max length.") from cause
    except optuna.exceptions.StorageInternalError as exc:
        error = storage_failure("sqlite:///o.db", exc)
    assert isinstance(error, SweepError)
    assert str(error) == ("study storage 'sqlite:///o.db' (hydra.sweeper.storage) failed: "
                          "(builtins.Exception) database or disk is full")


def test_a_schema_being_created_by_another_worker_is_not_refused(tmp_path):
    """Optuna creates its tables one by one: a worker looking in between (before the creation
    lock) had been refused, 'not an Optuna study database'."""
    import sqlite3

    from tvae.sweeps import check_storage

    partial = tmp_path / "optuna.db"
    with sqlite3.connect(partial) as db:
        db.execute("CREATE TABLE studies (study_id INTEGER)")
    check_storage(f"sqlite:///{partial}", shared=True, whole=False)  # being created: wait
    with pytest.raises(SweepError, match="is not an Optuna study database"):
        check_storage(f"sqlite:///{partial}", shared=True)  # (under the lock: whole or not)


def test_a_path_with_a_hash_is_checked_as_that_file(tmp_path, monkeypatch):
    """The read-only URI had ended the path at '#': SQLite opened (and created) 'x' instead."""
    import sqlite3

    monkeypatch.chdir(tmp_path)
    (tmp_path / "x#y").mkdir()
    with sqlite3.connect(tmp_path / "x#y" / "mlflow.db") as db:
        db.execute("CREATE TABLE experiments (id INTEGER)")
    with pytest.raises(SweepError, match="is not an Optuna study database"):
        StudyConfig("s", "sqlite:///x#y/mlflow.db").open_storage()
    assert not (tmp_path / "x").exists()


def test_a_trial_is_heartbeaten_while_a_slow_sampler_draws(tmp_path, monkeypatch):
    """Beaten once before the draw, a draw longer than the grace period had let another
    worker fail a live trial."""
    config = StudyConfig("s", f"sqlite:///{tmp_path}/optuna.db", heartbeat_interval=1,
                         grace_period=2)
    storage = config.open_storage()
    study = optuna.create_study(study_name="s", storage=storage)
    draw = SearchSpace.suggest
    monkeypatch.setattr(SearchSpace, "suggest",
                        lambda self, trial: (time.sleep(3.5), draw(self, trial)))
    with Heartbeat(storage, 1) as beat:
        _sweeper()._ask(study, storage, SearchSpace.parse({"a": "choice(1, 2)"}, []), beat)
        with experimental_ok():
            optuna.storages.fail_stale_trials(study)
    assert [t.state for t in study.trials] == [TrialState.RUNNING]


def test_a_pruner_watching_an_unlogged_metric_stops_at_the_sanity_check():
    """The check had waited for the first training epoch's validation, though a sanity check of
    every validation batch tells as much; the sanity check's scores (of the untrained model)
    are never reported to the pruner."""
    from types import SimpleNamespace

    import torch

    from tvae.sweep_job import MissingObjectiveError, TrialCallback

    trial = optuna.create_study().ask()
    logged = {"val/err_mean": torch.tensor(0.5), "val/loss": torch.tensor(-3.0)}
    sanity = SimpleNamespace(sanity_checking=True, callback_metrics=logged, current_epoch=0,
                             num_sanity_val_batches=[2], num_val_batches=[2])
    with pytest.raises(MissingObjectiveError, match=r"objective 'val/err_men' is not logged by "
                                                    r"validation, which logs \['val/err_mean'"):
        TrialCallback(trial, ["val/err_men"]).on_validation_end(sanity, None)
    TrialCallback(trial, ["val/err_mean"]).on_validation_end(sanity, None)
    # a sanity check of 2 of 3 batches: a horizon that no window of those reached is no typo
    partial = SimpleNamespace(**{**vars(sanity), "num_val_batches": [3]})
    TrialCallback(trial, ["val/err_h100"]).on_validation_end(partial, None)
    assert trial.storage.get_trial(trial._trial_id).intermediate_values == {}
    epoch = SimpleNamespace(sanity_checking=False, callback_metrics=logged, current_epoch=0)
    TrialCallback(trial, ["val/err_mean"]).on_validation_end(epoch, None)
    assert trial.storage.get_trial(trial._trial_id).intermediate_values == {0: 0.5}
