"""Training through the real Hydra configs: wiring, MLflow record, failure, resume, learning."""

import subprocess
import sys
from pathlib import Path

import hydra
import numpy as np
import pytest
import torch
from omegaconf import open_dict

import tvae
from tests.conftest import TINY
from tests.helpers import future_errors, only_run
from tvae.predictor import predictor_from_module
from tvae.train import run_training, train


@pytest.mark.parametrize("model", ["tvae", "tvae_ci"])
def test_fast_dev_run_from_the_real_configs(make_cfg, model):
    cfg = make_cfg(f"model={model}", "debug=fast_dev_run", "data.n_train=20", "data.n_test=4")
    metrics = train(cfg)
    assert np.isfinite(metrics["val/loss"]) and "test/err_given30" in metrics


def test_a_run_records_config_curves_checkpoint_and_figure(tiny_run):
    client, run = only_run(tiny_run["root"])
    assert run.info.status == "FINISHED"
    assert run.info.run_name.startswith("tvae-sim-")
    assert run.data.params["model/config/latent_dim"] == "8"  # debug=tiny's small TVAE
    assert run.data.params["data/simulator/physics/drag"] == "0.15"
    for name in ["val/loss", "val/kl", "val/nll", "val/err_mean", "val/err_h10", "train/loss"]:
        assert len(client.get_metric_history(run.info.run_id, name)) == 2, name  # per epoch
    assert "test/err_given50" in run.data.metrics
    artifacts = {a.path for a in client.list_artifacts(run.info.run_id)}
    assert {"config.yaml", "predictions.png", "checkpoints"} <= artifacts
    ckpts = {a.path for a in client.list_artifacts(run.info.run_id, "checkpoints")}
    assert ckpts == {"checkpoints/best.ckpt", "checkpoints/last.ckpt"}
    best = Path(run.data.tags["best_checkpoint"])
    assert best == tiny_run["ckpt"].resolve() and best.is_file()
    # checkpoint hyperparameters are primitives: loads with weights_only
    hp = torch.load(best, weights_only=True)["hyper_parameters"]
    assert hp["config"]["encoder_hidden"] == [32] and isinstance(hp["config"]["loc"], list)
    assert float(run.data.tags["heartbeat"]) * 1000 >= run.info.start_time // 1000 * 1000
    history = [m.value for m in client.get_metric_history(run.info.run_id, "val/loss")]
    assert tiny_run["metrics"]["best/val/loss"] == pytest.approx(min(history), rel=1e-6)


def test_a_one_epoch_run_uploads_its_last_checkpoint_too(make_cfg, tmp_path):
    """The test on best.ckpt restores the checkpoint callback's state saved in it, which does
    not know last.ckpt yet when the best epoch is the first: it was left out of MLflow."""
    train(make_cfg(*TINY, "trainer.max_epochs=1"))
    client, run = only_run(tmp_path)
    assert {a.path for a in client.list_artifacts(run.info.run_id, "checkpoints")} == \
        {"checkpoints/best.ckpt", "checkpoints/last.ckpt"}


def test_a_fresh_run_in_a_used_folder_sets_the_earlier_checkpoints_aside(make_cfg, tmp_path):
    """Lightning wrote best-v1.ckpt beside an earlier run's best.ckpt, which stayed the old
    model under the name every later step reads."""
    cfg = make_cfg(*TINY, "trainer.max_epochs=1", "logger=none", "test=false")
    folder = Path(run_training(cfg).best_checkpoint).parent
    first = torch.load(folder / "best.ckpt", weights_only=True)["state_dict"]
    with open_dict(cfg):
        cfg.seed = 1
    second = run_training(cfg)
    assert Path(second.best_checkpoint) == folder / "best.ckpt"
    assert sorted(p.name for p in folder.iterdir()) == ["best.ckpt", "last.ckpt"]
    aside = folder.with_name("checkpoints.previous-1")
    kept = torch.load(aside / "best.ckpt", weights_only=True)["state_dict"]
    assert all(torch.equal(kept[k], first[k]) for k in first)
    assert not all(torch.equal(torch.load(folder / "best.ckpt", weights_only=True)
                               ["state_dict"][k], first[k]) for k in first)


def test_without_the_checkpoint_callback_no_checkpoint_is_written(make_cfg, tmp_path):
    """callbacks=none is checkpointing off: Lightning wrote its own default one anyway, into
    the MLflow store's folder, where no run recorded it."""
    train(make_cfg(*TINY, "callbacks=none", "trainer.max_epochs=1", "test=false"))
    assert not list(tmp_path.rglob("*.ckpt"))


def test_a_crashed_run_is_failed_and_keeps_its_checkpoints(make_cfg, tmp_path):
    cfg = make_cfg(*TINY, "trainer.max_epochs=4", "+callbacks.boom.epoch=1",
                   "+callbacks.boom._target_=tests.helpers.FailAtEpoch")
    with pytest.raises(RuntimeError, match="deliberate failure"):
        train(cfg)
    client, run = only_run(tmp_path)
    assert run.info.status == "FAILED"
    assert run.data.tags["error"] == "RuntimeError: deliberate failure at epoch 1"
    assert len(client.get_metric_history(run.info.run_id, "val/loss")) >= 1
    assert (tmp_path / "run" / "checkpoints" / "best.ckpt").is_file()
    assert {a.path for a in client.list_artifacts(run.info.run_id, "checkpoints")}


