"""Camera intrinsics for the command line: any calibration file ``calib`` reads -> the camera of the images.

:func:`camera_for_images` matches a calibration file to the images it is used with:

* a file that states its image size (ROS, OpenCV, Kalibr) must be for the images' size, or for a
  size the images are a uniform resize of (the same factor on both axes, up to one pixel of
  rounding): K is then scaled with :meth:`Camera.scaled`; any other size is refused;
* a file without a size (3DMatch ``camera-intrinsics.txt``, KITTI) is taken to be for the images'
  size, and its principal point must lie near the images' centre (within
  :data:`CENTRE_TOLERANCE` of the width / height): a K of 640x480 images used for 4000x3000 ones
  puts it at (320, 240), far from (1999.5, 1499.5), and is refused instead of silently used.

:func:`check_image_files` applies the same rule to image files from their headers, before they are
decoded.

:class:`ImageCalibration` is the same match for a stream (``run``), made once per image size it meets.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np

from dinoreg_edge.calib.camera import CalibrationError, Camera
from dinoreg_edge.core.image_io import image_size
from dinoreg_edge.errors import InputError

#: Largest offset of the principal point from the image centre, as a fraction of the width / height,
#: for calibration files without an image size. Real cameras are within ~5 %; a K for images of
#: half or twice the size is 25 % off.
CENTRE_TOLERANCE = 0.125


def camera_for_images(path: str | Path, image_size: tuple[int, int], what: str = "intrinsics") -> Camera:
    """The camera of a calibration file, for images of ``image_size`` = (width, height) pixels
    (``what`` names the option or field that gave the file, for the message).

    Raises:
        CalibrationError (an InputError) naming the file and both sizes when the file cannot be
        for these images (see the module docstring).
    """
    from dinoreg_edge.calib.formats import detect_format, load_camera
    from dinoreg_edge.calib.formats.registry import REGISTRY

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{what} file not found: {path}")
    width, height = int(image_size[0]), int(image_size[1])
    fmt = detect_format(path)
    if not REGISTRY[fmt].has_image_size:
        camera = load_camera(path, format=fmt, image_size=(width, height))
        centre = np.array([(width - 1) / 2.0, (height - 1) / 2.0])
        offset = np.abs(np.array([camera.cx, camera.cy]) - centre) / np.array([width, height])
        if offset.max() > CENTRE_TOLERANCE:
            raise CalibrationError(
                f"{what} {path}: the file does not state its image size, and its principal point "
                f"({camera.cx:.6g}, {camera.cy:.6g}) is far from the centre ({centre[0]:g}, {centre[1]:g}) of the "
                f"{width}x{height} images (allowed: {CENTRE_TOLERANCE:.1%} of the width / height): is it the "
                "calibration of another resolution?"
            )
        return camera
    camera = load_camera(path, format=fmt)
    if camera.image_size == (width, height):
        return camera
    fw, fh = camera.image_size
    # A uniform resize: the other side follows from one side's factor, up to rounding to whole pixels.
    if abs(fh * width / fw - height) <= 1.0 and abs(fw * height / fh - width) <= 1.0:
        return camera.scaled(width, height)
    raise CalibrationError(
        f"{what} {path}: the calibration is for {fw}x{fh} images but the images are {width}x{height}, "
        f"not a resize of it by one factor (x {width / fw:.4g}, y {height / fh:.4g}); use a calibration of "
        "this resolution"
    )


def check_image_files(path: str | Path, images: Iterable[str | Path]) -> None:
    """Refuse a calibration that cannot be for these image files, from the sizes their headers declare
    (:func:`camera_for_images`), before anything is decoded. Files of a format whose header is not
    read are left to the check after decoding.

    Raises:
        CalibrationError naming the image file, the calibration file and both sizes.
    """
    for image in images:
        size = image_size(image)
        if size is None:
            continue
        try:
            camera_for_images(path, size)
        except CalibrationError as exc:
            raise CalibrationError(f"{exc} ({image} is {size[0]}x{size[1]})") from None


class ImageCalibration:
    """A calibration file for a stream's frames: :meth:`camera_for` matches it to each image size met
    (:func:`camera_for_images`, once per size; a size it cannot be for is refused every time), and
    ``T_cam_lidar`` holds its camera-LiDAR extrinsics, if it has any."""

    def __init__(self, path: str | Path, what: str = "calibration") -> None:
        from dinoreg_edge.calib.formats import load_calibration

        self.path, self.what = Path(path), what
        calibration = load_calibration(self.path)
        self.camera: Camera = getattr(calibration, "camera", calibration)  # as the file states it
        self.T_cam_lidar = getattr(calibration, "T_cam_lidar", None)
        self._by_size: dict[tuple[int, int], Camera | str] = {}  # a size's camera, or why it was refused

    def camera_for(self, image_size: tuple[int, int] | None) -> Camera:
        """The camera for images of ``image_size`` (width, height); None (no image): the file's own.

        Raises:
            CalibrationError (an InputError) naming the file and both sizes.
        """
        if image_size is None:
            return self.camera
        size = (int(image_size[0]), int(image_size[1]))
        if size not in self._by_size:
            try:
                self._by_size[size] = camera_for_images(self.path, size, self.what)
            except InputError as exc:
                self._by_size[size] = str(exc)
        found = self._by_size[size]
        if isinstance(found, str):
            raise CalibrationError(found)
        return found


def read_intrinsics(path: str | Path, image_size: tuple[int, int] | None = None) -> np.ndarray:
    """K (3, 3) from a 3DMatch ``camera-intrinsics.txt`` or a calibration file of ``calib.formats``.

    With ``image_size`` = (width, height), K is the one for images of that size
    (:func:`camera_for_images`); without, K as the file states it (3DMatch: for 640 x 480 images).
    """
    if image_size is not None:
        return np.array(camera_for_images(path, image_size).K)
    path = Path(path)
    if not path.is_file():
        raise InputError(f"intrinsics file not found: {path}")
    from dinoreg_edge.calib.formats import load_calibration

    calibration = load_calibration(path)
    camera = getattr(calibration, "camera", calibration)
    return np.asarray(camera.K, dtype=np.float64)
