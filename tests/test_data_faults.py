"""Recorded data under bad input: each fault is an error naming the file and the problem, or a
counted repair; per-axis settings match D; gross outliers never reach the standardisation."""

import json
import logging
import math
import re
import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from datamodules import Flight, FlightDataModule, RealDataModule, SimDataModule
from datamodules.flights import OutlierFence
from datamodules.loaders import load_flights

HEADER = "trajectory,t,x,y,z\n"


def _rows(flight_id, n, dt=0.01, scale=1.0, t0=0.0):
    """n rows of a slow straight flight (positions within a metre), times in units of `scale`."""
    return "".join(f"{flight_id},{(t0 + i * dt) / scale!r},{0.01 * i},{0.02 * i},{1 + 0.01 * i}\n"
                   for i in range(n))


def _flights_csv(tmp_path, n_flights=10, n=40, scale=1.0, extra="", name="f.csv"):
    path = tmp_path / name
    path.write_text(HEADER + "".join(_rows(f"f{k}", n, scale=scale) for k in range(n_flights))
                    + extra)
    return path


def _quiet(fn, *args, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return fn(*args, **kwargs)


def _dm(path, **kw):
    kw = {"rate_hz": 100.0, "horizon": 0.3, "batch_size": 4, "windows_per_epoch": 8, **kw}
    return RealDataModule(path=str(path), **kw)


# --- unreadable files: the error names the file and the likely cause --------------------------
def _parquet_bytes(tmp_path):
    import pandas as pd

    path = tmp_path / "good.parquet"
    pd.DataFrame({"trajectory": ["a"] * 12, "t": np.arange(12) * 0.01, "x": 0.0, "y": 0.0,
                  "z": 1.0}).to_parquet(path)
    return path.read_bytes()


@pytest.mark.parametrize(
    "name, content, match",
    [
        ("utf16.csv", lambda _: (HEADER + _rows("a", 12)).encode("utf-16"), "UTF-16"),
        ("utf16le.csv", lambda _: (HEADER + _rows("a", 12)).encode("utf-16-le"), "NUL bytes"),
        ("latin1.csv", lambda _: (HEADER + _rows("café", 12)).encode("latin-1"),
         r"line 2: byte 0xe9 is not UTF-8.*latin-1"),
        ("binary.csv", lambda _: bytes(range(256)) * 8, "binary"),
        ("semicolons.csv", lambda _: (HEADER + _rows("a", 12)).replace(",", ";").encode(),
         r"delimiter looks wrong.*\['trajectory;t;x;y;z'\]"),
        ("tabs.csv", lambda _: (HEADER + _rows("a", 12)).replace(",", "\t").encode(),
         "delimiter looks wrong"),
        ("corrupt.parquet", lambda tmp: _parquet_bytes(tmp)[:300], "not a readable Parquet"),
        ("text.parquet", lambda _: (HEADER + _rows("a", 12)).encode(), "not a readable Parquet"),
        ("garbage.npz", lambda _: b"not a zip archive at all", "not a readable legacy npz"),
        # an unclosed quote: the csv module reads the rest as one cell (its traceback had no
        # file name), past its size limit in a long file, else a row of too few cells
        ("quote.csv", lambda _: (HEADER + _rows("a", 3) + 'a,"0.03,0,0,1\n' + _rows("a", 9000)
                                 ).encode(),
         r"line 5: field larger than field limit .*a quote \" opened in that row"),
        ("short_quote.csv", lambda _: (HEADER + _rows("a", 3) + 'a,"0.03,0,0,1\n'
                                       + _rows("a", 5)).encode(),
         r"lines 5-10 \(one row: a quoted cell spans them\): 2 cells, header has 5"),
    ],
)
def test_unreadable_files_are_errors_that_name_the_file_and_cause(tmp_path, name, content,
                                                                     match):
    path = tmp_path / name
    path.write_bytes(content(tmp_path))
    with pytest.raises(ValueError, match=match) as caught:
        load_flights(path, allow_pickle=True)
    assert str(path) in str(caught.value)


def test_a_utf8_byte_order_mark_is_skipped(tmp_path):
    path = tmp_path / "bom.csv"
    path.write_text(HEADER + _rows("a", 12), encoding="utf-8-sig")
    flights, ids, report = load_flights(path)
    assert ids == ["a"] and len(flights[0].times) == 12 and not report.repairs


# --- empty cells: missing positions, dropped rows, counted ---------------------------------------
def test_empty_cells_are_missing_positions_or_dropped_times(tmp_path):
    rows = _rows("a", 14).splitlines(keepends=True)
    rows[2] = "a,0.02,,0.04,1.02\n"   # empty x → missing observation
    rows[4] = "a,0.04, ,,\n"         # blank cells → missing observation
    rows[6] = "a,,0.06,0.12,1.06\n"   # empty time → row dropped
    with pytest.warns(UserWarning, match="2 rows with a non-finite position kept as missing"):
        (f,), _, report = load_flights(_csv(tmp_path, "".join(rows)))
    assert report.repairs == {"rows with a non-finite position kept as missing": 2,
                              "rows with a non-finite time dropped": 1}
    assert len(f.times) == 13 and np.isnan(f.positions[[2, 4]]).all()
    assert np.isfinite(np.delete(f.positions, [2, 4], axis=0)).all()
    summary = report.summary()
    assert (summary["rows"], summary["rows_kept"], summary["flights_repaired"]) == (14, 13, 1)


def test_a_parquet_row_without_an_id_is_an_error_not_a_flight_named_none(tmp_path):
    import pandas as pd

    ids = ["a"] * 12 + ["b"] * 12
    ids[5] = ids[17] = None
    path = tmp_path / "null_ids.parquet"
    pd.DataFrame({"trajectory": ids, "t": np.arange(24) * 0.01, "x": 0.0, "y": 0.0,
                  "z": 1.0}).to_parquet(path)
    with pytest.raises(ValueError, match=r"2 rows have no 'trajectory' \(rows \[6, 18\];"):
        load_flights(path)


def test_parquet_nulls_are_missing_too(tmp_path):
    import pandas as pd

    x = np.arange(12) * 0.01
    x[3] = np.nan
    t = list(np.arange(12) * 0.01)
    t[5] = None
    path = tmp_path / "nulls.parquet"
    pd.DataFrame({"trajectory": ["a"] * 12, "t": t, "x": x, "y": 0.0, "z": 1.0}).to_parquet(path)
    with pytest.warns(UserWarning):
        (f,), _, report = load_flights(path)
    assert report.repairs == {"rows with a non-finite position kept as missing": 1,
                              "rows with a non-finite time dropped": 1}
    assert len(f.times) == 11 and np.isnan(f.positions[3]).all()


def _csv(tmp_path, body, name="f.csv"):
    path = tmp_path / name
    path.write_text(HEADER + body)
    return path


# --- time units and the rate check -----------------------------------------------------------
@pytest.mark.parametrize("unit, scale", [("ms", 1e-3), ("us", 1e-6), ("ns", 1e-9)])
def test_times_in_another_unit_stop_with_the_unit_to_set(tmp_path, unit, scale):
    path = _flights_csv(tmp_path, scale=scale)
    with pytest.raises(ValueError, match=rf"median time step .* {unit}; set data.time_unit={unit}"):
        _quiet(_dm(path).setup)
    dm = _dm(path, time_unit=unit)
    _quiet(dm.setup)
    np.testing.assert_allclose(dm.test_flights[0].times, np.arange(40) * 0.01, atol=1e-9)
    assert dm.load_summary()["rate_found_hz"] == pytest.approx(100.0)


@pytest.mark.parametrize(
    "rate_hz, time_unit, match",
    [
        (2.0, "s", r"rate_hz=2 expects .*set data.rate_hz to the recording's rate \(about 100 Hz"),
        (1e5, "s", r"the times look like ms; set data.time_unit=ms"),  # 1e5 Hz grid: step 1e-5 s
        (100.0, "ms", r"is 0.01 ms \(data.time_unit=ms\).*look like s; set data.time_unit=s"),
    ],
)
def test_a_rate_far_from_the_recordings_is_an_error(tmp_path, rate_hz, time_unit, match):
    path = _flights_csv(tmp_path)
    with pytest.raises(ValueError, match=match):
        _quiet(_dm(path, rate_hz=rate_hz, horizon=0.3 * 100 / rate_hz, time_unit=time_unit)
               .setup)


def test_an_unknown_time_unit_fails_when_the_datamodule_is_built(tmp_path):
    with pytest.raises(ValueError, match=r"time_unit must be one of \['s', 'ms', 'us', 'ns'\]"):
        _dm(tmp_path / "any.csv", time_unit="min")


class _Given(FlightDataModule):
    """Flights handed in directly: the base class's checks on its own."""

    name = "given"

    def __init__(self, flights: list[Flight], **kwargs) -> None:
        super().__init__(dim=3, **kwargs)
        self.given = flights

    def load_flights(self):
        return self.given[:-2], self.given[-2:]


def test_windows_with_nothing_to_score_are_an_error_not_a_silent_run():
    # one observation every 10 s on a 100 Hz grid: each 0.3 s window holds one observation
    sparse = [Flight(np.arange(12) * 10.0, np.ones((12, 3))) for _ in range(8)]
    with pytest.raises(ValueError, match="no validation window holds two observed grid steps"):
        _Given(sparse, rate_hz=100.0, horizon=0.3, batch_size=4, windows_per_epoch=8).setup()
    dense = [Flight(np.arange(12) * 0.01, np.ones((12, 3))) for _ in range(8)]
    _Given(dense, rate_hz=100.0, horizon=0.3, batch_size=4, windows_per_epoch=8).setup()


# --- gross outliers --------------------------------------------------------------------------
def test_a_gross_outlier_is_made_missing_and_kept_out_of_the_standardisation(tmp_path, caplog):
    path = _flights_csv(tmp_path, extra="".join(
        f"g{k},{i * 0.01!r},{1e6 if (k, i) == (0, 7) else 0.01 * i},0.0,1.0\n"
        for k in range(2) for i in range(40)))
    with pytest.warns(UserWarning, match=r"positions outside median ± 20 MAD .* made missing"), \
            caplog.at_level(logging.INFO, logger="datamodules"):
        dm = _dm(path)
        dm.setup()
    summary = dm.load_summary()
    assert summary["outliers"] == 1
    assert summary["outlier_fence"]["train_val"] + summary["outlier_fence"]["test"] == 1
    every = np.concatenate([f.positions for f in dm.train_flights + dm.val_flights
                            + dm.test_flights])
    assert np.nanmax(np.abs(every)) < 2 and np.isnan(every).all(1).sum() == 1
    assert dm.stats["max"][0] < 2 and dm.stats["std"][0] < 1  # fitted without the 1e6 m
    assert "1 outlier positions made missing" in caplog.text
    kept = _dm(path, outlier_mad=None)
    _quiet(kept.setup)
    assert kept.load_summary()["outliers"] == 0 and "outlier_fence" not in kept.load_summary()
    assert np.nanmax([np.nanmax(f.positions) for f in kept.train_flights + kept.val_flights
                      + kept.test_flights]) == 1e6


def test_a_flight_the_fence_leaves_too_few_observations_is_dropped_and_counted(tmp_path):
    """A flight of gross outliers only had been kept, counted as kept, with no observation;
    dropped, it had still counted as repaired (a repeated time stamp) and its duration (0.59 s,
    the others' 0.39 s) in the statistics of the kept flights."""
    path = _flights_csv(tmp_path, extra="".join(f"far,{max(i - 1, 0) * 0.01!r},1e6,1e6,1e6\n"
                                                for i in range(61)))
    with pytest.warns(UserWarning, match=r"flights \['far'\] dropped: fewer than "
                                         r"min_observations=10 observations left inside"):
        dm = _dm(path)
        dm.setup()
    s = dm.load_summary()
    assert (s["flights_read"], s["flights_kept"], s["flights_dropped"]) == (11, 10, 1)
    assert s["rows_kept"] == 400 and s["outliers"] == 61  # positions made missing
    assert s["repairs"] == {"flights with too few observations left by the outlier fence "
                            "dropped": 1, "repeated time stamps (averaged on the grid)": 1}
    assert s["flights_repaired"] == 0
    assert s["flight_duration_s"] == pytest.approx({"min": 0.39, "median": 0.39, "max": 0.39})
    split = dm.split()
    assert "far" not in [*split["train"], *split["val"], *split["test"]]
    assert all(np.isfinite(f.positions).all(1).sum() >= 10
               for f in dm.train_flights + dm.val_flights + dm.test_flights)


def test_the_fence_is_robust_and_leaves_axes_without_spread_alone():
    rng = np.random.default_rng(0)
    pos = np.column_stack([rng.normal(size=200), np.full(200, 0.79), rng.normal(size=200)])
    pos[5, 0] = 1e6
    fence = OutlierFence.fit([Flight(np.arange(200) * 0.01, pos)], k=20.0)
    assert fence.high[0] < 30 and math.isinf(fence.high[1])  # the 1e6 does not widen it
    probe = np.array([[0.0, 5.0, 0.0], [1e6, 0.79, 0.0], [np.nan, np.nan, np.nan]])
    assert fence.outside(probe).tolist() == [False, True, False]
    with pytest.raises(ValueError, match="outlier_mad must be > 0"):
        _dm("any.csv", outlier_mad=0.0)


# --- per-axis settings must have D entries -----------------------------------------------------
@pytest.mark.parametrize("override", ["rate_hz=1e9", "horizon=0.001"])
def test_a_grid_of_absurd_size_is_refused(override):
    """rate_hz=1e9 (GHz for Hz?) had asked numpy for 3 TiB; a grid of one step forecasts
    nothing."""
    name, value = override.split("=")
    with pytest.raises(ValueError, match=r"gives a grid of \d+ steps: it needs 2 to 20000"):
        SimDataModule(**{name: float(value)})


@pytest.mark.parametrize(
    "build, match",
    [
        (lambda: _dm("any.csv", translation=[1.0]), r"translation has 1 entries.*\(D = 3\)"),
        (lambda: _dm("any.csv", translation=[1.0, 2.0]), r"translation has 2 entries.*\(D = 3\)"),
        (lambda: _dm("any.csv", translation=[1.0, 2.0, 0.0, 0.0]), "translation has 4 entries"),
        (lambda: _dm("any.csv", position_columns=["u", "v"], translation=[1.0, 2.0]),
         r"rotation/translation augmentation needs 3-D positions, data has D = 2"),
        (lambda: SimDataModule(translation=[0.5]), r"translation has 1 entries.*\(D = 3\)"),
        (lambda: _dm("any.csv", position_columns=["x", "x", "z"]), "distinct columns"),
        (lambda: _dm("any.csv", position_columns=[]), "distinct columns"),
    ],
)
def test_per_axis_settings_must_match_the_data_when_built(build, match):
    with pytest.raises(ValueError, match=match):
        build()


def test_the_config_path_names_the_key(make_cfg):
    from tvae.config import instantiate

    with pytest.raises(ValueError, match=r"^data: translation has 1 entries.*\(D = 3\)"):
        instantiate(make_cfg("data=real", "data.translation=[1]"), "data")
    assert instantiate(make_cfg("data=real", "data.translation=[1,2,0]"), "data").dim == 3


# --- the load summary ----------------------------------------------------------------------
def test_the_load_summary_counts_what_was_read_repaired_and_dropped(tmp_path, caplog):
    extra = _rows("short", 4) + "f0,nan,1,2,3\n" + "f1,0.05,1,2,3\n"  # dropped; repeated t
    path = _flights_csv(tmp_path, extra=extra)
    with caplog.at_level(logging.INFO, logger="datamodules"):
        dm = _dm(path)
        _quiet(dm.setup)
    s = dm.load_summary()
    assert (s["flights_read"], s["flights_kept"], s["flights_dropped"]) == (11, 10, 1)
    assert (s["rows"], s["rows_kept"], s["flights_repaired"]) == (406, 401, 2)
    assert s["repairs"] == {"extra blocks of a flight's rows merged (two flights sharing an "
                            "id?)": 2, "flights sorted by time": 1,
                            "flights with too few observations dropped": 1,
                            "repeated time stamps (averaged on the grid)": 1,
                            "rows with a non-finite time dropped": 1}
    assert all(type(n) is int for n in s["repairs"].values())  # (numpy's were logged as text)
    assert s["flight_duration_s"] == pytest.approx({"min": 0.39, "median": 0.39, "max": 0.39})
    assert s["rate_found_hz"] == pytest.approx(100.0) and s["rate_hz"] == 100.0
    assert s["time_unit"] == "s" and s["path"] == str(path)
    assert re.search(r"10 of 11 flights kept \(2 repaired\), 401 of 406 rows", caplog.text)
    assert SimDataModule(n_train=4, n_test=1).load_summary() is None


def test_an_axis_without_spread_is_not_fenced_and_the_summary_is_strict_json(tmp_path):
    path = _csv(tmp_path, "".join(f"f{k},{i * 0.01!r},{0.01 * i},{0.02 * k},1.0\n"
                                  for k in range(10) for i in range(40)))  # z is constant
    dm = _dm(path)
    _quiet(dm.setup)
    fence = dm.load_summary()["outlier_fence"]
    assert fence["low"][2] is None and fence["high"][2] is None
    assert fence["low"][0] is not None and fence["low"][0] < 0.0
    json.dumps(dm.load_summary(), allow_nan=False)  # no Infinity/NaN tokens


# --- property: what a CSV holds comes back exactly -------------------------------------------
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    steps=st.lists(st.floats(1e-4, 1.0), min_size=10, max_size=40),
    t0=st.floats(-1e9, 1e9),
    data=st.data(),
)
def test_a_csv_round_trips_increasing_times_and_finite_positions(tmp_path_factory, steps, t0,
                                                                 data):
    times = t0 + np.cumsum([0.0, *steps])
    times = times[np.concatenate([[True], np.diff(times) > 0])]  # t0 may swallow tiny steps
    pos = np.array(data.draw(st.lists(
        st.tuples(*[st.floats(-1e6, 1e6, allow_subnormal=False)] * 3),
        min_size=len(times), max_size=len(times))))
    path = tmp_path_factory.getbasetemp() / "round_trip.csv"
    path.write_text(HEADER + "".join(",".join(["a", *map(repr, map(float, [t, *p]))]) + "\n"
                                     for t, p in zip(times, pos, strict=True)))
    (f,), ids, report = load_flights(path, min_observations=1)
    assert ids == ["a"] and not report.repairs
    np.testing.assert_array_equal(f.times, times - times[0])
    np.testing.assert_array_equal(f.positions, pos)


