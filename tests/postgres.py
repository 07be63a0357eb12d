"""A throwaway PostgreSQL server for tests: its own data folder, reachable only by unix socket.

The server binaries are Debian's (not on PATH, in /usr/lib/postgresql/<version>/bin). initdb
refuses to run as root, so as root the server runs as `nobody` (runuser) in a folder it owns.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest


def server_binaries() -> Path | None:
    """The folder with initdb and pg_ctl: on PATH, else Debian's newest version; None if none."""
    on_path = shutil.which("initdb")
    if on_path:
        return Path(on_path).parent
    found = sorted(Path("/usr/lib/postgresql").glob("*/bin/initdb"),
                   key=lambda p: int(p.parent.parent.name) if p.parent.parent.name.isdigit() else 0)
    return found[-1].parent if found else None


@contextmanager
def postgres_server() -> Iterator[str]:
    """Start a server, yield its SQLAlchemy URL (psycopg 3), always stop and delete it after."""
    bindir = server_binaries()
    if bindir is None:
        why = "no PostgreSQL server binaries (initdb, pg_ctl) on PATH or in " \
              "/usr/lib/postgresql/*/bin"
        if os.environ.get("CI"):  # CI must exercise the real server, not skip it
            pytest.fail(f"{why}; CI needs them (Debian: postgresql-15)")
        pytest.skip(why)
    as_user = ["runuser", "-u", "nobody", "--"] if os.geteuid() == 0 else []
    # a short path under /tmp: the socket path must stay under ~100 characters, and nobody
    # cannot enter pytest's root-only tmp folders
    folder = Path(tempfile.mkdtemp(prefix="tvae-pg-"))
    if as_user:
        shutil.chown(folder, "nobody")

    def pg(*args: str) -> None:
        out = subprocess.run([*as_user, *args], capture_output=True, text=True, timeout=120)
        if out.returncode:
            raise RuntimeError(f"{' '.join(args)} failed:\n{out.stdout}\n{out.stderr}")

    data, port = folder / "data", 5432  # no TCP: the port only names the socket file
    try:
        pg(str(bindir / "initdb"), "-D", str(data), "-A", "trust", "-U", "postgres")
        pg(str(bindir / "pg_ctl"), "-D", str(data), "-l", str(folder / "server.log"), "-w",
           "-o", f"-p {port} -k {folder} -c listen_addresses=''", "start")
        try:
            yield f"postgresql+psycopg://postgres@/postgres?host={folder}&port={port}"
        finally:
            pg(str(bindir / "pg_ctl"), "-D", str(data), "-m", "fast", "-w", "stop")
    finally:
        shutil.rmtree(folder, ignore_errors=True)
