"""`python -m tvae.ui` (`make ui`): the MLflow UI on the project's store, opened at the runs.

    python -m tvae.ui                        # the store of conf/paths (paths.mlflow_uri)
    python -m tvae.ui --port 5001 paths.root_dir=/elsewhere
    python -m tvae.ui --store sqlite:////tmp/other/mlflow.db

Starts the lean server (one worker, no job runner: plain `mlflow ui` starts 16 processes,
~3.4 GB), waits until it answers, then prints each experiment's runs page and chart comparison.
Those links matter because MLflow 3 opens an experiment on its GenAI (tracing) onboarding, not
on the training runs. Ctrl-C or SIGTERM stops the server with all its processes.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from types import FrameType, TracebackType
from typing import Any
from urllib.parse import urlencode

from hydra.errors import HydraException

from tvae.config import configured
from tvae.locks import missing_store
from tvae.run_summary import BEST_OF


def configured_store(overrides: Sequence[str] = ()) -> str:
    """The tracking URI training and evaluation log to: `paths.mlflow_uri` of the train config,
    after Hydra `overrides` (e.g. "paths.root_dir=/elsewhere")."""
    return configured("paths.mlflow_uri", tuple(overrides))


# MLflow 3's UI is in its GenAI mode unless the URL (or a click on "Model training") says not
_TRAINING_MODE = {"workflowType": "machine_learning"}


def runs_url(base_url: str, experiment_id: str) -> str:
    """The experiment's runs table in the UI's model-training mode, best `val/loss` first."""
    query = {**_TRAINING_MODE, "orderByKey": f"metrics.`best/{BEST_OF[0]}`",
             "orderByAsc": "true"}
    return f"{base_url}/#/experiments/{experiment_id}/runs?{urlencode(query)}"


def chart_url(base_url: str, experiment_id: str) -> str:
    """The runs compared as charts: a bar chart per run-level number, a line chart per curve."""
    query = {**_TRAINING_MODE, "compareRunsMode": "CHART"}
    return f"{base_url}/#/experiments/{experiment_id}/runs?{urlencode(query)}"


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port nothing listens on now (for tests and throwaway servers)."""
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


@dataclass(frozen=True)
class Experiment:
    """An experiment as the server lists it; only those with runs get URLs."""

    id: str
    name: str
    has_runs: bool