def test_stray_rows_far_from_a_flight_are_an_error_naming_it(tmp_path):
    """One row at t = 1e6 s asked numpy for 31 GiB; a logger's end record 30 s later left
    95 % of the training windows empty."""
    for t_stray in ("1000000.0", "31.0"):
        path = _flights_csv(tmp_path, extra=f"f3,{t_stray},1,2,3\n")
        with pytest.raises(ValueError, match=rf"flight 'f3' has no observation for .* s "
                                             rf"\(between t = 0.39 and "
                                             rf"{re.escape(f'{float(t_stray):g}')} s\), "
                                             rf"longer than the horizon"):
            _quiet(_dm(path).setup)


def test_loader_input_errors_name_the_problem(tmp_path):
    dup = tmp_path / "dup.csv"
    dup.write_text("trajectory,t,x,y,z,x\n0,0.0,1,2,3,9\n0,0.01,1,2,3,9\n")
    with pytest.raises(ValueError, match=r"the header names column\(s\) \['x'\] more than once"):
        load_flights(dup)
    no_id = tmp_path / "no_id.csv"
    no_id.write_text("trajectory,t,x,y,z\n0,0.0,1,2,3\n\n ,0.01,1,2,3\n")
    with pytest.raises(ValueError, match=r"1 rows have no 'trajectory' \(line 4;"):
        load_flights(no_id)  # line 4 of the file: the blank line 3 counts
    text = tmp_path / "text.csv"
    text.write_text("trajectory,t,x,y,z\n\n\n\n0,0.00,1,2,3\n0,0.01,1,2,oops\n")
    with pytest.raises(ValueError, match=r"column 'z' has 1 non-numeric cells \(line 6\)"):
        load_flights(text)
    with pytest.raises(ValueError, match="min_observations must be an integer >= 1"):
        load_flights(dup, min_observations=0)