def test_resume_continues_the_same_run(make_cfg, tmp_path):
    train(make_cfg(*TINY, "trainer.max_epochs=2"))
    last = tmp_path / "run" / "checkpoints" / "last.ckpt"
    assert torch.load(last, weights_only=True)["epoch"] == 1
    train(make_cfg(*TINY, "trainer.max_epochs=3", f"ckpt_path={last}"))
    client, run = only_run(tmp_path)  # still one run
    assert run.info.status == "FINISHED"
    assert len(client.get_metric_history(run.info.run_id, "val/loss")) == 3
    assert torch.load(last, weights_only=True)["epoch"] == 2
    # fewer epochs than it has: one line naming the setting (was Lightning's traceback)
    with pytest.raises(ValueError, match=r"has trained 3 epochs, more than "
                                         r"trainer.max_epochs=2: resume with "
                                         r"trainer.max_epochs >= 3"):
        train(make_cfg(*TINY, "trainer.max_epochs=2", f"ckpt_path={last}"))


def test_resume_from_a_missing_checkpoint_is_a_clear_error(make_cfg, tmp_path):
    with pytest.raises(FileNotFoundError, match="ckpt_path"):
        train(make_cfg(*TINY, f"ckpt_path={tmp_path}/nope.ckpt"))


def test_training_lowers_the_prediction_error(make_cfg, tmp_path):
    """A small problem the model must actually learn: error given 30 observations drops."""
    cfg = make_cfg(*TINY, "logger=none", "test=false", "data.n_train=400", "data.n_test=40",
                   "data.horizon=0.5", "data.simulator.duration=0.5", "data.windows_per_epoch=2048",
                   "data.batch_size=64", "model.config.latent_dim=16",
                   "model.config.encoder_hidden=[128]", "model.config.decoder_hidden=[128]",
                   "model.config.decoder_out_hidden=[256]", "model.optimizer.lr=3e-3",
                   "trainer.max_epochs=30")
    dm = hydra.utils.instantiate(cfg.data)
    dm.setup()
    untrained = hydra.utils.instantiate(cfg.model, data=dm.spec.as_dict())
    before = future_errors(predictor_from_module(untrained), dm.test_flights).mean()
    train(cfg)
    after = future_errors(tvae.load_predictor(tmp_path / "run/checkpoints/best.ckpt"),
                          dm.test_flights).mean()
    assert after < 0.3 * before, (before, after)
    assert after < 0.25, after  # metres, 30 observations given, 60 steps ahead at most


def test_validation_gives_each_window_its_own_draws_the_same_every_epoch(make_cfg):
    """One seed for a validation batch had given all its windows the same draws: their
    Monte-Carlo errors moved together in val/err_mean, the best checkpoint's and a sweep's
    score."""
    cfg = make_cfg(*TINY)
    dm = hydra.utils.instantiate(cfg.data)
    dm.setup()
    model = hydra.utils.instantiate(cfg.model, data=dm.spec.as_dict())
    x = dm.test_flights[0].positions
    steps = model.forecaster.config.n_steps
    values = torch.zeros(2, steps, 3)
    values[:, :20] = torch.as_tensor(x[:20], dtype=torch.float32)
    mask = torch.zeros(2, steps, dtype=torch.bool)
    mask[:, :20] = True
    batch = {"values": values, "mask": mask, "window": torch.arange(2)}  # one window twice
    err, _ = model.prediction_errors(batch, 10, "validation", seed=3)
    assert not torch.allclose(err[0, 10:20], err[1, 10:20])
    again, _ = model.prediction_errors(batch, 10, "validation", seed=3)
    torch.testing.assert_close(again, err)  # the same draws next epoch


