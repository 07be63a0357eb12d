"""`model.init_from`: a fine-tuned model starts from the loaded weights; mismatches are errors
that name what differs."""

import shutil
from pathlib import Path

import pytest
import torch
from omegaconf import open_dict

from tests.conftest import TINY
from tvae.config import instantiate
from tvae.eval import resolve_model
from tvae.predictor import load_predictor
from tvae.train import run_training


def _batch(n_steps: int, given: int = 20) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(0)
    t = torch.arange(n_steps) / 180.0
    values = torch.stack([torch.stack([-1.4 * t, 4.5 * t, 0.3 + 2.3 * t - 4.9 * t**2], -1)
                          + 0.01 * torch.randn(n_steps, 3, generator=gen) for _ in range(4)])
    return values, torch.arange(n_steps).expand(4, -1) < given


def _model(make_cfg, *overrides):
    """The model as training gets it: built, then set up for fitting (init_from loads then)."""
    cfg = make_cfg(*TINY, *overrides)
    dm = instantiate(cfg, "data")
    dm.setup("fit")
    model = instantiate(cfg, "model", data=dm.spec.as_dict())
    model.setup("fit")
    return model


def _same_samples(a, b, n_steps):
    values, mask = _batch(n_steps)
    draws = [f.sample(values, mask, 8, torch.Generator().manual_seed(1)) for f in (a, b)]
    return torch.equal(*draws)


def test_a_fine_tuned_model_starts_from_the_loaded_weights(tiny_run, make_cfg):
    source = load_predictor(tiny_run["ckpt"]).forecaster
    # other simulated flights, same kind of data: the checkpoint's scaling is kept
    model = _model(make_cfg, f"model.init_from={tiny_run['ckpt']}", "data.seed=5")
    assert _same_samples(model.forecaster, source, source.config.n_steps)
    assert model.forecaster.config == source.config  # scaling included
    fresh = _model(make_cfg, "data.seed=5")
    assert not _same_samples(fresh.forecaster, source, source.config.n_steps)


def test_refit_scaling_takes_the_new_datas_statistics(tiny_run, make_cfg):
    source = load_predictor(tiny_run["ckpt"]).forecaster
    model = _model(make_cfg, f"model.init_from={tiny_run['ckpt']}", "model.refit_scaling=true",
                   "data.simulator.pos_mean=[0,0,5]")
    new = model.forecaster
    assert new.config.loc[2] == pytest.approx(new.scaler.loc[2].item())
    assert abs(new.config.loc[2] - source.config.loc[2]) > 3
    for name, weight in source.state_dict().items():
        if not name.startswith("scaler."):
            assert torch.equal(new.state_dict()[name], weight), name


def test_a_calibrated_anchored_checkpoint_fine_tunes_with_the_configured_settings(
        tiny_run, make_cfg, tmp_path):
    """The temperature and physics anchor fitted after training are not carried over."""
    ckpt = torch.load(tiny_run["ckpt"], weights_only=True)
    ckpt["hyper_parameters"]["config"].update(  # as training with calibration and anchor writes
        latent_temperature=0.5, anchor_given=[10, 50], anchor_weight=[0.3, 0.8],
        anchor_drag=0.1, anchor_table_z=0.79)
    torch.save(ckpt, tmp_path / "calibrated.ckpt")
    model = _model(make_cfg, f"model.init_from={tmp_path / 'calibrated.ckpt'}")
    assert model.forecaster.config.latent_temperature == 1.0
    assert model.forecaster.config.anchor_given == () and model.forecaster.anchor is None
    source = load_predictor(tiny_run["ckpt"]).forecaster
    assert _same_samples(model.forecaster, source, source.config.n_steps)


def test_an_mlflow_run_id_resolves_to_its_best_checkpoint(tiny_run, make_cfg):
    uri = f"sqlite:///{tiny_run['root']}/mlruns/mlflow.db"
    _, run_id = resolve_model(str(tiny_run["ckpt"]), uri)
    model = _model(make_cfg, f"model.init_from={run_id}", f"model.tracking_uri={uri}")
    source = load_predictor(tiny_run["ckpt"]).forecaster
    assert _same_samples(model.forecaster, source, source.config.n_steps)


def test_mismatches_name_every_differing_field(tiny_run, make_cfg):
    ckpt = tiny_run["ckpt"]
    with pytest.raises(ValueError) as err:
        _model(make_cfg, f"model.init_from={ckpt}", "model.config.latent_dim=4",
               "data.rate_hz=100")
    msg = str(err.value)
    assert "latent_dim: 8 (checkpoint) vs 4" in msg
    assert "n_steps: 216 (checkpoint) vs 120" in msg and "dt:" in msg
    assert "encoder_hidden" not in msg  # only what differs
    with pytest.raises(ValueError, match=r"kind: tvae \(checkpoint\) vs lstm"):
        _model(make_cfg, "model=lstm", f"model.init_from={ckpt}")
    with pytest.raises(ValueError, match=r"scaling of axis 2: mean [34]\.\d+ .*refit_scaling=true"):
        _model(make_cfg, f"model.init_from={ckpt}", "data.simulator.pos_mean=[0,0,5]")
    with pytest.raises(ValueError, match="neither a checkpoint file nor an MLflow run id"):
        _model(make_cfg, "model.init_from=no-such-run")  # building needs no file; fitting does
    with pytest.raises(ValueError, match="no weights to start from"):
        _model(make_cfg, "model=physics", f"+model.init_from={ckpt}")


def test_fine_tuning_trains_on_from_the_checkpoint(tiny_run, make_cfg, tmp_path):
    pre = tmp_path / "pre.ckpt"
    shutil.copy(tiny_run["ckpt"], pre)
    cfg = make_cfg(*TINY, f"model.init_from={pre}", "logger=none", "test=false",
                   "data.seed=3", "trainer.max_epochs=1")
    result = run_training(cfg)
    tuned = load_predictor(result.best_checkpoint).forecaster
    source = load_predictor(tiny_run["ckpt"]).forecaster
    assert tuned.config == source.config  # same network and scaling, new weights
    assert not _same_samples(tuned, source, source.config.n_steps)
    # resuming it: its standardisation is the pre-trained model's, not this data's, and that
    # is no reason to refuse (it was); its checkpoint holds every weight, so the pre-trained
    # file is not needed any more (resuming had failed once it was gone)
    pre.unlink()
    last = Path(result.best_checkpoint).with_name("last.ckpt")
    with open_dict(cfg):
        cfg.trainer.max_epochs, cfg.ckpt_path = 2, str(last)
    resumed = run_training(cfg)
    assert torch.load(Path(resumed.best_checkpoint).with_name("last.ckpt"),
                      weights_only=True)["epoch"] == 1
    assert load_predictor(resumed.best_checkpoint).forecaster.config == source.config
