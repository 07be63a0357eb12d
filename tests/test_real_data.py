"""Loading recorded flights: every bad-input case, legacy npz, splits, the shipped MPI data."""

import json
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from datamodules import Flight, RealDataModule
from datamodules.loaders import load_flights, save_legacy_npz

MPI = Path(__file__).resolve().parents[1] / "datamodules/data/mpi_ballgun/trajectories.csv"
HEADER = "trajectory,t,x,y,z\n"


def _csv(tmp_path, body, header=HEADER, name="f.csv"):
    path = tmp_path / name
    path.write_text(header + body)
    return path


def _rows(flight_id, n, t0=0.0, dt=0.01):
    return "".join(f"{flight_id},{t0 + i * dt:.4f},{i},{2 * i},{3 * i}\n" for i in range(n))


def test_a_clean_csv_round_trips(tmp_path):
    flights, ids, _ = load_flights(_csv(tmp_path, _rows("a", 12) + _rows("b", 15, t0=3.0)))
    assert ids == ["a", "b"] and [len(f.times) for f in flights] == [12, 15]
    np.testing.assert_allclose(flights[1].times, np.arange(15) * 0.01, atol=1e-9)  # from 0
    np.testing.assert_allclose(flights[1].positions[:, 2], 3 * np.arange(15))


@pytest.mark.parametrize(
    "content, error, match",
    [
        ("", ValueError, "is empty"),
        (HEADER, ValueError, "no rows"),
        ("trajectory,t,x,y\n" + "a,0,1,2\n", ValueError, r"missing columns \['z'\]"),
        (HEADER + "a,0,1,2,3\na,0.01,1,oops,3\n", ValueError, r"'y' has 1 non-numeric .*line"),
        (HEADER + "a,zero,1,2,3\n", ValueError, r"'t' has 1 non-numeric"),
        (HEADER + "a,0,1,2\n", ValueError, "line 2: 4 cells"),
    ],
)
def test_bad_files_raise_errors_that_name_the_problem(tmp_path, content, error, match):
    path = tmp_path / "bad.csv"
    path.write_text(content)
    with pytest.raises(error, match=match):
        load_flights(path)


