"""tvae-export: the ONNX model equals the torch network and loads with the same contract."""

import json

import numpy as np
import pytest
import torch

import tvae
from tvae.export import CHECKSUM_KEY, METADATA_KEYS, export_onnx, main

pytest.importorskip("onnxruntime")


@pytest.fixture(scope="module")
def exported(tiny_run, tmp_path_factory):
    out = tmp_path_factory.mktemp("onnx") / "tiny.onnx"
    main([f"ckpt={tiny_run['ckpt']}", f"out={out}"])
    return out


@pytest.fixture(scope="module")
def query():
    from datamodules.simulator import BallSimulator

    f = BallSimulator().simulate(1, seed=9)[0]
    return f.times[:25], f.positions[:25], f.times[25:80:3]


def test_the_graph_equals_the_torch_sampling_path_for_the_same_latents(tiny_run, exported):
    torch_p = tvae.load_predictor(tiny_run["ckpt"])
    net = torch_p.forecaster
    onnx_f = tvae.load_predictor(exported).forecaster
    gen = torch.Generator().manual_seed(0)
    values = torch.randn((3, net.n_steps, 3), generator=gen)
    mask = torch.rand((3, net.n_steps), generator=gen) < 0.3
    eps = torch.randn((7, 3, net.latent_dim), generator=gen)  # other sizes than at export
    with torch.no_grad():
        want = net.sampler().sample_steps(values * mask[..., None], mask, eps)
    got = onnx_f.sample_steps(values * mask[..., None], mask, eps)
    assert got.shape == (7, 3, net.n_steps, 3)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)


def test_onnx_predictor_has_the_same_contract(tiny_run, exported, query):
    a = tvae.load_predictor(tiny_run["ckpt"]).predict(*query, n_samples=10, seed=3)
    p = tvae.load_predictor(exported)
    b = p.predict(*query, n_samples=10, seed=3)
    np.testing.assert_allclose(b.samples, a.samples, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(b.noise_var, a.noise_var, rtol=1e-6)
    times, obs, pred = query
    with pytest.raises(ValueError, match="past the horizon"):
        p.predict(times, obs, times[:1] + 5.0)
    with pytest.raises(ValueError, match="obs must have shape"):
        p.predict(times, obs[:, :2], pred)


def test_metadata_describes_grid_scaling_and_noise(tiny_run, exported):
    import onnx

    meta = {e.key: json.loads(e.value) for e in onnx.load(str(exported)).metadata_props}
    assert set(METADATA_KEYS) <= set(meta)
    cfg = tvae.load_predictor(tiny_run["ckpt"]).config
    assert meta["n_steps"] == cfg.n_steps and meta["dt"] == cfg.dt
    assert meta["loc"] == list(cfg.loc) and meta["scale"] == list(cfg.scale)
    assert len(meta["noise_var"]) == 3 and "eps (S, B, Z)" in meta["signature"]


def test_bad_files_and_options(tmp_path, exported):
    with pytest.raises(FileNotFoundError):
        tvae.load_predictor(tmp_path / "missing.onnx")
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"not onnx")
    with pytest.raises(ValueError, match="is not an ONNX model"):
        tvae.load_predictor(junk)
    with pytest.raises(ValueError, match="float32 on the CPU"):
        tvae.load_predictor(exported, dtype="bfloat16")
    with pytest.raises(SystemExit, match="missing argument"):
        main([f"ckpt={exported}"])
    with pytest.raises(SystemExit, match="unknown argument"):
        main(["ckpt=a", "out=b", "colour=red"])


@pytest.mark.parametrize("args, match", [
    (["ckpt={missing}", "out={out}"], r"^tvae-export: no checkpoint file at "),
    (["ckpt={ckpt}", "out={out}", "opset=abc"], r"^tvae-export: opset must be an integer"),
    (["ckpt={ckpt}", "out={out}", "opset=5"], r"^tvae-export: opset must be in \[13, "),
    (["ckpt={ckpt}", "out={tmp}/x.txt"], r"^tvae-export: out must name a \*\.onnx file"),
    (["ckpt={ckpt}", "out=/proc/no/x.onnx"], r"^tvae-export: .*/proc/no"),
])
def test_export_command_errors_are_one_line(tiny_run, tmp_path, args, match):
    """Bad arguments end the command with one line naming them, not a traceback (nor the
    graph torch prints when its exporter lacks an opset)."""
    values = {"missing": tmp_path / "missing.ckpt", "out": tmp_path / "x.onnx",
              "ckpt": tiny_run["ckpt"], "tmp": tmp_path}
    with pytest.raises(SystemExit, match=match) as done:
        main([a.format(**values) for a in args])
    assert "\n" not in str(done.value.code)


