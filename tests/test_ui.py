"""`python -m tvae.ui`: the lean MLflow server on a store and the URLs it prints."""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import subprocess
import sys
import time
import urllib.request
from http.client import HTTPResponse
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

import mlflow
import pytest
from hydra.core.global_hydra import GlobalHydra

from tvae.config import repo_root
from tvae.ui import (
    Experiment,
    LeanServer,
    chart_url,
    configured_store,
    describe,
    free_port,
    runs_url,
)
from tvae.ui import main as ui_main


def _query(url: str) -> tuple[str, dict[str, str]]:
    """(route, query) of a UI URL: both live in the fragment, after '#'."""
    route, _, query = urlsplit(url).fragment.partition("?")
    return route, {k: v[0] for k, v in parse_qs(query).items()}


def test_urls_open_the_runs_in_model_training_mode():
    route, query = _query(runs_url("http://127.0.0.1:5000", "7"))
    assert route == "/experiments/7/runs"
    assert query == {"workflowType": "machine_learning", "orderByKey": "metrics.`best/val/loss`",
                     "orderByAsc": "true"}  # best run first
    route, query = _query(chart_url("http://127.0.0.1:5000", "7"))
    assert route == "/experiments/7/runs"
    assert query == {"workflowType": "machine_learning", "compareRunsMode": "CHART"}


def test_an_ipv6_host_is_bracketed_in_the_servers_url():
    """http://::1:5999 had been sent as the Host header, which MLflow refuses (HTTP 403)."""
    assert LeanServer("sqlite:///x.db", host="::1", port=5999).url == "http://[::1]:5999"
    assert LeanServer("sqlite:///x.db", port=5999).url == "http://127.0.0.1:5999"


def test_the_listing_names_experiments_with_runs_only():
    default, train = Experiment("0", "Default", False), Experiment("3", "train", True)
    text = describe("http://h:1", [default, train])
    assert "Default" not in text and "train" in text
    assert runs_url("http://h:1", "3") in text and chart_url("http://h:1", "3") in text
    assert "no runs in this store yet" in describe("http://h:1", [default])


@pytest.mark.parametrize("args, message", [
    (["--store", "sqlite:////no/such/mlruns/mlflow.db"],
     r"no MLflow store at /no/such/mlruns/mlflow.db"),  # (a typo had created an empty one)
    (["--port", "99999"], r"--port must be in 1..65535, got 99999"),  # (uvicorn's traceback)
    # found by a new user: a misspelt root had been served as a new empty store, a misspelt
    # key printed 23 frames of Hydra's traceback
    (["paths.root_dir=/no/such"], r"no MLflow store at /no/such/mlruns/mlflow.db nor its "
                                  r"folder .*a misspelt paths.root_dir\?"),
    (["paths.rootdir=/no/such"], r"paths.rootdir=/no/such: Could not override 'paths.rootdir'"),
])
def test_a_bad_store_or_port_is_one_line_before_any_server(args, message, capsys):
    with pytest.raises(SystemExit) as stopped:
        ui_main(args)
    assert stopped.value.code == 2 and re.search(message, capsys.readouterr().err)
    assert not Path("/no/such").exists()


def test_the_store_is_the_configs_paths_mlflow_uri():
    GlobalHydra.instance().clear()
    assert configured_store() == f"sqlite:///{repo_root()}/mlruns/mlflow.db"
    assert configured_store(["paths.root_dir=/elsewhere"]) == "sqlite:////elsewhere/mlruns/mlflow.db"


def _children(pid: int) -> list[int]:
    path = Path(f"/proc/{pid}/task/{pid}/children")
    return [int(p) for p in path.read_text().split()] if path.exists() else []


def _get(url: str) -> HTTPResponse:
    return urllib.request.urlopen(url, timeout=5)


def test_the_cli_serves_the_store_prints_working_urls_and_stops_on_sigterm(tmp_path):
    store = f"sqlite:///{tmp_path}/mlflow.db"
    client = mlflow.MlflowClient(store)
    train_id = client.create_experiment("train", artifact_location=str(tmp_path / "artifacts"))
    client.create_experiment("empty", artifact_location=str(tmp_path / "artifacts"))
    run = client.create_run(train_id, run_name="tiny")
    client.log_metric(run.info.run_id, "best/val/loss", 1.5)
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    ui = subprocess.Popen([sys.executable, "-m", "tvae.ui", "--store", store, "--port", str(port)],
                          stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    servers: list[int] = []
    try:
        lines: list[str] = []
        deadline = time.monotonic() + 60
        while not lines or not lines[-1].startswith("Ctrl-C stops"):
            assert time.monotonic() < deadline and ui.poll() is None, "".join(lines)
            lines.append(ui.stdout.readline())
            servers = servers or _children(ui.pid)
        listing = "".join(lines[next(i for i, t in enumerate(lines) if t.startswith("MLflow UI")):])
        urls = re.findall(r"http://\S+", listing)[1:]  # after the base URL
        assert urls == [runs_url(base, train_id), chart_url(base, train_id)]  # not "empty"
        for url in urls:
            assert _get(url).status == 200  # the UI's page (the fragment is the browser's)
            exp_id = _query(url)[0].split("/")[2]
            with _get(f"{base}/api/2.0/mlflow/experiments/get?experiment_id={exp_id}") as answer:
                assert json.load(answer)["experiment"]["name"] == "train"
        with pytest.raises(RuntimeError, match="already answers.*--port"):
            LeanServer(store, port=port).start()
        previous = signal.getsignal(signal.SIGTERM)  # (main sets its own)
        try:
            with pytest.raises(SystemExit, match=r"^python -m tvae.ui: something already "
                                                 r"answers"):
                ui_main(["--store", store, "--port", str(port)])  # one line, no traceback
        finally:
            signal.signal(signal.SIGTERM, previous)
        ui.send_signal(signal.SIGTERM)
        assert ui.wait(timeout=20) == 0
        assert "MLflow server stopped." in ui.stdout.read()
        with pytest.raises(OSError):
            _get(f"{base}/health")
    finally:  # never leave a server behind, whatever failed above
        if ui.poll() is None:
            ui.kill()
            ui.wait()
        for pid in servers:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(pid, signal.SIGKILL)
        ui.stdout.close()
    assert servers and not any(Path(f"/proc/{pid}").exists() for pid in servers)
