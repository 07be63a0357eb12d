"""`tvae-train`: compose data × model × trainer from conf/, train, test, log to MLflow.

    tvae-train                                  # default TVAE on simulated flights
    tvae-train model=tvae_ci trainer.max_epochs=50
    tvae-train ckpt_path=outputs/train/<run>/checkpoints/last.ckpt   # resume the same run
"""

from __future__ import annotations

import logging
import math
import re
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path
from typing import Any

import hydra
import lightning as L
from lightning.pytorch.callbacks import Callback, ModelCheckpoint
from lightning.pytorch.loggers import MLFlowLogger
from lightning.pytorch.utilities import rank_zero_only
from lightning.pytorch.utilities.exceptions import SIGTERMException
from omegaconf import DictConfig

from tvae.checkpoint import check_resumable, read_checkpoint
from tvae.checkpointing import AtomicCheckpointIO, BestAndLastCheckpoint
from tvae.config import (
    CONFIG_DIR,
    SIGTERM_EXIT,
    TRAIN_CONFIG,
    input_errors,
    instantiate,
    silence_benign_warnings,
)
from tvae.finetune import with_scaling
from tvae.forecaster import FlightData, build_forecaster, flight_arrays
from tvae.heldout import (
    PRETRAINED,
    SET_ASIDE_SUFFIX,
    SPLIT_FILE,
    SeenFlightsError,
    check_same_split,
    pretrained_split,
    run_split,
)
from tvae.models import ForecastModule
from tvae.nets.tvae import TVAEConfig
from tvae.query import check_count, check_counts
from tvae.run_summary import log_headline_metrics, log_summary_params
from tvae.runs import run_exists
from tvae.tracking import Heartbeat, RunRecord, prepare_store

log = logging.getLogger(__name__)


@dataclass
class TrainingResult:
    metrics: dict[str, float]
    run_id: str | None
    best_checkpoint: str | None


def train(cfg: DictConfig) -> dict[str, float]:
    """Train (or resume) one model as configured; returns its final metrics as floats."""
    return run_training(cfg).metrics


