"""Soak test of ``dinoreg-edge run`` on the synthetic source: frames/s, skipped frames, memory growth.

    python -m dinoreg_edge.bench.run_soak [--frames 10000] [--fps 30] [--size 160x120] [--threads 2]
        [--bundle DIR | --deploy deploy.yaml] [--out DIR] [--json-out OUT]

The synthetic camera delivers frames in real time at ``--fps``; the run loop keeps only the newest
frame when it falls behind (and counts the rest). RSS is sampled every second; growth is measured
from the end of a warm-up (the first 2 % of the run, at least 30 s) to the end. Prints JSON and a table.
"""

from __future__ import annotations

import argparse
import os
import threading
import time
from pathlib import Path

from dinoreg_edge.bench.common import emit
from dinoreg_edge.core.threads import pin_threads


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=10000)
    parser.add_argument("--fps", type=float, default=30.0)
    parser.add_argument("--size", default="160x120")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--bundle", default="untrained:tiny")
    parser.add_argument("--out", type=Path, default=Path("out/soak"))
    parser.add_argument("--json-out", type=Path, default=None)
    args = parser.parse_args(argv)
    pin_threads(args.threads)
    from dinoreg_edge.app.deploy_config import DeployConfig
    from dinoreg_edge.app.run import run_stream

    w, h = (int(v) for v in args.size.lower().split("x"))
    config = DeployConfig.model_validate(
        {
            "bundle": args.bundle,
            "base_dir": Path.cwd(),
            "source": {
                "type": "synthetic",
                "options": {
                    "num_frames": args.frames,
                    "seed": 0,
                    "width": w,
                    "height": h,
                    "fps": args.fps,
                    "realtime": True,
                },
            },
            "runtime": {"threads": args.threads, "keep_latest_only": "always"},
            "outputs": {"dir": str(args.out)},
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
    traj_lines = sum(1 for _ in open(args.out / "trajectory.txt"))
    result = {
        "frames_source": args.frames,
        "fps_source": args.fps,
        "size": [w, h],
        "threads": args.threads,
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
    emit(result, rows, ("metric", "value"), args.json_out)


if __name__ == "__main__":
    main()
