"""Bad input ends in one line on stderr and exit code 2, never a traceback (README "Exit codes").

Light to import (typer loads when a message is printed): :func:`cli.main` imports this module before
typer, so that a Ctrl-C while typer and the commands load still ends in one line and exit 130.
"""

from __future__ import annotations

import functools
import json
import sys
from collections.abc import Callable
from typing import TYPE_CHECKING

from dinoreg_edge.errors import InputError

if TYPE_CHECKING:
    import typer

EXIT_OK = 0
EXIT_FAILED = 1  # the command ran, but its result failed (a registration, a demo pair, an export check)
EXIT_BAD_INPUT = 2  # a file, field or value that is not what was expected
EXIT_INTERRUPTED = 130  # 128 + SIGINT: Ctrl-C (the shell's own code for a command it interrupted)
INTERRUPTED = "interrupted (Ctrl-C)"


def fail(message: str, code: int = EXIT_FAILED) -> typer.Exit:
    """Print ``error: message`` on stderr and return the Exit to raise."""
    import typer

    typer.echo(f"error: {message}", err=True)
    return typer.Exit(code=code)


def clean_errors(fn: Callable) -> Callable:
    """Wrap a command so an :class:`InputError` (every bad-input error type derives from it) exits 2 with one
    line, and Ctrl-C (a ``KeyboardInterrupt``) exits 130 with one line.

    A command run with ``--json`` (its ``json_out`` flag) also prints ``{"status": "error", "reason": ...}``
    on stdout, so a script reading stdout always gets one JSON object.
    """

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except InputError as exc:
            raise _error(str(exc), EXIT_BAD_INPUT, kwargs) from None
        except KeyboardInterrupt:
            raise _error(INTERRUPTED, EXIT_INTERRUPTED, kwargs) from None

    return wrapper


def _error(reason: str, code: int, kwargs: dict) -> typer.Exit:
    if kwargs.get("json_out") is True:
        sys.stdout.write(json.dumps({"status": "error", "reason": reason}) + "\n")
    return fail(reason, code)
