"""Builds the default rig of the twin table (issue 3) from its stated geometry.

Run ``python -m gazetable.core.default_rig`` to regenerate ``data/default_rig.toml``; the numbers
here are the design's, the file is what every other part reads.
"""

from __future__ import annotations

import numpy as np

from gazetable.core.camera import CameraModel
from gazetable.core.geometry import look_at
from gazetable.core.rig import DEFAULT_RIG_PATH, RIG_VERSION, Rig, SensorSpec, Target, save_rig

CHILD_EYE_MM = np.array([-650.0, 0.0, 300.0])
ROBOT_HEAD_MM = np.array([650.0, 0.0, 350.0])
FACE_CAM_AZIMUTHS_DEG = {"face_right": -40.0, "face_centre": 0.0, "face_left": 40.0}
FACE_CAM_DIST = (-0.06, 0.02, 0.0, 0.0, 0.0)  # mild barrel distortion of a typical webcam


def build_default_rig(*, date: str = "2026-12-13") -> Rig:
    sensors: dict[str, SensorSpec] = {}
    cam = CameraModel.from_fov(1280, 720, 70.0, dist=FACE_CAM_DIST)
    drop = 120.0
    horiz = float(np.sqrt(600.0 ** 2 - drop ** 2))  # 600 mm from the head in 3D
    for sid, az in FACE_CAM_AZIMUTHS_DEG.items():
        a = np.radians(az)
        pos = CHILD_EYE_MM + np.array([horiz * np.cos(a), horiz * np.sin(a), -drop])
        sensors[sid] = SensorSpec(sid, "webcam-1280x720", "face_cam", cam, look_at(pos, CHILD_EYE_MM),
                                  False, 0.0, date)
    oak = CameraModel.from_fov(640, 400, 72.0)
    p1 = np.array([CHILD_EYE_MM[0] + 700.0, 0.0, 100.0])
    sensors["oak_child"] = SensorSpec("oak_child", "oak-d", "child_depth", oak, look_at(p1, CHILD_EYE_MM),
                                      True, 0.0, date)
    p2 = np.array([0.0, 0.0, 1300.0])
    # Pitched a little toward the robot so the table top and the robot's head both fit.
    sensors["oak_table"] = SensorSpec("oak_table", "oak-d", "table_depth", oak,
                                      look_at(p2, np.array([140.0, 0.0, 0.0]), up=np.array([0.0, 1.0, 0.0])),
                                      True, 0.0, date)
    targets = {
        "robot": Target("robot", "robot", ROBOT_HEAD_MM, np.array([180.0, 180.0, 180.0]), "the robot"),
        "therapist": Target("therapist", "therapist", np.array([100.0, 750.0, 450.0]),
                            np.array([200.0, 200.0, 250.0]), "the therapist"),
    }
    return Rig(sensors, (1200.0, 800.0), (0.0, 0.0, 1.0, 0.0), targets, CHILD_EYE_MM.copy(),
               "gazetable default twin table", date, "gazetable 0.1.0", RIG_VERSION)


if __name__ == "__main__":
    save_rig(build_default_rig(), DEFAULT_RIG_PATH)
    print(DEFAULT_RIG_PATH)
