"""Calibration stills at a higher resolution than the stream, and the lens that follows for the stream.

A depth unit's colour stream (640x400) is an ISP downscale of a far sharper sensor, and the
stereo pair itself is 1280x800. Calibration captures the depth units' colour views as stills at
``STILL_SCALE`` times the stream size, with the same aspect and field of view (the same sensor
crop, only less downscaling), so the solve runs on corners 2x finer and the stream's intrinsics
follow by scaling K (distortion coefficients act on normalised coordinates and are kept). A
still whose aspect differs from the stream's would mean another crop, i.e. another lens: refused.
"""

from __future__ import annotations

import logging

import numpy as np

from gazetable.calibration.detect import BoardView
from gazetable.calibration.errors import CalibrationError
from gazetable.core.camera import CameraModel

logger = logging.getLogger(__name__)

STILL_SCALE = 2.0  # 640x400 stream -> 1280x800 stills (the OV9282/OV9782 pair's native size)
ASPECT_TOL = 2e-3  # relative; integer rounding of a scaled size stays far below this


def still_size(stream_size: tuple[int, int], *, scale: float = STILL_SCALE) -> tuple[int, int]:
    """(width, height) of the still at ``scale`` times a stream of ``stream_size`` (even, same aspect)."""
    if scale <= 0:
        raise ValueError(f"still scale must be > 0, got {scale}")
    w, h = stream_size
    return int(round(w * scale / 2.0)) * 2, int(round(h * scale / 2.0)) * 2


def camera_at_size(camera: CameraModel, size: tuple[int, int], *, sensor_id: str) -> CameraModel:
    """``camera``'s lens at another output size of the same field of view (K scaled, distortion kept).

    Raises:
        CalibrationError: the size's aspect differs from the camera's (another crop of the sensor,
            so the lens does not follow by scaling), naming the sensor and both sizes.
    """
    w, h = int(size[0]), int(size[1])
    if (w, h) == (camera.width, camera.height):
        return camera
    if w <= 0 or h <= 0 or abs((w / h) / (camera.width / camera.height) - 1.0) > ASPECT_TOL:
        raise CalibrationError(
            f"image size {w}x{h} does not have the aspect of the stream's {camera.width}x{camera.height}",
            sensor=sensor_id,
            todo=f"capture stills with the stream's aspect and field of view (e.g. "
                 f"{'x'.join(map(str, still_size((camera.width, camera.height))))} or "
                 f"{camera.width}x{camera.height})")
    return camera.scaled(w, h)


def view_sizes(views: list[BoardView]) -> dict[str, tuple[int, int]]:
    """The one image size of each sensor's views.

    Raises:
        CalibrationError: one sensor's views come at two sizes (one lens per solve).
    """
    sizes: dict[str, set[tuple[int, int]]] = {}
    for v in views:
        sizes.setdefault(v.sensor_id, set()).add((int(v.image_size[0]), int(v.image_size[1])))
    for sid, s in sizes.items():
        if len(s) > 1:
            found = ", ".join(f"{w}x{h}" for w, h in sorted(s))
            raise CalibrationError(f"views at several image sizes ({found})", sensor=sid,
                                   todo="record all of this sensor's views at one size (stills or stream)")
    return {sid: next(iter(s)) for sid, s in sizes.items()}


def cameras_for_views(cameras: dict[str, CameraModel], views: list[BoardView]) -> dict[str, CameraModel]:
    """Each camera at the size of its sensor's views (unchanged where it has none)."""
    sizes = view_sizes(views)
    return {sid: camera_at_size(cam, sizes[sid], sensor_id=sid) if sid in sizes else cam
            for sid, cam in cameras.items()}


def rescale_view(view: BoardView, size: tuple[int, int]) -> BoardView:
    """The same detection in the pixels of another output size (pixel-centre convention)."""
    w, h = int(size[0]), int(size[1])
    if (w, h) == tuple(view.image_size):
        return view
    s = np.array([w / view.image_size[0], h / view.image_size[1]])
    return BoardView(view.sensor_id, view.view_id, view.ids, (view.corners_px + 0.5) * s - 0.5, (w, h),
                     view.sharpness)
