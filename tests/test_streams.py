"""Unseeded predictions continue one OS-seeded stream; copies and forked workers get their own."""

import copy
import os
import pickle
import signal

import numpy as np
import pytest
import torch

from tests.test_baselines import _physics_predictor
from tvae.forecaster import build_forecaster
from tvae.predictor import Predictor
from tvae.streams import numpy_stream, torch_stream

STREAMS = {
    "numpy": (numpy_stream, lambda gen: gen.standard_normal(4)),
    "torch": (lambda: torch_stream("cpu"), lambda gen: torch.randn(4, generator=gen).numpy()),
}


def _forked_draw(stream, draw) -> np.ndarray:
    """What a forked child draws from `stream` (inherited with the parent's state)."""
    read, write = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: draw, send, leave without running the parent's atexit hooks
        os.write(write, draw(stream.get()).tobytes())
        os._exit(0)
    os.close(write)
    data = os.read(read, 1024)
    os.close(read)
    os.waitpid(pid, 0)
    return np.frombuffer(data, dtype=np.float64 if len(data) == 32 else np.float32)


@pytest.mark.parametrize("kind", list(STREAMS))
def test_a_stream_continues_and_copies_or_forks_draw_their_own(kind):
    make, draw = STREAMS[kind]
    stream = make()
    gen = stream.get()
    assert stream.get() is gen  # one stream, seeded once
    first, second = draw(gen), draw(stream.get())
    assert not np.array_equal(first, second)
    for clone in (copy.deepcopy(stream), pickle.loads(pickle.dumps(stream))):
        assert not np.array_equal(draw(clone.get()), draw(copy.deepcopy(stream.get())))
    child = _forked_draw(stream, draw)
    assert len(child) == 4 and not np.array_equal(child, draw(stream.get()))


def test_a_forked_worker_predicts_instead_of_hanging(predictor):
    """After a parallel torch operation in the parent, a forked child's first one had hung
    for good (torch's OpenMP pool does not survive fork): a multiprocessing Pool of
    predictors never answered."""
    big = torch.randn(256, 256)
    big @ big  # the parent's thread pool in use
    times = np.arange(30) / 180
    obs = np.c_[0.1 * times, 1.0 + 3 * times, 0.5 + 2 * times - 4.9 * times**2]
    read, write = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: predict and multiply, or be killed by the alarm
        signal.alarm(30)
        f = predictor.predict(times, obs, times[-1:] + 0.1, seed=1)
        big @ big
        os.write(write, f"{torch.get_num_threads()} {f.mean.shape}".encode())
        os._exit(0)
    os.close(write)
    _, status = os.waitpid(pid, 0)
    answer = os.read(read, 1024).decode()
    os.close(read)
    assert os.waitstatus_to_exitcode(status) == 0, f"the child ended by {status}"
    assert answer == "1 (1, 3)"


def test_copied_predictors_do_not_repeat_each_others_unseeded_samples(predictor):
    times = np.arange(30) / 180
    obs = np.c_[0.1 * times, 1.0 + 3 * times, 0.5 + 2 * times - 4.9 * times**2]
    for p in (predictor, _physics_predictor()):  # a torch and a numpy stream
        p.predict(times, obs, times[-1:] + 0.1)  # the stream exists before the copy
        clone = copy.deepcopy(p)
        a, b = (q.predict(times, obs, times[-1:] + 0.1).samples for q in (p, clone))
        assert not np.array_equal(a, b)
        seeded = [q.predict(times, obs, times[-1:] + 0.1, seed=4).samples for q in (p, clone)]
        np.testing.assert_array_equal(*seeded)


def test_unseeded_lstm_samples_ignore_torchs_global_seed_and_copies_draw_their_own():
    """The LSTM draws its step noise itself: unseeded, from a stream of its own (a
    `FreshStream`, reseeded in forked workers: tested above), so neither a torch.manual_seed
    elsewhere nor a copy repeats its samples."""
    p = Predictor(build_forecaster("lstm", {"n_steps": 40, "dim": 3, "dt": 0.01,
                                            "loc": [0, 0, 0], "scale": [1, 1, 1],
                                            "hidden_size": 8}), "lstm")
    times = np.arange(10) * 0.01
    obs = np.c_[times, 1.0 + times, 0.5 - times]
    draws = []
    for q in (p, p, copy.deepcopy(p)):
        torch.manual_seed(0)
        draws.append(q.predict(times, obs, [0.2, 0.3], n_samples=4).samples)
    assert not np.array_equal(draws[0], draws[1]) and not np.array_equal(draws[1], draws[2])
    np.testing.assert_array_equal(*(p.predict(times, obs, [0.2], seed=3).samples
                                    for _ in range(2)))
