"""What each sensor delivered, measured from its frames, and the doctor's rows about it.

Rate and drops come from the frame stamps (an interval of k periods is k - 1 dropped frames);
exposure from the mean luma and the share of clipped pixels; the face from the service's own
landmarker on a few frames; a depth unit's valid share within the table top as the rig projects
it into that unit. A synthetic source (the twin, a replay) renders or decodes at this computer's
speed, so its rate and drops only warn.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from gazetable.core.rig import Rig
from gazetable.core.types import Frame
from gazetable.drivers.base import Device
from gazetable.service.config import Config
from gazetable.service.doctor.report import Row, failed, passed, warned

logger = logging.getLogger(__name__)

MIN_RATE_SHARE = 0.9
MAX_DROP_SHARE = 0.01
LUMA_RANGE = (40.0, 215.0)
MAX_CLIPPED_SHARE = 0.05
MIN_DEPTH_VALID = 0.5


@dataclass(frozen=True, slots=True)
class Expected:
    """What the config asks of a sensor."""

    sensor_id: str
    device_kind: str  # webcam, oak, twin, replay
    width: int
    height: int
    fps: float
    fourcc: str = ""  # webcams: the format they are asked for

    @property
    def synthetic(self) -> bool:
        return self.device_kind in ("twin", "replay")


def expected_streams(config: Config, devices: Sequence[Device]) -> dict[str, Expected]:
    """Per sensor, what its config entry asks (a twin or replay without streams: what the device says)."""
    out = {}
    for dev_cfg, dev in zip(config.devices, devices):
        streams = [(s.sensor_id, s.width, s.height, s.fps) for s in dev_cfg.streams] or [
            (s.sensor_id, s.width, s.height, s.fps) for s in dev.streams()]
        fourcc = str(getattr(dev, "fourcc", "")) if dev_cfg.kind == "webcam" else ""
        out.update({sid: Expected(sid, dev_cfg.kind, w, h, fps, fourcc) for sid, w, h, fps in streams})
    return out


@dataclass(frozen=True, slots=True)
class SensorStats:
    """What one sensor delivered while the doctor watched."""

    sensor_id: str
    frames: int
    size: tuple[int, int] | None = None
    fps: float = 0.0
    drops: int = 0
    fourcc: str = ""
    luma_mean: float | None = None
    clipped_share: float | None = None
    face: bool | None = None  # None: not a face camera
    face_detail: str = ""
    depth_valid_share: float | None = None
    depth_detail: str = ""
    problem: str = ""  # why it delivered nothing (open failure, lost)


def rate_and_drops(stamps_ns: Sequence[int], *, fps: float) -> tuple[float, int]:
    """(delivered fps from the median interval, frames missing from the stamps at ``fps``)."""
    t = np.sort(np.asarray(stamps_ns, np.int64))
    if t.size < 2:
        return 0.0, 0
    dt = np.diff(t).astype(np.float64)
    period = 1e9 / fps
    return float(1e9 / np.median(dt)), int(np.sum(np.maximum(np.rint(dt / period) - 1, 0)))


def exposure(image: np.ndarray) -> tuple[float, float]:
    """(mean luma 0-255, share of pixels at 250 or more) of a BGR image, on a quarter-size copy."""
    small = cv2.resize(image, None, fx=0.25, fy=0.25, interpolation=cv2.INTER_AREA) if image.shape[1] >= 320 else image
    gray = cv2.cvtColor(small, cv2.COLOR_BGR2GRAY)
    return float(gray.mean()), float(np.count_nonzero(gray >= 250)) / gray.size


def table_mask(rig: Rig, sensor_id: str, shape: tuple[int, int]) -> np.ndarray | None:
    """Pixels of the table top in ``sensor_id``'s image (at ``shape``), or None when it is out of view."""
    spec = rig.sensor(sensor_id)
    w, h = rig.table_size_mm
    corners = np.array([[x, y, 0.0] for x, y in ((-w / 2, -h / 2), (w / 2, -h / 2), (w / 2, h / 2), (-w / 2, h / 2))])
    cam = spec.camera.scaled(shape[1], shape[0]) if (spec.camera.height, spec.camera.width) != shape else spec.camera
    uv, ok = cam.project(spec.T_table_sensor.inverse().apply(corners))
    if not ok.all():
        return None
    mask = np.zeros(shape, np.uint8)
    cv2.fillPoly(mask, [np.round(uv).astype(np.int32)], 1)
    return mask.astype(bool) if mask.sum() >= 0.02 * mask.size else None


