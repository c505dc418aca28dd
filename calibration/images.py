"""Recorded calibration material on disk, so every step also runs non-interactively (``--from DIR``).

Layout::

    DIR/<sensor_id>/<view_id>.png         colour image of one board placement
    DIR/<sensor_id>/<view_id>.depth.png   aligned depth, uint16 mm (depth units; optional)
    DIR/gaze/<target_id>.npz              one gaze target's recording (t_ns, h, v, eye_mm,
                                          R_table_head, target_mm)

View ids name the placement: ``table`` (the anchor, flat at the table centre), ``table_*``,
``seat_*``, ``robot``, ``therapist``; the same id in two sensors' folders is the same placement.
"""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np

from gazetable.calibration.detect import BoardDetector, BoardView
from gazetable.calibration.errors import CalibrationError
from gazetable.calibration.gaze_procedure import TargetRecording

logger = logging.getLogger(__name__)


def image_files(src: Path, sensor_ids: list[str]) -> dict[str, list[Path]]:
    """Colour images per sensor (sorted by view id); unknown sensor folders are reported."""
    if not src.is_dir():
        raise CalibrationError(f"{src}: not a folder", todo="pass --from a folder laid out as <sensor>/<view>.png")
    extra = sorted(p.name for p in src.iterdir() if p.is_dir() and p.name not in sensor_ids and p.name != "gaze")
    if extra:
        logger.warning("%s: ignoring folder(s) %s (not sensors of the rig %s)", src, extra, sensor_ids)
    return {sid: sorted(p for p in (src / sid).glob("*.png") if not p.name.endswith(".depth.png"))
            for sid in sensor_ids if (src / sid).is_dir()}


def detect_folder(src: Path, detector: BoardDetector, sensor_ids: list[str], *,
                  kinds: tuple[str, ...] | None = None) -> tuple[list[BoardView], dict[str, list[str]]]:
    """Detect the board in every image; returns (views, {sensor: [view ids without a board]})."""
    views: list[BoardView] = []
    missed: dict[str, list[str]] = {}
    for sid, files in image_files(src, sensor_ids).items():
        for f in files:
            vid = f.stem
            if kinds is not None and not any(vid == k or vid.startswith(k + "_") for k in kinds):
                continue
            img = cv2.imread(str(f), cv2.IMREAD_COLOR)
            if img is None:
                raise CalibrationError(f"{f}: not a readable image", todo="re-record this view or delete the file")
            v = detector.detect(img, sensor_id=sid, view_id=vid)
            if v is None:
                missed.setdefault(sid, []).append(vid)
            else:
                views.append(v)
    logger.info("%s: board found in %d images, not in %d", src, len(views), sum(map(len, missed.values())))
    return views, missed


def load_depth(src: Path, sensor_id: str, view_id: str) -> np.ndarray | None:
    """The aligned depth image of a view, or None when it was not recorded."""
    f = src / sensor_id / f"{view_id}.depth.png"
    if not f.exists():
        return None
    d = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
    if d is None or d.dtype != np.uint16 or d.ndim != 2:
        raise CalibrationError(f"{f}: expected a 16-bit single-channel PNG (mm)",
                               todo="save depth with cv2.imwrite of the uint16 array")
    return d


def save_view_images(dst: Path, sensor_id: str, view_id: str, image: np.ndarray,
                     depth_mm: np.ndarray | None = None) -> None:
    """Write one captured view in the layout above (used by live and twin capture)."""
    folder = dst / sensor_id
    folder.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(folder / f"{view_id}.png"), image)
    if depth_mm is not None:
        cv2.imwrite(str(folder / f"{view_id}.depth.png"), depth_mm.astype(np.uint16))


def save_gaze_recording(dst: Path, rec: TargetRecording) -> Path:
    folder = dst / "gaze"
    folder.mkdir(parents=True, exist_ok=True)
    out = folder / f"{rec.target_id}.npz"
    geo = {} if rec.anchor_head_mm is None or rec.ray_head is None else {"anchor_head_mm": rec.anchor_head_mm,
                                                                         "ray_head": rec.ray_head}
    np.savez(out, target_mm=rec.target_mm, t_ns=rec.t_ns, h=rec.h, v=rec.v, eye_mm=rec.eye_mm,
             R_table_head=rec.R_table_head, **geo)
    return out


def load_gaze_recordings(src: Path) -> list[TargetRecording]:
    """Every ``gaze/<target>.npz`` in ``src``, each checked for its arrays."""
    files = sorted((src / "gaze").glob("*.npz"))
    if not files:
        raise CalibrationError(f"{src / 'gaze'}: no gaze recordings (*.npz)",
                               todo="run the gaze step live, or record the targets first")
    out = []
    for f in files:
        try:
            with np.load(f) as z:
                out.append(TargetRecording(f.stem, z["target_mm"].astype(float).reshape(3), z["t_ns"].astype(np.int64),
                                           z["h"].astype(float), z["v"].astype(float), z["eye_mm"].astype(float),
                                           z["R_table_head"].astype(float),
                                           z["anchor_head_mm"].astype(float) if "anchor_head_mm" in z else None,
                                           z["ray_head"].astype(float) if "ray_head" in z else None))
        except (OSError, KeyError, ValueError) as exc:
            raise CalibrationError(f"{f}: unreadable gaze recording ({exc})", todo="record this target again") from None
    return out
