"""The tvae sweeper: a Hydra multirun as an Optuna ask-and-tell loop.

For each trial the sweeper asks Optuna, launches one job with the trial's parameters and
`+sweep_trial=<number>`, and leaves the trial to the job (tvae.sweep_job): the job reports to the
pruner and tells Optuna the outcome through the shared storage. The sweeper settles what a job
could not (a job that died is FAIL), keeps `n_jobs` trials running (a slot that frees up takes
the next trial at once), stops at `n_trials`, at the study's `max_trials_total` or when the
failure budget is spent, and logs the summary (tvae.sweeps).
"""

from __future__ import annotations

import hashlib
import logging
import os
import signal
import subprocess
import sys
import time
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import optuna
from hydra.core.plugins import Plugins
from hydra.core.utils import JobStatus
from hydra.errors import CompactHydraException
from hydra.plugins.launcher import Launcher
from hydra.plugins.sweeper import Sweeper
from hydra.types import HydraContext, TaskFunction
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf
from optuna.trial import TrialState

from hydra_plugins.tvae_sweeper.space import SearchSpace
from tvae.config import CONFIG_DIR, SIGTERM_EXIT, TRAIN_CONFIG
from tvae.sweeps import (
    MISSING_OBJECTIVE,
    Heartbeat,
    StudyConfig,
    SweepError,
    element,
    experimental_ok,
    make_pruner,
    storage_failure,
    summary,
)

log = logging.getLogger(__name__)
DIRECTIONS = ("minimize", "maximize")
# the trials `max_trials_total` counts: those that ran or run (failed ones are replaced)
COUNTED = (TrialState.COMPLETE, TrialState.PRUNED, TrialState.RUNNING)
SETUP_ATTR = "setup_overrides"  # the study's: the fixed overrides of the sweep that created it
# overrides that say where things are and how a job runs, which workers on other machines may
# set otherwise without changing what a trial computes
PLACEMENT = ("paths.", "logger.", "sweep_", "data.path=", "data.num_workers=",
             "trainer.accelerator=", "trainer.devices=", "trainer.strategy=",
             "trainer.num_nodes=")


def over_failure_budget(failed: int, max_failure_rate: float, n_trials: int,
                        retries: int) -> bool:
    """More failed trials than the budget allows: max_failure_rate of the trials this sweep
    runs, n_trials plus the retries of its killed jobs (a retry is a trial run on top, so a
    killed job does not eat into the others' budget)."""
    return failed > max_failure_rate * (n_trials + retries)


class SweepStoppedError(CompactHydraException, RuntimeError):
    """More trials failed than the failure budget allows."""