def test_export_command_help(capsys):
    with pytest.raises(SystemExit) as done:
        main(["--help"])
    assert done.value.code == 0 and "tvae-export ckpt=<checkpoint>" in capsys.readouterr().out


def test_an_onnx_predictor_copies_and_pickles(exported, query):
    """As a checkpoint's predictor does: the copy runs its own session of the same model,
    even once the file is gone, and draws its own unseeded samples."""
    import copy
    import pickle
    import shutil

    moved = exported.with_name("moved.ONNX")  # the suffix in any case
    shutil.copy(exported, moved)
    p = tvae.load_predictor(moved)
    moved.unlink()
    for clone in (copy.deepcopy(p), pickle.loads(pickle.dumps(p))):
        assert clone.forecaster.session is not p.forecaster.session
        np.testing.assert_array_equal(clone.predict(*query, seed=3).samples,
                                      p.predict(*query, seed=3).samples)
        assert not np.array_equal(clone.predict(*query).samples, p.predict(*query).samples)


@pytest.mark.parametrize("key, value, match", [
    ("tvae_format", "{bad", "is not a tvae ONNX export"),
    ("config", None, "metadata entry 'config' is missing"),
    ("config", "[1, 2]", "metadata entry 'config' is missing or not a JSON dict"),
    ("noise_var", "[1.0]", r"'noise_var' has shape \(1,\), not \(3,\)"),
])
def test_damaged_metadata_is_named(tmp_path, exported, key, value, match):
    import onnx

    model = onnx.load(str(exported))
    entries = [(e.key, e.value) for e in model.metadata_props if e.key != key]
    del model.metadata_props[:]
    for k, v in [*entries, *([] if value is None else [(key, value)])]:
        entry = model.metadata_props.add()
        entry.key, entry.value = k, v
    damaged = tmp_path / "damaged.onnx"
    onnx.save(model, str(damaged))
    with pytest.raises(ValueError, match=match) as err:
        tvae.load_predictor(damaged)
    assert str(damaged) in str(err.value)


def test_a_missing_optional_runtime_names_its_extra():
    from tvae.extras import optional_module

    with pytest.raises(ImportError, match=r"'onnx' extra \(pip install -e '\.\[onnx\]'"):
        optional_module("no_such_runtime_here", "onnx")


def test_damaged_weights_or_a_missing_checksum_are_errors_not_other_forecasts(tmp_path,
                                                                               exported):
    """ONNX Runtime runs a model whose weight bytes were damaged without a word: the export's
    SHA-256 (in its metadata) catches it, and a file without one is refused."""
    import onnx

    data = bytearray(exported.read_bytes())
    middle = len(data) // 2  # inside the weights: the graph and metadata are small
    data[middle:middle + 64] = bytes(b ^ 0xFF for b in data[middle:middle + 64])
    damaged = tmp_path / "flipped.onnx"
    damaged.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="flipped.onnx is damaged: its bytes do not match"):
        tvae.load_predictor(damaged)
    model = onnx.load(str(exported))
    entries = [(e.key, e.value) for e in model.metadata_props if e.key != CHECKSUM_KEY]
    del model.metadata_props[:]
    for k, v in entries:
        entry = model.metadata_props.add()
        entry.key, entry.value = k, v
    unsigned = tmp_path / "unsigned.onnx"
    onnx.save(model, str(unsigned))
    with pytest.raises(ValueError, match="carries no checksum"):
        tvae.load_predictor(unsigned)


def test_export_takes_a_checkpoint_not_an_export_and_eval_says_so_too(tmp_path, exported):
    with pytest.raises(ValueError, match="is already an ONNX export: tvae-export takes"):
        export_onnx(exported, tmp_path / "again.onnx")
    from tvae.checkpoint import read_checkpoint

    with pytest.raises(ValueError, match="is an ONNX export, not a tvae checkpoint"):
        read_checkpoint(exported)  # (what tvae-eval, -compare and -calibrate read)
    with pytest.raises(TypeError, match="load_predictor takes a path"):
        tvae.load_predictor(None)
