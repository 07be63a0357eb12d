"""Which recorded flights a model has seen, from the split its training run saved (split.json),
checked against the flights an evaluation scores or a post-hoc fit uses: a test score computed
on flights the model trained on, or a temperature fitted on its test flights, is silently
optimistic. Data without flight ids (simulated flights) saves no split and is not checked.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)
SPLIT_FILE = "split.json"  # in the run folder, beside checkpoints/, and in the MLflow run


class SeenFlightsError(ValueError):
    """Flights held out from a model are used where it saw them, or the other way round."""


def run_split(ckpt: str | Path, run_id: str | None = None,
              tracking_uri: str | None = None) -> tuple[dict[str, Any], str] | None:
    """The split of the run that wrote `ckpt` and where it was found: split.json in the run
    folder (<run>/checkpoints/<ckpt>), else the MLflow run's artifact; None if neither is at
    hand (a checkpoint copied on its own, simulated data)."""
    beside = Path(ckpt).resolve().parent.parent / SPLIT_FILE
    if beside.is_file():
        return _read(beside), str(beside)
    if run_id and tracking_uri:
        import mlflow

        try:
            local = mlflow.MlflowClient(tracking_uri).download_artifacts(run_id, SPLIT_FILE)
        except Exception:  # no such artifact (simulated data), or the store is elsewhere
            return None
        return _read(Path(local)), f"MLflow run {run_id}'s {SPLIT_FILE}"
    return None


def _read(path: Path) -> dict[str, Any]:
    try:
        split = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise SeenFlightsError(f"{path}: the model's split cannot be read ({exc})") from None
    if not isinstance(split, dict):
        raise SeenFlightsError(f"{path}: the model's split is not a JSON object")
    return split


def check_unseen(ckpt: str | Path, data_split: dict[str, Any] | None, used: Sequence[str],
                 seen_as: Sequence[str], purpose: str, run_id: str | None = None,
                 tracking_uri: str | None = None) -> None:
    """Raise SeenFlightsError if any flight id in `used` (of the data whose split is
    `data_split`) is among the model's `seen_as` flights ("train", "val", "test") in its run's
    split; `purpose` says what `used` is for. Flights of another recording file are not
    compared (their ids name other flights)."""
    if data_split is None:
        return
    found = run_split(ckpt, run_id, tracking_uri)
    if found is None:
        log.info("%s: no %s of its training run found; its held-out flights are not checked",
                 ckpt, SPLIT_FILE)
        return
    split, where = found
    if not _same_file(split.get("source"), data_split.get("source")):
        return
    seen = {str(i) for role in seen_as for i in split.get(role, [])}
    overlap = sorted(set(map(str, used)) & seen)
    if overlap:
        raise SeenFlightsError(
            f"{len(overlap)} of the {len(used)} flights {purpose} are the model's "
            f"{' or '.join(seen_as)} flights ({where}), e.g. {', '.join(overlap[:5])}: give "
            f"the data split the model was trained with (data.seed, data.test_fraction, "
            f"data.split_file={where if where.endswith(SPLIT_FILE) else '<its split.json>'})")


def _same_file(a: Any, b: Any) -> bool:
    return a is not None and b is not None and Path(str(a)).resolve() == Path(str(b)).resolve()
