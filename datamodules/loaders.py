"""Loading recorded flights: long-format CSV (or Parquet) and the paper's legacy npz layout.

Every problem in a file either raises a ValueError that names the file and the problem, or is
repaired and counted in the load's `LoadReport` (one warning lists the repairs):
- a missing or empty file, text that is not UTF-8 (UTF-16, latin-1, binary), a corrupt Parquet
  or npz file, a wrong delimiter, missing columns, non-numeric cells → error (with line numbers);
- empty or non-finite position cells → missing observations (counted);
- empty or non-finite time cells → the row is dropped (counted);
- time stamps out of order inside a flight → the flight is sorted by time (counted);
- repeated time stamps → kept; they are averaged where they land on one grid step (counted);
- flights with fewer than `min_observations` usable observations → dropped (counted);
- a flight whose rows alternate between two tracks (two flights interleaved under one id?)
  → a warning naming it.
A UTF-8 byte-order mark is skipped. Times are read in `time_unit` and returned in seconds, each
flight from 0; `LoadReport.check_rate` catches times in another unit by their median step.
"""

from __future__ import annotations

import codecs
import csv
import io
import math
import pickle
import warnings
import zipfile
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from datamodules.flights import Flight

# seconds per unit of the time column
TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}
# How far the median time step may be from the grid step 1 / rate_hz, as a factor either way:
# a 1 kHz recording on a 100 Hz grid is fine, times in the wrong unit are off by 1000 or more.
RATE_TOLERANCE = 10.0
# A flight's median move from one row to the next over its median move over two rows, above
# which its rows alternate between two tracks (`_check_one_track`): about 0.5 on a smooth path,
# about 1 where noise dominates (a ball at rest), far above for two interleaved flights
INTERLEAVED = 5.0
# what a header read as one column holds when the file is separated by something else
_OTHER_DELIMITERS = (";", "\t", "|", " ")


def time_scale(time_unit: str) -> float:
    """Seconds per unit of the time column; an unknown unit is an error that lists the known."""
    if time_unit not in TIME_UNITS:
        raise ValueError(f"time_unit must be one of {list(TIME_UNITS)}, got {time_unit!r}")
    return TIME_UNITS[time_unit]


