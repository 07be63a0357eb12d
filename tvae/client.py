"""A small client of `tvae-serve` (the message format is in `tvae.serve`)."""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from tvae.extras import optional_module

SCHEMA = 1  # version of the message format (tvae.serve's docstring)


class ServerError(RuntimeError):
    """The server answered with an error (a bad request); the message is the server's."""


class Client:
    """REQ socket to a tvae-serve endpoint. `timeout_ms` bounds the wait for each reply;
    `encoding`: replies to `predict` as "json" (the protocol's default, which every version
    of the server speaks) or "binary" (raw arrays: about half the round trip)."""

    def __init__(self, endpoint: str = "tcp://127.0.0.1:5555", timeout_ms: int = 5000,
                 encoding: str = "json") -> None:
        zmq = optional_module("zmq", "serve")

        if encoding not in ("json", "binary"):
            raise ValueError(f"encoding must be 'json' or 'binary', got {encoding!r}")
        if isinstance(timeout_ms, bool) or not isinstance(timeout_ms, int) or timeout_ms < 1:
            raise ValueError(f"timeout_ms must be an integer >= 1, got {timeout_ms!r}")
        self.endpoint, self.timeout_ms, self.encoding = endpoint, timeout_ms, encoding
        self._context = zmq.Context()
        try:
            self._socket = self._connect()
        except ValueError:
            self._context.term()
            raise

    def _connect(self) -> Any:
        """A REQ socket connected to the endpoint, or a ValueError naming it."""
        zmq = optional_module("zmq", "serve")

        socket = self._context.socket(zmq.REQ)
        socket.setsockopt(zmq.LINGER, 0)
        socket.setsockopt(zmq.RCVTIMEO, self.timeout_ms)
        try:
            socket.connect(self.endpoint)
        except zmq.ZMQError as exc:
            socket.close()
            raise ValueError(f"cannot connect to endpoint {self.endpoint!r}: {exc} (an "
                             f"endpoint is e.g. tcp://127.0.0.1:5555)") from None
        return socket

    def request(self, message: dict[str, Any] | bytes) -> dict[str, Any]:
        """Send one request (a dict, or raw bytes) and return the decoded reply: its JSON
        fields, with a binary reply's arrays decoded into (writable) numpy arrays."""
        zmq = optional_module("zmq", "serve")

        if self._socket.closed:
            raise RuntimeError(f"this client of {self.endpoint} is closed")
        self._socket.send(message if isinstance(message, bytes) else
                          json.dumps(message, default=_plain).encode())
        try:
            frames = self._socket.recv_multipart()
        except zmq.Again:
            self._socket.close()  # a REQ socket without its reply cannot send again
            self._socket = self._connect()
            raise TimeoutError(f"no reply from {self.endpoint} within {self.timeout_ms} ms") \
                from None
        reply = json.loads(frames[0])
        specs = reply.pop("arrays", [])
        if len(specs) != len(frames) - 1:
            raise ServerError(f"a reply announced {len(specs)} arrays and carried "
                              f"{len(frames) - 1}")
        for (name, dtype, shape), data in zip(specs, frames[1:], strict=True):
            reply[name] = np.frombuffer(data, dtype=np.dtype(dtype)).reshape(shape).copy()
        return reply

    def predict(self, times: Any, obs: Any, pred_times: Any, n_samples: int = 30,
                samples: bool = False, t_start: float | None = None,
                seed: int | None = None) -> dict[str, np.ndarray]:
        """mean (K, D), cov (K, D, D), noise_var (D,) and, if asked, samples (S, K, D).
        The arrays are read as `Predictor.predict` reads them (tensors as their data, a masked
        array's masked entries as missing)."""
        obs = numbers("obs", _local(obs, "obs"))
        message = {"schema": SCHEMA, "times": numbers("times", _local(times, "times")).tolist(),
                   "obs": np.where(np.isnan(obs), None, obs).tolist(),
                   "pred_times": numbers("pred_times", _local(pred_times, "pred_times")).tolist(),
                   "n_samples": n_samples, "samples": samples, "encoding": self.encoding}
        message.update({k: v for k, v in (("t_start", t_start), ("seed", seed)) if v is not None})
        reply = self.request(message)
        if "error" in reply:
            raise ServerError(reply["error"])
        return {k: np.asarray(v) for k, v in reply.items() if k != "schema"}

    def close(self) -> None:
        self._socket.close()
        self._context.term()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _local(value: Any, name: str) -> Any:
    """A torch tensor or numpy masked array as `predict` reads it (`tvae.query.as_array`,
    which imports torch: a tensor's owner has it loaded already); anything else as it is."""
    if isinstance(value, np.ma.MaskedArray) or type(value).__module__.startswith("torch"):
        from tvae.query import as_array

        return as_array(value, name)
    return value


def numbers(name: str, value: Any) -> np.ndarray:
    """An array field of a request as float64 (None: NaN), or a ValueError naming the field.
    Numbers only, as `predict` takes them: numpy alone would read True as 1 and "0.1" as 0.1."""
    try:
        if isinstance(value, np.ndarray) and value.dtype.kind in "iuf":
            return value.astype(np.float64)
        cells = np.array(value, dtype=object)
        found = sorted({_kind(t) for t in {type(c) for c in cells.flat}} - {""})
        if found:
            raise TypeError(f"found {', '.join(found)}")
        return cells.astype(np.float64)
    except (ValueError, TypeError, OverflowError) as exc:
        raise ValueError(f"'{name}' must be a (nested) list of numbers of one shape: "
                         f"{exc}") from None


def _kind(cell_type: type) -> str:
    """What a cell of this type is, by name: "" for a number or None (NaN)."""
    if issubclass(cell_type, bool | np.bool_):
        return "booleans"
    if cell_type is type(None) or issubclass(cell_type, int | float | np.number):
        return ""
    return {str: "strings", list: "lists of another length", dict: "objects"}.get(
        cell_type, cell_type.__name__)


def _plain(value: Any) -> Any:
    """numpy scalars (np.int64 samples, a np.float32 time, np.bool_) as the JSON numbers and
    booleans they are; anything else is not JSON."""
    if isinstance(value, np.generic) and value.dtype.kind in "biuf":
        return value.item()
    raise TypeError(f"a request field of type {type(value).__name__} is not JSON (numbers, "
                    f"booleans and arrays of numbers are)")
