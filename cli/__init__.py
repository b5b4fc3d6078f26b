"""The ``dinoreg-edge`` console command.

One module per command (``cli/<module>.py``, each with a ``command`` function whose docstring is its
help; a command with subcommands, ``bench``, is a package ``cli/<module>/`` with an ``app``), shared options in :mod:`cli.options`, and :data:`COMMANDS`, the registry: adding a command is
one new module plus one line there. Every command turns bad input (any
:class:`~dinoreg_edge.errors.InputError`) into one line on stderr and exit code 2, never a traceback.
"""

from __future__ import annotations

import importlib
import sys
import warnings

import typer

from dinoreg_edge.cli.errors import clean_errors

# command name -> module under dinoreg_edge.cli (order = the order of `dinoreg-edge --help`)
COMMANDS: dict[str, str] = {
    "demo": "demo",
    "register": "register",
    "run": "run",
    "export": "export",
    "quantize": "quantize",
    "train": "train",
    "release": "release",
    "pairs": "pairs",
    "bench": "bench",
    "stress": "stress",
    "profile": "profile",
}

app = typer.Typer(
    add_completion=False, no_args_is_help=True, help="DINOReg edge deployment toolkit.", pretty_exceptions_enable=False
)


@app.callback()
def _root() -> None:
    """DINOReg edge deployment toolkit."""


for _name, _module in COMMANDS.items():
    _mod = importlib.import_module(f"dinoreg_edge.cli.{_module}")
    if isinstance(getattr(_mod, "app", None), typer.Typer):  # a command with subcommands (``bench``)
        app.add_typer(_mod.app, name=_name)
    else:
        app.command(_name)(clean_errors(_mod.command))


def _one_line_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """Warnings (a deprecated spelling) as one line on stderr, as errors are, without a source line."""
    print(f"warning: {message}", file=sys.stderr if file is None else file)


def main() -> None:
    warnings.showwarning = _one_line_warning
    app()


if __name__ == "__main__":
    main()