@dataclass
class LoadReport:
    """What one load read, repaired and dropped, and the time step it found."""

    path: Path
    time_unit: str
    rows: int = 0
    flights_read: int = 0
    repairs: Counter[str] = field(default_factory=Counter)  # rows (or flights) per reason
    # each kept flight's id → its rows (missing positions included) and duration in s
    kept: dict[str, tuple[int, float]] = field(default_factory=dict)
    repaired: set[str] = field(default_factory=set)  # ids of the kept flights with a repair
    median_step: float | None = None  # s, over the positive steps of the flights as loaded

    @property
    def flights_kept(self) -> int:
        return len(self.kept)

    def keep(self, flight_id: str, flight: Flight) -> None:
        self.kept[flight_id] = (len(flight.times), float(flight.times[-1]))

    def drop(self, flight_ids: Sequence[str], reason: str) -> None:
        """Kept flights dropped afterwards (the outlier fence left them too few observations),
        counted under `reason`."""
        for i in flight_ids:
            del self.kept[i]
            self.repaired.discard(i)
        if flight_ids:
            self.repairs[reason] += len(flight_ids)

    def warn(self) -> None:
        """One warning with every repair, so that none goes unnoticed."""
        if self.repairs:
            text = ", ".join(f"{n} {what}" for what, n in sorted(self.repairs.items()))
            warnings.warn(f"{self.path}: {text}", stacklevel=3)

    def check_rate(self, rate_hz: float) -> None:
        """Fail when the median time step is far from the grid step 1 / rate_hz.

        Times in another unit than `time_unit` (or a wrong rate_hz) would otherwise train
        silently on windows that hold one observation each; the error names the likely unit.
        """
        if self.median_step is None:
            raise ValueError(f"{self.path}: no flight has two distinct time stamps")
        if 1 / RATE_TOLERANCE <= self.median_step * rate_hz <= RATE_TOLERANCE:
            return
        raw = self.median_step / TIME_UNITS[self.time_unit]  # in the file's own numbers
        found = (f"{self.path}: the median time step between observations is {raw:.4g} "
                 f"{self.time_unit} (data.time_unit={self.time_unit}), but data.rate_hz="
                 f"{rate_hz:g} expects about {1 / rate_hz:.4g} s")
        unit = min(TIME_UNITS, key=lambda u: abs(math.log(raw * TIME_UNITS[u] * rate_hz)))
        if unit != self.time_unit and (
                1 / RATE_TOLERANCE <= raw * TIME_UNITS[unit] * rate_hz <= RATE_TOLERANCE):
            raise ValueError(f"{found}: the times look like {unit}; set data.time_unit={unit}")
        raise ValueError(f"{found}: set data.rate_hz to the recording's rate (about "
                         f"{1 / self.median_step:.4g} Hz) or data.time_unit (s, ms, us, ns)")

    def summary(self) -> dict[str, Any]:
        """The report in plain types (for the log and the run's records)."""
        durations = np.array([d for _, d in self.kept.values()])
        return {
            "path": str(self.path),
            "time_unit": self.time_unit,
            "rows": self.rows,
            "rows_kept": sum(n for n, _ in self.kept.values()),
            "flights_read": self.flights_read,
            "flights_kept": self.flights_kept,
            "flights_repaired": len(self.repaired),
            "flights_dropped": self.flights_read - self.flights_kept,
            "repairs": dict(sorted(self.repairs.items())),
            "flight_duration_s": {
                "min": float(durations.min()), "median": float(np.median(durations)),
                "max": float(durations.max()),
            } if len(durations) else None,
            "median_step_s": self.median_step,
            "rate_found_hz": 1 / self.median_step if self.median_step else None,
        }


