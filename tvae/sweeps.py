"""Optuna studies of tvae sweeps: their storage, trial heartbeats and the summary.

The project's sweeper (hydra_plugins.tvae_sweeper) asks Optuna for trials and launches one
`tvae-train` job per trial; the job's side of a trial is tvae.sweep_job. Sweeper, jobs and this
module's command line all reach a study through its storage, so workers in other processes or
on other machines share one study.

    python -m tvae.sweeps                     # the studies in the storage
    python -m tvae.sweeps <study>             # the summary of one, any time
    python -m tvae.sweeps <study> --storage postgresql+psycopg://user@host/db
"""

from __future__ import annotations

import argparse
import logging
import random
import shlex
import sqlite3
import threading
import time
import warnings
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import quote

import optuna
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.errors import CompactHydraException, HydraException
from hydra.utils import instantiate
from optuna.storages import RDBStorage, RetryHeartbeatStaleTrialCallback
from optuna.trial import FrozenTrial, TrialState

from tvae.config import configured
from tvae.locks import missing_store, sqlite_creation_lock, sqlite_file

log = logging.getLogger(__name__)
SCHEMA_ATTEMPTS = 5  # workers starting together on a new database server
# the summary's counts, in this order
STATES = {TrialState.COMPLETE: "complete", TrialState.PRUNED: "pruned",
          TrialState.FAIL: "failed", TrialState.RUNNING: "running", TrialState.WAITING: "waiting"}
DATA_ARGUMENTS = "data_arguments"  # a trial's user attribute: tvae-eval's arguments for its data
MISSING_OBJECTIVE = "missing_objective"  # a trial's user attribute: why no trial can be scored
TRIAL_NUMBER = "${sweep_trial}"  # the job config's reference to its trial's number
OVERRIDES = OverridesParser.create()  # Hydra's override grammar


class SweepError(CompactHydraException, ValueError):
    """A sweep that cannot run as configured: Hydra prints its message alone, no traceback."""


@contextmanager
def experimental_ok() -> Iterator[None]:
    """Heartbeats, stale-trial failing and metric names are Optuna features marked experimental;
    this module uses them on purpose."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        yield


def default_storage() -> str:
    """The storage the sweep files use unless told otherwise (`paths.optuna_storage`)."""
    return configured("paths.optuna_storage")


@dataclass(frozen=True)
class StudyConfig:
    """Where a study lives and how the liveness of its running trials is watched."""

    name: str
    storage: str
    heartbeat_interval: int = 30
    grace_period: int = 120
    max_retries: int = 0
    # the MLflow store of the trials' runs (to end the runs of dead jobs); None: no MLflow
    tracking_uri: str | None = None

    @classmethod
    def of(cls, sweeper: Mapping[str, Any]) -> StudyConfig:
        """From a `hydra.sweeper` config of the tvae sweeper."""
        uri = sweeper["mlflow_tracking_uri"]
        return cls(str(sweeper["study_name"]), str(sweeper["storage"]),
                   int(sweeper["heartbeat_interval"]), int(sweeper["grace_period"]),
                   int(sweeper["max_retries"]), None if uri is None else str(uri))

    def dead_trial(self) -> StaleTrial:
        """What happens to a trial whose job died: its MLflow run ended, the trial retried."""
        return StaleTrial(self.tracking_uri, self.max_retries)

    def open_storage(self) -> RDBStorage:
        """The storage with heartbeats on, so that the RUNNING trials of a dead process can be
        told from live ones (see `StaleTrial` for what happens to those)."""
        # first without the lock: no lock file is left beside another program's database
        check_storage(self.storage, shared=True, whole=False)
        stale = self.dead_trial()
        import sqlalchemy.exc

        attempts = SCHEMA_ATTEMPTS
        while True:
            try:  # first users race on the schema: sqlite under a lock, servers by retrying
                with sqlite_creation_lock(self.storage), experimental_ok():
                    # under the lock: a worker creating the schema writes its tables one by one
                    check_storage(self.storage, shared=True)
                    return RDBStorage(self.storage, heartbeat_interval=self.heartbeat_interval,
                                      grace_period=self.grace_period,
                                      heartbeat_stale_trial_callback=stale)
            except storage_errors() as exc:
                # another worker created the schema meanwhile: a unique row or table again
                race = isinstance(exc, sqlalchemy.exc.IntegrityError) or (
                    isinstance(exc, sqlalchemy.exc.ProgrammingError)
                    and "already exists" in str(exc))
                attempts -= 1
                if race and attempts:
                    time.sleep(0.2 + random.random())
                    continue
                message = str(exc).strip().splitlines()[0]
                raise SweepError(f"study storage {self.storage!r} (hydra.sweeper.storage) "
                                 f"cannot be opened: {message}") from None

    def trial_id(self, storage: RDBStorage, number: int) -> int:
        """The storage's id of trial `number` (heartbeats are recorded by id)."""
        study_id = storage.get_study_id_from_name(self.name)
        try:
            return storage.get_trial_id_from_study_id_trial_number(study_id, number)
        except KeyError:
            raise KeyError(f"study {self.name!r} in {self.storage} has no trial {number}") from None


