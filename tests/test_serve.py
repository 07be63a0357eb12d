"""tvae-serve: a round trip, bad requests answered with errors, a clean shutdown on SIGTERM."""

import json
import re
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

import tvae
from tvae.client import Client, ServerError


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def server(tiny_run):
    """The server in a subprocess on a free loopback port; always stopped at the end."""
    endpoint = f"tcp://127.0.0.1:{_free_port()}"
    proc = subprocess.Popen([sys.executable, "-m", "tvae.serve", f"ckpt={tiny_run['ckpt']}",
                             f"endpoint={endpoint}"], stdout=subprocess.PIPE, text=True)
    try:
        assert "listening on" in proc.stdout.readline()  # blocks until it is bound
        yield {"proc": proc, "endpoint": endpoint}
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=10)
        proc.stdout.close()


@pytest.fixture(scope="module")
def query(tiny_run):
    from datamodules.simulator import BallSimulator

    f = BallSimulator().simulate(1, seed=5)[0]
    return f.times[:30], f.positions[:30], f.times[30:60]


@pytest.mark.parametrize("encoding", ["binary", "json"])
def test_round_trip_matches_the_predictor(server, query, tiny_run, encoding):
    times, obs, pred = query
    obs = obs.copy()
    obs[4] = np.nan  # missing: sent as null
    with Client(server["endpoint"], encoding=encoding) as c:
        got = c.predict(times, obs, pred, n_samples=12, samples=True, seed=2)
        plain = c.predict(times, obs, pred, n_samples=12, seed=2)
    here = tvae.load_predictor(tiny_run["ckpt"]).predict(times, obs, pred, n_samples=12, seed=2)
    np.testing.assert_allclose(got["mean"], here.mean, rtol=1e-6)
    np.testing.assert_allclose(got["cov"], here.cov, rtol=1e-5, atol=1e-12)
    np.testing.assert_allclose(got["samples"], here.samples, rtol=1e-6)
    np.testing.assert_allclose(got["noise_var"], here.noise_var)
    assert "samples" not in plain and plain["mean"].shape == (30, 3)


@pytest.mark.parametrize("request_, match", [
    (b"not json", "Expecting value"),
    (b"[" * 100_000, "nested too deeply"),
    ({"times": "abc", "obs": [[0, 0, 0]], "pred_times": [0.1]}, "'times' must be a .*list of "
                                                                 "numbers"),
    ({"times": [0.0, 0.01], "obs": [[0, 0, 0], [0, 0]], "pred_times": [0.1]}, "'obs' must"),
    ({"times": [0.0], "obs": [[10**400, 0, 0]], "pred_times": [0.1]}, "'obs' must"),
    ({"times": [0.0], "obs": [[0, 0, 0]], "pred_times": [0.1], "schema": True}, "schema True"),
    (b"[1, 2]", "JSON object"),
    ({"times": [0.0]}, r"missing field\(s\) \['obs', 'pred_times'\]"),
    # found by a new user: raw parser text, an empty unknown list, a repeat and 1.0 passed
    (b"not json", r"^the request is not valid JSON: Expecting value"),
    (b'\xc3(', r"^the request is not valid JSON: .*codec can't decode byte 0xc3"),  # not UTF-8
    ({}, r"^missing field\(s\) \['obs', 'pred_times', 'times'\]; a request has"),
    (b'{"times": [0.0], "times": [1.0], "obs": [[0, 0, 0]], "pred_times": [0.1]}',
     r"repeats the field\(s\) \['times'\]"),
    ({"times": [0.0], "obs": [[0, 0, 0]], "pred_times": [0.1], "schema": 1.0}, "schema 1.0"),
    ({"times": [0.0], "obs": [[0, 0, 0]], "pred_times": [0.1], "colour": 1}, "colour"),
    ({"times": [0.0], "obs": [[0, 0]], "pred_times": [0.1]}, "obs must have shape"),
    ({"times": [0.0], "obs": [[0, 0, 0]], "pred_times": [0.1], "n_samples": "30"}, "n_samples"),
    ({"times": [0.0], "obs": [[0, 0, 0]], "pred_times": [0.1], "schema": 7}, "schema 7"),
    ({"times": [0.0], "obs": [[0, 0, 0]], "pred_times": [0.1], "samples": "yes"}, "'samples'"),
    ({"times": [0.0], "obs": [[0, 0, 0]], "pred_times": [0.1], "encoding": "xml"}, "'encoding'"),
    # numpy would read these as numbers; predict() refuses them, so must the server
    ({"times": [0.0], "obs": [[True, True, False]], "pred_times": [0.1]}, "'obs'.*booleans"),
    ({"times": ["0.0"], "obs": [[0, 0, 0]], "pred_times": [0.1]}, "'times'.*strings"),
    ({"times": [0.0], "obs": [[0, 0, 0]], "pred_times": [False]}, "'pred_times'.*booleans"),
    ({"times": [0.0], "obs": [[]], "pred_times": [0.1]}, "obs must have shape"),
    # 1000 samples x 400 times x 3 > MAX_JSON_SAMPLES: refused in JSON (binary carries them)
    ({"times": [0.0], "obs": [[0, 0, 0]], "pred_times": [0.001 * i for i in range(400)],
      "n_samples": 1000, "samples": True}, "over the limit .* in a JSON reply.*binary"),
])
def test_bad_requests_get_error_replies_and_the_server_keeps_serving(server, query, request_,
                                                                     match):
    with Client(server["endpoint"]) as c:
        reply = c.request(request_)
        assert set(reply) == {"schema", "error"} and reply["schema"] == 1
        assert re.search(match, reply["error"]), reply["error"]
        with pytest.raises(ServerError, match="pred_times"):
            c.predict(query[0], query[1], query[2] + 10.0)
        assert c.predict(*query, n_samples=4)["mean"].shape == (30, 3)  # still serving