def load_flights(
    path: str | Path,
    id_column: str = "trajectory",
    time_column: str = "t",
    position_columns: Sequence[str] = ("x", "y", "z"),
    time_unit: str = "s",
    min_observations: int = 10,
    allow_pickle: bool = False,
) -> tuple[list[Flight], list[str], LoadReport]:
    """Flights, their ids and the load's report from a .csv, .parquet or legacy .npz file
    (format by suffix); warns once if anything was repaired."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no data file at {path}")
    if isinstance(min_observations, bool) or not isinstance(min_observations, int) or \
            min_observations < 1:
        raise ValueError(f"min_observations must be an integer >= 1, got {min_observations!r}")
    scale = time_scale(time_unit)
    report = LoadReport(path, time_unit)
    suffix = path.suffix.lower()
    if suffix == ".npz":
        ids, raw = _read_legacy_npz(path, allow_pickle, len(position_columns))
    elif suffix in (".csv", ".parquet"):
        table, lines = _read_csv(path) if suffix == ".csv" else _read_parquet(path)
        ids, raw, scattered = _group(path, table, lines, id_column, time_column,
                                     list(position_columns))
        if scattered:
            report.repairs["extra blocks of a flight's rows merged (two flights sharing an "
                           "id?)"] += scattered
    else:
        raise ValueError(f"{path}: unknown data format {suffix!r} (use .csv, .parquet or .npz)")
    report.rows, report.flights_read = sum(len(t) for t, _ in raw), len(raw)
    flights, kept = [], []
    for flight_id, (times, pos) in zip(ids, raw, strict=True):
        flight = _clean(flight_id, times, pos, scale, min_observations, report)
        if flight is not None:
            _check_one_track(path, flight_id, flight)
            flights.append(flight)
            kept.append(flight_id)
            report.keep(flight_id, flight)
    report.warn()
    if not flights:
        raise ValueError(f"{path}: no usable flight (each needs >= {min_observations} "
                         "observations)")
    steps = np.concatenate([np.diff(f.times) for f in flights])
    if (steps > 0).any():
        report.median_step = float(np.median(steps[steps > 0]))
    return flights, kept, report


def _read_text(path: Path) -> str:
    """The file as UTF-8 text (a byte-order mark is skipped); other encodings are errors that
    name the likely one, since a bare UnicodeDecodeError names neither file nor cause."""
    data = path.read_bytes()
    if data.startswith((codecs.BOM_UTF16_LE, codecs.BOM_UTF16_BE)):
        raise ValueError(f"{path} is UTF-16 text (it starts with a UTF-16 byte-order mark): "
                         "save it as UTF-8")
    if b"\0" in data:
        raise ValueError(f"{path} holds NUL bytes: a binary file or UTF-16 text, not a UTF-8 "
                         "CSV file")
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        raise ValueError(f"{path}, line {line}: byte {data[exc.start]:#04x} is not UTF-8; the "
                         "file is probably latin-1 / Windows-1252 text (or binary): save it as "
                         "UTF-8") from None


def _read_csv(path: Path) -> tuple[dict[str, list[str]], _Lines]:
    """The columns, and where each row is in the file (blank lines are skipped)."""
    rows = _numbered_rows(path, csv.reader(io.StringIO(_read_text(path), newline="")))
    _, _, header = next(rows, (0, 0, None))
    if header is None:
        raise ValueError(f"{path} is empty")
    if len(header) == 1 and any(d in header[0].strip() for d in _OTHER_DELIMITERS):
        raise ValueError(f"{path}: the delimiter looks wrong: the header reads as one column "
                         f"{header}; the file must be comma-separated")
    names = [name.strip() for name in header]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise ValueError(f"{path}: the header names column(s) {twice} more than once")
    columns: dict[str, list[str]] = {name: [] for name in names}
    lines = []
    for first, line, row in rows:
        if not row:
            continue
        lines.append(line)
        if len(row) != len(names):
            where = f"line {line}" if first == line else \
                f"lines {first}-{line} (one row: a quoted cell spans them)"
            raise ValueError(f"{path}, {where}: {len(row)} cells, header has {len(names)}")
        for name, cell in zip(names, row, strict=True):
            columns[name].append(cell)
    if not columns[names[0]]:
        raise ValueError(f"{path} has a header but no rows")
    return columns, _Lines("line", np.asarray(lines))


def _numbered_rows(path: Path, reader: Any) -> Iterator[tuple[int, int, list[str]]]:
    """(first line, last line, row) of a csv reader's rows (a quoted cell may span lines);
    the csv module's errors as a ValueError naming the line where the row that failed
    starts (an unclosed quote reads the rest of the file as one cell, past its size limit)."""
    start = 1
    while True:
        try:
            row = next(reader)
        except StopIteration:
            return
        except csv.Error as exc:
            raise ValueError(f"{path}, line {start}: {exc} (a quote \" opened in that row and "
                             f"never closed?)") from None
        yield start, reader.line_num, row
        start = reader.line_num + 1


def _read_parquet(path: Path) -> tuple[dict[str, list], _Lines]:
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        raise ValueError(f"{path}: reading Parquet needs pyarrow (pip install pyarrow)") from None
    try:
        table = pq.read_table(path).to_pydict()
    except (pa.ArrowException, OSError) as exc:
        raise ValueError(f"{path} is not a readable Parquet file ({exc})") from None
    if not table or not next(iter(table.values())):
        raise ValueError(f"{path} is empty")
    return table, _Lines("row", np.arange(1, len(next(iter(table.values()))) + 1))


@dataclass(frozen=True)
class _Lines:
    """Where a table's rows are in its file, for error messages: CSV lines, Parquet rows."""

    unit: str
    numbers: np.ndarray  # (rows,)

    def name(self, rows: list[int] | np.ndarray) -> str:
        """E.g. "line 7" or "lines [3, 9, ...]" for data rows (0-based)."""
        at = [int(n) for n in self.numbers[np.asarray(rows, dtype=np.int64)[:5]]]
        if len(rows) == 1:
            return f"{self.unit} {at[0]}"
        return f"{self.unit}s {at}{' ...' if len(rows) > 5 else ''}"


