"""The session folder that ``gazetable record`` writes and :class:`ReplayDevice` reads.

Layout (docs/ARCHITECTURE.md, "Session folder")::

    manifest.json     {"format": "gazetable.session/1", "created", "rig", "streams": [...],
                       "has_truth", "meta"}
    <sensor>.avi      colour video (MJPG quality 95, or lossless FFV1)
    <sensor>.depth/   one uint16 PNG per frame (mm, 0 = invalid): 000000.png ...
    <sensor>.jsonl    one line per frame: {"seq", "t_ns", "device_t_ns", "truth"?}

The manifest is written when the writer opens (``complete: false``) and rewritten on close, so
a recording cut short by a crash still replays up to its last whole frame.
"""

from __future__ import annotations

import json
import logging
import re
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Literal, Mapping

import cv2
import numpy as np

from gazetable.core.rig import Rig, rig_from_dict, rig_to_dict
from gazetable.core.types import Frame
from gazetable.drivers.base import DeviceError, StreamInfo

logger = logging.getLogger(__name__)

SESSION_FORMAT = "gazetable.session/1"
MANIFEST_NAME = "manifest.json"
Codec = Literal["MJPG", "FFV1"]
_SENSOR_ID_RE = re.compile(r"^[A-Za-z0-9_.-]+$")


class EndOfStream(DeviceError):
    """A finite source (a replay, a video file) has nothing more; the capture thread stops
    reading it instead of reconnecting."""


class SessionFormatError(EndOfStream):
    """A session folder that is missing, truncated or corrupt; the message names the file."""


@dataclass(frozen=True, slots=True)
class SessionStream:
    """One stream as the manifest records it."""

    info: StreamInfo
    video: str
    codec: Codec
    depth: str | None
    frames: str
    frame_count: int | None = None


@dataclass(frozen=True, slots=True)
class SessionManifest:
    """A parsed, checked ``manifest.json``."""

    path: Path
    created: str
    rig: Rig | None
    streams: tuple[SessionStream, ...]
    has_truth: bool
    meta: Mapping[str, Any]
    complete: bool

    def stream(self, sensor_id: str) -> SessionStream:
        for s in self.streams:
            if s.info.sensor_id == sensor_id:
                return s
        raise SessionFormatError(f"{self.path / MANIFEST_NAME}: no stream {sensor_id!r} "
                                 f"(has {[s.info.sensor_id for s in self.streams]})")


def _json_default(obj: Any) -> Any:
    # truth records carry numpy arrays and scalars from the twin
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, (tuple, set)):
        return list(obj)
    raise TypeError(f"not JSON-serialisable: {type(obj).__name__}")


def _field(d: Mapping[str, Any], key: str, typ: type | tuple[type, ...], where: str) -> Any:
    if key not in d:
        raise SessionFormatError(f"{where}: missing field {key!r}")
    v = d[key]
    if not isinstance(v, typ) or isinstance(v, bool) and typ is not bool:
        raise SessionFormatError(f"{where}: field {key!r} has wrong type {type(v).__name__}")
    return v


