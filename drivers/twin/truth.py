"""Ground truth the twin attaches to every ``Frame.truth`` (JSON-serialisable except ``id_buffer``).

Keys (table frame, mm, unit vectors; per-image values in distorted pixels of that sensor):

- ``schema``: ``"gazetable.twin_truth/1"``; ``scenario``, ``seed``, ``t_s`` (scene time),
  ``latency_ns`` (this sensor's capture-to-host latency, already added to ``Frame.t_ns``)
- ``present``: the child is at the table; ``head``: ``{"R", "t_mm", "yaw_deg", "pitch_deg"}``
  (``T_table_head``; head frame x forward, y the child's left, z up, origin between the irises)
  or ``None`` when away
- ``eyes``: per ``"left"``/``"right"`` (the child's): ``eyeball_centre_mm``, ``pupil_centre_mm``
  (centre of the pupil disc on the eyeball), ``optical_axis``, ``visual_axis`` (optical turned by
  kappa), ``kappa_deg`` [nasal, up], ``iris_radius_mm``, ``pupil_radius_mm``, ``closure`` (0 open
  .. 1 shut)
- ``eye_corners_mm``: per eye ``[outer, inner]``
- ``gaze``: ``{"origin_mm" (midpoint of the eyeball centres), "direction", "fixation_point_mm"}``
  or ``None``; ``looked_at``: object id, ``robot``, ``therapist`` or ``elsewhere`` (also during
  saccades and when away); ``in_saccade``, ``blink`` (closure)
- ``robot``: the robot's head ``{"position_mm", "R"}`` (table frame; R's columns its forward,
  left, up) or ``None`` without a robot target; ``therapist_mm``: the therapist's head centre
  (or ``None``)
- ``objects``: ``{id: {"shape", "centre_mm", "size_mm"}}``; ``led_on``: the event box LED as
  this sensor sees it; ``cue``: the cue being reacted to (``{"t_s", "who", "target", ...}``) or
  ``None``
- ``camera``: this sensor's view: ``face_visible`` (the face turns < 75 deg from the camera and
  an iris shows, or the lids mid-blink), ``facing_deg``, ``face_pixels``, ``pupil_px`` /
  ``eyeball_px`` / ``eye_corners_px`` per eye (``None`` when behind the camera),
  ``pupil_pixels`` per eye (rendered pupil pixels; 0 = hidden), ``id_legend`` {id: name}
- ``id_buffer``: uint16 (H, W) array of :mod:`.ids` (in memory only; sessions store it as PNG
  under ``<sensor>.ids/NNNNNN.png``)
"""

from __future__ import annotations

import logging
from typing import Any

import cv2
import numpy as np

from gazetable.core.rig import Rig
from gazetable.drivers.twin import ids
from gazetable.drivers.twin.eyes import EyeLooks
from gazetable.drivers.twin.head import HeadModel
from gazetable.drivers.twin.timeline import Moment

logger = logging.getLogger(__name__)

SCHEMA = "gazetable.twin_truth/1"
EYES = ("left", "right")


def _l(a: np.ndarray | None) -> Any:
    return None if a is None else np.asarray(a, dtype=np.float64).round(6).tolist()


def common_truth(m: Moment, *, scenario: str, seed: int, head: HeadModel, looks: EyeLooks) -> dict[str, Any]:
    """The sensor-independent part of the truth of one instant."""
    st = m.state
    eyes: dict[str, Any] = {}
    corners: dict[str, Any] = {}
    gaze = None
    head_d = None
    if m.present and st.T_table_head is not None:
        T = st.T_table_head
        head_d = {"R": _l(T.R), "t_mm": _l(T.t), "yaw_deg": round(m.head_yaw_deg, 6), "pitch_deg": round(m.head_pitch_deg, 6)}
        for e in EYES:
            c = m.eyeball_centres_mm[e]
            pupil = c + m.optical_axes[e] * np.sqrt(head.eyeball_radius_mm ** 2 - looks.pupil_radius_mm ** 2)
            eyes[e] = {"eyeball_centre_mm": _l(c), "pupil_centre_mm": _l(pupil), "optical_axis": _l(m.optical_axes[e]),
                       "visual_axis": _l(m.visual_axes[e]), "kappa_deg": [looks.kappa_nasal_deg, looks.kappa_up_deg],
                       "iris_radius_mm": looks.iris_radius_mm, "pupil_radius_mm": looks.pupil_radius_mm,
                       "closure": round(float(st.lid_closure.get(e, 0.0)), 6)}
            corners[e] = _l(T.apply(head.eye_corners_mm[e]))
        origin = 0.5 * (m.eyeball_centres_mm["left"] + m.eyeball_centres_mm["right"])
        v = m.visual_axes["left"] + m.visual_axes["right"]
        direction = (m.fixation_point_mm - origin) if (m.fixation_point_mm is not None and not m.in_saccade) else v
        gaze = {"origin_mm": _l(origin), "direction": _l(direction / np.linalg.norm(direction)),
                "fixation_point_mm": _l(m.fixation_point_mm)}
    return {
        "schema": SCHEMA, "scenario": scenario, "seed": seed, "t_s": round(st.t_s, 9), "present": m.present,
        "head": head_d, "eyes": eyes, "eye_corners_mm": corners, "gaze": gaze, "looked_at": m.looked_at,
        "in_saccade": m.in_saccade, "blink": round(m.blink, 6),
        "objects": {o.object_id: {"shape": o.shape, "centre_mm": _l(o.centre_mm()), "size_mm": _l(o.size_mm)}
                    for o in st.objects},
        "cue": m.cue,
        "robot": None if m.robot_head is None else {"position_mm": _l(m.robot_head.t), "R": _l(m.robot_head.R)},
        "therapist_mm": _l(st.therapist_mm),
    }


