"""``python -m dinoreg_edge.cli``: the same as the ``dinoreg-edge`` console command."""

from dinoreg_edge.cli import main

main()
