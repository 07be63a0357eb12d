"""The `key=value` command lines of the small entry points (tvae-export, tvae-serve), as the
Hydra ones read, without Hydra's start-up cost."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any


def parse_args(argv: list[str], required: tuple[str, ...], defaults: dict[str, Any],
               usage: str = "") -> dict[str, str]:
    """`key=value` arguments (the Hydra-style CLI of the other entry points, without Hydra);
    -h or --help prints `usage` and exits."""
    if "-h" in argv or "--help" in argv:
        print(usage.strip())
        raise SystemExit(0)
    args = dict(defaults)
    for item in argv:
        key, sep, value = item.partition("=")
        if not sep or key not in (*required, *defaults):
            raise SystemExit(f"unknown argument {item!r}; expected key=value with keys "
                             f"{', '.join((*required, *defaults))}")
        args[key] = value
    missing = [k for k in required if k not in args]
    if missing:
        raise SystemExit(f"missing argument(s): {', '.join(f'{k}=...' for k in missing)}")
    return args


def int_arg(args: dict[str, str], key: str, minimum: int) -> int:
    """The integer argument `key`, at least `minimum`, else a ValueError naming it."""
    try:
        value = int(args[key])
    except ValueError:
        raise ValueError(f"{key} must be an integer, got {args[key]!r}") from None
    if value < minimum:
        raise ValueError(f"{key} must be >= {minimum}, got {value}")
    return value


@contextmanager
def clean_errors(prog: str) -> Iterator[None]:
    """Bad arguments, files or extras end the command with one line naming the problem, not a
    traceback (other exceptions are bugs, and keep theirs)."""
    try:
        yield
    except (ValueError, TypeError, OSError, ImportError) as exc:
        raise SystemExit(f"{prog}: {exc}") from None
