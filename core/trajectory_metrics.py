"""Trajectory error against ground truth: ATE and RPE as the TUM RGB-D benchmark defines them.

* ATE (absolute trajectory error): the estimated camera positions are aligned to the ground truth
  by the rigid motion that fits them best in least squares (Horn / Umeyama without scale, as the
  benchmark's ``evaluate_ate.py``), then the RMSE of the position residuals, metres.
* RPE (relative pose error) over ``delta`` frames: for every i, the error of the estimated motion
  ``inv(P_i) P_{i+delta}`` against the true one; RMSE of its translation (metres) and of its rotation
  angle (degrees), as ``evaluate_rpe.py`` with a fixed frame delta.

Poses are camera-to-world (4, 4); frames without a ground-truth pose are left out of both.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from dinoreg_edge.core.transforms import relative_rotation_error_deg
from dinoreg_edge.errors import InputError


@dataclass(frozen=True)
class TrajectoryError:
    """ATE and RPE of one estimated trajectory (module docstring); ``frames``: poses compared."""

    frames: int
    ate_rmse_m: float
    rpe_translation_rmse_m: float
    rpe_rotation_rmse_deg: float

    def to_json(self) -> dict[str, float | int]:
        return {k: (v if isinstance(v, int) else round(float(v), 6)) for k, v in asdict(self).items()}


def rigid_alignment(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """The rigid motion (4, 4) minimising sum ||T source_i - target_i||^2 over (N, 3) point sets
    (Umeyama 1991 without scale; N >= 3 non-collinear points give a unique answer)."""
    mu_s, mu_t = source.mean(axis=0), target.mean(axis=0)
    H = (source - mu_s).T @ (target - mu_t)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0])
    R = Vt.T @ D @ U.T
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, mu_t - R @ mu_s
    return T


def trajectory_error(estimated: np.ndarray, ground_truth: np.ndarray, delta: int = 1) -> TrajectoryError:
    """ATE and RPE of ``estimated`` (N, 4, 4) against ``ground_truth`` (N, 4, 4), both camera-to-world
    and frame by frame; a ground-truth pose that is not finite (NaN) leaves that frame out."""
    est, gt = np.asarray(estimated, np.float64), np.asarray(ground_truth, np.float64)
    if est.ndim != 3 or est.shape[1:] != (4, 4) or est.shape != gt.shape:
        raise InputError(
            f"trajectory_error: expected two (N, 4, 4) pose arrays of one length, got {est.shape} and {gt.shape}"
        )
    if delta < 1:
        raise InputError(f"trajectory_error: delta must be >= 1 frame, got {delta}")
    known = np.isfinite(gt).all(axis=(1, 2)) & np.isfinite(est).all(axis=(1, 2))
    if known.sum() < 3:
        raise InputError(f"trajectory_error: {int(known.sum())} frames have both poses; need at least 3")
    align = rigid_alignment(est[known, :3, 3], gt[known, :3, 3])
    moved = est[known, :3, 3] @ align[:3, :3].T + align[:3, 3]
    ate = float(np.sqrt(np.mean(np.sum((moved - gt[known, :3, 3]) ** 2, axis=1))))
    pairs = [i for i in range(len(est) - delta) if known[i] and known[i + delta]]
    trans, rot = [], []
    for i in pairs:
        d_est = np.linalg.solve(est[i], est[i + delta])
        d_gt = np.linalg.solve(gt[i], gt[i + delta])
        err = np.linalg.solve(d_gt, d_est)
        trans.append(float(np.linalg.norm(err[:3, 3])))
        rot.append(float(relative_rotation_error_deg(d_est[:3, :3], d_gt[:3, :3])))

    def rms(v: list[float]) -> float:
        return float(np.sqrt(np.mean(np.square(v)))) if v else float("nan")

    return TrajectoryError(int(known.sum()), ate, rms(trans), rms(rot))
