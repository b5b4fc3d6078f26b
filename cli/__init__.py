"""The ``dinoreg-edge`` console command.

One module per command (``cli/<module>.py``, each with a ``command`` function whose docstring is its
help; a command with subcommands, ``bench``, is a package ``cli/<module>/`` with an ``app``), shared options in :mod:`cli.options`, and :data:`COMMANDS`, the registry: adding a command is
one new module plus one line there. Every command turns bad input (any
:class:`~dinoreg_edge.errors.InputError`) into one line on stderr and exit code 2, never a traceback.

Importing this package is light (the standard library only): typer and the command modules load in
:func:`build_app`, inside :func:`main`'s protection, so Ctrl-C while they load is one line and exit 130.
``app`` (the typer application, e.g. for ``CliRunner``) is built on first use.
"""

from __future__ import annotations

import functools
import importlib
import sys
import warnings
from typing import Any

from dinoreg_edge.cli.errors import EXIT_INTERRUPTED, INTERRUPTED

# command name -> module under dinoreg_edge.cli (order = the order of `dinoreg-edge --help`)
COMMANDS: dict[str, str] = {
    "demo": "demo",
    "register": "register",
    "run": "run",
    "export": "export",
    "quantize": "quantize",
    "train": "train",
    "adapt": "adapt",
    "release": "release",
    "pairs": "pairs",
    "bench": "bench",
    "stress": "stress",
    "profile": "profile",
}


def _root() -> None:
    """DINOReg edge deployment toolkit."""


@functools.cache  # built once; an interrupted build is not cached
def build_app() -> Any:
    """The typer application with every command of :data:`COMMANDS` (imports typer and the command modules)."""
    import typer

    from dinoreg_edge.cli.errors import clean_errors

    application = typer.Typer(
        add_completion=False,
        no_args_is_help=True,
        help="DINOReg edge deployment toolkit.",
        pretty_exceptions_enable=False,
    )
    application.callback()(_root)
    for name, module in COMMANDS.items():
        mod = importlib.import_module(f"dinoreg_edge.cli.{module}")
        if isinstance(getattr(mod, "app", None), typer.Typer):  # a command with subcommands (``bench``)
            application.add_typer(mod.app, name=name)
        else:
            application.command(name)(clean_errors(mod.command))
    return application


def __getattr__(name: str) -> Any:
    if name == "app":
        return build_app()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _one_line_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """Warnings (a deprecated spelling) as one line on stderr, as errors are, without a source line."""
    print(f"warning: {message}", file=sys.stderr if file is None else file)


def main() -> None:
    """The console command. Ctrl-C anywhere, the imports of typer and the commands included: one line, exit 130."""
    try:
        warnings.showwarning = _one_line_warning
        build_app()()
    except KeyboardInterrupt:
        print(f"error: {INTERRUPTED}", file=sys.stderr)
        sys.exit(EXIT_INTERRUPTED)


if __name__ == "__main__":
    main()
