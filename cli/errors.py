"""Bad input ends in one line on stderr and exit code 2, never a traceback (README "Exit codes")."""

from __future__ import annotations

import functools
import json
import sys
from collections.abc import Callable

import typer

from dinoreg_edge.errors import InputError

EXIT_OK = 0
EXIT_FAILED = 1  # the command ran, but its result failed (a registration, a demo pair, an export check)
EXIT_BAD_INPUT = 2  # a file, field or value that is not what was expected


def fail(message: str, code: int = EXIT_FAILED) -> typer.Exit:
    """Print ``error: message`` on stderr and return the Exit to raise."""
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(code=code)


def clean_errors(fn: Callable) -> Callable:
    """Wrap a command so an :class:`InputError` (every bad-input error type derives from it) exits 2 with one line.

    A command run with ``--json`` (its ``json_out`` flag) also prints ``{"status": "error", "reason": ...}``
    on stdout, so a script reading stdout always gets one JSON object.
    """

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except InputError as exc:
            if kwargs.get("json_out") is True:
                sys.stdout.write(json.dumps({"status": "error", "reason": str(exc)}) + "\n")
            raise fail(str(exc), EXIT_BAD_INPUT) from None

    return wrapper
