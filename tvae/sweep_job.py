"""The job side of a sweep trial: one `tvae-train` job runs the trial the sweeper handed it.

The sweeper passes the trial's number as `+sweep_trial=<number>`; study and storage are in the
job's own `hydra.sweeper` config. From then on the job owns the trial, through the shared
storage, wherever it runs (in the sweeper's process, in a slot process, on another machine): it
beats the trial's heartbeat, reports a validation objective to the pruner every validation epoch,
records its MLflow run and checkpoints on the trial, and tells Optuna how it ended. A retry
of a trial whose job died (`tvae.sweeps.StaleTrial`) resumes from that job's last checkpoint
when the file is on this machine, in the same MLflow run; elsewhere it starts afresh.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Protocol

import lightning as L
import numpy as np
import optuna
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.core.hydra_config import HydraConfig
from lightning.pytorch.callbacks import ModelCheckpoint
from lightning.pytorch.loggers import MLFlowLogger
from omegaconf import DictConfig, OmegaConf, open_dict
from optuna.trial import TrialState

from hydra_plugins.tvae_sweeper.config import TvaeSweeperConf
from tvae.checkpoint import read_checkpoint
from tvae.config import CONFIG_DIR
from tvae.heldout import SplitChangedError
from tvae.sweeps import (
    DATA_ARGUMENTS,
    MISSING_OBJECTIVE,
    STATES,
    Heartbeat,
    StudyConfig,
    element,
    make_pruner,
    storage_failure,
)

log = logging.getLogger(__name__)
LAST_CHECKPOINT = "last_checkpoint"  # the trial's user attribute: where its job's last.ckpt is


class MissingObjectiveError(KeyError):
    """An objective the trial's run does not log: every trial of the sweep would fail so."""


class TrainingOutcome(Protocol):
    metrics: dict[str, float]
    best_checkpoint: str | None


TrainFn = Callable[[DictConfig, Sequence[L.Callback]], TrainingOutcome]


def prediction_flops(checkpoint: str, n_given: int = 30, n_samples: int = 30) -> float:
    """Floating-point operations of one prediction with `n_samples` samples from `n_given`
    observations, counted by torch's FlopCounterMode (matrix products). It follows from the
    model's sizes alone, so unlike a latency measured on a shared CPU it is the same on every
    run and every machine: a cost objective that sampler and Pareto front can rely on."""
    from torch.utils.flop_counter import FlopCounterMode

    from tvae.predictor import load_predictor

    predictor = load_predictor(checkpoint)
    times = np.arange(n_given) * predictor.dt
    future = np.arange(n_given, predictor.n_steps) * predictor.dt
    with FlopCounterMode(display=False) as counter:
        predictor.predict(times, np.zeros((n_given, predictor.dim)), future,
                          n_samples=n_samples, seed=0)
    return float(counter.get_total_flops())


VALIDATION = "val/"  # the metrics that validation logs (and a pruner can watch) start so
# objectives computed from the trained model rather than read from the run's metrics
COSTS: dict[str, Callable[[str], float]] = {"cost/predict_flops": prediction_flops}


