"""Procedural synthetic RGB-D source: textured indoor rooms ray-cast in numpy.

A scene is an axis-aligned room (a box seen from inside) furnished with yaw-rotated boxes, spheres
and vertical cylinders, all drawn from ``numpy.random.default_rng(seed)``. Every surface carries a
baked procedural texture (multi-octave value noise on a base colour plus random "posters": stripes,
blobs, polygons, colour grids, text) so that both the image and the geometry give a registration
method something to hold on to. A vectorised ray caster returns exact depth, Lambertian-shaded
colour and the ground-truth camera pose.

Conventions (same as OpenCV / 7-Scenes / the rest of dinoreg-edge):

* World frame: metres, z up, room floor at z = 0, room spanning ``[0, Lx] x [0, Ly] x [0, Lz]``.
* Camera frame: x right, y down, z forward. ``pose`` is camera-to-world (4x4).
* Pixels: u = column, v = row, pixel centres at integer coordinates; ``depth`` is the camera-frame
  z of the surface seen through the pixel centre (metres, float32, 0 = invalid).
* ``T_src_to_ref = inv(pose_ref) @ pose_src`` maps src camera points into the ref camera frame:
  ``p_ref = R @ p_src + t``.

Torch-free: numpy, cv2 (texture drawing / resizing) and scipy (overlap KD-tree) only.

Modules, one job each: ``validation`` (SyntheticError, argument checks), ``camera`` (default
intrinsics, look_at), ``shapes`` (Box, Sphere, Cylinder, RoomLayout), ``layout`` (random rooms),
``textures`` (procedural images), ``atlas`` (the scene's face textures), ``raycast`` (ray /
primitive hits), ``shading`` (surface coordinates, normals, light), ``noise`` (SensorNoise),
``frame`` (SyntheticFrame), ``overlap`` (ground-truth overlap on the core geometry), ``poses``
(camera placement, trajectories), ``pairs`` (pairs with a requested overlap), ``scene``
(SyntheticScene) and ``source`` (SyntheticSource).
"""

from __future__ import annotations

from dinoreg_edge.devices.synthetic.camera import (
    KINECT_CX,
    KINECT_CY,
    KINECT_FX,
    KINECT_SIZE,
    default_intrinsics,
    look_at,
)
from dinoreg_edge.devices.synthetic.frame import SyntheticFrame
from dinoreg_edge.devices.synthetic.layout import random_layout
from dinoreg_edge.devices.synthetic.noise import SensorNoise, apply_sensor_noise
from dinoreg_edge.devices.synthetic.overlap import compute_overlap
from dinoreg_edge.devices.synthetic.scene import SyntheticScene
from dinoreg_edge.devices.synthetic.shapes import Box, Cylinder, RoomLayout, Sphere
from dinoreg_edge.devices.synthetic.source import SyntheticSource
from dinoreg_edge.devices.synthetic.validation import SyntheticError

__all__ = [
    "KINECT_CX",
    "KINECT_CY",
    "KINECT_FX",
    "KINECT_SIZE",
    "SyntheticError",
    "SyntheticFrame",
    "SensorNoise",
    "Box",
    "Sphere",
    "Cylinder",
    "RoomLayout",
    "SyntheticScene",
    "SyntheticSource",
    "apply_sensor_noise",
    "compute_overlap",
    "default_intrinsics",
    "look_at",
    "random_layout",
]