def storage_errors() -> tuple[type[BaseException], ...]:
    """What opening a study storage raises for a storage that is not one: a bad URL, an
    unknown dialect or a missing driver, a server that cannot be reached, a file that is no
    database, a folder that cannot hold it (or its lock)."""
    import sqlalchemy.exc

    return (sqlalchemy.exc.ArgumentError, sqlalchemy.exc.DatabaseError,
            sqlalchemy.exc.NoSuchModuleError, ImportError, OSError)


OPTUNA_TABLES = {"studies", "trials", "version_info"}  # (among others) in every study database


def check_storage(storage: str, shared: bool, whole: bool = True) -> None:
    """Refuse a sqlite storage that cannot hold a sweep's study: an in-memory one where other
    processes must reach the study (`shared`: each job would open its own, empty one), or an
    existing file of other tables (Optuna would add its own to it). `whole`: Optuna's tables
    must all be there; else some of them will do (before the creation lock: another worker
    may be creating them one by one)."""
    path = sqlite_file(storage)
    if path is None:
        if storage.startswith("sqlite:") and shared:  # sqlite:// or sqlite:/: in memory
            path = ":memory:"
        else:
            return
    if shared and (path in ("", ":memory:") or "mode=memory" in storage):
        raise SweepError(f"study storage {storage!r} (hydra.sweeper.storage) is an in-memory "
                         f"database, private to each process: the jobs could not reach the "
                         f"study. Give a file, sqlite:///<path>, or a database server")
    if not path or not Path(path).is_file():
        return
    try:  # (the path quoted: a '#' or '?' in it would end the URI's path)
        with sqlite3.connect(f"file:{quote(path)}?mode=ro", uri=True) as db:
            tables = {row[0] for row in db.execute(
                "SELECT name FROM sqlite_master WHERE type = 'table'")}
    except sqlite3.DatabaseError as exc:
        raise SweepError(f"study storage {storage!r} (hydra.sweeper.storage) cannot be "
                         f"opened: {exc}") from None
    if tables and not (tables >= OPTUNA_TABLES if whole else tables & OPTUNA_TABLES):
        raise SweepError(f"study storage {storage!r} (hydra.sweeper.storage): {path} is not an "
                         f"Optuna study database (it holds the tables {sorted(tables)[:6]}"
                         f"{', ...' if len(tables) > 6 else ''}); give another file")


def has_study_tables(storage: str) -> bool:
    """Whether the database holds Optuna's tables, looked up without Optuna, which creates
    them on opening (a summary of an empty file or server must not write into it)."""
    import sqlalchemy

    engine = sqlalchemy.create_engine(storage)
    try:
        return set(sqlalchemy.inspect(engine).get_table_names()) >= OPTUNA_TABLES
    finally:
        engine.dispose()


def storage_failure(storage: str, exc: BaseException) -> SweepError:
    """A storage operation that failed (a full disk, a read-only file, a server gone), named
    with the database's own reason: Optuna's message for any failed commit guesses "invalid
    data, e.g. exceeding max length"."""
    cause = exc.__cause__ or exc
    return SweepError(f"study storage {storage!r} (hydra.sweeper.storage) failed: "
                      f"{str(cause).strip().splitlines()[0]}")


