"""Which recorded flights a model has seen, from the split its training run saved (split.json),
checked against the flights an evaluation scores or a post-hoc fit uses: a test score computed
on flights the model trained on, or a temperature fitted on its test flights, is silently
optimistic. Data without flight ids (simulated flights) saves no split and is not checked.
"""

from __future__ import annotations

import json
import logging
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from tvae.locks import missing_store

log = logging.getLogger(__name__)
SPLIT_FILE = "split.json"  # in the run folder, in its checkpoints/, and in the MLflow run
PRETRAINED = "pretrained"  # a fine-tuning run's split: that of the model it started from
# a checkpoint folder that a later run set aside is named <folder><SET_ASIDE_SUFFIX><n>
SET_ASIDE_SUFFIX = ".previous-"
SET_ASIDE = re.compile(re.escape(SET_ASIDE_SUFFIX) + r"\d+$")


class SeenFlightsError(ValueError):
    """Flights held out from a model are used where it saw them, or the other way round."""


class SplitChangedError(SeenFlightsError):
    """The data splits its flights otherwise than the model's run did."""


def run_split(ckpt: str | Path, run_id: str | None = None, tracking_uri: str | None = None,
              beside: bool = True) -> tuple[dict[str, Any], str] | None:
    """The split of the run that wrote `ckpt` and where it was found: split.json beside it,
    else in the run folder (<run>/checkpoints/<ckpt>; neither looked for without `beside`),
    else MLflow run `run_id`'s artifact; None if none is at hand (a checkpoint copied on its
    own, simulated data)."""
    here = Path(ckpt).resolve().parent
    # the run folder's split.json is not that of checkpoints set aside in it (tvae.train:
    # <folder>.previous-<n>, by code that did not move the split along): the next run's
    candidates = [here / SPLIT_FILE] + ([] if SET_ASIDE.search(here.name) else
                                        [here.parent / SPLIT_FILE])
    for path in candidates if beside else ():
        if path.is_file():
            return _read(path), str(path)
    if not (run_id and tracking_uri) or missing_store(tracking_uri):
        log.info("%s: no %s of its training run found; its held-out flights are not checked",
                 ckpt, SPLIT_FILE)
        return None
    import mlflow

    try:
        local = mlflow.MlflowClient(tracking_uri).download_artifacts(run_id, SPLIT_FILE)
    except Exception as exc:  # no such artifact (simulated data), or the store is elsewhere
        log.info("%s: no %s in MLflow run %s, its held-out flights are not checked (%s)", ckpt,
                 SPLIT_FILE, run_id, str(exc).splitlines()[0] if str(exc) else type(exc).__name__)
        return None
    return _read(Path(local)), f"MLflow run {run_id}'s {SPLIT_FILE}"


def _read(path: Path) -> dict[str, Any]:
    try:
        split = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise SeenFlightsError(f"{path}: the model's split cannot be read ({exc})") from None
    if not isinstance(split, dict):
        raise SeenFlightsError(f"{path}: the model's split is not a JSON object")
    return split


def check_unseen(model_split: tuple[dict[str, Any], str] | None,
                 data_split: dict[str, Any] | None, used: Sequence[str], seen_as: Sequence[str],
                 purpose: str) -> None:
    """Raise SeenFlightsError if any flight id in `used` (of the data whose split is
    `data_split`) is among the model's `seen_as` flights ("train", "val", "test") in its
    run's split (`model_split`, from `run_split`), or among the flights a model it was
    fine-tuned from learned on (its "train" and "val"); `purpose` says what `used` is for.
    Flights of other recordings are not compared (their ids name other flights)."""
    if data_split is None or model_split is None:
        return
    split, where = model_split
    used = set(map(str, used))
    for level, roles in _levels(split, seen_as):
        if not _same_recordings(level, data_split):
            log.warning("%s was made of other recordings (%s) than these (%s): their flights "
                        "are not compared", where, level.get("source"), data_split.get("source"))
            continue
        overlap = sorted(used & {str(i) for role in roles for i in level.get(role, [])})
        if overlap:
            whose = "model's" if level is split else "pre-trained model's (model.init_from)"
            raise SeenFlightsError(
                f"{len(overlap)} of the {len(used)} flights {purpose} are the {whose} "
                f"{' or '.join(roles)} flights ({where}), e.g. {', '.join(overlap[:5])}: give "
                f"the data split the model was trained with (data.seed, data.test_fraction, "
                f"data.split_file={where if where.endswith(SPLIT_FILE) else '<its split.json>'})")


def check_same_split(model_split: tuple[dict[str, Any], str] | None,
                     data_split: dict[str, Any] | None, what: str) -> None:
    """Raise SeenFlightsError unless the data splits its flights as the model's run did (`what`
    names the step: resuming a run on another split would train on its test flights)."""
    if data_split is None or model_split is None:
        return
    split, where = model_split
    if not _same_recordings(split, data_split):
        log.warning("%s: the model's run read other recordings (%s) than these (%s)", what,
                    split.get("source"), data_split.get("source"))
        return
    changed = [role for role in ("train", "val", "test")
               if sorted(map(str, split.get(role, []))) != sorted(map(str, data_split[role]))]
    if changed:
        raise SplitChangedError(
            f"{what}: the data splits its flights otherwise than the model's run did ({where}): "
            f"its {', '.join(changed)} flights differ; give the data settings it was trained "
            f"with (data.seed, data.test_fraction, data.val_fraction, data.split_file)")


def _levels(split: dict[str, Any], seen_as: Sequence[str]):
    """The split and those of the models it was fine-tuned from, each with the roles that
    count as seen: `seen_as` for the model itself, the flights a pre-trained one learned on."""
    yield split, tuple(seen_as)
    learned = tuple(r for r in seen_as if r in ("train", "val"))
    level = split.get(PRETRAINED)
    while isinstance(level, dict):
        if learned:
            yield level, learned
        level = level.get(PRETRAINED)


def _same_recordings(a: dict[str, Any], b: dict[str, Any]) -> bool:
    """The same recordings: the same content (a copy elsewhere), or the same file (edited since,
    e.g. a stray row dropped: its ids still name the same flights)."""
    if a.get("source_sha256") and a.get("source_sha256") == b.get("source_sha256"):
        return True
    x, y = a.get("source"), b.get("source")
    same = x is not None and y is not None and Path(str(x)).resolve() == Path(str(y)).resolve()
    if same and a.get("source_sha256") and b.get("source_sha256"):
        log.warning("%s changed since the model's run read it: its flight ids are taken to "
                    "name the same flights", x)
    return same


def pretrained_split(init_from: str | None, tracking_uri: str | None) -> dict[str, Any] | None:
    """The split of the model a fine-tuning run starts from (`model.init_from`), to keep in
    the run's own split.json; None without one or where it has none (simulated data)."""
    if not init_from:
        return None
    if Path(init_from).is_file():
        from tvae.checkpoint import read_checkpoint

        found = run_split(init_from, read_checkpoint(init_from).get("mlflow_run_id"),
                          tracking_uri)
    else:  # an MLflow run id: its split.json artifact (Pretrained.load fetches the weights)
        found = run_split(f"model.init_from={init_from}", init_from, tracking_uri, beside=False)
    return found[0] if found else None
