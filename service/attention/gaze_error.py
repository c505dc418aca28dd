"""The gaze error the target posterior expects: by the yaw the camera sees, calibrated or not.

The error of a ray grows with the head's turn away from the camera that measured it (seed 002
Table II: yaw against its frontal camera), so the posterior looks the error up at the
camera-relative yaw (the head's forward axis against the optical axis of the ray's camera),
not at the yaw from the table's axis: with cameras at 0 and +-40 deg a table yaw of 30 deg is
about 10 deg off the camera used. A child whose gaze model is calibrated gets the error this
system's calibrated gaze has (``CALIBRATED``: mean absolute horizontal / vertical error per
camera-relative yaw, ``bench/gaze_accuracy.py`` on the tuning face); an uncalibrated one seed
002's uncalibrated table (``GazeErrorModel()``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable

import numpy as np

from gazetable.core.rig import Rig
from gazetable.core.types import GazeRay
from gazetable.service.attention.posterior import GazeErrorModel

# bench/gaze_accuracy.py, calibrated, per frame on fixations, seeds 0-1 at 10 fps (gaze_eval and
# yaw_sweep, the tuning face), binned by camera-relative yaw (docs/BENCHMARKS.md, target accuracy)
CALIBRATED = GazeErrorModel(yaw_deg=(0.0, 15.0, 30.0, 45.0), mae_h_deg=(1.9, 2.6, 3.4, 4.3),
                            mae_v_deg=(2.4, 2.7, 3.1, 3.7))


def camera_yaw_deg(ray: GazeRay, rig: Rig) -> float | None:
    """The angle between the ray's head direction and the direction back along its camera's
    optical axis (0 = facing the camera), or None without a head direction or a known camera."""
    spec = rig.sensors.get(ray.sensor_id)
    if ray.head_direction is None or spec is None:
        return None
    fwd = np.asarray(ray.head_direction, dtype=np.float64)
    n = float(np.linalg.norm(fwd))
    if not np.isfinite(n) or n < 1e-9:
        return None
    back = -spec.T_table_sensor.R[:, 2]
    return float(np.degrees(np.arccos(np.clip(float(fwd @ back) / n, -1.0, 1.0))))


class ErrorModels:
    """Which error model a child's rays get: ``calibrated`` for the children whose gaze model is
    calibrated (those the gaze stage has parameters for), else ``default``."""

    def __init__(self, calibrated_children: Iterable[str] = (), *, calibrated: GazeErrorModel = CALIBRATED,
                 default: GazeErrorModel = GazeErrorModel()) -> None:
        self.calibrated, self.default = calibrated, default
        self._children = frozenset(calibrated_children)

    def for_child(self, child_code: str | None) -> GazeErrorModel:
        return self.calibrated if child_code is not None and child_code in self._children else self.default

    @staticmethod
    def at_camera_yaw(ray: GazeRay, rig: Rig) -> GazeRay:
        """``ray`` with the head yaw the error model reads set to its camera-relative yaw."""
        yaw = camera_yaw_deg(ray, rig)
        return ray if yaw is None else dataclasses.replace(ray, head_yaw_deg=yaw)
