"""The command line as a user meets it: every registered command, its help, the shared options, exit codes.

Runs through typer's ``CliRunner`` (the same click command the console script runs).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from dinoreg_edge.cli import COMMANDS, app

ROOT = Path(__file__).resolve().parents[1]
GROUP = typer.main.get_command(app)
SHARED_HELP = {"--threads", "--json", "--json-out", "--root", "--refine"}


def _invoke(*args: str):
    return CliRunner().invoke(app, list(args), env={"COLUMNS": "240"})


def _leaves(group, prefix: str = "") -> dict:
    """Every command that runs something, by its full name (``bench registration``), subcommands included."""
    found = {}
    for name, cmd in group.commands.items():
        full = f"{prefix}{name}"
        found.update(_leaves(cmd, full + " ") if hasattr(cmd, "commands") else {full: cmd})
    return found


LEAVES = _leaves(GROUP)


def _options(name: str) -> dict:
    cmd = LEAVES.get(name) or GROUP.commands[name]
    return {opt: p for p in cmd.params for opt in getattr(p, "opts", [])}


def test_registry_is_what_the_console_command_offers() -> None:
    assert sorted(GROUP.commands) == sorted(COMMANDS)
    for module in COMMANDS.values():
        one = (ROOT / "cli" / f"{module}.py").is_file() or (ROOT / "cli" / module / "__init__.py").is_file()
        assert one, f"cli/{module}.py: a command is one module (with subcommands, one package)"
    listed = _invoke("--help")
    assert listed.exit_code == 0
    for name in COMMANDS:
        assert name in listed.output


@pytest.mark.parametrize("name", list(COMMANDS))
def test_every_command_has_help(name: str) -> None:
    result = _invoke(name, "--help")
    assert result.exit_code == 0, result.output
    summary = (GROUP.commands[name].help or "").strip()
    assert summary, f"{name}: no help text (the command function's docstring)"
    assert summary.split()[0] in result.output
    for opt in _options(name):
        if opt.startswith("--"):
            assert opt in result.output, f"{name} --help does not list {opt}"


def test_shared_options_mean_the_same_everywhere() -> None:
    """--json prints to stdout (a flag), --json-out takes a file, --root is a folder, --threads an int >= 1."""
    seen: dict[str, set[str]] = {}
    for name in LEAVES:
        opts = _options(name)
        assert "--pairs-root" not in opts, f"{name}: the image root option is --root"
        for opt, param in opts.items():
            seen.setdefault(opt, set()).add(name)
            if opt == "--json":
                assert param.is_flag, f"{name} --json must be a flag (print JSON); a file is --json-out"
            if opt == "--json-out":
                assert not param.is_flag and param.bare_type() == "Path", f"{name} --json-out must take a path"
            if opt == "--threads":
                assert param.bare_type() == "int" and param.min == 1, f"{name} --threads"
    # one declaration per shared option: the same help text wherever it appears
    for opt in SHARED_HELP:
        helps = {
            (p.help or "").split(" (default")[0].split(" Repeatable")[0]
            for n in seen.get(opt, ())
            for o, p in _options(n).items()
            if o == opt
        }
        assert len(helps) <= 1 or opt == "--root", f"{opt} is declared with different help texts: {helps}"
    # every command that measures writes JSON a script can read
    for name in ("bench registration", "stress", "profile", "quantize"):
        assert "--json-out" in _options(name), name
    for name in ("demo", "register", "run"):
        assert "--json" in _options(name), name


@pytest.mark.parametrize(
    "args, says",
    [
        (["export", "--random-init", "--preset", "tiny", "--image-size", "100", "100", "--out", "{tmp}/b"], "14"),
        (["export", "--random-init", "--preset", "no-such-preset", "--out", "{tmp}/b"], "no-such-preset"),
        (["bench", "{tmp}/missing.json", "--baseline", "sift"], "pairs file not found"),
        (["profile", "--bundle", "{tmp}/nowhere"], "nowhere"),
        (["run", "{tmp}/missing.yaml"], "deploy config not found"),
        (["pairs", "{tmp}/noscan", "--out", "{tmp}/p.json"], "scene folder not found"),
        (["stress", "{tmp}/missing.json", "--bundle", "{tmp}/nowhere"], "nowhere"),
        (["train", "--out", "{tmp}/run"], "nothing to train on"),
        (["quantize", "{tmp}/nowhere", "--calib", "{tmp}", "--out", "{tmp}/q"], "nowhere"),
        (
            [
                "register",
                "--bundle",
                "{tmp}",
                "--ref-color",
                "a.jpg",
                "--ref-depth",
                "a.png",
                "--src-color",
                "b.jpg",
                "--src-depth",
                "b.png",
                "--intrinsics",
                "{tmp}/k.txt",
            ],
            "intrinsics file not found",
        ),
        (["demo", "--limit", "2"], "--root and --limit apply to --pairs"),
    ],
)
def test_bad_input_is_one_line_and_exit_code_2(tmp_path: Path, args: list[str], says: str) -> None:
    result = CliRunner().invoke(app, [a.replace("{tmp}", str(tmp_path)) for a in args])
    assert result.exit_code == 2, (result.exit_code, result.output, result.exception)
    assert "Traceback" not in result.output
    errors = [line for line in result.output.splitlines() if line.startswith("error: ")]
    assert len(errors) == 1 and says in errors[0], result.output


def test_item16_json_flag_prints_an_error_object_for_bad_input(tmp_path: Path) -> None:
    """--json: a script reading stdout gets one JSON object, for bad input too (exit code 2)."""
    deploy = tmp_path / "deploy.yaml"
    deploy.write_text("bundle: ../nowhere\nsource: {type: synthetic, options: {num_frames: 2}}\n")
    result = CliRunner().invoke(app, ["run", str(deploy), "--json"])
    assert result.exit_code == 2
    doc = json.loads(result.stdout)  # exactly one object; the error line goes to stderr
    assert doc["status"] == "error" and "not a bundle folder" in doc["reason"]
