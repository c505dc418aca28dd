"""The types that flow through gazetable (DESIGN.md, "What flows").

All are frozen, slotted dataclasses. ``Frame``, ``FrameSet`` and ``FaceObservation`` stay in
process (they hold images and arrays); the rest are wire messages with ``to_dict``/``from_dict``
and a ``schema`` version. Times are host-monotonic nanoseconds (``time.monotonic_ns``), which
all processes on one machine share; lengths are millimetres in the table frame unless named.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar, Literal, Mapping

import numpy as np

from gazetable.core.encoded import EncodedImage
from gazetable.core.wire import WireMessage

Vec3 = tuple[float, float, float]
SensorState = Literal["ok", "degraded", "stalled", "lost"]
EpisodeKind = Literal["fixation", "eye_contact", "joint_attention", "look_away"]
MarkerKind = Literal["trial_start", "prompt", "reward", "trial_end", "sync_flash"]
MarkerSource = Literal["api", "event_box", "bus"]
CueWho = Literal["robot", "therapist"]
ELSEWHERE = "elsewhere"


@dataclass(frozen=True, slots=True)
class Frame:
    """One image (and optional depth) from one sensor.

    ``image`` is BGR uint8 HxWx3; ``depth_mm`` is uint16 HxW aligned to ``image`` (0 = invalid);
    ``truth`` is set by the twin only and is stripped by the stage runner before any stage.
    ``pixels`` holds the image as delivered: an array, or an :class:`EncodedImage` (an MJPG frame)
    that ``image`` decodes on first access; ``image_shape`` never decodes.
    """

    sensor_id: str
    seq: int
    t_ns: int
    pixels: np.ndarray | EncodedImage
    depth_mm: np.ndarray | None = None
    truth: Mapping[str, Any] | None = None
    device_t_ns: int | None = None

    @property
    def image(self) -> np.ndarray:
        p = self.pixels
        return p.decode() if isinstance(p, EncodedImage) else p

    @property
    def image_shape(self) -> tuple[int, ...]:
        p = self.pixels
        return p.shape if isinstance(p, EncodedImage) else tuple(getattr(p, "shape", ()))


@dataclass(frozen=True, slots=True)
class FrameSet:
    """Frames from all sensors taken around one reference time."""

    seq: int
    t_ref_ns: int
    frames: Mapping[str, Frame]
    missing: tuple[str, ...] = ()

    def without_truth(self) -> "FrameSet":
        frames = {
            k: Frame(f.sensor_id, f.seq, f.t_ns, f.pixels, f.depth_mm, None, f.device_t_ns)
            for k, f in self.frames.items()
        }
        return FrameSet(self.seq, self.t_ref_ns, frames, self.missing)


@dataclass(frozen=True, slots=True)
class ViewQuality:
    """What limits one camera's view of the face, as the face stage found it (the selector scores it)."""

    eye_missing: tuple[bool, bool] = (False, False)  # per eye (left, right: the child's): not wholly in the frame
    too_small: bool = False  # the face is smaller than the face stage's minimum


@dataclass(frozen=True, slots=True)
class FaceObservation:
    """A face seen by one camera: landmarks in pixels, head pose in that camera's frame.

    ``landmarks_px`` is (N, 2) float (MediaPipe's 478 points where available); ``head_R_cam``
    and ``head_t_cam_mm`` map head-model coordinates into the camera frame (OpenCV axes).
    ``eye_centres_px`` / ``iris_centres_px`` are (2, 2): rows left eye, right eye (the child's).
    """

    sensor_id: str
    t_ns: int
    bbox_px: tuple[float, float, float, float]
    landmarks_px: np.ndarray
    head_R_cam: np.ndarray
    head_t_cam_mm: np.ndarray
    quality: float
    iris_centres_px: np.ndarray | None = None
    eye_centres_px: np.ndarray | None = None
    eye_corners_px: np.ndarray | None = None
    eye_openness: tuple[float, float] = (1.0, 1.0)
    frontalness_deg: float = 0.0
    view: ViewQuality = ViewQuality()
    notes: tuple[str, ...] = ()  # what limits the view, in words (logs, the dashboard)


