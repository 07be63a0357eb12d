"""`python -m tvae.runs`: MLflow runs whose process died without a word.

A run whose process is killed outright (SIGKILL, the OOM killer, a power cut) cannot set its
own status: it stays RUNNING forever. Training refreshes the run's `heartbeat` tag (unix time)
every `HEARTBEAT_S` seconds (`tvae.tracking.Heartbeat`), so a RUNNING run whose heartbeat is
much older than that is dead:

    python -m tvae.runs stale                        # list them, in every experiment
    python -m tvae.runs stale --mark                 # and mark them KILLED
    python -m tvae.runs stale --older-than 3600 --tracking-uri http://mlflow-host:5000

A KILLED run resumes like any other (`tvae-train ckpt_path=<its checkpoints>/last.ckpt`): it
turns RUNNING again, and its end sets the true status.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from mlflow import MlflowClient
from mlflow.exceptions import MlflowException

from tvae.config import configured
from tvae.locks import missing_store

log = logging.getLogger(__name__)
HEARTBEAT_TAG = "heartbeat"  # unix time (s) at which the run's process was last alive
HEARTBEAT_S = 30.0  # how often training refreshes it
STALE_AFTER_S = 20 * HEARTBEAT_S  # twenty missed heartbeats: no live run is that quiet


@dataclass(frozen=True)
class StaleRun:
    run_id: str
    experiment: str
    name: str
    last_seen: float  # unix time of its last heartbeat (of its start if it sent none, or no number)


def run_exists(tracking_uri: str, run_id: str) -> bool:
    """Whether the store holds the run, and not in its trash (deleted)."""
    try:
        run = MlflowClient(tracking_uri).get_run(run_id)
    except MlflowException as exc:
        if exc.error_code == "RESOURCE_DOES_NOT_EXIST":
            return False
        raise
    return run.info.lifecycle_stage != "deleted"


def find_stale(client: MlflowClient, older_than_s: float = STALE_AFTER_S,
               now: float | None = None) -> list[StaleRun]:
    """RUNNING runs, in every experiment, not heard from for `older_than_s` seconds or more."""
    now = time.time() if now is None else now
    experiments = {e.experiment_id: e.name for e in client.search_experiments()}
    if not experiments:
        return []
    stale = []
    for run in _all_pages(client, list(experiments)):
        last_seen = _last_seen(run)
        if now - last_seen >= older_than_s:
            stale.append(StaleRun(run.info.run_id, experiments[run.info.experiment_id],
                                  run.info.run_name, last_seen))
    return stale


def _last_seen(run: Any) -> float:
    """Unix time of a run's last heartbeat; its start where it sent none, or where the tag is
    no number (edited by hand: one such run had failed the whole listing)."""
    beat = run.data.tags.get(HEARTBEAT_TAG)
    try:
        seen = float(beat) if beat is not None else math.nan
    except ValueError:
        seen = math.nan
    if math.isfinite(seen):
        return seen
    if beat is not None:
        log.warning("run %s: its %s tag %r is not a unix time; taking its start time",
                    run.info.run_id, HEARTBEAT_TAG, beat)
    return run.info.start_time / 1000


def _all_pages(client: MlflowClient, experiment_ids: list[str]) -> list:
    runs, token = [], None
    while True:
        page = client.search_runs(experiment_ids, "attributes.status = 'RUNNING'",
                                  page_token=token)
        runs += page
        token = page.token
        if not token:
            return runs


def mark_killed(client: MlflowClient, runs: Sequence[StaleRun]) -> None:
    """KILLED, ending when it was last heard from."""
    for run in runs:
        client.set_terminated(run.run_id, "KILLED", end_time=int(run.last_seen * 1000))


def default_tracking_uri() -> str:
    """The store `tvae-train` logs to unless told otherwise (conf/paths/default.yaml)."""
    return configured("paths.mlflow_uri")


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tvae.runs", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    commands = parser.add_subparsers(dest="command", required=True)
    stale = commands.add_parser("stale", help="RUNNING runs whose heartbeat stopped")
    stale.add_argument("--older-than", type=float, default=STALE_AFTER_S, metavar="S",
                       help=f"seconds since the last heartbeat (default {STALE_AFTER_S:.0f})")
    stale.add_argument("--mark", action="store_true", help="mark them KILLED")
    stale.add_argument("--tracking-uri", default=None,
                       help="MLflow store (default: tvae-train's, under the project root)")
    args = parser.parse_args(argv)
    if not math.isfinite(args.older_than) or args.older_than < 0:
        parser.error(f"--older-than must be a finite number of seconds >= 0, got "
                     f"{args.older_than}")
    if args.older_than < 2 * HEARTBEAT_S:
        print(f"note: live runs refresh their heartbeat every {HEARTBEAT_S:.0f} s: with "
              f"--older-than {args.older_than:g} a live run may be listed"
              + (" and marked KILLED" if args.mark else ""), file=sys.stderr)

    uri = args.tracking_uri or default_tracking_uri()
    if missing_store(uri):
        print(f"no MLflow store at {uri}: no runs")  # and none created by asking
        return 0
    import sqlalchemy.exc

    now = time.time()
    try:
        client = MlflowClient(uri)
        runs = find_stale(client, args.older_than, now)
    except (MlflowException, sqlalchemy.exc.SQLAlchemyError) as exc:
        parser.exit(2, f"{parser.prog}: error: the MLflow store {uri} cannot be read: "
                       f"{str(exc).strip().splitlines()[0]}\n")
    for run in runs:
        print(f"{run.run_id}  {run.experiment}/{run.name}  silent for {now - run.last_seen:.0f} s")
    if args.mark:
        try:
            mark_killed(client, runs)
        except (MlflowException, sqlalchemy.exc.SQLAlchemyError) as exc:
            parser.exit(2, f"{parser.prog}: error: the MLflow store {uri} took not every mark "
                           f"(those before the failure are made; run it again): "
                           f"{str(exc).strip().splitlines()[0]}\n")
    verb = "marked KILLED" if args.mark else "stale (--mark marks them KILLED)"
    print(f"{len(runs)} run(s) {verb}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
