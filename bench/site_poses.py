"""How close the poses ``adapt`` gives a recording come to its ground truth (adapt/site_poses.py).

    dinoreg-edge bench site-poses RECORDING [--frames A:B] [--bundle models/default-int8]
        [--trajectory-out traj.txt] [--json-out OUT.json]

Reads a recording folder (any replay layout with RGB-D frames), hides its poses from the chain,
tracks it, closes loops, optimises the pose graph, and reports the ATE / RPE of the tracked and of
the optimised trajectory against the recording's own poses, the edges tried and kept, and the wall
time. ``--trajectory-out`` writes the optimised trajectory in the TUM format.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

from dinoreg_edge.bench.common import emit
from dinoreg_edge.core.threads import pin_threads
from dinoreg_edge.data.locations import MODELS_DIR


def site_poses_report(
    recording: Path,
    frames: tuple[int, int] | None = None,
    bundle: Path = MODELS_DIR / "default-int8",
    threads: int = 2,
    trajectory_out: Path | None = None,
    json_out: Path | None = None,
) -> dict[str, Any]:
    pin_threads(threads)
    from dinoreg_edge.adapt.site_poses import estimate_site_poses, tum_lines
    from dinoreg_edge.app.deploy_config import KeyframeConfig
    from dinoreg_edge.devices.replay import open_source
    from dinoreg_edge.runtime.pipeline import Registrar
    from dinoreg_edge.runtime.stream import KeyframePolicy

    start, stop = frames if frames is not None else (0, None)
    with open_source(recording) as source:
        loaded = [f for f in source if f.index >= start and (stop is None or f.index < stop)]
    truth = {f.index: f.pose for f in loaded}
    hidden = [dataclasses.replace(f, pose=None) for f in loaded]  # the chain never reads them
    registrar = Registrar(bundle, threads=threads)
    t0 = time.perf_counter()
    poses = estimate_site_poses(hidden, registrar, KeyframePolicy.from_config(KeyframeConfig()))
    seconds = time.perf_counter() - t0
    poses.ground_truth = _truth_of(poses.keys, truth)
    result = {"recording": str(recording), "frames": len(loaded), "seconds": round(seconds, 1), **poses.summary()}
    if trajectory_out is not None:
        trajectory_out.write_text("".join(tum_lines(poses)))
    errors = result["errors"] or {}
    rows = [
        (name, str(e["frames"]), f"{100 * e['ate_rmse_m']:.2f}", f"{100 * e['rpe_translation_rmse_m']:.2f}")
        for name, e in errors.items()
    ]
    print(
        f"{result['frames']} frames, {result['loops_registered']} of {result['loop_candidates']} loop candidates "
        f"registered, {result['loops_kept']} kept, {seconds:.0f} s"
    )
    emit(result, rows, ("trajectory", "frames", "ATE cm", "RPE cm"), json_out)
    return result


def _truth_of(keys: Any, truth: dict[int, Any]) -> Any:
    import numpy as np

    return np.array([np.full((4, 4), np.nan) if truth.get(int(k)) is None else truth[int(k)] for k in keys])
