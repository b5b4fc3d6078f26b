"""The ``dinoreg-edge`` console command (subcommands are added module by module)."""
from __future__ import annotations

import typer

app = typer.Typer(add_completion=False, no_args_is_help=True, help="DINOReg edge deployment toolkit.")


@app.callback()
def _root() -> None:
    """DINOReg edge deployment toolkit."""


def main() -> None:
    app()