def run_training(cfg: DictConfig, extra_callbacks: Sequence[Callback] = ()) -> TrainingResult:
    """`train`, also telling where the run and its best checkpoint are; `extra_callbacks` join
    the configured ones (a sweep trial's pruning)."""
    silence_benign_warnings()
    with input_errors():  # (a bad setting, data file or checkpoint: its message)
        check_run_config(cfg)
        L.seed_everything(cfg.seed, workers=True)
        datamodule: FlightData = instantiate(cfg, "data")
        datamodule.setup("fit")
        model: ForecastModule = instantiate(cfg, "model", data=datamodule.spec.as_dict())

        callbacks: list[Callback] = [
            hydra.utils.instantiate(c) for c in (cfg.get("callbacks") or {}).values()
        ] + list(extra_callbacks)
        ckpt_cb = next((c for c in callbacks if isinstance(c, ModelCheckpoint)), None)
        ckpt_path = cfg.get("ckpt_path")
        split = datamodule.split()  # recorded data: the flight ids of each split, else None
        resume = _resume_checkpoint(ckpt_path, model, split,
                                    (cfg.get("trainer") or {}).get("max_epochs"))
        if resume is not None and model.pretrained is not None:
            model.resume_fine_tuning(resume)
        if resume is not None and ckpt_cb is not None:
            # go on in the run's own checkpoint folder: Lightning then restores the best score and
            # path, so best.ckpt stays the best over the whole run
            ckpt_cb.dirpath = str(Path(ckpt_path).resolve().parent)
            if isinstance(ckpt_cb, BestAndLastCheckpoint):  # (a moved folder: tvae.checkpointing)
                ckpt_cb.resumed_run = resume.get("mlflow_run_id")
        logger, continued, origin = _make_logger(cfg, model, datamodule, resume)
    # One MLflow run, kept by global rank 0; under DDP the other processes only train. Each
    # process knows its rank before `fit` from its launcher: Lightning's (one node), torchrun
    # or srun.
    rank_zero = rank_zero_only.rank == 0
    record = RunRecord(logger if rank_zero else None, continued)
    try:
        if resume is None and ckpt_cb is not None and ckpt_cb.dirpath and rank_zero:
            _set_aside(Path(ckpt_cb.dirpath))  # (once the run can start: a failed start moves
            # nothing; a failed move ends the run FAILED)
        # no checkpoint callback (callbacks=none): no checkpoints, not Lightning's default one
        trainer: L.Trainer = instantiate(cfg, "trainer", callbacks=[*callbacks, Heartbeat(record)],
                                         logger=logger or False, plugins=[AtomicCheckpointIO()],
                                         enable_checkpointing=ckpt_cb is not None,
                                         max_time=max_time(cfg))
        record.log_config(cfg)
        record.set_tags({"model": model.model_name, "data": datamodule.name,
                         **({"resumed_from_run": origin} if origin else {}),
                         **(cfg.get("tags") or {})})
        log_summary_params(record, model, datamodule, resumed=continued)
        if split is not None and rank_zero:  # held-out flights, to evaluate on the same ones
            split = _with_pretrained(split, cfg, resume, ckpt_path)
            # also beside the checkpoints: set aside, moved or copied, they take it along
            folders = [Path(cfg.paths.output_dir),
                       *([Path(ckpt_cb.dirpath)] if ckpt_cb is not None and ckpt_cb.dirpath
                         else [])]
            record.log_split(split, [f / SPLIT_FILE for f in dict.fromkeys(folders)])
        load_summary = datamodule.load_summary()
        if load_summary is not None:  # what was read from the recordings, repaired and dropped
            record.log_load_summary(load_summary)

        if model.trainable:
            # weights_only: our checkpoints hold plain data only (`tvae.checkpoint`)
            trainer.fit(model, datamodule=datamodule, ckpt_path=ckpt_path, weights_only=True)
        else:  # gradient-free (physics): estimate it, score it, save it
            model.fit_directly(flight_arrays(datamodule, "train"))
            trainer.validate(model, datamodule=datamodule, verbose=False)
            if ckpt_cb is not None:
                _save_fitted(trainer, ckpt_cb)
        metrics = _floats(trainer.callback_metrics)
        checkpointed = {} if ckpt_cb is None or ckpt_cb.best_model_score is None else \
            {f"best/{ckpt_cb.monitor}": float(ckpt_cb.best_model_score)}
        metrics.update(checkpointed)
        best = ckpt_cb.best_model_path if ckpt_cb is not None else ""
        for step, fit in (("anchor", _anchor), ("calibration", _calibrate)):
            if (cfg.get(step) or {}).get("enabled"):
                metrics.update(fit(cfg, trainer, model, datamodule, best, record))
        if cfg.get("test"):
            test_metrics = trainer.test(model, datamodule=datamodule, ckpt_path=best or None,
                                        verbose=True, weights_only=True)
            metrics.update(_floats(test_metrics[0] if test_metrics else {}))
            if best and record.logger is not None and cfg.get("plot_flights", 1) > 0:
                _log_prediction_figure(record, best, datamodule, cfg)
        metrics.update(log_headline_metrics(record, checkpointed))  # best/val/*, as in the run
        result = TrainingResult(metrics, record.run_id,
                                str(Path(best).resolve()) if best else None)
    except BaseException as exc:  # also Ctrl-C and SIGTERM: the run gets its true status
        try:
            record.close(ckpt_cb, exc)
        finally:
            if isinstance(exc, SIGTERMException):  # Lightning's has no exit code: 0, "success"
                raise SystemExit(SIGTERM_EXIT) from exc
        raise
    record.close(ckpt_cb, None)
    return result


def check_run_config(cfg: DictConfig) -> None:
    """The run-level values that would otherwise fail deep inside Lightning, or worse, pass:
    `trainer.max_epochs=0` trains nothing and tests the untrained model."""
    seed = cfg.get("seed")
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**32:
        raise ValueError(f"seed must be an integer in [0, 2**32) (numpy's seed range), got "
                         f"{seed!r}")
    epochs = (cfg.get("trainer") or {}).get("max_epochs")
    if epochs is not None and (isinstance(epochs, bool) or not isinstance(epochs, int) or
                               not (epochs >= 1 or epochs == -1)):
        raise ValueError(f"trainer.max_epochs must be an integer >= 1, or -1 for no limit "
                         f"(then trainer.max_time ends the run), got {epochs!r}")
    max_time(cfg)
    every = (cfg.get("trainer") or {}).get("check_val_every_n_epoch")
    if every not in (None, 1):  # ReduceLROnPlateau and the best checkpoint read it each epoch
        raise ValueError(f"trainer.check_val_every_n_epoch must be 1: the learning-rate "
                         f"schedule and the best checkpoint follow val/loss every epoch, got "
                         f"{every!r}")
    for name, least in (("n_given", 1), ("n_samples", 2), ("plot_flights", 0)):
        if name in cfg:
            check_count(name, cfg[name], minimum=least)
    optimizer = (cfg.get("model") or {}).get("optimizer") or {}
    for name in ("lr", "weight_decay"):
        value = optimizer.get(name)
        if value is not None and (isinstance(value, bool) or not isinstance(value, int | float)
                                  or not value >= 0 or (name == "lr" and not value > 0)):
            raise ValueError(f"model.optimizer.{name} must be a number "
                             f"{'> 0' if name == 'lr' else '>= 0'}, got {value!r}")
    for step in ("anchor", "calibration"):  # run after training: checked before it
        settings = cfg.get(step) or {}
        if settings.get("enabled"):
            check_counts(f"{step}.given", settings.get("given"))
            check_count(f"{step}.n_samples", settings.get("n_samples"), minimum=2)
            if step == "calibration":
                check_count("calibration.repeats", settings.get("repeats"), minimum=1)