def camera_truth(common: dict[str, Any], *, rig: Rig, sensor_id: str, id_buffer: np.ndarray | None,
                 led_on: bool, latency_ns: int) -> dict[str, Any]:
    """``common`` plus this sensor's per-image truth (a new dict; ``common`` is not changed)."""
    spec = rig.sensor(sensor_id)
    T_cam_table = spec.T_table_sensor.inverse()
    cam = spec.camera
    out = dict(common)
    view: dict[str, Any] = {"pupil_px": {}, "eyeball_px": {}, "eye_corners_px": {}, "pupil_pixels": {}}
    if id_buffer is not None:
        # uint8 histogram (ids >= 255 pooled; only the face/eye ids are counted here): ~1 ms
        small = np.minimum(id_buffer, 255).astype(np.uint8)
        counts = cv2.calcHist([small], [0], None, [256], [0, 256]).ravel().astype(np.int64)
        face_px = int(counts[list(ids.FACE_IDS)].sum())
    else:
        counts, face_px = None, 0
    eye_px = 0
    for e in common["eyes"]:
        pts = np.array([common["eyes"][e]["pupil_centre_mm"], common["eyes"][e]["eyeball_centre_mm"],
                        *common["eye_corners_mm"][e]])
        uv, ok = cam.project(T_cam_table.apply(pts))
        named = [None if not v else [round(float(a), 4) for a in p] for p, v in zip(uv, ok)]
        view["pupil_px"][e], view["eyeball_px"][e] = named[0], named[1]
        view["eye_corners_px"][e] = named[2:]
        view["pupil_pixels"][e] = int(counts[ids.PUPIL[e]]) if counts is not None else 0
        if counts is not None:
            eye_px += int(counts[ids.IRIS[e]] + counts[ids.PUPIL[e]])
    facing = None
    visible = False
    if common["present"] and common["head"] is not None:
        fwd = np.array(common["head"]["R"])[:, 0]
        to_cam = spec.T_table_sensor.t - np.array(common["head"]["t_mm"])
        facing = float(np.degrees(np.arccos(np.clip(fwd @ to_cam / np.linalg.norm(to_cam), -1.0, 1.0))))
        if counts is not None:
            # Visible: the face turns toward the camera and an iris shows (or the lids, mid-blink).
            visible = facing < 75.0 and (eye_px >= 10 or (common["blink"] > 0.5 and face_px > 500))
        else:
            uv, ok = cam.project(T_cam_table.apply(np.array([common["eyes"][e]["pupil_centre_mm"] for e in common["eyes"]])))
            inside = ok & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
            visible = facing < 75.0 and bool(np.any(inside))
    view["face_visible"] = bool(visible)
    view["facing_deg"] = None if facing is None else round(facing, 4)
    view["face_pixels"] = face_px
    view["id_legend"] = {str(k): v for k, v in ids.LEGEND.items()} | {
        str(ids.OBJECT_BASE + i): o for i, o in enumerate(common["objects"])}
    out["camera"] = view
    out["led_on"] = bool(led_on)
    out["latency_ns"] = int(latency_ns)
    out["sensor_id"] = sensor_id
    if id_buffer is not None:
        out["id_buffer"] = id_buffer
    return out