def test_a_null_row_is_a_missing_observation_and_extra_frames_an_error(server, query):
    import zmq

    times, obs, pred = query
    with Client(server["endpoint"]) as c:
        rows = obs.tolist()
        rows[3] = None
        reply = c.request({"times": times.tolist(), "obs": rows, "pred_times": pred.tolist(),
                           "seed": 1})
        nan = obs.copy()
        nan[3] = np.nan
        np.testing.assert_array_equal(reply["mean"], c.predict(times, nan, pred, seed=1)["mean"])
    with zmq.Context() as ctx, ctx.socket(zmq.REQ) as sock:
        sock.setsockopt(zmq.RCVTIMEO, 5000)
        sock.connect(server["endpoint"])
        sock.send_multipart([json.dumps({"times": [0.0], "obs": [[0, 0, 0]],
                                         "pred_times": [0.1]}).encode(), b"extra"])
        assert json.loads(sock.recv())["error"] == "a request is one frame (a JSON object), got 2"
    with Client(server["endpoint"]) as c:  # still serving
        assert c.predict(*query, n_samples=4)["mean"].shape == (30, 3)


def test_a_client_sends_numpy_scalars_as_numbers(server, query):
    with Client(server["endpoint"]) as c:
        got = c.predict(*query, n_samples=np.int64(5), seed=np.uint32(3),
                        t_start=np.float64(query[0][0]), samples=np.bool_(True))
        want = c.predict(*query, n_samples=5, seed=3, samples=True)
    np.testing.assert_array_equal(got["samples"], want["samples"])


def test_a_client_reads_tensors_and_masked_arrays_as_predict_does(server, query, tiny_run):
    """A tensor that requires grad had failed in torch's numpy(); a masked array's masked
    entries had been sent as observations."""
    import torch

    times, obs, pred = query
    masked = np.ma.masked_array(obs, mask=np.zeros_like(obs, dtype=bool))
    masked[3] = np.ma.masked
    missing = obs.copy()
    missing[3] = np.nan
    local = tvae.load_predictor(tiny_run["ckpt"]).predict(times, missing, pred, n_samples=4,
                                                          seed=2)
    with Client(server["endpoint"]) as c:
        got = c.predict(torch.tensor(times), masked, torch.tensor(pred), n_samples=4, seed=2)
        want = c.predict(times, missing, pred, n_samples=4, seed=2)
        grad = c.predict(times, torch.tensor(obs, requires_grad=True), pred, n_samples=4,
                         seed=2)
    np.testing.assert_array_equal(got["mean"], want["mean"])
    np.testing.assert_allclose(got["mean"], local.mean, rtol=1e-6)
    plain = tvae.load_predictor(tiny_run["ckpt"]).predict(times, obs, pred, n_samples=4, seed=2)
    np.testing.assert_allclose(grad["mean"], plain.mean, rtol=1e-6)
    assert not np.allclose(got["mean"], grad["mean"])  # the masked row was left out


def test_a_client_refuses_what_the_server_would_and_names_a_bad_endpoint(server, query):
    times, obs, pred = query
    with Client(server["endpoint"]) as c:
        with pytest.raises(ValueError, match="'obs'.*booleans"):
            c.predict(times, obs > 0, pred)
        with pytest.raises(ValueError, match="'times'.*strings"):
            c.predict(times.astype(str), obs, pred)
        rows = obs.tolist()
        rows[3] = [None] * 3  # None is NaN: a missing observation, as in the request
        nan = obs.copy()
        nan[3] = np.nan
        np.testing.assert_array_equal(c.predict(times, rows, pred, seed=1)["mean"],
                                      c.predict(times, nan, pred, seed=1)["mean"])
    with pytest.raises(RuntimeError, match="is closed"):
        c.predict(*query)
    with pytest.raises(ValueError, match="cannot connect to endpoint 'nonsense'"):
        Client("nonsense")


