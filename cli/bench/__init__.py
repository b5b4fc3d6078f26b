"""``dinoreg-edge bench <name>``: the benchmarks, one typer subcommand each.

One module per subcommand (``cli/bench/<module>.py``, with a ``command`` function whose docstring is
its help, or an ``app``, a typer group such as ``poses record|compare``); the computation is in
``bench/<module>.py``. :data:`BENCH_COMMANDS` is the registry: adding a benchmark is one module plus
one line there. ``dinoreg-edge bench PAIRS.json ...`` (a pairs file or an option where the
subcommand's name goes) is ``dinoreg-edge bench registration PAIRS.json ...``, the form this command
had before it had subcommands.
"""

from __future__ import annotations

import importlib
import os

import typer
from typer.core import TyperGroup

from dinoreg_edge.cli.errors import clean_errors

# subcommand -> module under dinoreg_edge.cli.bench (order = the order of `dinoreg-edge bench --help`)
BENCH_COMMANDS: dict[str, str] = {
    "registration": "registration",
    "acceptance": "acceptance",
    "adapt-table": "adapt_table",
    "architecture-latency": "architecture_latency",
    "calibrate-neighbors": "calibrate_neighbors",
    "classical-caps": "classical_caps",
    "classical-memory": "classical_memory",
    "focal-sweep": "focal_sweep",
    "forward-pass": "forward_pass",
    "geometry-speed": "geometry_speed",
    "icp-from-ground-truth": "icp_from_ground_truth",
    "icp-rules": "icp_rules",
    "poses": "poses",
    "runtime-vs-torch": "runtime_vs_torch",
    "scene-table": "scene_table",
    "site-poses": "site_poses",
    "soak": "soak",
    "subgraph-ops": "subgraph_ops",
    "trajectory": "trajectory",
    "verifier": "verifier",
}
DEFAULT_COMMAND = "registration"


def routes_to_registration(first: str, commands: dict) -> bool:
    """Whether ``bench FIRST ...`` is the older ``bench PAIRS.json ...`` form: FIRST is no subcommand's
    name but a pairs file (a ``.json`` name or an existing file) or an option (``bench --bundle B P.json``)."""
    if first in commands or first in ("--help", "-h"):
        return False
    return first.startswith("-") or first.endswith(".json") or os.path.isfile(first)


class BenchGroup(TyperGroup):
    """The ``bench`` group, which sends the older ``bench PAIRS.json ...`` form to ``bench registration``."""

    def parse_args(self, ctx: typer.Context, args: list[str]) -> list[str]:
        if args and routes_to_registration(args[0], self.commands):
            args = [DEFAULT_COMMAND, *args]
        return super().parse_args(ctx, args)


app = typer.Typer(
    cls=BenchGroup,
    no_args_is_help=True,
    help="Benchmarks: registration metrics (`bench PAIRS.json` is `bench registration PAIRS.json`), latency, "
    "calibration and comparisons.",
)

for _name, _module in BENCH_COMMANDS.items():
    _mod = importlib.import_module(f"dinoreg_edge.cli.bench.{_module}")
    if isinstance(getattr(_mod, "app", None), typer.Typer):
        app.add_typer(_mod.app, name=_name)
    else:
        app.command(_name)(clean_errors(_mod.command))
