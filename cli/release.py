"""``dinoreg-edge release``: a training checkpoint as a release checkpoint (float16 weights, a summary)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def command(
    checkpoint: Annotated[Path, typer.Argument(help="Training checkpoint (best.pt / last.pt).")],
    out: Annotated[Path, typer.Argument(help="Release checkpoint to write.")],
) -> None:
    """Turn a training checkpoint into a release checkpoint: float16 weights, a compact training summary (needs torch)."""
    from dinoreg_edge.model.release import write_release

    path = write_release(checkpoint, out)
    typer.echo(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB)")
