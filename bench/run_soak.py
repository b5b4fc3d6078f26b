"""Soak test of ``dinoreg-edge run`` on the synthetic source: frames/s, skipped frames, memory growth.

    dinoreg-edge bench soak [--frames 10000] [--fps 30] [--size 160x120] [--threads 2]
        [--bundle DIR] [--out DIR] [--json-out OUT]

The synthetic camera delivers frames in real time at ``--fps``; the run loop keeps only the newest
frame when it falls behind (and counts the rest). RSS is sampled every second; growth is measured
from the end of a warm-up (the first 2 % of the run, at least 30 s) to the end. Prints JSON and a table.
"""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path
from typing import Any

from dinoreg_edge.bench.common import emit, moved_to_cli
from dinoreg_edge.core.threads import pin_threads
from dinoreg_edge.errors import InputError


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def parse_size(size: str) -> tuple[int, int]:
    """``WxH`` (``160x120``) -> (width, height)."""
    try:
        w, h = (int(v) for v in size.lower().split("x"))
    except ValueError:
        raise InputError(f"--size: expected WIDTHxHEIGHT such as 160x120, got {size!r}") from None
    return w, h


def soak(
    frames: int = 10000,
    fps: float = 30.0,
    size: str = "160x120",
    threads: int = 2,
    bundle: str = "untrained:tiny",
    out: Path = Path("out/soak"),
    json_out: Path | None = None,
) -> dict[str, Any]:
    """``run`` on ``frames`` synthetic frames delivered in real time; print JSON and a table."""
    w, h = parse_size(size)
    pin_threads(threads)
    from dinoreg_edge.app.deploy_config import DeployConfig
    from dinoreg_edge.app.run import run_stream

    config = DeployConfig.model_validate(
        {
            "bundle": bundle,
            "base_dir": Path.cwd(),
            "source": {
                "type": "synthetic",
                "options": {
                    "num_frames": frames,
                    "seed": 0,
                    "width": w,
                    "height": h,
                    "fps": fps,
                    "realtime": True,
                },
            },
            "runtime": {"threads": threads, "keep_latest_only": "always"},
            "outputs": {"dir": str(out)},
        }
    )
    samples: list[tuple[float, float]] = []
    done = threading.Event()

    def sampler() -> None:
        t0 = time.monotonic()
        while not done.is_set():
            samples.append((time.monotonic() - t0, _rss_mb()))
            done.wait(1.0)

    thread = threading.Thread(target=sampler, daemon=True)
    thread.start()
    summary = run_stream(config, say=print)
    done.set()
    thread.join()
    duration = samples[-1][0] if samples else 0.0
    warm = max(30.0, 0.02 * duration)
    after = [r for t, r in samples if t >= warm] or [r for _, r in samples]
    traj_lines = sum(1 for _ in open(out / "trajectory.txt"))
    result = {
        "frames_source": frames,
        "fps_source": fps,
        "size": [w, h],
        "threads": threads,
        "frames_in": summary["frames_in"],
        "processed": summary["processed"],
        "registered": summary["registered"],
        "failed": summary["failed"],
        "bad_frames": summary["bad_frames"],
        "errors": summary["errors"],
        "skipped_latest": summary["skipped_latest"],
        "keyframes": summary["keyframes"],
        "fps_processed": summary["fps"],
        "wall_s": summary["wall_s"],
        "trajectory_lines": traj_lines,
        "rss_start_mb": after[0],
        "rss_end_mb": after[-1],
        "rss_max_mb": max(r for _, r in samples),
        "rss_growth_mb": after[-1] - after[0],
        "stopped_by": summary["stopped_by"],
    }
    rows = [(k, f"{v:.2f}" if isinstance(v, float) else str(v)) for k, v in result.items()]
    emit(result, rows, ("metric", "value"), json_out)
    return result


if __name__ == "__main__":
    moved_to_cli("soak")