class TrialCallback(L.Callback):
    """Ties the Lightning run to its Optuna trial: records the MLflow run on the trial as soon
    as the trainer sets up (fit, or validate for a fitted model), and the last checkpoint's
    path when training starts (a retry resumes from it). The objectives named as validation
    metrics (VALIDATION, e.g. val/err_mean) must be logged by validation: one that is not stops
    the run at the first whole validation (MissingObjectiveError), the sanity check where it
    ran every validation batch, before any training step. A single
    such objective is reported after every validation epoch as the trial's intermediate value,
    and optuna.TrialPruned raised when the study's pruner says so; other objectives (costs,
    test metrics, or several, which Optuna cannot prune) are not reported."""

    def __init__(self, trial: optuna.Trial, objectives: Sequence[str]) -> None:
        self.trial = trial
        self.validated = [name for name in objectives if name.startswith(VALIDATION)]
        self.monitor = objectives[0] if len(objectives) == 1 and self.validated else None
        self.mlflow: MLFlowLogger | None = None
        self._last = ""

    def setup(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        if self.mlflow is None and isinstance(trainer.logger, MLFlowLogger):
            self.mlflow = trainer.logger
            self.trial.set_user_attr("mlflow_run_id", self.mlflow.run_id)

    def _record_last(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """The last checkpoint written so far, as ModelCheckpoint names it (last-v1.ckpt where
        the folder held another run's last.ckpt): the file a retry resumes from."""
        ckpt = trainer.checkpoint_callback
        path = ckpt.last_model_path if isinstance(ckpt, ModelCheckpoint) else ""
        if path and path != self._last:
            self._last = path
            self.trial.set_user_attr(LAST_CHECKPOINT, str(Path(path).resolve()))

    on_train_epoch_start = on_train_end = _record_last

    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        logged = trainer.callback_metrics
        # the validation windows are the same every epoch: what a whole validation does not
        # log it never will (the sanity check's is whole where it ran every batch)
        whole = not trainer.sanity_checking or \
            trainer.num_sanity_val_batches == trainer.num_val_batches
        for name in self.validated:
            if whole and name not in logged:
                raise MissingObjectiveError(f"objective {name!r} is not logged by validation, "
                                            f"which logs {sorted(logged)}")
        if self.monitor is None or trainer.sanity_checking:  # (the untrained model's score)
            return
        value, epoch = float(logged[self.monitor]), trainer.current_epoch
        self.trial.report(value, step=epoch)
        if self.trial.should_prune():
            raise optuna.TrialPruned(f"pruned after epoch {epoch}: {self.monitor}={value:.4g}")

    def end_run(self, state: TrialState) -> None:
        """Tag the MLflow run with the trial's final state; a pruned run ends KILLED, not
        FAILED (Lightning marks any run that ends in an exception failed)."""
        if self.mlflow is None:
            return
        client, run_id = self.mlflow.experiment, self.mlflow.run_id
        client.set_tag(run_id, "sweep_state", STATES[state])
        if state == TrialState.PRUNED:
            client.set_terminated(run_id, "KILLED")

    def log_metric(self, name: str, value: float) -> None:
        if self.mlflow is not None:
            self.mlflow.experiment.log_metric(self.mlflow.run_id, name, value)


class SweepTrial:
    """The Optuna trial a job runs, found by the number the sweeper passed explicitly."""

    def __init__(self, study_config: StudyConfig, number: int, objectives: Sequence[str],
                 pruner: optuna.pruners.BasePruner) -> None:
        self.storage_url = study_config.storage
        self.storage = study_config.open_storage()
        self.study = optuna.load_study(study_name=study_config.name, storage=self.storage,
                                       pruner=pruner)
        self.number = number
        self.trial_id = study_config.trial_id(self.storage, number)
        self.objectives = list(objectives)
        self.heartbeat_interval = study_config.heartbeat_interval
        state = self.storage.get_trial(self.trial_id).state
        if state != TrialState.RUNNING:
            raise ValueError(f"trial {number} of study {study_config.name!r} is {state.name}: "
                             f"only a RUNNING trial, as the sweeper hands it out, can be run")

    @classmethod
    def of_job(cls, cfg: DictConfig) -> SweepTrial | None:
        """This job's trial when the sweeper launched it (`sweep_trial` is set), else None."""
        number = cfg.get("sweep_trial")
        if number is None:
            return None
        sweeper = HydraConfig.get().sweeper
        if sweeper.get("_target_") != TvaeSweeperConf._target_:
            raise ValueError(f"sweep_trial={number} needs hydra/sweeper=tvae_optuna (study and "
                             f"storage), but hydra.sweeper is {sweeper.get('_target_')}")
        return cls(StudyConfig.of(sweeper), int(number), sweeper.objectives,
                   make_pruner(sweeper.pruner))

    def run(self, cfg: DictConfig, train: TrainFn) -> float | list[float] | None:
        """Train with `train(cfg, extra_callbacks)` and tell Optuna the outcome: COMPLETE with
        the objective values (returned), PRUNED (returns None) or FAIL (the error propagates:
        the job failed). A storage that fails (a full disk) is an error with its reason; the
        run's checkpoints and MLflow run stay, the trial goes stale and is retried."""
        try:
            return self._run(cfg, train)
        except optuna.exceptions.StorageInternalError as exc:
            raise storage_failure(self.storage_url, exc) from None

    def _run(self, cfg: DictConfig, train: TrainFn) -> float | list[float] | None:
        with open_dict(cfg):
            cfg.tags = {**(cfg.get("tags") or {}), "study": self.study.study_name,
                        "trial": self.number}
        resumed = self._resume_retry(cfg)
        trial = optuna.Trial(self.study, self.trial_id)
        trial.set_user_attr(DATA_ARGUMENTS, data_arguments(cfg, "eval"))
        tracker = TrialCallback(trial, self.objectives)
        with Heartbeat(self.storage, self.heartbeat_interval) as heartbeat:
            heartbeat.add(self.trial_id)
            try:
                result = self._train(cfg, train, tracker, resumed)
                values = [self._objective(name, result, tracker) for name in self.objectives]
            except optuna.TrialPruned as pruned:
                log.info("trial %d: %s", self.number, pruned)
                self._finish(tracker, state=TrialState.PRUNED)
                return None
            except Exception as exc:
                log.exception("trial %d failed", self.number)
                if isinstance(exc, MissingObjectiveError):  # the sweeper stops on it
                    trial.set_user_attr(MISSING_OBJECTIVE, str(exc.args[0]))
                self._finish(tracker, state=TrialState.FAIL)
                raise
            trial.set_user_attr("checkpoint", result.best_checkpoint)
            self._finish(tracker, values=values)
        return values[0] if len(values) == 1 else values

    def _train(self, cfg: DictConfig, train: TrainFn, tracker: TrialCallback,
               resumed: bool) -> TrainingOutcome:
        """`train`; a resumed retry whose data splits its flights otherwise than the dead
        job's (`data.seed=${sweep_trial}`) starts afresh (the refusal comes before any run)."""
        try:
            return train(cfg, [tracker])
        except SplitChangedError as exc:
            if not resumed:
                raise
            log.warning("trial %d cannot resume: %s; it starts afresh", self.number, exc)
        with open_dict(cfg):
            cfg.ckpt_path = None
            cfg.tags.pop("resumes_trial")
        return train(cfg, [tracker])

    def _resume_retry(self, cfg: DictConfig) -> bool:
        """A retry of a trial whose job died goes on from that job's last checkpoint (which
        also continues its MLflow run), unless the job sets `ckpt_path` itself; without a
        readable checkpoint here (not trained that far, another machine's disk) or with one
        that another run wrote there since, it starts afresh."""
        frozen = self.storage.get_trial(self.trial_id)
        history = frozen.system_attrs.get("retry_history")
        path = frozen.user_attrs.get(LAST_CHECKPOINT)
        if not history or cfg.get("ckpt_path") is not None:
            return False
        try:
            if path is None:
                raise FileNotFoundError("its job saved no checkpoint")
            # whole and a tvae checkpoint (train checks the model), of the dead job's run
            run_id = read_checkpoint(path).get("mlflow_run_id")
            if run_id != frozen.user_attrs.get("mlflow_run_id"):
                raise ValueError(f"{path} is MLflow run {run_id}'s, not the dead trial's "
                                 f"{frozen.user_attrs.get('mlflow_run_id')}")
        except (OSError, ValueError) as exc:
            log.warning("trial %d retries trial %d from the start: %s", self.number,
                        history[-1], exc)
            return False
        log.info("trial %d retries trial %d from its last checkpoint %s", self.number,
                 history[-1], path)
        with open_dict(cfg):
            cfg.ckpt_path = path
            cfg.tags["resumes_trial"] = history[-1]
        return True

    def _finish(self, tracker: TrialCallback, values: list[float] | None = None,
                state: TrialState | None = None) -> None:
        # tell() turns a NaN value into FAIL: the run's tag follows what Optuna recorded
        frozen = self.study.tell(self.number, values, state=state)
        tracker.end_run(frozen.state)

    def _objective(self, name: str, result: TrainingOutcome, tracker: TrialCallback) -> float:
        """An objective's value: the run's best value of that metric, or a cost (COSTS)."""
        if name in COSTS:
            if not result.best_checkpoint:
                raise ValueError(f"objective {name!r} is computed from the best checkpoint, "
                                 f"and this run saved none")
            value = COSTS[name](result.best_checkpoint)
            tracker.log_metric(name, value)
            return value
        for key in (f"best/{name}", name):
            if key in result.metrics:
                return float(result.metrics[key])
        raise MissingObjectiveError(f"objective {name!r} is neither a metric of the run "
                                    f"({sorted(result.metrics)}) nor a cost ({sorted(COSTS)})")


def data_arguments(cfg: DictConfig, config_name: str) -> list[str]:
    """The command-line arguments that give conf/<config_name>.yaml (e.g. tvae-eval's) the
    data config of `cfg`, a job's composed config (Hydra's runtime config set): its config
    folders and search path, its data group choice and each data key whose value differs from
    that group's, whether an experiment= or debug= overlay, the command line or a sweep set it.
    Values are resolved (`${sweep_trial}` means nothing to tvae-eval), except where both hold
    the same text."""
    hydra_cfg = HydraConfig.get()
    searchpath = list(hydra_cfg.searchpath)
    given = [f"hydra.searchpath={_override_value(searchpath)}"] if searchpath else []
    given.append(f"data={hydra_cfg.runtime.choices['data']}")
    if GlobalHydra.instance().is_initialized():  # in an app: its config sources
        reference = compose(config_name, overrides=given).data
    else:  # (a config composed and set outside an app)
        with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
            reference = compose(config_name, overrides=given).data
    given[:0] = [f"--config-dir={source.path}" for source in hydra_cfg.runtime.config_sources
                 if source.provider == "command-line"]
    ours, theirs = (_leaves(OmegaConf.to_container(c, resolve=True)) for c in (cfg.data, reference))
    ours_raw, theirs_raw = (_leaves(OmegaConf.to_container(c)) for c in (cfg.data, reference))
    for key, value in ours.items():
        if key not in theirs:
            given.append(f"+data.{key}={_override_value(value)}")
        elif ours_raw.get(key) != theirs_raw.get(key) and value != theirs[key]:
            given.append(f"data.{key}={_override_value(value)}")
    return given + [f"~data.{key}" for key in theirs if key not in ours]


def _leaves(node: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """A nested dict's values by dotted key (lists and empty dicts are values)."""
    out = {}
    for key, value in node.items():
        if isinstance(value, dict) and value:
            out.update(_leaves(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def _override_value(value: Any) -> str:
    """A config value in Hydra's override grammar (lists and dicts nested)."""
    if isinstance(value, list):
        return "[" + ",".join(map(_override_value, value)) + "]"
    if isinstance(value, dict):
        return "{" + ",".join(f"{k}:{_override_value(v)}" for k, v in value.items()) + "}"
    return element(value)