@pytest.mark.parametrize("offset", [0.0, 0.005])
def test_two_flights_interleaved_under_one_id_are_named_in_a_warning(tmp_path, offset):
    """Rows of two flights alternating under one id: with the same time stamps they had been
    averaged into a flight half-way between the two, else sorted into a zigzag, counted as
    repairs only (a warning, not an error: a trajectory may zigzag for real)."""
    rows = "".join(f"f,{i * 0.01 + k * offset!r},{0.01 * i + 2 * k},{0.02 * i},{1 + k}\n"
                   for i in range(40) for k in range(2))
    path = _csv(tmp_path, _rows("g", 40) + rows)
    with pytest.warns(UserWarning, match=r"flight 'f' alternates between two tracks: .* "
                                         r"rows of two flights under one id, interleaved\?"):
        load_flights(path)
    rng = np.random.default_rng(0)  # a ball at rest, noisy: no track to alternate between
    still = "".join(f"s,{i * 0.01!r},{x:.6f},{y:.6f},{1 + z:.6f}\n"
                    for i, (x, y, z) in enumerate(0.01 * rng.standard_normal((40, 3))))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no warning at all
        flights, ids, _ = load_flights(_csv(tmp_path, _rows("g", 40) + still, "still.csv"))
    assert ids == ["g", "s"]


def test_grouping_is_linear_and_keeps_each_flights_rows_in_file_order(tmp_path):
    from datamodules.loaders import _group, _Lines

    ids = ["b", "a", "b", "c", "a"]
    table = {"trajectory": ids, "t": ["0", "0", "1", "0", "1"], "x": ["1", "2", "3", "4", "5"]}
    lines = _Lines("line", np.arange(2, 7))
    names, flights, scattered = _group(tmp_path, table, lines, "trajectory", "t", ["x"])
    assert names == ["b", "a", "c"] and scattered == 2  # 5 blocks of rows for 3 flights
    assert [f[1][:, 0].tolist() for f in flights] == [[1.0, 3.0], [2.0, 5.0], [4.0]]


def test_a_recording_of_one_flight_says_it_has_too_few(tmp_path):
    """It failed with numpy's "need at least one array to concatenate" (the outlier fence
    fitted on no training flights)."""
    path = _csv(tmp_path, _rows("a", 40))
    with pytest.raises(ValueError, match="needs at least 2 training flights and 1 test flight"):
        _quiet(_dm(path).setup)
