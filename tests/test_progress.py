"""Long work shows progress in a log (no terminal): a line with count, rate and ETA, not silence."""

from __future__ import annotations

import io

from rich.console import Console

from dinoreg_edge.cli import progress as P


def test_not_a_terminal_gets_log_lines_with_rate_and_eta(monkeypatch, capsys):
    console = Console(file=io.StringIO(), force_terminal=False)
    with P.progress("registering pairs", "pairs", console=console, every_s=0.0) as report:
        for done in range(1, 5):
            report(done, 4)
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 4, lines
    assert lines[0].startswith("registering pairs: 1/4 pairs, ") and "ETA" in lines[0]
    assert lines[-1].startswith("registering pairs: 4/4 pairs") and "ETA" not in lines[-1]


def test_a_resumed_job_counts_only_its_own_work_in_the_rate():
    lines = P._LogLines("fine-tuning", "steps", io.StringIO(), 0.0, start=500)
    lines.t0, lines.done, lines.total = 0.0, 510, 1000  # 10 steps of this run in 10 s
    text = lines.line(10.0)
    assert "510/1000 steps, 1.00/s" in text and "ETA 490 s" in text, text


def test_lines_are_rate_limited_but_the_last_one_is_always_written(capsys):
    console = Console(file=io.StringIO(), force_terminal=False)
    with P.progress("overlaps", "pairs", console=console, every_s=3600.0) as report:
        for done in range(1, 101):
            report(done, 100)
    lines = capsys.readouterr().err.strip().splitlines()
    assert [line.split(",")[0] for line in lines] == ["overlaps: 1/100 pairs", "overlaps: 100/100 pairs"]


def test_a_terminal_gets_a_bar_and_no_log_lines(capsys):
    console = Console(file=io.StringIO(), force_terminal=True)
    with P.progress("x", "pairs", console=console) as report:
        report(1, 2)
    assert capsys.readouterr().err == ""