TIME_UNITS = ("weeks", "days", "hours", "minutes", "seconds", "milliseconds")


def max_time(cfg: DictConfig) -> str | timedelta | None:
    """`trainer.max_time` checked, as Lightning takes it: "DD:HH:MM:SS", a mapping of time
    units as a timedelta (Hydra would hand on a config node, which Lightning refused) or
    None. A number had failed there as "'int' object has no attribute 'total_seconds'"."""
    value = (cfg.get("trainer") or {}).get("max_time")
    if value is None:
        return None
    if isinstance(value, str) and re.fullmatch(r"\d+:\d\d:\d\d:\d\d", value.strip()):
        return value
    if isinstance(value, Mapping) and value and set(value) <= set(TIME_UNITS) and all(
            not isinstance(v, bool) and isinstance(v, int | float) and 0 <= v < math.inf
            for v in value.values()):
        try:
            return timedelta(**{str(k): v for k, v in value.items()})
        except OverflowError:  # (beyond a timedelta's 999999999 days)
            pass
    raise ValueError(f"trainer.max_time must be \"DD:HH:MM:SS\" (e.g. \"00:00:14:00\"), a "
                     f"mapping of {', '.join(TIME_UNITS)} to numbers >= 0 (e.g. "
                     f"{{minutes: 14}}) or null for no limit, got {value!r}")


def _save_fitted(trainer: L.Trainer, ckpt_cb: ModelCheckpoint) -> None:
    """A fitted model's checkpoint, as best and last, where training would have put them.

    The callback learns the paths and score first: the checkpoints carry its state, and
    loading one (for the test) restores it."""
    folder = Path(ckpt_cb.dirpath)
    best = folder / f"{ckpt_cb.filename or 'best'}.ckpt"
    last = folder / f"{ckpt_cb.CHECKPOINT_NAME_LAST}.ckpt"
    ckpt_cb.best_model_path = str(best)
    monitored = trainer.callback_metrics.get(ckpt_cb.monitor)
    if monitored is not None:
        ckpt_cb.best_model_score = monitored
    if ckpt_cb.save_last:
        ckpt_cb.last_model_path = str(last)
    trainer.save_checkpoint(best)
    if ckpt_cb.save_last:
        trainer.save_checkpoint(last)


def _anchor(cfg: DictConfig, trainer: L.Trainer, model: ForecastModule, datamodule: Any,
            best: str, record: RunRecord) -> dict[str, float]:
    """`anchor.enabled`: the TVAE's physics anchor (`tvae.anchor`): the ball model fitted on
    the training flights, the blend weights on the validation flights."""
    from tvae.anchor import AnchorError, anchor_checkpoint

    settings = cfg.anchor
    return _post_hoc("anchor", AnchorError, lambda: anchor_checkpoint(
        best, best, flight_arrays(datamodule, "train"), flight_arrays(datamodule, "val"),
        list(settings.given), int(settings.n_samples), int(settings.seed)),
        trainer, model, best, record)


def _calibrate(cfg: DictConfig, trainer: L.Trainer, model: ForecastModule, datamodule: Any,
               best: str, record: RunRecord) -> dict[str, float]:
    """`calibration.enabled`: the TVAE's latent temperature fitted on the validation flights
    (`tvae.calibration`)."""
    from tvae.calibration import CalibrationError, calibrate_checkpoint

    settings = cfg.calibration
    return _post_hoc("calibration", CalibrationError, lambda: calibrate_checkpoint(
        best, best, flight_arrays(datamodule, "val"), list(settings.given),
        int(settings.n_samples), int(settings.seed), int(settings.repeats)),
        trainer, model, best, record)


