"""Loading recorded flights: long-format CSV (or Parquet) and the paper's legacy npz layout.

Every problem in a file either raises a ValueError that names it, or is repaired and counted in
one warning per kind:
- missing file / empty file / missing columns / non-numeric cells → error (with row numbers);
- rows with a NaN or inf position → kept as missing observations (counted);
- rows with a NaN or inf time → dropped (counted);
- time stamps out of order inside a flight → the flight is sorted by time (counted);
- repeated time stamps → kept; they are averaged where they land on one grid step (counted);
- flights with fewer than `min_observations` usable observations → dropped (counted).
"""

from __future__ import annotations

import csv
import logging
import warnings
from collections import Counter
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from datamodules.flights import Flight

log = logging.getLogger(__name__)


class LoadReport(Counter):
    """Counts of repaired problems; `warn()` reports them once per load."""

    def warn(self, path: Path) -> None:
        if self:
            text = ", ".join(f"{n} {what}" for what, n in sorted(self.items()))
            warnings.warn(f"{path}: {text}", stacklevel=3)


def load_flights(
    path: str | Path,
    id_column: str = "trajectory",
    time_column: str = "t",
    position_columns: Sequence[str] = ("x", "y", "z"),
    min_observations: int = 10,
    allow_pickle: bool = False,
) -> tuple[list[Flight], list[str]]:
    """Flights and their ids from a .csv, .parquet or legacy .npz file (format by suffix)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no data file at {path}")
    report = LoadReport()
    suffix = path.suffix.lower()
    if suffix == ".npz":
        ids, raw = _read_legacy_npz(path, allow_pickle, len(position_columns))
    elif suffix in (".csv", ".parquet"):
        table = _read_csv(path) if suffix == ".csv" else _read_parquet(path)
        ids, raw = _group(path, table, id_column, time_column, list(position_columns), report)
    else:
        raise ValueError(f"{path}: unknown data format {suffix!r} (use .csv, .parquet or .npz)")
    flights, kept = [], []
    for flight_id, (times, pos) in zip(ids, raw, strict=True):
        flight = _clean(times, pos, report)
        if flight is None or np.isfinite(flight.positions).all(1).sum() < min_observations:
            report["flights with too few observations dropped"] += 1
            continue
        flights.append(flight)
        kept.append(flight_id)
    report.warn(path)
    if not flights:
        raise ValueError(f"{path}: no usable flight (each needs >= {min_observations} "
                         "observations)")
    return flights, kept


def _read_csv(path: Path) -> dict[str, list[str]]:
    with open(path, newline="") as f:
        reader = csv.reader(f)
        header = next(reader, None)
        if header is None:
            raise ValueError(f"{path} is empty")
        columns: dict[str, list[str]] = {name.strip(): [] for name in header}
        names = list(columns)
        for line, row in enumerate(reader, start=2):
            if not row:
                continue
            if len(row) != len(names):
                raise ValueError(f"{path}, line {line}: {len(row)} cells, header has "
                                 f"{len(names)}")
            for name, cell in zip(names, row, strict=True):
                columns[name].append(cell)
    if not columns[names[0]]:
        raise ValueError(f"{path} has a header but no rows")
    return columns


def _read_parquet(path: Path) -> dict[str, list]:
    try:
        import pyarrow.parquet as pq
    except ImportError:
        raise ValueError(f"{path}: reading Parquet needs pyarrow (pip install pyarrow)") from None
    table = pq.read_table(path).to_pydict()
    if not table or not next(iter(table.values())):
        raise ValueError(f"{path} is empty")
    return table


def _numeric(path: Path, name: str, cells: list) -> np.ndarray:
    try:
        return np.asarray(cells, dtype=np.float64)
    except (TypeError, ValueError):
        bad = []
        for i, c in enumerate(cells):
            try:
                float(c)
            except (TypeError, ValueError):
                bad.append(i + 2)  # header is line 1
        raise ValueError(f"{path}: column {name!r} has {len(bad)} non-numeric cells "
                         f"(lines {bad[:5]}{' ...' if len(bad) > 5 else ''})") from None


def _group(path, table, id_column, time_column, position_columns, report):
    missing = [c for c in [id_column, time_column, *position_columns] if c not in table]
    if missing:
        raise ValueError(f"{path}: missing columns {missing} (has {list(table)}); set "
                         "data.id_column / data.time_column / data.position_columns")
    ids = np.asarray([str(v) for v in table[id_column]])
    times = _numeric(path, time_column, table[time_column])
    pos = np.stack([_numeric(path, c, table[c]) for c in position_columns], axis=1)
    bad_time = ~np.isfinite(times)
    if bad_time.any():
        report["rows with a non-finite time dropped"] += int(bad_time.sum())
        ids, times, pos = ids[~bad_time], times[~bad_time], pos[~bad_time]
    order, first = np.unique(ids, return_index=True)
    order = order[np.argsort(first)]  # flights in file order
    groups = [(times[ids == i], pos[ids == i]) for i in order]
    return list(order), groups


def _read_legacy_npz(path: Path, allow_pickle: bool, dim: int):
    if not allow_pickle:
        raise ValueError(
            f"{path} is in the legacy npz layout (object arrays Times, X), which only loads by "
            "running pickle: set data.allow_pickle=true, for files you trust only")
    with np.load(path, allow_pickle=True) as data:
        if "Times" not in data or "X" not in data:
            raise ValueError(f"{path}: a legacy npz file needs arrays 'Times' and 'X', has "
                             f"{list(data)}")
        times, xs = list(data["Times"]), list(data["X"])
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


def _clean(times: np.ndarray, pos: np.ndarray, report: LoadReport) -> Flight | None:
    bad = ~np.isfinite(pos).all(axis=1)
    if bad.any():
        report["rows with a non-finite position kept as missing"] += int(bad.sum())
        pos = pos.copy()
        pos[bad] = np.nan
    if len(times) == 0:
        return None
    if np.any(np.diff(times) < 0):
        report["flights sorted by time"] += 1
        order = np.argsort(times, kind="stable")
        times, pos = times[order], pos[order]
    repeats = int((np.diff(times) == 0).sum())
    if repeats:
        report["repeated time stamps (averaged on the grid)"] += repeats
    return Flight(times - times[0], pos)


def save_legacy_npz(path: str | Path, flights: Sequence[Flight]) -> None:
    """Write flights in the paper's legacy layout (object arrays Times, X)."""
    times = np.empty(len(flights), dtype=object)
    xs = np.empty(len(flights), dtype=object)
    for i, f in enumerate(flights):
        times[i], xs[i] = f.times, f.positions
    np.savez(path, Times=times, X=xs)