def _numeric(path: Path, name: str, cells: list, lines: _Lines) -> np.ndarray:
    """A column as float64; empty cells (how most tools write NaN) are NaN."""
    cells = ["nan" if isinstance(c, str) and not c.strip() else c for c in cells]
    try:
        return np.asarray(cells, dtype=np.float64)
    except (TypeError, ValueError):
        bad = []
        for i, c in enumerate(cells):
            try:
                float(c)
            except (TypeError, ValueError):
                bad.append(i)
        raise ValueError(f"{path}: column {name!r} has {len(bad)} non-numeric cells "
                         f"({lines.name(bad)})") from None


def _group(
    path: Path, table: dict[str, list], lines: _Lines, id_column: str, time_column: str,
    position_columns: list[str],
) -> tuple[list[str], list[tuple[np.ndarray, np.ndarray]], int]:
    """Rows → (times, positions) per flight id, flights in file order, and how many more
    blocks of rows there were than flights (a flight's rows apart from each other: merged,
    and reported, as two flights numbered alike would be)."""
    missing = [c for c in [id_column, time_column, *position_columns] if c not in table]
    if missing:
        raise ValueError(f"{path}: missing columns {missing} (has {list(table)}); set "
                         "data.id_column / data.time_column / data.position_columns")
    # a null id (Parquet None, NaN) is no id: str() would make a flight named "None"
    ids = np.asarray(["" if v is None or (isinstance(v, float) and math.isnan(v)) else
                      str(v).strip() for v in table[id_column]])
    times = _numeric(path, time_column, table[time_column], lines)
    pos = np.stack([_numeric(path, c, table[c], lines) for c in position_columns], axis=1)
    if (ids == "").any():
        rows = np.flatnonzero(ids == "")
        raise ValueError(f"{path}: {len(rows)} rows have no {id_column!r} ({lines.name(rows)}; "
                         f"every row needs its flight's id)")
    # one pass: the rows of each id in file order, the ids in order of first appearance
    names, first, which = np.unique(ids, return_index=True, return_inverse=True)
    rank = np.empty(len(names), dtype=np.int64)
    rank[np.argsort(first)] = np.arange(len(names))
    which = rank[which]  # (rows,) flight number in order of appearance
    rows = np.argsort(which, kind="stable")
    bounds = np.r_[0, np.cumsum(np.bincount(which))]
    blocks = np.count_nonzero(np.r_[True, ids[1:] != ids[:-1]])
    flights = [(times[rows[b:e]], pos[rows[b:e]])
               for b, e in zip(bounds[:-1], bounds[1:], strict=True)]
    return [str(ids[rows[b]]) for b in bounds[:-1]], flights, int(blocks - len(names))


def _read_legacy_npz(
    path: Path, allow_pickle: bool, dim: int
) -> tuple[list[str], list[tuple[np.ndarray, np.ndarray]]]:
    """Times and X of each flight; read without pickle first, so that a file that is not in
    the layout, or holds plain numeric arrays, is told as such (not asked for pickle)."""
    pickled = False  # object arrays, which only pickle reads
    try:
        try:
            times, xs = _legacy_arrays(path, allow_pickle=False)
        except ValueError as exc:
            pickled = "allow_pickle" in str(exc)
            if not (pickled and allow_pickle):
                raise
            times, xs = _legacy_arrays(path, allow_pickle=True)
    except (OSError, EOFError, ValueError, pickle.UnpicklingError, zipfile.BadZipFile) as exc:
        if pickled and not allow_pickle:
            raise ValueError(
                f"{path} is in the legacy npz layout (object arrays Times, X), which only loads "
                "by running pickle: set data.allow_pickle=true, for files you trust only"
            ) from None
        raise ValueError(f"{path} is not a readable legacy npz file: {exc}") from None
    if len(times) != len(xs):
        raise ValueError(f"{path}: {len(times)} Times entries but {len(xs)} X entries")
    raw = []
    for i, (t, x) in enumerate(zip(times, xs, strict=True)):
        t, x = np.asarray(t, dtype=np.float64).ravel(), np.asarray(x, dtype=np.float64)
        if x.ndim != 2 or x.shape != (len(t), dim):
            raise ValueError(f"{path}: flight {i} has X of shape {x.shape} for {len(t)} times "
                             f"and D = {dim}")
        raw.append((t, x))
    return [str(i) for i in range(len(raw))], raw