def _post_hoc(step: str, error: type[Exception], fit: Callable[[], Any], trainer: L.Trainer,
              model: ForecastModule, best: str, record: RunRecord) -> dict[str, float]:
    """A post-hoc TVAE prediction setting (`step`: calibration, anchor) fitted by `fit` and
    written into the best checkpoint, which the test, the figure and every later use then
    read; the in-memory model predicts with it too. Other kinds have no such settings; a
    failed fit (`error`) leaves the trained model as it is, with the reason logged and tagged
    on the run."""
    if model.kind != "tvae":
        log.info("%s.enabled: a %s model has none; left as it is", step, model.model_name)
        return {}
    out: dict[str, float] = {}
    if rank_zero_only.rank == 0:  # one writer; under DDP the others wait for the file
        try:
            if not best:
                raise error(f"{step}.enabled writes into the best checkpoint, and this run has "
                            "none (callbacks=default keeps one)")
            result = fit()
        except error as exc:  # the trained model stands; say why the step did not apply
            log.warning("%s failed, the model is left as it was: %s", step, exc)
            if record.logger is not None:
                record.logger.experiment.set_tag(record.run_id, f"{step}_error", str(exc)[:4000])
        else:
            log.info("%s: %s", step, result.describe())
            out = result.metrics()
            if record.logger is not None:
                for key, value in out.items():
                    record.logger.experiment.log_metric(record.run_id, key, value)
    trainer.strategy.barrier(step)
    if not best:
        return out
    config = TVAEConfig.from_dict(read_checkpoint(best)["hyper_parameters"]["config"])
    if config != model.forecaster.config:
        model.forecaster = build_forecaster(model.kind, config.to_dict(),
                                            model.forecaster.state_dict()).to(model.device)
        model.hparams["config"] = model.forecaster.config.to_dict()
    return out