class StaleTrial:
    """Called for each trial that `optuna.storages.fail_stale_trials` (or the sweeper, for a
    slot job killed by a signal) has just marked FAIL: its job died, so its MLflow run (if it
    got one) is ended FAILED here; then the trial is queued again with the same parameters, up
    to max_retries times, and the retry resumes from the dead job's last checkpoint where that
    file is at hand (`tvae.sweep_job.SweepTrial`)."""

    def __init__(self, tracking_uri: str | None, max_retries: int) -> None:
        self.tracking_uri = tracking_uri
        self.max_retries = max_retries
        with experimental_ok():
            self.retry = RetryHeartbeatStaleTrialCallback(max_retry=max_retries)

    def __call__(self, study: optuna.Study, trial: FrozenTrial,
                 why: str = "was stale (its job died)") -> bool:
        """End the dead trial's MLflow run, queue its retry; whether it was queued."""
        run_id = trial.user_attrs.get("mlflow_run_id")
        if run_id and self.tracking_uri:
            import mlflow  # 2 s to import, and only needed once a job has died

            try:  # another machine's store, or a server that is down: the retry still counts
                client = mlflow.MlflowClient(self.tracking_uri)
                client.set_tag(run_id, "sweep_state", STATES[TrialState.FAIL])
                # KILLED (SIGTERM) is kept; FINISHED too would be a lie: Lightning marks a run
                # FINISHED after each fit and test, while the job still had work to do
                if client.get_run(run_id).info.status != "KILLED":
                    client.set_terminated(run_id, "FAILED")
            except Exception as exc:
                log.warning("trial %d: its MLflow run %s in %s could not be ended FAILED: %s",
                            trial.number, run_id, self.tracking_uri, exc)
        retries = len(trial.system_attrs.get("retry_history", []))  # before this one
        again = retries < self.max_retries
        log.warning("trial %d of study %r %s: FAIL%s", trial.number, study.study_name, why,
                    f", queued again (retry {retries + 1} of {self.max_retries})" if again else
                    f", not retried (max_retries={self.max_retries})")
        if again:
            self.retry(study, trial)
        return again


class Heartbeat:
    """Records the heartbeat of a set of running trials every `interval` seconds from a daemon
    thread. When their process dies the beats stop, and once the grace period has passed the
    next worker's `optuna.storages.fail_stale_trials` marks those trials FAIL."""

    def __init__(self, storage: RDBStorage, interval: float) -> None:
        self._storage = storage
        self._interval = interval
        self._trial_ids: set[int] = set()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, name="trial-heartbeat", daemon=True)

    def add(self, trial_id: int) -> None:
        self._storage.record_heartbeat(trial_id)  # at once: a trial never beaten is never stale
        with self._lock:
            self._trial_ids.add(trial_id)

    def discard(self, trial_id: int) -> None:
        with self._lock:
            self._trial_ids.discard(trial_id)

    def __enter__(self) -> Heartbeat:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()

    def _beat(self) -> None:
        while not self._stop.wait(self._interval):
            with self._lock:
                trial_ids = sorted(self._trial_ids)
            for trial_id in trial_ids:
                try:
                    self._storage.record_heartbeat(trial_id)
                except Exception:  # a storage hiccup must not end the beat: the next one retries
                    log.warning("heartbeat of trial id %d failed", trial_id, exc_info=True)


def make_pruner(config: Mapping[str, Any] | None) -> optuna.pruners.BasePruner:
    """A sweep's pruner from its `hydra.sweeper.pruner` config. Each job builds it for its own
    trial's should_prune (the pruner is not stored in the study); no config means no pruning,
    where Optuna's default would be a median pruner."""
    return instantiate(config) if config else optuna.pruners.NopPruner()