def read_manifest(path: str | Path) -> SessionManifest:
    """Parse and check ``<path>/manifest.json``; errors name the file and the field."""
    folder = Path(path)
    mpath = folder / MANIFEST_NAME
    if not folder.is_dir():
        raise SessionFormatError(f"{folder}: session folder does not exist")
    try:
        data = json.loads(mpath.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SessionFormatError(f"{mpath}: missing manifest") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise SessionFormatError(f"{mpath}: not valid JSON ({e})") from None
    if not isinstance(data, dict):
        raise SessionFormatError(f"{mpath}: top level is not an object")
    fmt = data.get("format")
    if fmt != SESSION_FORMAT:
        raise SessionFormatError(f"{mpath}: field 'format' is {fmt!r}, expected {SESSION_FORMAT!r}")
    rig = None
    if data.get("rig") is not None:
        try:
            rig = rig_from_dict(_field(data, "rig", dict, str(mpath)), source=f"{mpath}:rig")
        except ValueError as e:
            raise SessionFormatError(f"{mpath}: field 'rig': {e}") from None
    streams = []
    for i, s in enumerate(_field(data, "streams", list, str(mpath))):
        where = f"{mpath}: streams[{i}]"
        if not isinstance(s, dict):
            raise SessionFormatError(f"{where}: not an object")
        sid = _field(s, "sensor_id", str, where)
        if not _SENSOR_ID_RE.match(sid):
            raise SessionFormatError(f"{where}: bad sensor_id {sid!r}")
        role = _field(s, "role", str, where)
        if role not in ("face_cam", "child_depth", "table_depth"):
            raise SessionFormatError(f"{where}: field 'role' is {role!r}")
        codec = _field(s, "codec", str, where)
        if codec not in ("MJPG", "FFV1"):
            raise SessionFormatError(f"{where}: field 'codec' is {codec!r} (MJPG or FFV1)")
        info = StreamInfo(sid, role, int(_field(s, "width", int, where)), int(_field(s, "height", int, where)),
                          float(_field(s, "fps", (int, float), where)), bool(s.get("has_depth", False)))
        depth = s.get("depth")
        if info.has_depth and not isinstance(depth, str):
            raise SessionFormatError(f"{where}: has_depth but field 'depth' is {depth!r}")
        streams.append(SessionStream(info, _field(s, "video", str, where), codec, depth,
                                     _field(s, "frames", str, where), s.get("frame_count")))
    if not streams:
        raise SessionFormatError(f"{mpath}: field 'streams' is empty")
    return SessionManifest(folder, str(data.get("created", "")), rig, tuple(streams),
                           bool(data.get("has_truth", False)), dict(data.get("meta") or {}),
                           bool(data.get("complete", True)))


class _StreamWriter:
    """Video, depth folder and index of one sensor."""

    def __init__(self, folder: Path, info: StreamInfo, codec: Codec, quality: int) -> None:
        self.info = info
        self.count = 0
        self.last_t_ns: int | None = None
        self.video_path = folder / f"{info.sensor_id}.avi"
        if codec == "MJPG":
            # OpenCV's own MJPEG muxer honours the quality property; FFmpeg's ignores it
            self.video = cv2.VideoWriter(str(self.video_path), cv2.CAP_OPENCV_MJPEG,
                                         cv2.VideoWriter_fourcc(*"MJPG"), info.fps, (info.width, info.height))
            if self.video.isOpened():
                self.video.set(cv2.VIDEOWRITER_PROP_QUALITY, float(quality))
        else:
            self.video = cv2.VideoWriter(str(self.video_path), cv2.CAP_FFMPEG,
                                         cv2.VideoWriter_fourcc(*"FFV1"), info.fps, (info.width, info.height))
        if not self.video.isOpened():
            raise DeviceError(f"{self.video_path}: cannot open a {codec} video writer")
        self.depth_dir = folder / f"{info.sensor_id}.depth" if info.has_depth else None
        if self.depth_dir is not None:
            self.depth_dir.mkdir(exist_ok=True)
        self.index_path = folder / f"{info.sensor_id}.jsonl"
        self.index = self.index_path.open("w", encoding="utf-8")

    def write(self, frame: Frame) -> None:
        info, sid = self.info, self.info.sensor_id
        img = frame.image
        if not isinstance(img, np.ndarray) or img.dtype != np.uint8 or img.shape != (info.height, info.width, 3):
            raise ValueError(f"sensor {sid!r}: image {getattr(img, 'shape', None)} "
                             f"{getattr(img, 'dtype', None)}, stream wants ({info.height}, {info.width}, 3) uint8")
        if self.last_t_ns is not None and frame.t_ns <= self.last_t_ns:
            raise ValueError(f"sensor {sid!r}: t_ns {frame.t_ns} not after previous {self.last_t_ns}")
        if self.depth_dir is not None:
            d = frame.depth_mm
            if not isinstance(d, np.ndarray) or d.dtype != np.uint16 or d.shape != (info.height, info.width):
                raise ValueError(f"sensor {sid!r}: depth {getattr(d, 'shape', None)} {getattr(d, 'dtype', None)}, "
                                 f"stream wants ({info.height}, {info.width}) uint16")
            png = self.depth_dir / f"{self.count:06d}.png"
            # level 1: depth PNGs are written per frame while recording, speed over size
            if not cv2.imwrite(str(png), np.ascontiguousarray(d), [cv2.IMWRITE_PNG_COMPRESSION, 1]):
                raise DeviceError(f"{png}: cannot write depth PNG")
        self.video.write(np.ascontiguousarray(img))
        rec: dict[str, Any] = {"seq": int(frame.seq), "t_ns": int(frame.t_ns),
                               "device_t_ns": None if frame.device_t_ns is None else int(frame.device_t_ns)}
        if frame.truth is not None:
            rec["truth"] = frame.truth
        self.index.write(json.dumps(rec, default=_json_default, separators=(",", ":")) + "\n")
        self.count += 1
        self.last_t_ns = frame.t_ns

    def close(self) -> None:
        self.video.release()
        self.index.close()


class SessionWriter:
    """Writes a session folder frame by frame.

    Args:
        path: the folder (created; must be empty or absent).
        rig: the rig the session was recorded with (stored in the manifest).
        streams: what each sensor delivers; frames must match (shape, dtype, depth).
        codec: ``"MJPG"`` (quality ``quality``) or lossless ``"FFV1"``.
        meta: free-form JSON-able metadata (scenario, seed, software version...).
    """

    def __init__(self, path: str | Path, *, rig: Rig | None, streams: list[StreamInfo], codec: Codec = "MJPG",
                 meta: Mapping[str, Any] | None = None, quality: int = 95) -> None:
        if codec not in ("MJPG", "FFV1"):
            raise ValueError(f"codec {codec!r}: expected 'MJPG' or 'FFV1'")
        if not streams:
            raise ValueError("SessionWriter needs at least one stream")
        self.path = Path(path)
        if self.path.exists() and any(self.path.iterdir()):
            raise FileExistsError(f"{self.path}: session folder exists and is not empty")
        self.path.mkdir(parents=True, exist_ok=True)
        ids = [s.sensor_id for s in streams]
        if len(set(ids)) != len(ids):
            raise ValueError(f"duplicate sensor ids in streams: {ids}")
        for sid in ids:
            if not _SENSOR_ID_RE.match(sid):
                raise ValueError(f"sensor id {sid!r} is not usable as a file name")
        self._codec: Codec = codec
        self._rig = rig
        self._meta = dict(meta or {})
        self._has_truth = False
        self._created = datetime.now(timezone.utc).isoformat(timespec="seconds")
        self._writers = {s.sensor_id: _StreamWriter(self.path, s, codec, quality) for s in streams}
        self._closed = False
        self._write_manifest(complete=False)
        logger.info("recording session %s (%d streams, %s)", self.path, len(streams), codec)

    def _write_manifest(self, *, complete: bool) -> None:
        streams = []
        for sid, w in self._writers.items():
            d = asdict(w.info)
            d.update(video=w.video_path.name, codec=self._codec,
                     depth=None if w.depth_dir is None else w.depth_dir.name,
                     frames=w.index_path.name, frame_count=w.count if complete else None)
            streams.append(d)
        manifest = {"format": SESSION_FORMAT, "created": self._created,
                    "rig": None if self._rig is None else rig_to_dict(self._rig),
                    "streams": streams, "has_truth": self._has_truth, "meta": self._meta, "complete": complete}
        tmp = self.path / (MANIFEST_NAME + ".tmp")
        tmp.write_text(json.dumps(manifest, indent=1, default=_json_default), encoding="utf-8")
        tmp.replace(self.path / MANIFEST_NAME)  # atomic: a crash never leaves half a manifest

    def write(self, frame: Frame) -> None:
        """Append one frame; raises ``ValueError`` naming the sensor for a mismatching frame."""
        if self._closed:
            raise ValueError(f"{self.path}: writer is closed")
        w = self._writers.get(frame.sensor_id)
        if w is None:
            raise ValueError(f"{self.path}: frame from unknown sensor {frame.sensor_id!r} "
                             f"(streams {sorted(self._writers)})")
        w.write(frame)
        self._has_truth |= frame.truth is not None

    def frame_counts(self) -> dict[str, int]:
        return {sid: w.count for sid, w in self._writers.items()}

    def close(self) -> None:
        """Finish the videos and indexes and write the final manifest; safe to call twice."""
        if self._closed:
            return
        self._closed = True
        for w in self._writers.values():
            w.close()
        self._write_manifest(complete=True)
        logger.info("session %s closed: %s", self.path, self.frame_counts())

    def __enter__(self) -> "SessionWriter":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