def _make_logger(cfg: DictConfig, model: ForecastModule, datamodule: Any,
                 resume: dict[str, Any] | None) -> tuple[MLFlowLogger | None, bool, str | None]:
    """The MLflow logger; whether it continues an existing run: `logger.mlflow.run_id`, else
    the run that wrote the checkpoint training resumes from; and that run's id where it is not
    in this store (a checkpoint from another machine): training then goes on in a new run."""
    logger_cfg = (cfg.get("logger") or {}).get("mlflow")
    if logger_cfg is None:
        return None, False, None
    run_name = cfg.get("run_name") or (
        f"{model.model_name}-{datamodule.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    )
    uri = logger_cfg.tracking_uri
    prepare_store(uri)
    run_id, origin = logger_cfg.get("run_id"), None
    if run_id is not None and not run_exists(uri, run_id):
        raise ValueError(f"logger.mlflow.run_id={run_id}: no such run in the MLflow store {uri} "
                         f"(or it was deleted)")
    if run_id is None and resume is not None and resume.get("mlflow_run_id"):
        run_id = resume["mlflow_run_id"]
        if not run_exists(uri, run_id):
            log.warning("the checkpoint's MLflow run %s is not in the store %s (or deleted): "
                        "training goes on in a new run, tagged resumed_from_run", run_id, uri)
            run_id, origin = None, resume["mlflow_run_id"]
    logger = hydra.utils.instantiate(logger_cfg, run_name=run_name, run_id=run_id)
    return logger, run_id is not None, origin


def _with_pretrained(split: dict[str, Any], cfg: DictConfig, resume: dict[str, Any] | None,
                     ckpt_path: str | None) -> dict[str, Any]:
    """The data split, and for a fine-tuning run the split of the model it started from
    (`pretrained`, what those weights learned on): resumed, the run's own record of it (its
    split.json beside the checkpoint or in its MLflow run: the pre-trained file may be gone),
    else read from `model.init_from`; no `pretrained` where that model saved no split
    (simulated data)."""
    model_cfg = cfg.get("model") or {}
    init_from = model_cfg.get("init_from")
    if not init_from:
        return split
    pretrained = None
    if resume is not None:
        mlflow_cfg = (cfg.get("logger") or {}).get("mlflow") or {}
        own = run_split(ckpt_path, resume.get("mlflow_run_id"), mlflow_cfg.get("tracking_uri"))
        pretrained = own[0].get(PRETRAINED) if own else None
    if pretrained is None:
        pretrained = pretrained_split(init_from, model_cfg.get("tracking_uri"))
    return split if pretrained is None else {**split, PRETRAINED: pretrained}


def _set_aside(folder: Path) -> None:
    """A fresh run whose checkpoint folder holds an earlier run's checkpoints (a run folder
    used again, e.g. a fixed hydra.run.dir) moves them to <folder>.previous-<n> first: Lightning
    would write best-v1.ckpt beside them and leave best.ckpt the old run's, which later steps
    (fine-tuning from .../best.ckpt, tvae-eval) would then take silently."""
    if not folder.is_dir() or not any(folder.glob("*.ckpt")):
        return
    n = 1
    while folder.with_name(f"{folder.name}{SET_ASIDE_SUFFIX}{n}").exists():
        n += 1
    aside = folder.with_name(f"{folder.name}{SET_ASIDE_SUFFIX}{n}")
    folder.rename(aside)
    split = folder.parent / SPLIT_FILE  # that run's: it goes along (a run of code before kept
    if split.is_file():  # it only in the run folder), so that none is left for the next run
        if (aside / SPLIT_FILE).exists():
            split.unlink()
        else:
            split.rename(aside / SPLIT_FILE)
    log.warning("%s held the checkpoints of an earlier run: moved to %s (resume a run with "
                "ckpt_path=<its last.ckpt>)", folder, aside)


def _resume_checkpoint(ckpt_path: str | None, model: ForecastModule,
                       split: dict[str, Any] | None,
                       max_epochs: int | None = None) -> dict[str, Any] | None:
    """The checkpoint training resumes from (None: a fresh start), checked to hold the
    configured model, and for recorded data to go on with the flights its run trained on (the
    data's `split`; another one would train on its test flights), before any MLflow run is
    touched."""
    if ckpt_path is None:
        return None
    if not Path(ckpt_path).is_file():
        raise FileNotFoundError(f"ckpt_path={ckpt_path}: no checkpoint file there to resume from")
    if not model.trainable:
        raise ValueError(f"ckpt_path={ckpt_path}: a {model.kind} model is fitted in one go, so "
                         "there is no training to resume; run without ckpt_path")
    ckpt = read_checkpoint(ckpt_path)
    done, epochs = ckpt.get("epoch"), max_epochs
    if isinstance(done, int) and isinstance(epochs, int) and epochs != -1 and done >= epochs:
        raise ValueError(f"ckpt_path={ckpt_path} has trained {done + 1} epochs, more than "
                         f"trainer.max_epochs={epochs}: resume with trainer.max_epochs >= "
                         f"{done + 1} (its own, or more to train on)")
    if split is not None:  # (simulated data has no flight ids to compare)
        check_same_split(run_split(ckpt_path), split, f"ckpt_path={ckpt_path}")
    hparams = dict(model.hparams)
    if model.pretrained is not None and not model.pretrained.refit_scaling:
        # a fine-tuned run standardises as its pre-trained model did, not as this data does
        hparams["config"] = with_scaling(hparams["config"], ckpt["hyper_parameters"]["config"])
    check_resumable(ckpt_path, ckpt, hparams)
    return ckpt


def _log_prediction_figure(record: RunRecord, best: str, datamodule: Any, cfg: DictConfig) -> None:
    import matplotlib.pyplot as plt

    from tvae.plots import plot_predictions
    from tvae.predictor import load_predictor

    predictor = load_predictor(best)
    flights = flight_arrays(datamodule, "test")[:cfg.plot_flights]
    fig = plot_predictions(predictor, flights, n_given=cfg.n_given, n_samples=cfg.n_samples,
                           title=f"{predictor.kind}: test flights, {cfg.n_given} given "
                                 "observations")
    record.log_figure(fig, "predictions.png")
    plt.close(fig)


def _floats(metrics: dict[str, Any]) -> dict[str, float]:
    return {k: float(v) for k, v in metrics.items()}


@hydra.main(version_base="1.3", config_path=CONFIG_DIR, config_name=TRAIN_CONFIG)
def main(cfg: DictConfig) -> float | list[float] | None:
    """Hydra entry point: returns the optimised metric.

    A job of a sweep (`+sweep_trial=<number>`) runs that Optuna trial: see tvae.sweep_job.
    """
    from tvae.sweep_job import SweepTrial

    trial = SweepTrial.of_job(cfg)
    if trial is not None:
        return trial.run(cfg, run_training)
    try:
        metrics = run_training(cfg).metrics
    except SeenFlightsError as exc:  # (resuming on another split: the settings to give)
        raise SystemExit(f"tvae-train: {exc}") from None
    value = metrics.get(f"best/{cfg.optimized_metric}", metrics.get(cfg.optimized_metric))
    log.info("%s = %s", cfg.optimized_metric, value)
    return value


if __name__ == "__main__":
    main()