class TvaeSweeper(Sweeper):
    """Hydra's Sweeper interface over an Optuna study (see the module docstring); the settings
    are those of TvaeSweeperConf, checked here before anything runs."""

    def __init__(self, study_name: str, storage: str, direction: Any, objectives: list[str],
                 n_trials: int, n_jobs: int, max_trials_total: int | None,
                 max_failure_rate: float, heartbeat_interval: int, grace_period: int,
                 max_retries: int, mlflow_tracking_uri: str | None, sampler: DictConfig | None,
                 pruner: DictConfig | None, params: DictConfig) -> None:
        self.study_config = StudyConfig(study_name, storage, heartbeat_interval, grace_period,
                                        max_retries, mlflow_tracking_uri)
        self.directions = [direction] if isinstance(direction, str) else list(direction)
        self.objectives = list(objectives)
        if any(d not in DIRECTIONS for d in self.directions):
            raise SweepError(f"hydra.sweeper.direction: each must be one of {DIRECTIONS}, got "
                             f"{self.directions}")
        if len(self.objectives) != len(self.directions):
            raise SweepError(f"hydra.sweeper: {len(self.objectives)} objectives "
                             f"{self.objectives} for {len(self.directions)} directions")
        for name, value, least in (("n_trials", n_trials, 1), ("n_jobs", n_jobs, 1),
                                   ("max_trials_total", max_trials_total, 1),
                                   ("max_failure_rate", max_failure_rate, 0),
                                   ("heartbeat_interval", heartbeat_interval, 1),
                                   ("max_retries", max_retries, 0)):
            if value is not None and value < least:
                raise SweepError(f"hydra.sweeper.{name} must be at least {least}, got {value}")
        if grace_period <= heartbeat_interval:
            raise SweepError(f"hydra.sweeper.grace_period={grace_period} must exceed "
                             f"heartbeat_interval={heartbeat_interval}: live trials would look "
                             f"stale")
        for group, value in (("sampler", sampler), ("pruner", pruner)):
            if value is not None and not isinstance(value, Mapping):  # e.g. sampler=random
                raise SweepError(f"hydra.sweeper.{group} must be a {group} config, got "
                                 f"{value!r}: choose one as a config group, "
                                 f"hydra/sweeper/{group}={value}")
        pruning = pruner is not None and pruner.get("_target_") != "optuna.pruners.NopPruner"
        if pruning and len(self.directions) > 1:
            raise SweepError("Optuna prunes single-objective studies only: choose "
                             "hydra/sweeper/pruner=none for a multi-objective sweep")
        self.n_trials = n_trials
        self.n_jobs = n_jobs
        self.max_trials_total = max_trials_total
        self.max_failure_rate = max_failure_rate
        self.sampler = sampler
        self.pruner = pruner
        self.params = params
        self.config: DictConfig | None = None
        self.launcher: Launcher | None = None

    def setup(self, *, hydra_context: HydraContext, task_function: TaskFunction,
              config: DictConfig) -> None:
        self.config = config
        self.hydra_context = hydra_context
        self.launcher = Plugins.instance().instantiate_launcher(
            hydra_context=hydra_context, task_function=task_function, config=config)

    def sweep(self, arguments: list[str]) -> None:
        """Run up to n_trials trials, n_jobs at a time; `arguments` are the command line's
        overrides (its sweeps join the search space, the rest go to every job). A storage that
        fails on the way (a full disk, a read-only file) ends the sweep with its reason; the
        trials it could not settle go stale and are failed by the next sweep."""
        try:
            self._sweep(arguments)
        except optuna.exceptions.StorageInternalError as exc:
            raise storage_failure(self.study_config.storage, exc) from None

    def _sweep(self, arguments: list[str]) -> None:
        assert self.config is not None and self.launcher is not None
        space = SearchSpace.parse(self.params, arguments)
        if not space.distributions:
            raise SweepError("nothing to sweep: neither hydra.sweeper.params nor the command "
                             "line has a choice(), range() or interval()")
        self._check_jobs_compose(space)
        storage = self.study_config.open_storage()
        study = self._open_study(storage)
        _compare_setup(study, space)
        # every override and config flag of the invocation, so that each trial records how
        # to retrain it
        hydra_overrides = [o for o in self.config.hydra.overrides.hydra
                           if not o.startswith("hydra.mode=")]
        flags = config_arguments(self.config)
        jobs: _InProcess | _Processes = (
            _InProcess(self.launcher) if self.n_jobs == 1
            else _Processes([*_this_program(), *flags], Path(str(self.config.hydra.sweep.dir)),
                            hydra_overrides, self.n_jobs))
        in_flight: dict[int, int] = {}  # trial number -> trial id
        asked = failed = retries = 0  # retries: of this sweep's killed jobs, run on top
        over_budget = preempted = False
        with Heartbeat(storage, self.study_config.heartbeat_interval) as heartbeat:
            try:
                while True:
                    while (len(in_flight) < self.n_jobs and asked < self.n_trials + retries
                           and not over_budget):
                        # a worker that died since: fail, retry; before the cap is counted,
                        # which counts its trial while it is RUNNING
                        with experimental_ok():
                            optuna.storages.fail_stale_trials(study)
                        if self._study_full(study):
                            break
                        trial = self._ask(study, storage, space, heartbeat)
                        in_flight[trial.number] = self.study_config.trial_id(storage, trial.number)
                        overrides = space.overrides(trial.params)
                        trial.set_user_attr("overrides", [*flags, *overrides, *hydra_overrides])
                        jobs.start(trial.number, [*overrides, f"+sweep_trial={trial.number}"])
                        asked += 1
                    if not in_flight:
                        break
                    for number, killed_by in jobs.wait():
                        heartbeat.discard(in_flight.pop(number))
                        state, retried = self._settle(study, storage, number, killed_by)
                        failed += state == TrialState.FAIL
                        retries += retried
                        over_budget = over_failure_budget(failed, self.max_failure_rate,
                                                          self.n_trials, retries)
            except SystemExit as exc:  # SIGTERM in a job of this process (n_jobs=1): preempted
                preempted = exc.code == SIGTERM_EXIT
                raise
            finally:
                jobs.stop()
                for number in in_flight:  # interrupted: their jobs were stopped
                    running = storage.get_trial(in_flight[number]).state == TrialState.RUNNING
                    frozen = study.tell(number, state=TrialState.FAIL, skip_if_finished=True)
                    if preempted and running:  # like a killed slot job: retried (a later sweep)
                        self.study_config.dead_trial()(study, frozen, "was stopped by SIGTERM")
        log.info("sweep summary\n%s", summary(study))
        if over_budget:
            raise SweepStoppedError(
                f"sweep stopped: {failed} of the {asked} trials this sweep ran in study "
                f"{study.study_name!r} failed, more than max_failure_rate={self.max_failure_rate}"
                f" (sweep_max_failure_rate) of n_trials={self.n_trials}"
                + (f" + {retries} retries of killed jobs" if retries else ""))

    def _check_jobs_compose(self, space: SearchSpace) -> None:
        """Compose the job config of every choice and range end once, before any trial: a
        misspelt override, a choice() naming no config or a bad run setting would otherwise
        fail trial after trial until the failure budget is spent."""
        from tvae.train import check_run_config  # (not at plugin discovery: it loads torch)

        assert self.hydra_context is not None and self.config is not None
        for params in space.probes():
            overrides = space.overrides(params)
            try:  # as jobs.start gives it, `sweep_trial` included (a config may use it)
                check_run_config(self.hydra_context.config_loader.load_sweep_config(
                    self.config, [*overrides, "+sweep_trial=0"]))
            except Exception as exc:
                raise SweepError(f"the sweep's job with {' '.join(overrides)} cannot be "
                                 f"composed, so no trial would run: {exc}") from None

    def _open_study(self, storage: optuna.storages.RDBStorage) -> optuna.Study:
        """Create or load the study; check it optimises what this sweep does."""
        name = self.study_config.name
        study = optuna.create_study(study_name=name, storage=storage, directions=self.directions,
                                    load_if_exists=True)
        directions = [d.name.lower() for d in study.directions]
        with experimental_ok():
            names = study.metric_names
            if directions != self.directions or names not in (None, self.objectives):
                raise SweepError(
                    f"study {name!r} in {self.study_config.storage} optimises {names} "
                    f"({directions}), this sweep {self.objectives} ({self.directions}): a study "
                    f"keeps its objectives; give this sweep another hydra.sweeper.study_name")
            if names is None:
                study.set_metric_names(self.objectives)
        # (its sampler is set for each trial: _ask)
        return optuna.load_study(study_name=name, storage=storage, pruner=make_pruner(self.pruner))

    def _sampler(self, number: int) -> optuna.samplers.BaseSampler:
        """The configured sampler (Optuna's default TPE without one) for trial `number`, its
        seed mixed with that number."""
        if self.sampler is None:
            return optuna.samplers.TPESampler()
        cfg = OmegaConf.to_container(self.sampler, resolve=True)
        assert isinstance(cfg, dict)
        if cfg.get("seed") is not None:
            digest = hashlib.sha256(f"{cfg['seed']}/{number}".encode()).digest()
            cfg["seed"] = int.from_bytes(digest[:4], "little")
        return instantiate(cfg)

    def _study_full(self, study: optuna.Study) -> bool:
        """Whether the study holds max_trials_total counted trials (all workers together; workers
        asking at the very same moment may each start one more)."""
        if self.max_trials_total is None:
            return False
        return len(study.get_trials(deepcopy=False, states=COUNTED)) >= self.max_trials_total

    def _ask(self, study: optuna.Study, storage: optuna.storages.RDBStorage,
             space: SearchSpace, heartbeat: Heartbeat) -> optuna.Trial:
        """The next trial (a queued one first) with its parameters drawn by a sampler seeded
        from the configured seed and the trial's number, in `heartbeat` from the moment it
        exists (a trial never beaten is never stale: a sweeper killed while its sampler drew
        had left it RUNNING for good; beaten through the draw, a slow sampler's trial does not
        look stale). Numbers are unique in a study, so neither a rerun nor another worker
        replays a draw, whatever seed each was given, while the same seed and study history
        still give the same draws."""
        with warnings.catch_warnings():  # the heartbeat is ours, not Study.optimize's
            warnings.filterwarnings("ignore", message="Heartbeat of storage is supposed")
            number = study.ask().number  # nothing drawn yet
        trial_id = None
        try:
            trial_id = self.study_config.trial_id(storage, number)
            heartbeat.add(trial_id)
            study.sampler = self._sampler(number)
            # a Trial again, for the new sampler's before_trial; then it draws
            trial = optuna.Trial(study, trial_id)
            space.suggest(trial)
        except Exception as exc:  # the trial exists: not left RUNNING
            if trial_id is not None:
                heartbeat.discard(trial_id)
            study.tell(number, state=TrialState.FAIL, skip_if_finished=True)
            if isinstance(exc, ValueError) and "dynamic value space" in str(exc):
                raise SweepError(f"study {study.study_name!r} drew its parameters from another "
                                 f"search space than this sweep's (a choice() changed?): "
                                 f"{exc}; give this sweep another hydra.sweeper.study_name"
                                 ) from None
            raise
        return trial

    def _settle(self, study: optuna.Study, storage: optuna.storages.RDBStorage,
                number: int, killed_by: int | None = None) -> tuple[TrialState, bool]:
        """The trial's final state, and whether its retry was queued; FAIL for one whose job
        ended without telling: it crashed before training, or a signal killed its process
        (`killed_by`, e.g. SIGKILL from the OOM killer, SIGTERM from a scheduler). A killed job
        died like a stale trial's: its MLflow run is ended FAILED and the trial retried
        (`StudyConfig.dead_trial`), in this sweep, on top of its n_trials."""
        frozen = storage.get_trial(self.study_config.trial_id(storage, number))
        retried = False
        if frozen.state == TrialState.RUNNING:
            died = "" if killed_by is None else f" ({_signal_name(killed_by)} killed it)"
            log.error("trial %d: its job ended without telling Optuna how%s: marked FAIL",
                      number, died)
            frozen = study.tell(number, state=TrialState.FAIL, skip_if_finished=True)
            if killed_by is not None:
                retried = self.study_config.dead_trial()(
                    study, frozen, f"was killed by {_signal_name(killed_by)}")
        log.info("trial %d: %s %s", number, frozen.state.name, frozen.values or "")
        missing = frozen.user_attrs.get(MISSING_OBJECTIVE)
        if missing:  # a misspelt objective: every further trial would fail the same way
            raise SweepError(f"sweep stopped: trial {number} cannot be scored: {missing} "
                             f"(hydra.sweeper.objectives {self.objectives})")
        return frozen.state, retried


