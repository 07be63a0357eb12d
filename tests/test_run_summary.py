"""Headline metrics and short params: what the MLflow UI compares runs by."""

from __future__ import annotations

import mlflow
import pytest
import torch

from tests.conftest import TINY
from tvae.config import instantiate
from tvae.eval import evaluate
from tvae.run_summary import SUMMARY_PARAMS, summary_params


def _run(root):
    client = mlflow.MlflowClient(f"sqlite:///{root}/mlruns/mlflow.db")
    (run,) = client.search_runs([client.get_experiment_by_name("train").experiment_id])
    return client, run


def test_a_tiny_run_has_the_headline_metrics_of_its_training(tiny_run):
    client, run = _run(tiny_run["root"])
    metrics, returned = run.data.metrics, tiny_run["metrics"]
    for name in ("val/loss", "val/err_mean"):
        history = [m.value for m in client.get_metric_history(run.info.run_id, name)]
        assert len(history) == 2  # two epochs
        assert metrics[f"best/{name}"] == min(history) == returned[f"best/{name}"]
    # the best epoch's val/loss is the one the best checkpoint was chosen by
    state = torch.load(tiny_run["ckpt"], weights_only=True)["callbacks"]
    (ckpt_state,) = [v for k, v in state.items() if k.startswith("ModelCheckpoint")]
    assert metrics["best/val/loss"] == pytest.approx(float(ckpt_state["best_model_score"]))
    for n in (10, 30, 50, 100):
        assert metrics[f"test/err_given{n}"] == pytest.approx(returned[f"test/err_given{n}"])


def test_the_best_of_a_resumed_run_takes_each_epochs_last_value(tmp_path):
    """A run killed after logging epoch 1 but before checkpointing it trains epoch 1 again on
    resume: both values are in its history, and the first try's weights are gone, so its
    value must not be the run's best (a sweep's objective is that best)."""
    from types import SimpleNamespace

    from tvae.run_summary import log_headline_metrics

    client = mlflow.MlflowClient(f"sqlite:///{tmp_path}/mlflow.db")
    run_id = client.create_run(client.create_experiment("e")).info.run_id
    for step, value, ms in ((0, 5.0, 1000), (1, 1.0, 2000), (1, 3.0, 3000), (2, 4.0, 4000)):
        client.log_metric(run_id, "val/loss", value, timestamp=ms, step=step)
    record = SimpleNamespace(logger=SimpleNamespace(experiment=client), run_id=run_id)
    assert log_headline_metrics(record) == {"best/val/loss": 3.0}
    assert client.get_run(run_id).data.metrics["best/val/loss"] == 3.0
    # killed between writing the first try's best.ckpt and its last.ckpt: that checkpoint, of
    # score 1.0, is the run's best (its weights exist), whatever the re-run epoch scored
    assert log_headline_metrics(record, {"best/val/loss": 1.0, "best/other": 7.0}) == {
        "best/val/loss": 1.0}
    assert client.get_run(run_id).data.metrics["best/val/loss"] == 1.0


@pytest.mark.parametrize("values", [(float("nan"), 3.0, 2.0), (3.0, float("nan"), 2.0)])
def test_an_epoch_that_scored_nan_is_never_the_best(tmp_path, values):
    """Python's min() over values with a NaN had depended on their order (NaN first: NaN)."""
    from types import SimpleNamespace

    from tvae.run_summary import log_headline_metrics

    client = mlflow.MlflowClient(f"sqlite:///{tmp_path}/mlflow.db")
    run_id = client.create_run(client.create_experiment("e")).info.run_id
    for step, value in enumerate(values):
        client.log_metric(run_id, "val/loss", value, timestamp=1000 * (step + 1), step=step)
    record = SimpleNamespace(logger=SimpleNamespace(experiment=client), run_id=run_id)
    assert log_headline_metrics(record) == {"best/val/loss": 2.0}


def test_a_tiny_run_has_the_short_params(tiny_run):
    _, run = _run(tiny_run["root"])
    short = {k: v for k, v in run.data.params.items() if k in SUMMARY_PARAMS}
    assert short == {  # debug=tiny's networks, 40 flights of which 10 % validate, no augmentation
        "model_kind": "tvae", "latent_dim": "8", "encoder_hidden": "32",
        "decoder_hidden": "32", "decoder_out_hidden": "64", "data": "sim",
        "n_train_flights": "36", "missing_rate": "0", "outlier_rate": "0", "rotation_deg": "0",
        "translation": "0",
    }


def test_evaluation_adds_its_headline_numbers_to_the_run(tiny_run, make_cfg, tmp_path):
    uri = f"sqlite:///{tiny_run['root']}/mlruns/mlflow.db"
    cfg = make_cfg(f"ckpt={tiny_run['ckpt']}", "data.n_train=20", "data.n_test=6",
                   "given=[10,30]", "latency_calls=5", f"tracking_uri={uri}", config_name="eval")
    result = evaluate(cfg)
    _, run = _run(tiny_run["root"])
    metrics = run.data.metrics
    assert metrics["eval/error_mean"] == pytest.approx(result["error_mean"])
    assert metrics["eval/error_given30"] == pytest.approx(result["vs_given"]["error"][1])
    assert metrics["eval/loglik_mean"] == pytest.approx(result["loglik_mean"])
    assert metrics["eval/coverage_axis_1sigma"] == pytest.approx(result["coverage"]["axis_1sigma"])
    assert metrics["eval/latency_median_ms"] == pytest.approx(result["latency_ms"]["median"])


def _params(make_cfg, *overrides: str) -> dict[str, str]:
    cfg = make_cfg("debug=tiny", *overrides)
    datamodule = instantiate(cfg, "data")
    datamodule.setup("fit")
    return summary_params(instantiate(cfg, "model", data=datamodule.spec.as_dict()), datamodule)


_DATA_PARAMS = {"data", "n_train_flights", "missing_rate", "outlier_rate", "rotation_deg",
                "translation"}


@pytest.mark.parametrize(("overrides", "expected"), [
    (["model=tvae_ci", "model.config.encoder_hidden=[512,128]"],
     {"model_kind": "tvae_ci", "latent_dim": "8", "encoder_hidden": "512-128",
      "decoder_hidden": "32", "decoder_out_hidden": "64"}),
    (["model=lstm", "model.config.num_layers=2"],
     {"model_kind": "lstm", "lstm_hidden": "16", "lstm_layers": "2", "lstm_differences": "True"}),
    (["model=physics"], {"model_kind": "physics"}),
])
def test_each_kind_gets_its_own_sizes(make_cfg, overrides, expected):
    params = _params(make_cfg, *TINY[1:], *overrides)
    assert {k: v for k, v in params.items() if k not in _DATA_PARAMS} == expected
    assert params.keys() >= _DATA_PARAMS  # every run has these


def test_real_data_and_augmentation_read_compactly(make_cfg):
    params = _params(make_cfg, "data=real", "data.rotation_deg=45", "data.translation=[0.6,0.8,0]",
                     "data.missing_rate=0.25")
    assert params["data"] == "real:trajectories.csv"
    assert (params["rotation_deg"], params["translation"]) == ("45", "0.6,0.8,0")
    assert (params["missing_rate"], params["outlier_rate"]) == ("0.25", "0")
    assert int(params["n_train_flights"]) > 100  # the 158 MPI flights less test and validation