class LeanServer:
    """`mlflow server` on `store`, one worker and no job runner, as a context manager.

    The server runs in its own process group, so that a terminal's Ctrl-C reaches only this
    process, which then stops the whole group (every process the server started) and waits.
    """

    def __init__(self, store: str, host: str = "127.0.0.1", port: int = 5000) -> None:
        self.store, self.host, self.port = store, host, port
        self.url = f"http://{f'[{host}]' if ':' in host else host}:{port}"  # (IPv6 bracketed)
        self.process: subprocess.Popen | None = None

    def start(self, timeout: float = 60.0) -> LeanServer:
        """Start the server and return once it answers; an error if it exits or stays silent."""
        if _answers(f"{self.url}/health"):
            raise RuntimeError(f"something already answers on {self.url}: choose another --port")
        env = {**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"}
        cmd = [sys.executable, "-m", "mlflow", "server", "--backend-store-uri", self.store,
               "--workers", "1", "--host", self.host, "--port", str(self.port),
               "--uvicorn-opts", "--no-access-log"]  # keeps the printed URLs on screen
        self.process = subprocess.Popen(cmd, env=env, start_new_session=True)
        deadline = time.monotonic() + timeout
        try:
            while not _answers(f"{self.url}/health"):
                if self.process.poll() is not None:
                    raise RuntimeError(f"mlflow server exited with status "
                                       f"{self.process.returncode} before answering (store "
                                       f"{self.store}); its output is above")
                if time.monotonic() > deadline:
                    raise TimeoutError(f"mlflow server did not answer on {self.url} within "
                                       f"{timeout:.0f} s")
                time.sleep(0.25)
        except BaseException:  # Ctrl-C while waiting too: no server is left behind
            self.stop()
            raise
        return self

    def stop(self, timeout: float = 10.0) -> None:
        """SIGTERM to the server's process group, SIGKILL if it has not exited in `timeout` s."""
        if self.process is None or self.process.poll() is not None:
            return
        os.killpg(self.process.pid, signal.SIGTERM)
        try:
            self.process.wait(timeout)
        except subprocess.TimeoutExpired:
            os.killpg(self.process.pid, signal.SIGKILL)
            self.process.wait()

    def experiments(self) -> list[Experiment]:
        """The store's active experiments (the newest 1000), oldest first, asked through the
        server's REST API: what a browser will see."""
        found = self._post("experiments/search", {"max_results": 1000})
        experiments = []
        for e in reversed(found.get("experiments", [])):
            runs = self._post("runs/search", {"experiment_ids": [e["experiment_id"]],
                                              "max_results": 1})
            experiments.append(Experiment(e["experiment_id"], e["name"], bool(runs.get("runs"))))
        return experiments

    def _post(self, endpoint: str, body: dict[str, Any]) -> dict[str, Any]:
        request = urllib.request.Request(f"{self.url}/api/2.0/mlflow/{endpoint}",
                                         data=json.dumps(body).encode(), method="POST",
                                         headers={"Content-Type": "application/json"})
        try:
            with urllib.request.urlopen(request, timeout=30) as response:
                return json.load(response)
        except OSError as exc:  # urllib's HTTPError and URLError are OSErrors
            raise RuntimeError(f"the MLflow server at {self.url} did not answer {endpoint}: "
                               f"{exc}") from None

    def __enter__(self) -> LeanServer:
        return self.start() if self.process is None else self

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()


def _answers(url: str) -> bool:
    try:
        with urllib.request.urlopen(url, timeout=2) as response:
            return response.status == 200
    except OSError:  # refused, reset, timed out, HTTP error
        return False


def describe(base_url: str, experiments: Sequence[Experiment]) -> str:
    """The text printed once the server is up: per experiment with runs, its two URLs."""
    lines = [f"MLflow UI on {base_url}. MLflow 3 opens experiments on its GenAI view; these go "
             "straight to the training runs:"]
    with_runs = [e for e in experiments if e.has_runs]
    for e in with_runs:
        lines += [f"  {e.name}",
                  f"    runs:   {runs_url(base_url, e.id)}",
                  f"    charts: {chart_url(base_url, e.id)}"]
    if not with_runs:
        lines.append("  (no runs in this store yet: `make train` logs one)")
    lines.append("Ctrl-C stops the server.")
    return "\n".join(lines)


def _stop_on_sigterm(signum: int, frame: FrameType | None) -> None:
    raise KeyboardInterrupt  # unwinds through LeanServer.__exit__ like Ctrl-C


def _configured(parser: argparse.ArgumentParser, overrides: Sequence[str]) -> str:
    """The configured store, or the parser's one-line error for overrides Hydra refuses."""
    try:
        return configured_store(overrides)
    except HydraException as exc:
        parser.error(f"{' '.join(overrides)}: {str(exc).strip().splitlines()[0]}")


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m tvae.ui", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("overrides", nargs="*",
                        help="Hydra overrides of the train config, e.g. paths.root_dir=DIR")
    parser.add_argument("--store", help="tracking URI to serve (default: paths.mlflow_uri)")
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=5000)
    args = parser.parse_args(argv)
    if args.store and args.overrides:
        parser.error("give either --store or config overrides, not both")
    if not 1 <= args.port <= 65535:
        parser.error(f"--port must be in 1..65535, got {args.port}")
    store = args.store or _configured(parser, args.overrides)
    missing = missing_store(store)  # (MLflow would make a new, empty one there)
    if missing and (args.store or not Path(missing).parent.is_dir()):
        parser.error(f"no MLflow store at {missing} "
                     + (f"(--store {args.store})" if args.store else
                        f"nor its folder (paths.mlflow_uri {store}): nothing trained here "
                        f"yet, or a misspelt paths.root_dir?"))
    signal.signal(signal.SIGTERM, _stop_on_sigterm)
    try:
        with LeanServer(store, args.host, args.port) as server:
            print(describe(server.url, server.experiments()), flush=True)
            server.process.wait()
        sys.exit(f"mlflow server exited with status {server.process.returncode}")
    except KeyboardInterrupt:
        print("MLflow server stopped.")
    except (RuntimeError, TimeoutError) as exc:  # (the server is stopped by then)
        sys.exit(f"python -m tvae.ui: {exc}")


if __name__ == "__main__":
    main()
