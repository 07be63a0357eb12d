"""Where things are: the Hydra config folder, the output root, the shipped data; the resolvers;
the constants the entry points and the sweeper share (tvae-train's config name, exit status).

Entry points (`tvae-train`, `tvae-eval`, `tvae-compare`, sweeps, tests) import this module;
importing it registers the `${tvae_root:}`, `${tvae_data:}` and `${tvae_artifacts:...}` resolvers
the configs use.
It works the same from a checkout (editable install) and from an installed wheel.
"""

from __future__ import annotations

import logging
import os
import signal
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import hydra
from hydra.errors import CompactHydraException, InstantiationException
from omegaconf import DictConfig, OmegaConf

from tvae.locks import sqlite_file

_PACKAGE = Path(__file__).resolve().parent


def _find_config_dir() -> Path:
    # a wheel installs conf/ as tvae/conf; a checkout has it beside the package
    for candidate in (_PACKAGE / "conf", _PACKAGE.parent / "conf"):
        if (candidate / "train.yaml").is_file():
            return candidate
    raise FileNotFoundError(f"tvae's Hydra configs (train.yaml) are neither in {_PACKAGE} "
                            f"nor beside it: a broken installation")


CONFIG_DIR = str(_find_config_dir())
TRAIN_CONFIG = "train"  # tvae-train's primary config, conf/train.yaml
SIGTERM_EXIT = 128 + signal.SIGTERM  # tvae-train's exit status when SIGTERM stopped it
IN_CHECKOUT = Path(CONFIG_DIR).parent == _PACKAGE.parent


def repo_root() -> str:
    """Where mlruns/, outputs/, multirun/ and sweeps/ go: $TVAE_ROOT, else the checkout that
    holds this package, else (an installed package) the current folder."""
    if os.environ.get("TVAE_ROOT"):
        return os.environ["TVAE_ROOT"]
    return str(_PACKAGE.parent) if IN_CHECKOUT else os.getcwd()


def data_dir() -> str:
    """The data shipped with the package (datamodules/data), installed or in a checkout."""
    return str(_PACKAGE.parent / "datamodules" / "data")


SERVED_STORES = ("http", "https", "databricks")  # MLflow tracking servers: they place files


def artifact_location(tracking_uri: str, root_dir: str) -> str | None:
    """Where a new experiment of the MLflow store `tracking_uri` keeps its runs' files: beside
    a sqlite store's file (the default store's: mlruns/artifacts); None, the store's own
    place, for a tracking server (a local folder would leave each machine's files on that
    machine) or a folder store; else root_dir/mlruns/artifacts (MLflow's default for a
    database store is a folder relative to the working directory)."""
    scheme = tracking_uri.partition(":")[0].lower() if "://" in tracking_uri else ""
    database = sqlite_file(tracking_uri)
    if database and database != ":memory:":
        return str(Path(database).resolve().parent / "artifacts")
    if scheme in SERVED_STORES or scheme in ("", "file"):
        return None
    return str(Path(root_dir) / "mlruns" / "artifacts")


for _name, _fn in (("tvae_root", repo_root), ("tvae_data", data_dir),
                   ("tvae_artifacts", artifact_location)):
    if not OmegaConf.has_resolver(_name):
        OmegaConf.register_new_resolver(_name, _fn)


def configured(key: str, overrides: list[str] | tuple[str, ...] = ()) -> str:
    """One value of the composed train config (after Hydra `overrides`), e.g.
    "paths.mlflow_uri": command-line tools read their defaults from the one place they live."""
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        return str(OmegaConf.select(compose("train", overrides=list(overrides)), key))


def instantiate(cfg: DictConfig, key: str, **kwargs: Any) -> Any:
    """`hydra.utils.instantiate(cfg[key])`; a bad value's own ValueError or TypeError reaches
    the user as such, prefixed with the config key, instead of Hydra's wrapper around it."""
    try:
        return hydra.utils.instantiate(cfg[key], **kwargs)
    except InstantiationException as exc:
        cause = exc.__cause__
        if type(cause) in (ValueError, TypeError):
            raise type(cause)(f"{key}: {cause}") from exc
        raise


class ConfigValueError(CompactHydraException, ValueError):
    """A setting, file or checkpoint that the command cannot use: Hydra prints the message
    alone, not the traceback up to where a check found it (HYDRA_FULL_ERROR=1 shows it)."""


class ConfigTypeError(CompactHydraException, TypeError):
    """`ConfigValueError` for a value of the wrong type."""


class ConfigFileNotFoundError(CompactHydraException, FileNotFoundError):
    """`ConfigValueError` for a file that is not there."""


_COMPACT = {ValueError: ConfigValueError, TypeError: ConfigTypeError,
            FileNotFoundError: ConfigFileNotFoundError}


@contextmanager
def input_errors() -> Iterator[None]:
    """The body checks a command's input (config, data files, checkpoints): its plain
    ValueErrors, TypeErrors and FileNotFoundErrors reach the user as their one-line message
    (their subclasses, which callers catch by name, pass as they are)."""
    try:
        yield
    except (ValueError, TypeError, FileNotFoundError) as exc:
        compact = _COMPACT.get(type(exc))
        if compact is None:
            raise
        raise compact(str(exc)) from exc


class _NoTips(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith("💡 Tip")


def silence_benign_warnings() -> None:
    """Hide what the stack prints on every run though nothing is wrong: Lightning's
    advertising tip, torch's LeafSpec deprecation raised inside Lightning, the warning for an
    IterableDataset with __len__ (ours is split over ranks and workers, so its length holds),
    and Lightning's for a checkpoint folder that is not empty (tvae-train has moved an earlier
    run's checkpoints aside by then: what is left is this run's split.json, or the run being
    resumed). Everything else still shows."""
    logging.getLogger("lightning.pytorch.utilities.rank_zero").addFilter(_NoTips())
    warnings.filterwarnings("ignore", message=r".*isinstance\(treespec, LeafSpec\)")
    warnings.filterwarnings("ignore", message=r"Your `IterableDataset` has `__len__` defined")
    warnings.filterwarnings("ignore", message=r"Checkpoint directory .* exists and is not empty")