def test_cli_entry_point_runs_and_returns_the_metric(tmp_path):
    out = subprocess.run(
        [sys.executable, "-m", "tvae.train", *TINY, "logger=none", "test=false",
         f"paths.root_dir={tmp_path}", "trainer.max_epochs=1"],
        capture_output=True, text=True, cwd=tmp_path,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert "val/loss = " in out.stderr + out.stdout
    assert list((tmp_path / "outputs" / "train").glob("*/checkpoints/best.ckpt"))


@pytest.mark.parametrize("command, message", [
    (["tvae.train", "model.config.latent_dim=0"],
     "model: latent_dim must be a positive integer, got 0"),
    (["tvae.train", "data=real", "data.path=/no/such.csv"], "no data file at /no/such.csv"),
    (["tvae.eval", "ckpt=no_such.ckpt"], "'no_such.ckpt' is neither a checkpoint file nor"),
])
def test_a_bad_setting_is_its_message_not_a_traceback(tmp_path, command, message):
    """The message had come after up to 57 lines of traceback, mostly Hydra's instantiate."""
    out = subprocess.run([sys.executable, "-m", *command, "logger=none" if "train" in
                          command[0] else "log_to_mlflow=false", f"paths.root_dir={tmp_path}"],
                         capture_output=True, text=True, cwd=tmp_path)
    assert out.returncode == 1
    assert message in out.stderr, out.stderr[-3000:]
    assert "Traceback" not in out.stderr and 'File "' not in out.stderr  # no frame at all


def test_input_errors_are_compact_but_keep_their_kind_and_named_subclasses():
    from hydra.errors import CompactHydraException

    from tvae.config import input_errors
    from tvae.heldout import SeenFlightsError

    for error in (ValueError("v"), TypeError("t"), FileNotFoundError("f")):
        with pytest.raises(type(error), match=str(error)) as caught, input_errors():
            raise error
        assert isinstance(caught.value, CompactHydraException)
    with pytest.raises(SeenFlightsError) as caught, input_errors():  # caught by name elsewhere
        raise SeenFlightsError("seen")
    assert type(caught.value) is SeenFlightsError


def test_bad_config_values_fail_early_with_the_name(make_cfg):
    with pytest.raises(ValueError, match="encoder_hidden"):
        train(make_cfg(*TINY, "model.config.encoder_hidden=[0]"))
    with pytest.raises(TypeError, match="latent_dim must be int"):
        train(make_cfg(*TINY, "model.config.latent_dim=1.5"))
    with pytest.raises(ValueError, match=r"no field\(s\) \['latent_size'\]"):
        train(make_cfg(*TINY, "+model.config.latent_size=8"))
    with pytest.raises(ValueError, match="missing_rate"):
        train(make_cfg(*TINY, "data.missing_rate=1.5"))
    for bad in ("0", "-2", "abc", "2.5"):  # 0 would test an untrained model and pass
        with pytest.raises(ValueError, match=r"trainer.max_epochs must be an integer >= 1, or "
                                             r"-1 for no limit"):
            train(make_cfg(*TINY, f"trainer.max_epochs={bad}"))
    with pytest.raises(ValueError, match="seed must be an integer .*, got 'abc'"):
        train(make_cfg(*TINY, "seed=abc"))
    for bad in ("seed=-1", "seed=4294967296"):  # (Lightning's error named no setting)
        with pytest.raises(ValueError, match=r"seed must be an integer in \[0, 2\*\*32\)"):
            train(make_cfg(*TINY, bad))
    with pytest.raises(ValueError, match="data.seed must be >= 0, got -1"):
        train(make_cfg(*TINY, "data.seed=-1"))
    for bad in ("5", "-1", "'5 minutes'", "{minute:1}", "{minutes:-1}", "{minutes:inf}",
                "{minutes:nan}", "{days:1e10}"):  # (a number had; too large: OverflowError)
        with pytest.raises(ValueError, match=r'trainer.max_time must be "DD:HH:MM:SS"'):  # failed
            train(make_cfg(*TINY, f"trainer.max_time={bad}"))  # in Lightning: no total_seconds)


def test_max_time_as_a_mapping_of_time_units_is_lightnings_own(make_cfg):
    """Hydra had handed the mapping on as its config node, which Lightning refused."""
    metrics = train(make_cfg(*TINY, "trainer.max_time={minutes:10}", "logger=none",
                             "test=false"))
    assert metrics


@pytest.mark.parametrize("override, error, match", [
    ("n_samples=0", ValueError, "n_samples must be >= 2, got 0"),
    # (found by validation after the first training epoch)
    ("n_given=300", ValueError, r"val_given = 300 \(n_given\) must be smaller than the "
                                r"model's horizon of \d+ grid steps"),
    ("plot_flights=abc", TypeError, "plot_flights must be an integer"),
    ("plot_flights=-1", ValueError, "plot_flights must be >= 0"),
    ("trainer.check_val_every_n_epoch=3", ValueError, "check_val_every_n_epoch must be 1"),
    ("calibration.repeats=0", ValueError, "calibration.repeats must be >= 1"),
    ("anchor.given=[0]", ValueError, "every entry of anchor.given must be >= 1"),
    ("calibration.n_samples=1", ValueError, "calibration.n_samples must be >= 2"),
    ("model.optimizer.lr=abc", ValueError, "model.optimizer.lr must be a number > 0"),
    ("model.optimizer.weight_decay=-1", ValueError, "weight_decay must be a number >= 0"),
])
def test_settings_used_after_training_are_checked_before_it(make_cfg, tmp_path, override,
                                                            error, match):
    """Each of these trained the whole run first, then failed (or only warned) at its end."""
    steps = ["anchor.enabled=true", "calibration.enabled=true"]
    with pytest.raises(error, match=match):
        train(make_cfg(*TINY, *steps, override))
    assert not (tmp_path / "run" / "checkpoints").exists()  # nothing trained


def test_validation_that_cannot_score_the_future_is_an_error(make_cfg):
    """Flights shorter than the horizon (0.5 s of 1.2 s) that end before n_given."""
    with pytest.raises(ValueError, match="no validation flight has an observation after its "
                                         "first val_given = 100 steps"):
        train(make_cfg(*TINY, "n_given=100", "data.simulator.duration=0.5", "logger=none",
                       "test=false"))
