"""``dinoreg-edge register``: one RGB-D pair -> the transform mapping source points into the reference frame."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import typer

from dinoreg_edge.cli.errors import EXIT_FAILED
from dinoreg_edge.cli.options import Acceptance, Fallback, JsonStdout, ModelScale, Refine, Threads


def command(
    bundle: Path = typer.Option(..., help="Bundle folder."),
    ref_color: Path = typer.Option(..., help="Reference colour image."),
    ref_depth: Path = typer.Option(..., help="Reference depth PNG."),
    src_color: Path = typer.Option(..., help="Source colour image."),
    src_depth: Path = typer.Option(..., help="Source depth PNG."),
    intrinsics: Path = typer.Option(..., help="Camera calibration (3DMatch txt, ROS / OpenCV / Kalibr YAML)."),
    depth_scale: float = typer.Option(1000.0, help="Raw depth units per metre (1000 = mm, TUM: 5000)."),
    threads: Threads = 2,
    json_out: JsonStdout = False,
    refine: Refine = "icp",
    acceptance: Acceptance = "bundle",
    model_scale: ModelScale = "auto",
    fallback: Fallback = "classical",
) -> None:
    """Register one RGB-D pair: the transform mapping source points into the reference frame.

    The calibration is matched to the images' size (a resized calibration is scaled, another size
    refused; a 3DMatch txt is taken to be for the images' size) and lens distortion is removed from
    both frames first (colour bilinear, depth nearest-neighbour). An estimate the bundle's acceptance
    rule does not trust (e.g. two frames of different places) is 'failed', with the reason. Exit 1
    when the result is 'failed'.
    """
    import numpy as np

    from dinoreg_edge.calib.undistort import undistort_rgbd
    from dinoreg_edge.data.pairs import read_rgbd
    from dinoreg_edge.errors import InputError
    from dinoreg_edge.runtime.intrinsics import camera_for_images, check_image_files
    from dinoreg_edge.runtime.pipeline import Registrar
    from dinoreg_edge.runtime.settings import RegistrationSettings

    # checked before the images are read
    settings = RegistrationSettings.build(
        threads=threads, refine=refine, acceptance=acceptance, model_scale=model_scale, fallback=fallback
    )
    if not intrinsics.is_file():
        raise InputError(f"intrinsics file not found: {intrinsics}")
    check_image_files(intrinsics, (ref_depth, ref_color, src_depth, src_color))  # from the headers: no decoding
    (rc, rd), (sc, sd) = read_rgbd(ref_color, ref_depth, depth_scale), read_rgbd(src_color, src_depth, depth_scale)
    if rd.shape != sd.shape:
        raise InputError(
            f"{ref_depth} is {rd.shape[1]}x{rd.shape[0]} but {src_depth} is {sd.shape[1]}x{sd.shape[0]}: "
            "one calibration serves one image size; both frames must have it"
        )
    camera = camera_for_images(intrinsics, (rd.shape[1], rd.shape[0]))
    rc, rd, undistorted = undistort_rgbd(camera, rc, rd)
    sc, sd, _ = undistort_rgbd(camera, sc, sd)
    result = Registrar(bundle, settings).register_rgbd(rc, rd, sc, sd, undistorted.K)
    if json_out:
        sys.stdout.write(json.dumps(result.to_json()) + "\n")
        if not result.ok:
            raise typer.Exit(code=EXIT_FAILED)
        return
    typer.echo(f"status: {result.status}" + (f" ({result.reason})" if result.reason else ""))
    typer.echo("T (src -> ref):\n" + np.array2string(result.T, precision=4, suppress_small=True))
    typer.echo(
        f"inliers {result.inliers} / {result.num_correspondences} correspondences, confidence {result.confidence:.2f}"
    )
    if result.refinement is not None:
        r = result.refinement
        typer.echo(
            f"ICP refinement {'kept' if r['accepted'] else 'rejected (LGR pose kept)'}: learned correspondences "
            f"within the verify radius {r['support_initial']} (LGR) -> {r['support_icp']} (ICP)"
        )
    typer.echo("timings (ms): " + ", ".join(f"{k} {v:.0f}" for k, v in result.timings_ms.items()))
    if not result.ok:
        raise typer.Exit(code=EXIT_FAILED)