def _legacy_arrays(path: Path, allow_pickle: bool) -> tuple[list[Any], list[Any]]:
    if not zipfile.is_zipfile(path):  # (a pickle or .npy file: never unpickled)
        raise ValueError("it is not an npz archive (a zip of .npy arrays)")
    with np.load(path, allow_pickle=allow_pickle) as data:  # (an NpzFile: a zip)
        if "Times" not in data or "X" not in data:
            raise ValueError(f"it needs arrays 'Times' and 'X', has {list(data)}")
        return list(data["Times"]), list(data["X"])


def _clean(
    flight_id: str, times: np.ndarray, pos: np.ndarray, scale: float, min_observations: int,
    report: LoadReport,
) -> Flight | None:
    """One flight's rows repaired (and counted in `report`), times in seconds from its first
    (scaled after the subtraction, which keeps the precision of large epoch times), or None if
    too few rows are usable."""
    found: Counter[str] = Counter()
    bad_time = ~np.isfinite(times)
    if bad_time.any():
        found["rows with a non-finite time dropped"] += int(bad_time.sum())
        times, pos = times[~bad_time], pos[~bad_time]
    bad = ~np.isfinite(pos).all(axis=1)
    if bad.any():
        found["rows with a non-finite position kept as missing"] += int(bad.sum())
        pos = pos.copy()
        pos[bad] = np.nan
    if int((~bad).sum()) < min_observations:
        report.repairs["flights with too few observations dropped"] += 1
        return None
    if np.any(np.diff(times) < 0):
        found["flights sorted by time"] += 1
        order = np.argsort(times, kind="stable")
        times, pos = times[order], pos[order]
    repeats = int((np.diff(times) == 0).sum())
    if repeats:
        found["repeated time stamps (averaged on the grid)"] += repeats
    report.repairs.update(found)
    if found:
        report.repaired.add(flight_id)
    return Flight((times - times[0]) * scale, pos)


def _check_one_track(path: Path, flight_id: str, flight: Flight) -> None:
    """A warning where a flight's rows, in time order, alternate between two tracks, as the
    rows of two flights interleaved under one id do (repeated time stamps would average them,
    other times zigzag between them). A ball's path is smooth: from one row to the next it
    moves about half as far as over two rows, or noise-sized both; two interleaved flights
    move far from one row to the next and little over two. A warning, not an error: a
    trajectory may zigzag for real (something vibrating at the frame rate)."""
    pos = flight.positions[np.isfinite(flight.positions).all(axis=1)]
    if len(pos) < 8:
        return
    one = float(np.median(np.linalg.norm(pos[1:] - pos[:-1], axis=1)))
    two = float(np.median(np.linalg.norm(pos[2:] - pos[:-2], axis=1)))
    if one > INTERLEAVED * two:
        warnings.warn(f"{path}: flight {flight_id!r} alternates between two tracks: in time "
                      f"order its positions move {one:.3g} m from one row to the next (median) "
                      f"but {two:.3g} m over two rows; rows of two flights under one id, "
                      f"interleaved? Then give each flight its own id", stacklevel=3)


def save_legacy_npz(path: str | Path, flights: Sequence[Flight]) -> None:
    """Write flights in the paper's legacy layout (object arrays Times, X)."""
    times = np.empty(len(flights), dtype=object)
    xs = np.empty(len(flights), dtype=object)
    for i, f in enumerate(flights):
        times[i], xs[i] = f.times, f.positions
    np.savez(path, Times=times, X=xs)