def test_missing_file_and_unknown_format(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_flights(tmp_path / "nope.csv")
    (tmp_path / "x.txt").write_text("1")
    with pytest.raises(ValueError, match="unknown data format"):
        load_flights(tmp_path / "x.txt")


def test_repairs_are_counted_in_one_warning(tmp_path):
    rows = _rows("a", 12).splitlines(keepends=True)
    rows[3] = "a,0.03,nan,6,9\n"            # non-finite position → missing
    rows[5] = "a,inf,5,10,15\n"             # non-finite time → dropped
    rows[7], rows[8] = rows[8], rows[7]     # out of order → sorted
    rows.append("a,0.11,11,22,33\n")        # repeated time stamp → kept (averaged on the grid)
    body = "".join(rows) + _rows("short", 4)  # too short → dropped
    with pytest.warns(UserWarning) as caught:
        flights, ids, _ = load_flights(_csv(tmp_path, body))
    text = str(caught[0].message)
    for part in ("1 rows with a non-finite position kept as missing",
                 "1 rows with a non-finite time dropped", "1 flights sorted by time",
                 "1 repeated time stamps", "1 flights with too few observations dropped"):
        assert part in text, part
    (f,) = flights
    assert ids == ["a"] and np.all(np.diff(f.times) >= 0) and len(f.times) == 12
    assert np.isnan(f.positions[3]).all()


def test_a_file_with_no_usable_flight_is_an_error(tmp_path):
    with pytest.raises(ValueError, match="no usable flight"), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        load_flights(_csv(tmp_path, _rows("a", 3)))


def test_an_npz_that_needs_no_pickle_is_not_asked_for_it(tmp_path):
    """Every npz had been called the pickled legacy layout without data.allow_pickle."""
    other = tmp_path / "plain.npz"
    np.savez(other, a=np.zeros(3))
    with pytest.raises(ValueError, match=r"plain.npz is not a readable legacy npz file: it "
                                         r"needs arrays 'Times' and 'X', has \['a'\]"):
        load_flights(other)
    numeric = tmp_path / "numeric.npz"  # equal-length flights: plain float arrays
    t = np.arange(12) * 0.01
    np.savez(numeric, Times=np.stack([t, t]), X=np.random.default_rng(0).normal(size=(2, 12, 3)))
    loaded, ids, _ = load_flights(numeric)
    assert ids == ["0", "1"] and loaded[1].positions.shape == (12, 3)


class _Touches:
    """Unpickled, it creates the file `marker`: whether a load ran pickle shows."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return Path.touch, (self.marker,)


def test_a_pickle_or_npy_file_named_npz_is_refused_without_running_pickle(tmp_path):
    """Any file that numpy reads only with pickle had been called the legacy npz layout, and
    with data.allow_pickle=true unpickled (code run) before being refused."""
    import pickle

    marker = tmp_path / "ran"
    pickled = tmp_path / "pickled.npz"
    pickled.write_bytes(pickle.dumps({"Times": _Touches(marker)}))
    npy = tmp_path / "array.npz"
    with npy.open("wb") as f:
        np.save(f, np.array([_Touches(marker)], dtype=object), allow_pickle=True)
    for path in (pickled, npy):
        for allow in (False, True):
            with pytest.raises(ValueError, match=rf"{path.name} is not a readable legacy npz "
                                                 r"file: it is not an npz archive"):
                load_flights(path, allow_pickle=allow)
    assert not marker.exists()


def test_custom_columns_and_dimensions(tmp_path):
    body = "".join(f"f1,{i * 0.01},{i},{-i}\n" for i in range(11))
    flights, _, _ = load_flights(_csv(tmp_path, body, header="id,time,u,v\n"), id_column="id",
                              time_column="time", position_columns=["u", "v"])
    assert flights[0].positions.shape == (11, 2)


def test_legacy_npz_needs_the_pickle_flag(tmp_path):
    flights = [Flight(np.arange(n) * 0.01, np.random.default_rng(n).normal(size=(n, 3)))
               for n in (12, 20)]
    path = tmp_path / "legacy.npz"
    save_legacy_npz(path, flights)
    with pytest.raises(ValueError, match="allow_pickle=true"):
        load_flights(path)
    loaded, ids, _ = load_flights(path, allow_pickle=True)
    assert ids == ["0", "1"]
    for a, b in zip(flights, loaded, strict=True):
        np.testing.assert_array_equal(a.positions, b.positions)
        np.testing.assert_allclose(a.times, b.times)


def test_the_shipped_mpi_recordings_load_with_their_table_and_rates():
    with pytest.warns(UserWarning, match="7 repeated time stamps"):
        flights, ids, _ = load_flights(MPI)
    assert len(flights) == 158 and len(set(ids)) == 158
    z_min = np.median([np.nanmin(f.positions[:, 2]) for f in flights])
    assert 0.77 < z_min < 0.83  # the table is near 0.79 m, not 0


def _dm(**kw):
    return RealDataModule(path=str(MPI), rate_hz=100.0, **kw)


def test_splits_are_reproducible_and_disjoint(tmp_path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        a, b, c = _dm(seed=0), _dm(seed=0), _dm(seed=1)
        for dm in (a, b, c):
            dm.setup()
    sa, sb, sc = a.split(), b.split(), c.split()
    assert sa == sb and sa["test"] != sc["test"]
    assert len(sa["test"]) == 32 and len(sa["val"]) == 13 and len(sa["train"]) == 113
    assert not set(sa["test"]) & set(sa["train"] + sa["val"])
    # a saved split gives exactly those test flights back, whatever the seed
    path = tmp_path / "split.json"
    path.write_text(json.dumps(sa))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        d = _dm(seed=5, split_file=str(path))
        d.setup()
    assert d.split()["test"] == sa["test"]
    path.write_text(json.dumps({"test": ["not-a-flight"]}))
    with pytest.raises(ValueError, match="not in the data"), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        _dm(split_file=str(path)).setup()


def test_real_training_saves_the_split_with_the_run(make_cfg, tmp_path):
    from tvae.train import train

    cfg = make_cfg("data=real", f"data.path={MPI}", "debug=tiny", "test=false",
                   "data.rotation_deg=45", "data.translation=[0.6,0.8,0.0]")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        train(cfg)
    # the split, written beside the checkpoints first, had made Lightning warn on every fresh
    # run that the checkpoint folder "exists and is not empty"
    assert not [w for w in caught if "exists and is not empty" in str(w.message)]
    split = json.loads((tmp_path / "run" / "split.json").read_text())
    assert len(split["test"]) == 32
    import mlflow

    client = mlflow.MlflowClient(f"sqlite:///{tmp_path}/mlruns/mlflow.db")
    run = client.search_runs([client.get_experiment_by_name("train").experiment_id])[0]
    assert {"split.json", "load_summary.json"} <= {a.path for a in
                                                    client.list_artifacts(run.info.run_id)}
    summary = json.loads(Path(client.download_artifacts(run.info.run_id, "load_summary.json",
                                                        str(tmp_path))).read_text())
    assert summary["flights_kept"] == 158 and summary["rate_found_hz"] == pytest.approx(100.0)
    assert run.data.metrics["data/flights_kept"] == 158
    assert run.data.metrics["data/outliers"] == 0


def test_eval_and_calibration_refuse_flights_the_model_has_seen(make_cfg, tmp_path):
    """A model trained with data.seed=0 scored on data.seed=1's test flights would be scored
    on flights it trained on (and calibrated on its test flights): errors naming them. The
    split comes from split.json in the run folder, or from the MLflow run for a checkpoint
    kept elsewhere; the model's own split passes."""
    import shutil

    from omegaconf import open_dict

    from tvae.calibration import calibrate
    from tvae.eval import evaluate
    from tvae.heldout import SeenFlightsError
    from tvae.train import train

    data = ["data=real", f"data.path={MPI}"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        train(make_cfg(*data, "debug=tiny", "test=false", "data.windows_per_epoch=16",
                       "trainer.max_epochs=1"))
    ckpt = tmp_path / "run" / "checkpoints" / "best.ckpt"
    alone = tmp_path / "alone" / "checkpoints" / "best.ckpt"  # no split.json beside it
    alone.parent.mkdir(parents=True)
    shutil.copy(ckpt, alone)
    uri = f"sqlite:///{tmp_path}/mlruns/mlflow.db"
    quick = ["given=[10]", "latency_calls=1", "bootstrap.resamples=100", "log_to_mlflow=false",
             f"tracking_uri={uri}"]
    for model in (ckpt, alone):
        with pytest.raises(SeenFlightsError, match=r"of the 32 flights scored here are the "
                                                   r"model's train or val flights"):
            evaluate(make_cfg(f"ckpt={model}", *data, "data.seed=1", *quick,
                              config_name="eval"))
    assert evaluate(make_cfg(f"ckpt={ckpt}", *data, *quick, config_name="eval"))["n_flights"]
    with pytest.raises(SeenFlightsError, match="to fit the calibration on are the model's "
                                               "train or test flights"):
        calibrate(make_cfg(f"ckpt={ckpt}", *data, "data.seed=1", f"out={tmp_path / 'c.ckpt'}",
                           config_name="calibrate"))
    with pytest.raises(SeenFlightsError, match="to fit the anchor's blend on are the model's "
                                               "train or test flights"):
        calibrate(make_cfg(f"ckpt={ckpt}", *data, "data.seed=1", "temperature=1.0",
                           "anchor.enabled=true", f"out={tmp_path / 'c.ckpt'}",
                           config_name="calibrate"))
    assert not (tmp_path / "c.ckpt").exists()

    # what a fine-tuning run keeps of the model it starts from: by path or by MLflow run id
    from tvae.checkpoint import read_checkpoint
    from tvae.heldout import pretrained_split

    saved = json.loads((tmp_path / "run" / "split.json").read_text())
    run_id = read_checkpoint(ckpt)["mlflow_run_id"]
    assert pretrained_split(str(ckpt), uri) == pretrained_split(run_id, uri) == saved
    assert pretrained_split(str(ckpt), None) == saved  # the run folder's, no store needed

    # resuming the run on another split would train on its test flights
    with pytest.raises(SeenFlightsError, match=r"the data splits its flights otherwise than "
                                               r"the model's run did .*its train, val, test"):
        train(make_cfg(*data, "data.seed=1", "debug=tiny", "trainer.max_epochs=2",
                       f"ckpt_path={tmp_path / 'run/checkpoints/last.ckpt'}"))
    # and `tvae-train` says so in one line (it had printed the traceback up to the check)
    out = subprocess.run([sys.executable, "-m", "tvae.train", *data, "data.seed=1", "debug=tiny",
                          "logger=none", f"paths.root_dir={tmp_path / 'cli'}",
                          f"ckpt_path={tmp_path / 'run/checkpoints/last.ckpt'}"],
                         capture_output=True, text=True, cwd=tmp_path)
    assert out.returncode == 1
    assert "tvae-train: ckpt_path=" in out.stderr and "its train, val, test" in out.stderr
    assert "Traceback" not in out.stderr and 'File "' not in out.stderr, out.stderr[-3000:]

    # the same recordings elsewhere (another machine, a copy) are known by their digest
    copy = tmp_path / "copy.csv"
    shutil.copy(MPI, copy)
    with pytest.raises(SeenFlightsError, match="scored here are the model's train or val"):
        evaluate(make_cfg(f"ckpt={ckpt}", "data=real", f"data.path={copy}", "data.seed=1",
                          *quick, config_name="eval"))
    # a model fine-tuned (with its own split, data.seed=1) from the first one: its test
    # flights are seed 1's, but the pre-trained weights learned on seed 0's training flights
    tuned = make_cfg(*data, "data.seed=1", "debug=tiny", "test=false",
                     "data.windows_per_epoch=16", "trainer.max_epochs=1",
                     f"model.init_from={ckpt}")
    with open_dict(tuned):
        tuned.paths.output_dir = str(tmp_path / "tuned")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        train(tuned)
    with pytest.raises(SeenFlightsError, match=r"are the pre-trained model's \(model.init_from"
                                               r"\) train or val flights"):
        evaluate(make_cfg(f"ckpt={tmp_path / 'tuned/checkpoints/best.ckpt'}", *data,
                          "data.seed=1", *quick, config_name="eval"))
    # resumed once the pre-trained file is gone, from its last.ckpt copied on its own, it
    # keeps that record (its run's split.json in MLflow)
    elsewhere = tmp_path / "elsewhere" / "last.ckpt"
    elsewhere.parent.mkdir()
    shutil.copy(tmp_path / "tuned/checkpoints/last.ckpt", elsewhere)
    with open_dict(tuned):
        tuned.model.init_from = str(tmp_path / "moved-away.ckpt")
        tuned.trainer.max_epochs = 2
        tuned.ckpt_path = str(elsewhere)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        train(tuned)
    assert json.loads((elsewhere.parent / "split.json").read_text())["pretrained"] == saved


def test_a_run_folder_used_again_keeps_each_runs_split_and_checkpoint(make_cfg, tmp_path):
    """A second run in a first one's folder sets the first's checkpoints aside. Its split.json
    had stayed behind, overwritten by the second's: the first model was then scored on its own
    training flights without a word. Its MLflow run's best_checkpoint tag still named the
    path, now the second model's. And a start that failed had already moved them."""
    from tvae.checkpoint import read_checkpoint
    from tvae.eval import evaluate, resolve_model
    from tvae.heldout import SeenFlightsError, run_split
    from tvae.train import train

    data = ["data=real", f"data.path={MPI}"]
    tiny = ["debug=tiny", "test=false", "data.windows_per_epoch=16", "trainer.max_epochs=1"]
    folder = tmp_path / "run" / "checkpoints"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        train(make_cfg(*data, *tiny))
        first = read_checkpoint(folder / "best.ckpt")["mlflow_run_id"]
        split = json.loads((tmp_path / "run" / "split.json").read_text())
        with pytest.raises(ValueError, match="no such run"):
            train(make_cfg(*data, *tiny, "data.seed=1",
                           "logger.mlflow.run_id=0123456789abcdef0123456789abcdef"))
        assert (folder / "best.ckpt").is_file() and not folder.with_name(
            "checkpoints.previous-1").exists()
        train(make_cfg(*data, *tiny, "data.seed=1"))
    aside = folder.with_name("checkpoints.previous-1")
    assert json.loads((aside / "split.json").read_text()) == split
    # one set aside by code that left its split behind: the run folder's is not its own
    (aside / "split.json").unlink()
    assert run_split(aside / "best.ckpt") is None
    assert json.loads((folder / "split.json").read_text())["seed"] == 1
    uri = f"sqlite:///{tmp_path}/mlruns/mlflow.db"
    with pytest.raises(SeenFlightsError, match="scored here are the model's train or val"):
        evaluate(make_cfg(f"ckpt={aside / 'best.ckpt'}", *data, "data.seed=1", "given=[10]",
                          "latency_calls=1", "log_to_mlflow=false", f"tracking_uri={uri}",
                          config_name="eval"))
    ckpt, run_id = resolve_model(first, uri)
    assert run_id == first and read_checkpoint(ckpt)["mlflow_run_id"] == first
    # a run on simulated data (no split) after it leaves no split.json of another run there
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        train(make_cfg("debug=tiny", "data.n_train=40", "data.n_test=8", "test=false"))
    assert not (tmp_path / "run" / "split.json").exists()
    assert json.loads((folder.with_name("checkpoints.previous-2") / "split.json")
                      .read_text())["seed"] == 1


def test_an_edited_recordings_file_is_still_the_same_recordings():
    """Its digest changed (a stray row dropped), its path and flight ids did not: still
    checked; a copy elsewhere is known by its digest."""
    from tvae.heldout import SeenFlightsError, check_same_split, check_unseen

    model = ({"train": ["a", "b"], "val": ["c"], "test": ["d"], "source": "/data/rec.csv",
              "source_sha256": "old"}, "/runs/1/split.json")
    edited = {"train": ["a"], "val": ["c"], "test": ["b", "d"], "source": "/data/rec.csv",
              "source_sha256": "new"}
    with pytest.raises(SeenFlightsError, match="1 of the 2 flights scored here"):
        check_unseen(model, edited, edited["test"], ("train", "val"), "scored here")
    with pytest.raises(SeenFlightsError, match="its train, test flights differ"):
        check_same_split(model, edited, "ckpt_path=x")
    copy = {**edited, "source": "/elsewhere/copy.csv", "source_sha256": "old"}
    with pytest.raises(SeenFlightsError):
        check_unseen(model, copy, copy["test"], ("train", "val"), "scored here")
    other = {**edited, "source": "/elsewhere/other.csv"}  # other recordings: ids name others
    check_unseen(model, other, other["test"], ("train", "val"), "scored here")
