"""Local sqlite stores: the file a URL names, whether it is there, and a file lock for their
first use by several processes at once. (No MLflow or Optuna here: light to import.)"""

from __future__ import annotations

import fcntl
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from urllib.parse import unquote


def sqlite_file(url: str) -> str | None:
    """The database file of a `sqlite:///<path>[?query]` URL ("" for none, ":memory:" for
    SQLite's in-memory one), %-escapes decoded as SQLAlchemy decodes them; None for other
    URLs."""
    if not url.startswith("sqlite:///"):
        return None
    return unquote(url.removeprefix("sqlite:///").partition("?")[0])


def missing_store(tracking_uri: str) -> str | None:
    """The file of a sqlite store that is not there (None for one that is, or another kind of
    store): MLflow creates the store on first contact, so a look-up in a misspelt place had
    left a new empty store there."""
    database = sqlite_file(tracking_uri)
    return database if database and database != ":memory:" and \
        not Path(database).is_file() else None


@contextmanager
def sqlite_creation_lock(url: str) -> Iterator[None]:
    """Hold an exclusive lock beside a `sqlite:///` database while the body creates or
    migrates its schema (concurrent creators race otherwise); other URLs need none."""
    path = sqlite_file(url)
    if not path or path == ":memory:":
        yield
        return
    db = Path(path)
    db.parent.mkdir(parents=True, exist_ok=True)
    with open(db.with_name(db.name + ".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