def test_sigterm_during_a_request_still_delivers_its_reply(tiny_run):
    """SIGTERM stops the server after the request in hand, whose reply (here ~13 MB, seconds
    to build) must still reach the client before the socket closes."""
    endpoint = f"tcp://127.0.0.1:{_free_port()}"
    proc = subprocess.Popen([sys.executable, "-m", "tvae.serve", f"ckpt={tiny_run['ckpt']}",
                             f"endpoint={endpoint}"], stdout=subprocess.PIPE, text=True)
    try:
        assert "listening on" in proc.stdout.readline()
        with Client(endpoint, timeout_ms=60_000) as c:
            c.request({"times": [0.0], "obs": [[0, 1, 0.3]], "pred_times": [0.1]})  # warm
            c._socket.send(json.dumps({
                "times": [0.0], "obs": [[0, 1, 0.3]], "n_samples": 100, "samples": True,
                "pred_times": np.linspace(0, 1, 2000).tolist()}).encode())
            time.sleep(0.3)  # the request is in hand
            proc.send_signal(signal.SIGTERM)
            reply = json.loads(c._socket.recv())
        assert np.shape(reply["samples"]) == (100, 2000, 3)
        assert proc.wait(timeout=30) == 0 and "stopped" in proc.stdout.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
        proc.stdout.close()


def test_sigterm_stops_the_server_cleanly(tiny_run):
    endpoint = f"tcp://127.0.0.1:{_free_port()}"
    proc = subprocess.Popen([sys.executable, "-m", "tvae.serve", f"ckpt={tiny_run['ckpt']}",
                             f"endpoint={endpoint}"], stdout=subprocess.PIPE, text=True)
    try:
        assert "listening on" in proc.stdout.readline()
        start = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
        assert time.monotonic() - start < 5
        assert "stopped" in proc.stdout.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
        proc.stdout.close()


def test_a_binary_reply_is_a_json_header_and_raw_arrays(server, query):
    """What a C++ client reads: the header names each array's dtype and shape, the frames
    hold exactly those bytes."""
    import zmq

    times, obs, pred = query
    with zmq.Context() as ctx, ctx.socket(zmq.REQ) as sock:
        sock.setsockopt(zmq.RCVTIMEO, 5000)
        sock.connect(server["endpoint"])
        sock.send(json.dumps({"times": times.tolist(), "obs": obs.tolist(),
                              "pred_times": pred.tolist(), "n_samples": 8, "samples": True,
                              "encoding": "binary"}).encode())
        header, *frames = sock.recv_multipart()
    specs = json.loads(header)["arrays"]
    assert [s[0] for s in specs] == ["mean", "cov", "noise_var", "samples"]
    assert [s[2] for s in specs] == [[30, 3], [30, 3, 3], [3], [8, 30, 3]]
    for (_, dtype, shape), frame in zip(specs, frames, strict=True):
        assert np.dtype(dtype).byteorder in "<|=" and len(frame) == np.dtype(dtype).itemsize \
            * int(np.prod(shape))


@pytest.mark.parametrize("args, match", [
    (["threads=0"], "threads must be >= 1"),
    (["threads=two"], "threads must be an integer"),
    (["dtype=float16"], "dtype must be one of"),
    (["endpoint=tcp://127.0.0.1:99999"], "a TCP port is 1-65535"),
    (["endpoint=garbage"], "cannot listen on endpoint 'garbage'"),
])
def test_serve_command_errors_are_one_line(tiny_run, args, match):
    from tvae.serve import main

    with pytest.raises(SystemExit, match=f"^tvae-serve: .*{match}") as done:
        main([f"ckpt={tiny_run['ckpt']}", *args])
    assert "\n" not in str(done.value.code)


def test_a_port_in_use_is_named_and_a_wildcard_port_is_printed(tiny_run):
    from tvae.serve import main

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(SystemExit, match=f"cannot listen on endpoint .*:{port}.* in use"):
            main([f"ckpt={tiny_run['ckpt']}", f"endpoint=tcp://127.0.0.1:{port}"])
    proc = subprocess.Popen([sys.executable, "-m", "tvae.serve", f"ckpt={tiny_run['ckpt']}",
                             "endpoint=tcp://127.0.0.1:*"], stdout=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        endpoint = re.search(r"listening on (tcp://127\.0\.0\.1:\d+)", line).group(1)
        with Client(endpoint) as c:
            assert c.request({"times": [0.0], "obs": [[0, 1, 0.3]], "pred_times": [0.1]}
                             )["mean"]
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=10)
        proc.stdout.close()


def test_a_client_without_a_server_times_out():
    with Client(f"tcp://127.0.0.1:{_free_port()}", timeout_ms=200) as c, \
            pytest.raises(TimeoutError, match="no reply"):
        c.request({"times": []})
