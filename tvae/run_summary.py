"""What a user compares training runs by, under short stable names in the MLflow run.

The full resolved config is logged too (`model/config/latent_dim`, ...), but those names are
long, differ by model kind and are buried among a hundred others. These are the few that tell
models apart, flat, so that they can be picked as columns of the runs table and as axes of the
parallel-coordinates view without searching:

- params (`SUMMARY_PARAMS`): model kind, network sizes, data set, training flights and
  augmentation rates;
- metrics: `best/<m>` for each of `BEST_OF`, the lowest value any epoch reached (an epoch
  trained again after a kill: its last value) (the test
  errors `test/err_given{n}` and the evaluation's `eval/*` are already run-level metrics).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from tvae.models import ForecastModule
    from tvae.tracking import RunRecord

# validation metrics whose best epoch is a headline number (all are losses or errors: lower wins)
BEST_OF = ("val/loss", "val/err_mean")

# short param name <- field of the forecaster's config, where that kind has it
_SIZE_FIELDS = {
    "latent_dim": "latent_dim",
    "encoder_hidden": "encoder_hidden",
    "decoder_hidden": "decoder_hidden",
    "decoder_out_hidden": "decoder_out_hidden",
    "lstm_hidden": "hidden_size",
    "lstm_layers": "num_layers",
    "lstm_differences": "difference_input",
}
_AUGMENTATION = ("missing_rate", "outlier_rate", "rotation_deg", "translation")
SUMMARY_PARAMS = ("model_kind", *_SIZE_FIELDS, "data", "n_train_flights", *_AUGMENTATION)


def summary_params(model: ForecastModule, datamodule: Any) -> dict[str, str]:
    """The short params of a model about to be trained on `datamodule` (set up for "fit").

    Layer widths read "512-128", per-axis values "0.6,0.8,0" ("0": no translation); the data
    set is "sim" or "real:<file name>". Sizes a kind does not have are left out.
    """
    config = model.forecaster.config.to_dict()
    params = {"model_kind": model.model_name}
    params.update({short: _compact(config[field], "-")
                   for short, field in _SIZE_FIELDS.items() if field in config})
    path = getattr(datamodule, "path", None)
    params["data"] = f"{datamodule.name}:{Path(path).name}" if path else datamodule.name
    params["n_train_flights"] = str(len(datamodule.train_flights))
    aug = {**datamodule.aug_args, "translation": datamodule.aug_args["translation"] or 0}
    params.update({k: _compact(aug[k], ",") for k in _AUGMENTATION})
    return params


def log_summary_params(record: RunRecord, model: ForecastModule, datamodule: Any,
                       resumed: bool) -> None:
    """`summary_params` into the run, if it is new: a resumed run has them, and MLflow params
    cannot change."""
    if record.logger is None or resumed:
        return
    from mlflow.entities import Param

    params = [Param(k, v) for k, v in summary_params(model, datamodule).items()]
    record.logger.experiment.log_batch(record.run_id, params=params)


def log_headline_metrics(record: RunRecord,
                         checkpointed: Mapping[str, float] | None = None) -> dict[str, float]:
    """`best/<m>` for each metric of `BEST_OF` that the run has logged, from its whole history
    (a resumed run's earlier epochs included), the last value logged at each step: a run
    killed after logging an epoch but before checkpointing it trains that epoch again on
    resume, and the weights of the first try are gone. `checkpointed`: the best checkpoint's
    own score of its monitored metric (`{"best/val/loss": ...}`), taken as it is: that
    checkpoint may be a first try's (killed between writing it and last.ckpt), and it is what
    the run's best is. Epochs that scored NaN do not count. Returns what was logged."""
    if record.logger is None:
        return {}
    client = record.logger.experiment
    best = {}
    for name in BEST_OF:
        latest = {m.step: m.value for m in sorted(
            client.get_metric_history(record.run_id, name), key=lambda m: m.timestamp)}
        if latest:  # NaN epochs never best (as for the checkpoint), whatever their order
            finite = [v for v in latest.values() if not math.isnan(v)]
            best[f"best/{name}"] = min(finite) if finite else math.nan
    best.update({k: v for k, v in (checkpointed or {}).items() if k in best})
    for key, value in best.items():
        client.log_metric(record.run_id, key, value)
    return best


def _compact(value: Any, sep: str) -> str:
    if isinstance(value, Sequence) and not isinstance(value, str):
        return sep.join(_compact(v, sep) for v in value)
    return f"{value:g}" if isinstance(value, float) else str(value)