@dataclass(frozen=True, slots=True)
class GazeRay(WireMessage):
    """The child's gaze as a ray in the table frame."""

    SCHEMA: ClassVar[str] = "gazetable.gaze/1"
    t_ns: int
    origin_mm: Vec3
    direction: Vec3
    confidence: float
    sensor_id: str
    source: Literal["face", "held", "blink", "none"] = "face"
    left_direction: Vec3 | None = None
    right_direction: Vec3 | None = None
    head_direction: Vec3 | None = None
    head_yaw_deg: float = 0.0
    reason: str = ""


@dataclass(frozen=True, slots=True)
class AttentionEstimate(WireMessage):
    """Posterior over targets (object ids, ``robot``, ``therapist``, ``elsewhere``)."""

    SCHEMA: ClassVar[str] = "gazetable.attention/1"
    t_ns: int
    posterior: dict[str, float]
    map_target: str
    map_probability: float
    sensor_id: str = ""
    gaze_confidence: float = 0.0
    error: str = ""  # empty, or why attention could not be computed for this frame (then "elsewhere")


@dataclass(frozen=True, slots=True)
class Episode(WireMessage):
    """A stretch of looking: fixation, eye contact, joint attention or looking away."""

    SCHEMA: ClassVar[str] = "gazetable.episode/1"
    kind: EpisodeKind
    target: str
    start_ns: int
    end_ns: int
    duration_s: float
    mean_posterior: float
    cue_id: str | None = None
    latency_s: float | None = None
    success: bool | None = None
    caption: str = ""


@dataclass(frozen=True, slots=True)
class SensorHealth(WireMessage):
    """How one sensor is doing, kept current by its capture thread."""

    SCHEMA: ClassVar[str] = "gazetable.health/1"
    sensor_id: str
    state: SensorState
    fps: float
    drops: int
    reconnects: int
    last_frame_age_s: float
    bad_frames: int = 0
    message: str = ""
    t_ns: int = 0


@dataclass(frozen=True, slots=True)
class TableObject(WireMessage):
    """An object on the table, tracked with a stable id."""

    SCHEMA: ClassVar[str] = "gazetable.object/1"
    object_id: str
    label: str
    centroid_mm: Vec3
    extent_mm: Vec3
    mean_uv: tuple[float, float]
    size_mm: float
    last_seen_ns: int
    kind: Literal["object", "robot", "therapist", "area"] = "object"
    stale: bool = False


@dataclass(frozen=True, slots=True)
class Cue(WireMessage):
    """A robot or therapist announces which target the child should look at."""

    SCHEMA: ClassVar[str] = "gazetable.cue/1"
    t_ns: int
    who: CueWho
    target_id: str
    cue_id: str = ""


@dataclass(frozen=True, slots=True)
class Marker(WireMessage):
    """A trial event: start, prompt, reward, end, or a sync flash."""

    SCHEMA: ClassVar[str] = "gazetable.marker/1"
    t_ns: int
    kind: MarkerKind
    source: MarkerSource
    note: str = ""
    target_id: str | None = None


@dataclass(frozen=True, slots=True)
class RobotPose(WireMessage):
    """The robot's head pose in the table frame, as the robot measures it (its own clock)."""

    SCHEMA: ClassVar[str] = "gazetable.robot_pose/1"
    t_ns: int  # the robot's clock when the pose was measured (need not be the table's)
    position_mm: Vec3  # head centre, table frame (the base registered through the rig's robot target)
    orientation_wxyz: tuple[float, float, float, float]  # unit quaternion, head -> table (x out of its face)
    latency_ms: float = 0.0  # measurement to send, as the robot declares it
    target_id: str = "robot"  # the rig target this head is


WIRE_TYPES: tuple[type[WireMessage], ...] = (
    GazeRay, AttentionEstimate, Episode, SensorHealth, TableObject, Cue, Marker, RobotPose,
)


def vec3(v: Any) -> Vec3:
    """A plain float triple from any 3-vector (numpy or sequence)."""
    a = np.asarray(v, dtype=float).reshape(3)
    return (float(a[0]), float(a[1]), float(a[2]))


