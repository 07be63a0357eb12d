"""Round-trip latency of `tvae-serve` on loopback at a fixed request rate (prints, asserts
nothing). Starts the server in a subprocess on a free 127.0.0.1 port and always stops it.

    python bench/serve_roundtrip.py                    # 100 requests/s, 1000 requests, <= 30 s
    python bench/serve_roundtrip.py --ckpt best.ckpt --rate 180 --count 2000

The query is bench/latency.py's (30 given observations, the rest of the horizon, 30 samples);
the in-process `predict` of the same model is timed first, for the cost of the transport.
"""

from __future__ import annotations

import argparse
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from models import data_spec, flight, time_calls, write_checkpoint  # noqa: E402

from tvae.client import Client  # noqa: E402
from tvae.predictor import load_predictor  # noqa: E402


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--ckpt", help="a trained checkpoint (default: random-weight TVAE)")
    parser.add_argument("--rate", type=float, default=100.0, help="requests per second")
    parser.add_argument("--count", type=int, default=1000, help="requests at most")
    parser.add_argument("--seconds", type=float, default=30.0, help="time limit")
    parser.add_argument("--given", type=int, default=30)
    parser.add_argument("--samples", type=int, default=30)
    parser.add_argument("--encoding", choices=("binary", "json"), default="json",
                        help="the replies' encoding (see tvae.serve)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    times, obs = flight()
    with tempfile.TemporaryDirectory() as tmp:
        ckpt = Path(args.ckpt) if args.ckpt else write_checkpoint("tvae", Path(tmp) / "t.ckpt",
                                                                 data_spec())
        p = load_predictor(ckpt)
        t, y = times[: args.given], obs[: args.given]
        pred = times[0] + np.arange(args.given, p.n_steps) * p.dt
        local = time_calls(lambda: p.predict(t, y, pred, n_samples=args.samples), 200)
        endpoint = f"tcp://127.0.0.1:{_free_port()}"
        server = subprocess.Popen([sys.executable, "-m", "tvae.serve", f"ckpt={ckpt}",
                                   f"endpoint={endpoint}"], stdout=subprocess.PIPE, text=True)
        try:
            if "listening" not in server.stdout.readline():
                raise RuntimeError("tvae-serve did not start")
            rtt = _round_trips(endpoint, t, y, pred, args)
        finally:
            server.terminate()
            server.wait(timeout=10)
    print(f"in-process predict: median {np.median(local):.3f} ms  p99 "
          f"{np.percentile(local, 99):.3f} ms")
    print(f"tvae-serve round trip at {args.rate:g} requests/s, {len(rtt)} requests, "
          f"{args.encoding} replies: p50 {np.percentile(rtt, 50):.3f} ms  p99 "
          f"{np.percentile(rtt, 99):.3f} ms  (transport + encoding: "
          f"{np.median(rtt) - np.median(local):.3f} ms at the median)")


def _round_trips(endpoint: str, t, y, pred, args) -> np.ndarray:
    """Requests at a fixed rate (each starts on its tick), bounded in count and time."""
    out = []
    with Client(endpoint, timeout_ms=5000, encoding=args.encoding) as client:
        for _ in range(10):  # warm-up
            client.predict(t, y, pred, n_samples=args.samples)
        start = time.perf_counter()
        for i in range(args.count):
            tick = start + i / args.rate
            if tick - start > args.seconds:
                break
            time.sleep(max(0.0, tick - time.perf_counter()))
            sent = time.perf_counter()
            client.predict(t, y, pred, n_samples=args.samples)
            out.append(time.perf_counter() - sent)
    return np.array(out) * 1e3


if __name__ == "__main__":
    main()