def element(value: Any) -> str:
    """A value as Hydra's override grammar reads it back unchanged (strings quoted only when
    they would otherwise parse as something else, e.g. "1" or "true")."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        try:
            if OVERRIDES.parse_override(f"k={value}").value() == value:
                return value
        except HydraException:
            pass
        return "'" + value.replace("\\", "\\\\").replace("'", "\\'") + "'"
    if isinstance(value, int | float):
        return repr(value)
    raise TypeError(f"{value!r}: only null, bool, int, float and str values can be swept")


def retrain_command(trial: FrozenTrial) -> str | None:
    """`tvae-train` with every config flag and override of the trial's job (those of the sweep
    invocation and the trial's parameters) as a single run, `${sweep_trial}` replaced by the
    trial's number (a single run has none); None for a trial without recorded overrides."""
    overrides = trial.user_attrs.get("overrides")
    if overrides is None:
        return None
    overrides = [o.replace(TRIAL_NUMBER, str(trial.number)) for o in overrides]
    return shlex.join(["tvae-train", *overrides, "hydra.mode=RUN"])


def summary(study: optuna.Study) -> str:
    """Counts by state; the best trial (or the Pareto front of a multi-objective study) with its
    parameters, MLflow run, checkpoint and the commands to retrain and evaluate it."""
    trials = study.get_trials(deepcopy=False)
    counts = ", ".join(f"{sum(t.state == s for t in trials)} {n}" for s, n in STATES.items())
    lines = [f"study {study.study_name!r}: {len(trials)} trials: {counts}"]
    complete = [t for t in trials if t.state == TrialState.COMPLETE]
    if not complete:
        return "\n".join([*lines, "no complete trial yet"])
    with experimental_ok():
        names = study.metric_names or [f"value {i}" for i in range(len(study.directions))]
    if len(study.directions) == 1:
        best = study.best_trial
        lines.append(f"best {names[0]}: {best.value:.6g} (trial {best.number})")
        lines += _describe(best, names)
    else:
        front = sorted(study.best_trials, key=lambda t: t.values)
        lines.append(f"Pareto front of {' vs '.join(names)}: {len(front)} trials")
        for t in front:
            lines.append(f"trial {t.number}: " + ", ".join(
                f"{n}={v:.6g}" for n, v in zip(names, t.values, strict=True)))
            lines += _describe(t, names)
    return "\n".join(lines)


def _describe(trial: FrozenTrial, names: list[str]) -> list[str]:
    ckpt = trial.user_attrs.get("checkpoint")
    retrain = retrain_command(trial) or "(the trial recorded no overrides)"
    lines = [f"  parameters: {trial.params}",
             f"  MLflow run: {trial.user_attrs.get('mlflow_run_id')}",
             f"  checkpoint: {ckpt}",
             f"  retrain:    {retrain}"]
    if ckpt:  # (trials run before their jobs recorded their data: its command-line overrides)
        data = trial.user_attrs.get(DATA_ARGUMENTS) or [
            o for o in trial.user_attrs.get("overrides") or []
            if o.lstrip("+~").split("=")[0].split(".")[0] == "data"]
        flags = [a for a in data if a.startswith("--")]  # before the overrides (argparse)
        command = ["tvae-eval", *flags, f"ckpt={element(ckpt)}",
                   *(a for a in data if a not in flags)]
        lines.append(f"  evaluate:   {shlex.join(command)}")
    return lines


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m tvae.sweeps",
                                     description="Studies of tvae sweeps and their summaries.")
    parser.add_argument("study", nargs="?", help="a study name; without it, list the studies")
    parser.add_argument("--storage", default=None, help="default: paths.optuna_storage")
    args = parser.parse_args(argv)
    storage = args.storage or default_storage()
    if database := missing_store(storage):
        parser.error(f"no study database at {database} (storage {storage!r})")  # (reading
    try:  # must not create one; nor take a lock: an existing study's schema exists)
        check_storage(storage, shared=False)
        names = optuna.get_all_study_names(storage) if has_study_tables(storage) else []
    except SweepError as exc:
        parser.error(str(exc))
    except storage_errors() as exc:
        parser.error(f"study storage {storage!r} cannot be opened: "
                     f"{str(exc).strip().splitlines()[0]}")
    if args.study is None:
        print("\n".join(names) if names else f"no studies in {storage}")
    elif args.study not in names:
        parser.error(f"no study {args.study!r} in {storage}; the studies there: "
                     f"{', '.join(names) or 'none'}")
    else:
        print(summary(optuna.load_study(study_name=args.study, storage=storage)))


if __name__ == "__main__":
    main()
