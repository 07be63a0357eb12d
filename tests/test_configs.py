"""Every option of every config group composes, and what it configures can be built."""

from pathlib import Path

import hydra
import pytest
import torch
from omegaconf import OmegaConf

from tvae.config import CONFIG_DIR
from tvae.forecaster import DataSpec
from tvae.models import ForecastModule

GROUPS = ("data", "model", "trainer", "callbacks", "logger", "debug", "experiment",
          "hparams_search")
SPEC = DataSpec(n_steps=216, dim=3, dt=1 / 180, loc=(0.0, 0.0, 0.3), scale=(0.5, 1.0, 0.2))


def _options(group: str) -> list[str]:
    return sorted(p.stem for p in (Path(CONFIG_DIR) / group).glob("*.yaml"))


@pytest.mark.parametrize("override", [f"{g}={o}" for g in GROUPS for o in _options(g)])
def test_each_option_composes_and_builds(make_cfg, override):
    cfg = make_cfg(override)
    own = OmegaConf.masked_copy(cfg, [k for k in cfg if k != "hydra"])
    resolved = OmegaConf.to_container(own, resolve=True)  # every interpolation resolves
    assert resolved["n_given"] >= 1
    datamodule = hydra.utils.instantiate(cfg.data)
    assert datamodule.name in ("sim", "real")
    model = hydra.utils.instantiate(cfg.model, data=SPEC.as_dict())
    assert isinstance(model, ForecastModule) and model.forecaster.config.n_steps == 216
    for callback in (cfg.get("callbacks") or {}).values():
        hydra.utils.instantiate(callback)
    if cfg.trainer.accelerator != "gpu" or torch.cuda.is_available():
        hydra.utils.instantiate(cfg.trainer, logger=False)


def test_every_group_has_options():
    assert all(_options(g) for g in GROUPS), {g: _options(g) for g in GROUPS}


@pytest.mark.parametrize("override, where", [
    ([], "{root}/mlruns/artifacts"),  # beside the default sqlite store, as before
    (["paths.mlflow_uri=sqlite:///{tmp}/other/runs.db"], "{tmp}/other/artifacts"),
    (["logger.mlflow.tracking_uri=sqlite:///{tmp}/x%23y/runs.db"], "{tmp}/x#y/artifacts"),
    (["paths.mlflow_uri=http://mlflow-host:5000"], None),  # the server's artifact store
    (["logger.mlflow.tracking_uri=https://mlflow-host"], None),
    (["paths.mlflow_uri={tmp}/filestore"], None),  # a folder store keeps them inside
    (["paths.mlflow_uri=postgresql://u@db/mlflow"], "{root}/mlruns/artifacts"),
])
def test_new_experiments_keep_their_files_with_the_store(make_cfg, tmp_path, override, where):
    """A local folder had been given to every store: with a tracking server each machine's
    checkpoints stayed on that machine, out of the others' (and the server's) reach."""
    from tvae.config import artifact_location

    cfg = make_cfg(*(o.format(tmp=tmp_path) for o in override))
    expected = where and where.format(root=tmp_path, tmp=tmp_path)
    assert cfg.logger.mlflow.artifact_location == expected
    assert artifact_location(cfg.logger.mlflow.tracking_uri, str(tmp_path)) == expected
