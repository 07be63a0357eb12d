"""`tvae-serve`: predictions over ZeroMQ REQ/REP, a JSON request, a JSON or binary reply.

    tvae-serve ckpt=best.ckpt                      # tcp://127.0.0.1:5555; or endpoint=...
    tvae.client.Client("tcp://127.0.0.1:5555").predict(times, obs, pred_times)

Request (one frame, a JSON object): {"schema": 1 (optional), "times": [N], "obs": [N][D] (a
null row, or null or NaN in a row = missing), "pred_times": [K], "n_samples": int (default
30), "samples": bool (default false), "t_start": float (optional), "seed": int (optional),
"encoding": "json" (default) or "binary"}; array fields hold JSON numbers only (true or
"0.1" is an error, as in `predict`).
Reply, "json": one frame {"schema": 1, "mean": [K][D], "cov": [K][D][D], "noise_var": [D],
"samples": [S][K][D] (when asked; at most MAX_JSON_SAMPLES coordinates)}. "binary": a
multipart message, first the JSON header {"schema": 1, "arrays": [[name, dtype, shape], ...]}
(dtype a numpy string such as "<f4"), then one frame per array with its raw C-order bytes:
the same arrays without the cost of printing and parsing thousands of decimal numbers.
Errors are always one JSON frame {"schema": 1, "error": "<message>"}. A bad request gets an
error reply and the server goes on; SIGTERM or SIGINT stop it after the request in hand.
"""

from __future__ import annotations

import json
import signal
import sys
from typing import Any

import numpy as np

from tvae.cli import clean_errors, int_arg, parse_args
from tvae.client import SCHEMA, numbers
from tvae.extras import optional_module
from tvae.predictor import Predictor, load_predictor

FIELDS = {"schema", "times", "obs", "pred_times", "n_samples", "samples", "t_start", "seed",
          "encoding"}
ENCODINGS = ("json", "binary")
POLL_MS = 100  # how often the loop looks for a stop signal while idle
LINGER_MS = 2000  # how long a stopping server waits to deliver the reply in hand
MAX_JSON_SAMPLES = 2**20  # sample coordinates (S·K·D) in a JSON reply: ~20 MB of text


def _request_object(frame: bytes) -> dict[str, Any]:
    """A request frame as a JSON object whose keys each appear once (a repeated key would
    otherwise leave only its last value, unnoticed)."""
    def pairs(items: list[tuple[str, Any]]) -> dict[str, Any]:
        keys = [k for k, _ in items]
        repeated = sorted({k for k in keys if keys.count(k) > 1})
        if repeated:
            raise ValueError(f"the request repeats the field(s) {repeated}")
        return dict(items)

    try:
        msg = json.loads(frame, object_pairs_hook=pairs)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:  # (not UTF-8 text at all)
        raise ValueError(f"the request is not valid JSON: {exc}") from None
    if not isinstance(msg, dict):
        raise ValueError("a request must be a JSON object")
    return msg


def answer(predictor: Predictor, frames: list[bytes]) -> list[bytes]:
    """The reply frames to one request's frames; any bad input becomes an error reply naming
    it."""
    try:
        if len(frames) != 1:
            raise ValueError(f"a request is one frame (a JSON object), got {len(frames)}")
        msg = _request_object(frames[0])
        unknown = sorted(set(msg) - FIELDS)
        missing = sorted({"times", "obs", "pred_times"} - set(msg))
        if unknown or missing:
            found = [f"unknown field(s) {unknown}" if unknown else "",
                     f"missing field(s) {missing}" if missing else ""]
            raise ValueError(f"{', '.join(f for f in found if f)}; a request has "
                             f"{sorted(FIELDS)}")
        schema = msg.get("schema", SCHEMA)
        if type(schema) is not int or schema != SCHEMA:  # (not 1.0, not true)
            raise ValueError(f"schema {msg['schema']!r} is not supported (this server: "
                             f"{SCHEMA})")
        if not isinstance(msg.get("samples", False), bool):
            raise ValueError(f"'samples' must be true or false, got {msg['samples']!r}")
        if msg.get("encoding", "json") not in ENCODINGS:
            raise ValueError(f"'encoding' must be one of {list(ENCODINGS)}, got "
                             f"{msg['encoding']!r}")
        obs = msg["obs"]
        if isinstance(obs, list):  # a null row: a missing observation, as a NaN row is
            obs = [[None] * predictor.dim if row is None else row for row in obs]
        obs = numbers("obs", obs)  # null -> NaN: a missing observation
        f = predictor.predict(numbers("times", msg["times"]),
                              obs.reshape(0, predictor.dim) if obs.shape == (0,) else obs,
                              numbers("pred_times", msg["pred_times"]),
                              n_samples=msg.get("n_samples", 30), t_start=msg.get("t_start"),
                              seed=msg.get("seed"))
    except (ValueError, TypeError) as exc:  # json.JSONDecodeError is a ValueError
        return [error_reply(str(exc))]
    except RecursionError:
        return [error_reply("the request is nested too deeply to parse")]
    arrays = {"mean": f.mean, "cov": f.cov, "noise_var": f.noise_var}
    json_reply = msg.get("encoding", "json") == "json"
    if msg.get("samples", False):
        if json_reply and f.samples.size > MAX_JSON_SAMPLES:
            return [error_reply(f"{f.samples.size} sample coordinates are over the limit of "
                                f"{MAX_JSON_SAMPLES} in a JSON reply (as text they take ~20 "
                                f"bytes each): ask for fewer, or for encoding 'binary'")]
        arrays["samples"] = f.samples
    if json_reply:
        return [json.dumps({"schema": SCHEMA, **{k: a.tolist() for k, a in arrays.items()}}
                           ).encode()]
    header = {"schema": SCHEMA, "arrays": [[k, a.dtype.newbyteorder("<").str, list(a.shape)]
                                           for k, a in arrays.items()]}
    return [json.dumps(header).encode(),
            *(np.ascontiguousarray(a, dtype=a.dtype.newbyteorder("<")).tobytes()
              for a in arrays.values())]