def depth_valid(depth_mm: np.ndarray, mask: np.ndarray | None) -> float:
    region = depth_mm[mask] if mask is not None else depth_mm.reshape(-1)
    return float(np.count_nonzero(region)) / max(region.size, 1)


def faces_found(frames: Sequence[Frame], rig: Rig, *, model_path: Path) -> tuple[bool, str]:
    """Whether the service's landmarker finds a face in any of one face camera's ``frames``."""
    from gazetable.service.perception.landmarker import CameraLandmarker

    if not frames:
        return False, "no frame to look at"
    sid = frames[0].sensor_id
    spec = rig.sensor(sid)
    uv, ok = spec.camera.project(spec.T_table_sensor.inverse().apply(rig.child_eye_mm[None]))
    centre = (float(uv[0, 0]), float(uv[0, 1])) if ok[0] else None
    lm = CameraLandmarker(sid, model_path, expected_centre_px=centre)
    try:
        hits = sum(lm.detect(f.image, f.t_ns) is not None for f in frames)
    finally:
        lm.close()
    return hits > 0, f"face in {hits} of {len(frames)} frames"


def sensor_rows(st: SensorStats, want: Expected) -> list[Row]:
    """The rows about one sensor: delivered at all, size, format, rate, drops, exposure, face, depth."""
    sid = st.sensor_id
    if st.frames == 0:
        return [failed("frames", sid, st.problem or "no frame at all",
                       "check the cable and `gazetable devices`; the message above names the device")]
    rows = []
    if st.size is not None and st.size != (want.width, want.height):
        rows.append(failed("size", sid, f"{st.size[0]}x{st.size[1]}, configured {want.width}x{want.height}",
                           "the camera does not offer that size: pick one `gazetable devices` lists"))
    elif st.size is not None:
        rows.append(passed("size", sid, f"{st.size[0]}x{st.size[1]}"))
    if want.fourcc and st.fourcc:
        rows.append(passed("format", sid, st.fourcc) if st.fourcc == want.fourcc else warned(
            "format", sid, f"{st.fourcc} instead of {want.fourcc} (uncompressed: USB bandwidth and CPU)",
            "a camera with MJPG, or a lower size"))
    share = st.fps / want.fps if want.fps else 1.0
    slow = synthetic_note = ""
    if share < MIN_RATE_SHARE:
        slow = f"{st.fps:.1f} fps of {want.fps:g}"
        synthetic_note = " (rendered or decoded at this computer's speed)" if want.synthetic else ""
    if slow:
        rows.append(warned("rate", sid, slow + synthetic_note) if want.synthetic else failed(
            "rate", sid, slow, "one camera per USB controller, MJPG, and enough light (auto exposure slows the rate)"))
    else:
        rows.append(passed("rate", sid, f"{st.fps:.1f} fps"))
    drop_share = st.drops / max(st.frames + st.drops, 1)
    if drop_share > MAX_DROP_SHARE:
        detail = f"{st.drops} dropped of {st.frames + st.drops} ({100 * drop_share:.1f} %)"
        rows.append(warned("drops", sid, detail + synthetic_note) if want.synthetic else failed(
            "drops", sid, detail, "USB bandwidth or a busy computer: fewer cameras per USB controller"))
    else:
        rows.append(passed("drops", sid, f"{st.drops} of {st.frames + st.drops}"))
    if st.luma_mean is not None and st.clipped_share is not None:
        lo, hi = LUMA_RANGE
        detail = f"mean {st.luma_mean:.0f}, clipped {100 * st.clipped_share:.1f} %"
        if st.luma_mean < lo:
            rows.append(failed("exposure", sid, detail + ": too dark", "more light on the child's side of the table"))
        elif st.luma_mean > hi or st.clipped_share > MAX_CLIPPED_SHARE:
            rows.append(failed("exposure", sid, detail + ": too bright or clipped",
                               "no window or lamp behind the child in this camera's view; less light"))
        else:
            rows.append(passed("exposure", sid, detail))
    if st.face is not None:
        rows.append(passed("face", sid, st.face_detail) if st.face else failed(
            "face", sid, f"no face found ({st.face_detail})",
            "sit in the child's seat facing the robot, and check the camera points at the seat"))
    if st.depth_valid_share is not None:
        detail = f"{100 * st.depth_valid_share:.0f} % valid {st.depth_detail}".rstrip()
        rows.append(passed("depth", sid, detail) if st.depth_valid_share >= MIN_DEPTH_VALID else failed(
            "depth", sid, detail, "clean the lenses, light the table, and check the unit sees the table top"))
    return rows