class _InProcess:
    """Each job through Hydra's launcher, one at a time (the basic launcher runs it here), as
    job number `number`: its folder is the trial's (`hydra.sweep.subdir`, by default
    `<sweep dir>/<trial number>`), never an earlier trial's of the same study."""

    def __init__(self, launcher: Launcher) -> None:
        self.launcher = launcher
        self.done: list[int] = []

    def start(self, number: int, overrides: list[str]) -> None:
        try:
            (ret,) = self.launcher.launch([overrides], initial_job_idx=number)
            if ret.status == JobStatus.FAILED:
                ret.return_value  # noqa: B018 - re-raises the job's exception
        except Exception as exc:
            log.error("trial %d: %s: %s", number, type(exc).__name__, exc)
        self.done.append(number)

    def wait(self) -> list[tuple[int, int | None]]:
        """The trials whose jobs ended, none killed by a signal (they ran in this process)."""
        done, self.done = self.done, []
        return [(number, None) for number in done]

    def stop(self) -> None:
        """Nothing runs between calls."""


class _Processes:
    """Each job in its own process, `program` (this one again) as a single run with the job's
    overrides, up to n_jobs at once, in `<sweep dir>/<trial number>`. `wait` returns as soon as
    any job ends, so that the freed slot takes the next trial at once; each process gets its
    share of the CPU threads."""

    def __init__(self, program: list[str], sweep_dir: Path, hydra_overrides: list[str],
                 n_jobs: int) -> None:
        self.program = program
        self.sweep_dir = sweep_dir
        self.hydra_overrides = hydra_overrides
        threads = str(max(1, (os.cpu_count() or 1) // n_jobs))
        self.env = {"OMP_NUM_THREADS": threads, **os.environ}
        self.running: dict[int, tuple[subprocess.Popen, Path]] = {}

    def start(self, number: int, overrides: list[str]) -> None:
        job_dir = self.sweep_dir / str(number)
        job_dir.mkdir(parents=True, exist_ok=True)
        command = [*self.program, *overrides, *self.hydra_overrides, "hydra.mode=RUN",
                   f"hydra.run.dir={element(str(job_dir))}"]
        output = job_dir / "job.out"
        with open(output, "w") as out:
            proc = subprocess.Popen(command, stdout=out, stderr=subprocess.STDOUT, env=self.env)
        log.info("trial %d: %s  [output: %s]", number, " ".join(overrides), output)
        self.running[number] = (proc, output)

    def wait(self) -> list[tuple[int, int | None]]:
        """As soon as any job has ended: the trials whose jobs ended, each with the signal that
        killed its process (None: it exited)."""
        while True:
            done = [n for n, (proc, _) in self.running.items() if proc.poll() is not None]
            if done:
                ended = []
                for number in done:
                    proc, output = self.running.pop(number)
                    if proc.returncode:
                        log.error("trial %d: its job exited with %d, see %s", number,
                                  proc.returncode, output)
                    ended.append((number, _killed_by(proc.returncode)))
                return ended
            time.sleep(0.2)

    def stop(self) -> None:
        for proc, _ in self.running.values():
            proc.terminate()
        for proc, _ in self.running.values():
            proc.wait()


def _killed_by(returncode: int) -> int | None:
    """The signal that ended a job process: a negative return code, or tvae-train's exit
    status after SIGTERM (Lightning catches that signal in training: the run ends KILLED)."""
    if returncode < 0:
        return -returncode
    return signal.SIGTERM if returncode == SIGTERM_EXIT else None


def _signal_name(number: int) -> str:
    try:
        return signal.Signals(number).name
    except ValueError:  # a real-time signal has no name
        return f"signal {number}"


def _compare_setup(study: optuna.Study, space: SearchSpace) -> None:
    """Record the fixed overrides of the sweep that creates a study; warn when a later sweep of
    it fixes others (another data set, epoch budget, model): its trials' values would not
    compare with the earlier ones, and the best trial would mix setups. Placement overrides
    (PLACEMENT) are left out."""
    setup = sorted(o for o in space.fixed if not o.lstrip("+~").startswith(PLACEMENT))
    recorded = study.user_attrs.get(SETUP_ATTR)
    if recorded is None:
        study.set_user_attr(SETUP_ATTR, setup)
    elif recorded != setup:
        log.warning("study %r ran its trials with the fixed overrides %s, this sweep has %s: "
                    "their values may not compare (a study holds one setup; another one "
                    "needs another hydra.sweeper.study_name)", study.study_name,
                    [o for o in recorded if o not in setup] or "(no others)",
                    [o for o in setup if o not in recorded] or "(no others)")


def config_arguments(config: DictConfig) -> list[str]:
    """The sweep command line's config flags that a job process must be given to compose the
    same configs: --config-name, --config-path and each --config-dir, where they differ from
    tvae-train's own."""
    arguments = []
    if config.hydra.job.config_name != TRAIN_CONFIG:
        arguments.append(f"--config-name={config.hydra.job.config_name}")
    for source in config.hydra.runtime.config_sources:
        where = source.path if source.schema == "file" else f"{source.schema}://{source.path}"
        if source.provider == "main" and where != CONFIG_DIR:
            arguments.append(f"--config-path={where}")
        elif source.provider == "command-line":
            arguments.append(f"--config-dir={source.path}")
    return arguments


def _this_program() -> list[str]:
    """The command that started this process: `python -m <module>` or a script (a console
    script such as tvae-train)."""
    spec = getattr(sys.modules["__main__"], "__spec__", None)
    if spec is not None:
        return [sys.executable, "-m", spec.name.removesuffix(".__main__")]
    return [sys.executable, os.path.abspath(sys.argv[0])]