def error_reply(message: str) -> bytes:
    return json.dumps({"schema": SCHEMA, "error": message}).encode()


def serve(predictor: Predictor, endpoint: str = "tcp://127.0.0.1:5555") -> None:
    """Answer requests on `endpoint` until SIGTERM/SIGINT (then close cleanly and return)."""
    zmq = optional_module("zmq", "serve")

    stop: list[bool] = []
    previous = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
    context = socket = None
    try:  # whatever fails from here on, the signal handlers are given back
        for s in previous:
            signal.signal(s, lambda *_: stop.append(True))
        context = zmq.Context()
        socket = context.socket(zmq.REP)
        _bind(socket, endpoint)
        bound = socket.getsockopt_string(zmq.LAST_ENDPOINT)  # a wildcard port resolved
        print(f"tvae-serve: {predictor.kind} model, listening on {bound}", flush=True)
        while not stop:
            if socket.poll(POLL_MS):
                request = socket.recv_multipart()  # all its frames: REP then may reply
                try:
                    frames = answer(predictor, request)
                except Exception as exc:  # a bug must not take the server down: say it
                    frames = [error_reply(f"internal error: {exc!r}")]
                socket.send_multipart(frames)
    finally:
        if socket is not None:
            socket.close(linger=LINGER_MS)  # the last reply still goes out, within LINGER_MS
        if context is not None:
            context.term()
        for s, handler in previous.items():
            signal.signal(s, handler)
    print("tvae-serve: stopped", flush=True)


def _bind(socket: Any, endpoint: str) -> None:
    """Bind, or a ValueError naming the endpoint (ZeroMQ wraps a TCP port past 65535 around
    to another port instead of refusing it)."""
    zmq = optional_module("zmq", "serve")
    port = endpoint.rpartition(":")[2]
    if endpoint.startswith("tcp://") and port.isdigit() and not 0 < int(port) < 65536:
        raise ValueError(f"endpoint {endpoint!r}: a TCP port is 1-65535 (or * for any free "
                         f"one)")
    try:
        socket.bind(endpoint)
    except zmq.ZMQError as exc:
        raise ValueError(f"cannot listen on endpoint {endpoint!r}: {exc} (an endpoint is "
                         f"e.g. tcp://127.0.0.1:5555; is the port already in use?)") from None


def main(argv: list[str] | None = None) -> None:
    args = parse_args(sys.argv[1:] if argv is None else argv, ("ckpt",),
                      {"endpoint": "tcp://127.0.0.1:5555", "dtype": "float32", "threads": "1"},
                      __doc__.split("\n\n")[0] + "\n\n    tvae-serve ckpt=<checkpoint or "
                      ".onnx> [endpoint=tcp://127.0.0.1:5555] [dtype=float32|bfloat16] "
                      "[threads=1]")
    import torch

    with clean_errors("tvae-serve"):
        torch.set_num_threads(int_arg(args, "threads", 1))  # torch's (ONNX Runtime: 1)
        serve(load_predictor(args["ckpt"], dtype=args["dtype"]), args["endpoint"])


if __name__ == "__main__":
    main()
