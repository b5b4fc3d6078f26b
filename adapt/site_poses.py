"""Poses of a recording without ground truth: the stream tracker, loop closures, a pose graph.

``dinoreg-edge adapt`` (docs/design.md, "Adapting to a site") needs the camera poses of a user's
recording to build training pairs, and a user has no ground truth. The steps:

1. **Track** the recording with the runtime's stream (:class:`runtime.stream.StreamRegistrar`,
   tracking on): every frame registered against its keyframe gives an *odometry* edge (the frame's
   pose relative to the keyframe) and the tracked trajectory.
2. **Close loops**: keyframes far apart in time (at least ``min_loop_gap`` frames) whose tracked
   poses put the cameras near each other and looking the same way are registered as a pair by the
   full pipeline (the model, the verifier, the classical second opinion); an accepted pair is a
   *loop* edge. Drift makes such pairs disagree with the tracked poses; that is what they correct.
3. **Optimise** the pose graph with Open3D's global optimisation (Levenberg-Marquardt with its line
   process, ``edge_prune_threshold``), which drops the loop edges that disagree with the rest, and
   keep the frames connected to the first one. Each edge's information matrix is Open3D's
   ``get_information_matrix_from_point_clouds`` on the two frames' dense clouds.

Why Open3D: its pose graph optimiser is the one of its reconstruction system, built for exactly
these RGB-D odometry + loop-closure graphs (robust line process, no tuning of kernel widths), it
is already a dependency (the classical second opinion), and it needs no other library.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dinoreg_edge.core.trajectory_metrics import TrajectoryError, trajectory_error
from dinoreg_edge.core.transforms import invert_transform
from dinoreg_edge.errors import InputError
from dinoreg_edge.runtime.frames import PreparedFrame, RgbdInput
from dinoreg_edge.runtime.icp import cap_points
from dinoreg_edge.runtime.stream import KeyframePolicy, StreamRegistrar

INFORMATION_POINTS = 3000  # points per cloud for an edge's information matrix


@dataclass(frozen=True)
class SitePoseSettings:
    """Loop-closure candidates and the optimisation.

    Attributes:
        min_loop_gap: frames apart (in the recording) for two keyframes to be a loop candidate.
        max_loop_distance_m: tracked camera centres at most this far apart, metres.
        max_loop_angle_deg: tracked viewing directions at most this far apart, degrees.
        max_loops_per_keyframe: candidates per keyframe (the nearest earlier keyframes first).
        max_correspondence_m: the information matrices' and the optimisation's correspondence distance.
        edge_prune_threshold: Open3D's line-process threshold: loop edges weighted below it are dropped.
    """

    min_loop_gap: int = 30
    max_loop_distance_m: float = 1.0
    max_loop_angle_deg: float = 45.0
    max_loops_per_keyframe: int = 2
    max_correspondence_m: float = 0.05
    edge_prune_threshold: float = 0.25


@dataclass(frozen=True)
class PoseEdge:
    """``T`` (4, 4) maps points of frame ``source`` into frame ``target`` (a registration of source to target)."""

    source: int
    target: int
    T: np.ndarray
    information: np.ndarray
    loop: bool


@dataclass
class SitePoses:
    """A recording's pseudo ground truth.

    Attributes:
        keys: (N,) frame indices (of the recording) that have a pose, in order.
        timestamps: (N,) seconds.
        tracked: (N, 4, 4) camera-to-world poses of the stream tracker (world = the first frame).
        poses: (N, 4, 4) the poses after the pose graph optimisation.
        ground_truth: (N, 4, 4) the recording's own poses (NaN where it has none), never used above.
        edges: the graph's edges before the optimisation; ``kept_loops``: loop edges it kept.
        loop_candidates: keyframe pairs tried for a loop; ``failed_frames``: frames the tracker lost.
    """

    keys: np.ndarray
    timestamps: np.ndarray
    tracked: np.ndarray
    poses: np.ndarray
    ground_truth: np.ndarray
    edges: list[PoseEdge] = field(default_factory=list)
    kept_loops: int = 0
    loop_candidates: int = 0
    failed_frames: list[int] = field(default_factory=list)

    def errors(self) -> dict[str, TrajectoryError] | None:
        """ATE / RPE of the tracked and the optimised poses against the recording's own poses, or None
        when fewer than 3 frames have one."""
        if np.isfinite(self.ground_truth).all(axis=(1, 2)).sum() < 3:
            return None
        return {
            "tracked": trajectory_error(self.tracked, self.ground_truth),
            "optimised": trajectory_error(self.poses, self.ground_truth),
        }

    def summary(self) -> dict[str, Any]:
        errors = self.errors()
        loops = [e for e in self.edges if e.loop]
        return {
            "frames_with_pose": len(self.keys),
            "failed_frames": len(self.failed_frames),
            "odometry_edges": len(self.edges) - len(loops),
            "loop_candidates": self.loop_candidates,
            "loops_registered": len(loops),
            "loops_kept": self.kept_loops,
            "errors": None if errors is None else {k: v.to_json() for k, v in errors.items()},
        }


def tum_lines(poses: SitePoses) -> list[str]:
    """The optimised trajectory as TUM lines (``timestamp tx ty tz qx qy qz qw``; ``run``'s writer)."""
    from dinoreg_edge.app.run_outputs import tum_line

    return [tum_line(float(stamp), T) for stamp, T in zip(poses.timestamps, poses.poses)]


# ----------------------------------------------------------------------------- the steps


@dataclass
class _Track:
    """What tracking leaves for the graph: per frame with a pose its index, time, tracked pose, own
    pose; the odometry edges; the keyframes' prepared frames; the frames it lost."""

    keys: list[int] = field(default_factory=list)
    stamps: list[float] = field(default_factory=list)
    tracked: list[np.ndarray] = field(default_factory=list)
    truth: list[np.ndarray] = field(default_factory=list)
    edges: list[PoseEdge] = field(default_factory=list)
    keyframes: dict[int, PreparedFrame] = field(default_factory=dict)
    failed: list[int] = field(default_factory=list)


def track_recording(
    frames: Iterable[Any],
    registrar: Any,
    policy: KeyframePolicy,
    settings: SitePoseSettings,
    progress: Callable[[int], None] | None = None,
) -> _Track:
    """Step 1: every frame (a ``devices.base.Frame`` with colour, depth and camera) through the stream."""
    stream = StreamRegistrar(registrar, policy, tracking="icp")
    track = _Track()
    previous: tuple[int, PreparedFrame] | None = None
    for n, frame in enumerate(frames, 1):
        if frame.depth is None or frame.camera is None:
            raise InputError(f"frame {frame.index} ({frame.source}): adapt needs RGB-D frames with a camera")
        step = stream.register_frame(RgbdInput(frame.color, frame.depth, frame.camera.K), key=frame.index)
        ok = step.result is None or step.result.ok
        if step.rekeyed and previous is not None and step.keyframe == previous[0]:
            track.keyframes[previous[0]] = previous[1]  # the stream moved its keyframe to the last frame
        if not ok:
            track.failed.append(frame.index)
        else:
            track.keys.append(frame.index)
            track.stamps.append(float(frame.timestamp))
            track.tracked.append(step.T_world)
            track.truth.append(np.full((4, 4), np.nan) if frame.pose is None else np.asarray(frame.pose, float))
            if step.result is not None and step.keyframe in track.keyframes:
                ref = track.keyframes[step.keyframe]
                info = information(ref, step.frame, step.result.T, settings.max_correspondence_m)
                track.edges.append(PoseEdge(frame.index, step.keyframe, step.result.T, info, loop=False))
        if step.new_keyframe and ok:
            track.keyframes[frame.index] = step.frame
        previous = (frame.index, step.frame) if ok else None
        if progress is not None:
            progress(n)
    return track


def information(ref: PreparedFrame, src: PreparedFrame, T: np.ndarray, max_distance_m: float) -> np.ndarray:
    """(6, 6) Open3D's information matrix of the edge ``T`` (src -> ref) on the frames' dense clouds."""
    from dinoreg_edge.runtime.classical import open3d

    o3d = open3d()

    def cloud(frame: PreparedFrame) -> Any:
        points = frame.fine_points_m if frame.icp_cloud is None else frame.icp_cloud
        return o3d.geometry.PointCloud(
            o3d.utility.Vector3dVector(np.asarray(cap_points(points, INFORMATION_POINTS), np.float64))
        )

    return np.asarray(
        o3d.pipelines.registration.get_information_matrix_from_point_clouds(
            cloud(src), cloud(ref), float(max_distance_m), np.asarray(T, np.float64)
        )
    )


def loop_candidates(track: _Track, settings: SitePoseSettings) -> list[tuple[int, int]]:
    """Step 2's pairs (earlier keyframe, later keyframe): far apart in time, near in the tracked poses."""
    pose_of = dict(zip(track.keys, track.tracked))
    keys = sorted(k for k in track.keyframes if k in pose_of)
    pairs = []
    for b in keys:
        near = []
        for a in keys:
            if b - a < settings.min_loop_gap:
                continue
            Ta, Tb = pose_of[a], pose_of[b]
            distance = float(np.linalg.norm(Ta[:3, 3] - Tb[:3, 3]))
            cos = float(np.clip(Ta[:3, 2] @ Tb[:3, 2], -1.0, 1.0))  # the cameras' viewing axes
            if distance <= settings.max_loop_distance_m and np.degrees(np.arccos(cos)) <= settings.max_loop_angle_deg:
                near.append((distance, a))
        pairs += [(a, b) for _, a in sorted(near)[: settings.max_loops_per_keyframe]]
    return pairs


def close_loops(track: _Track, registrar: Any, settings: SitePoseSettings) -> tuple[list[PoseEdge], int]:
    """Step 2: each candidate registered by the full pair pipeline; the accepted ones as loop edges."""
    candidates = loop_candidates(track, settings)
    edges = []
    for a, b in candidates:
        ref, src = track.keyframes[a], track.keyframes[b]
        result = registrar.register(ref, src)
        if result.ok:
            edges.append(PoseEdge(b, a, result.T, information(ref, src, result.T, settings.max_correspondence_m), True))
    return edges, len(candidates)


def optimise(track: _Track, loops: list[PoseEdge], settings: SitePoseSettings) -> tuple[np.ndarray, int, np.ndarray]:
    """Step 3: (poses (N, 4, 4) after the optimisation, loop edges kept, (N,) bool frames connected to
    the first) over ``track``'s frames."""
    from dinoreg_edge.runtime.classical import open3d

    reg = open3d().pipelines.registration
    index = {k: i for i, k in enumerate(track.keys)}
    edges = [e for e in track.edges + loops if e.source in index and e.target in index]
    graph = reg.PoseGraph()
    for T in track.tracked:
        graph.nodes.append(reg.PoseGraphNode(np.asarray(T, np.float64)))
    for e in edges:
        graph.edges.append(reg.PoseGraphEdge(index[e.source], index[e.target], e.T, e.information, uncertain=e.loop))
    if edges:
        option = reg.GlobalOptimizationOption(
            max_correspondence_distance=settings.max_correspondence_m,
            edge_prune_threshold=settings.edge_prune_threshold,
            reference_node=0,
        )
        reg.global_optimization(
            graph, reg.GlobalOptimizationLevenbergMarquardt(), reg.GlobalOptimizationConvergenceCriteria(), option
        )
    kept = sum(1 for e in graph.edges if e.uncertain)
    links = [(int(e.source_node_id), int(e.target_node_id)) for e in graph.edges]
    poses = np.array([np.asarray(n.pose) for n in graph.nodes])
    # the optimiser keeps node 0 where it was; re-anchor so that the first frame is the world frame
    poses = np.einsum("ij,njk->nik", invert_transform(poses[0]), poses)
    return poses, kept, _connected_to_first(len(track.keys), links)


def _connected_to_first(n: int, links: list[tuple[int, int]]) -> np.ndarray:
    """(n,) bool: the nodes a chain of ``links`` connects to node 0."""
    neighbours: dict[int, list[int]] = {}
    for a, b in links:
        neighbours.setdefault(a, []).append(b)
        neighbours.setdefault(b, []).append(a)
    seen, todo = {0}, [0]
    while todo:
        for m in neighbours.get(todo.pop(), []):
            if m not in seen:
                seen.add(m)
                todo.append(m)
    return np.array([i in seen for i in range(n)], bool)


def estimate_site_poses(
    frames: Iterable[Any],
    registrar: Any,
    policy: KeyframePolicy,
    settings: SitePoseSettings | None = None,
    progress: Callable[[int], None] | None = None,
) -> SitePoses:
    """Steps 1-3 (the module docstring) over a recording's frames; see :class:`SitePoses`."""
    settings = settings or SitePoseSettings()
    track = track_recording(frames, registrar, policy, settings, progress)
    if len(track.keys) < 3:
        raise InputError(f"only {len(track.keys)} frames of the recording could be tracked; adapt needs at least 3")
    loops, tried = close_loops(track, registrar, settings)
    poses, kept, connected = optimise(track, loops, settings)
    keep = np.flatnonzero(connected)
    return SitePoses(
        keys=np.asarray(track.keys)[keep],
        timestamps=np.asarray(track.stamps)[keep],
        tracked=np.asarray(track.tracked)[keep],
        poses=poses[keep],
        ground_truth=np.asarray(track.truth)[keep],
        edges=track.edges + loops,
        kept_loops=kept,
        loop_candidates=tried,
        failed_frames=track.failed + [int(k) for i, k in enumerate(track.keys) if not connected[i]],
    )
