"""Find the ChArUco board in one image: corner ids, sub-pixel corners and a sharpness score.

OpenCV 4.13's ``CharucoDetector`` reports corners about +0.5 px off in both axes (measured on
its own ``generateImage`` output, where the square edges are known exactly); a final
``cornerSubPix`` from its estimate removes that bias, so we always run it, with a window per
corner small enough to stay clear of the markers (see ``_subpix_windows``).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

from gazetable.calibration.board import BoardSpec, make_board

logger = logging.getLogger(__name__)

MIN_CORNERS = 6  # fewer than this and PnP/homography become unreliable


@dataclass(frozen=True, slots=True)
class BoardView:
    """One sensor's detection of the board in one placement (``view_id`` names the placement)."""

    sensor_id: str
    view_id: str
    ids: np.ndarray          # (N,) int ChArUco corner ids
    corners_px: np.ndarray   # (N, 2) float64 distorted pixels
    image_size: tuple[int, int]  # (width, height)
    sharpness: float = 0.0   # variance of the Laplacian inside the board's hull

    def __post_init__(self) -> None:
        if self.ids.shape[0] != self.corners_px.shape[0]:
            raise ValueError(f"{self.sensor_id}/{self.view_id}: {self.ids.shape[0]} ids vs "
                             f"{self.corners_px.shape[0]} corners")

    @property
    def n(self) -> int:
        return int(self.ids.shape[0])

    def to_dict(self) -> dict[str, object]:
        return {"sensor_id": self.sensor_id, "view_id": self.view_id, "ids": self.ids.tolist(),
                "corners_px": self.corners_px.tolist(), "image_size": list(self.image_size),
                "sharpness": self.sharpness}

    @staticmethod
    def from_dict(d: dict[str, object]) -> "BoardView":
        return BoardView(str(d["sensor_id"]), str(d["view_id"]), np.asarray(d["ids"], dtype=np.int64),
                         np.asarray(d["corners_px"], dtype=np.float64).reshape(-1, 2),
                         (int(d["image_size"][0]), int(d["image_size"][1])),  # type: ignore[index]
                         float(d.get("sharpness", 0.0)))  # type: ignore[arg-type]


class BoardDetector:
    """Reusable detector for one board spec (the OpenCV detector is costly to build)."""

    def __init__(self, spec: BoardSpec, *, min_corners: int = MIN_CORNERS) -> None:
        self.spec = spec
        self.min_corners = min_corners
        self._board = make_board(spec)
        self._detector = cv2.aruco.CharucoDetector(self._board)

    def detect(self, image: np.ndarray, *, sensor_id: str, view_id: str) -> BoardView | None:
        """The board's corners in ``image`` (BGR or grey), or None when fewer than ``min_corners``."""
        if image is None or image.ndim not in (2, 3) or image.size == 0:
            raise ValueError(f"{sensor_id}/{view_id}: not an image (shape {getattr(image, 'shape', None)})")
        grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        corners, ids, _, _ = self._detector.detectBoard(grey)
        if ids is None or len(ids) < self.min_corners:
            return None
        ids = ids.reshape(-1).astype(np.int64)
        if self._board.checkCharucoCornersCollinear(ids.reshape(-1, 1).astype(np.int32)):
            return None  # corners on one line give no pose: not a usable view
        raw = corners.reshape(-1, 2).astype(np.float32)
        wins = _subpix_windows(ids, raw, self.spec.squares_x - 1)
        pts = raw.copy()
        for win in np.unique(wins):  # a few distinct window sizes per view: one call each
            m = wins == win
            pts[m] = cv2.cornerSubPix(grey, raw[m].reshape(-1, 1, 2).copy(), (int(win), int(win)), (-1, -1),
                                      (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-3)).reshape(-1, 2)
        uv = pts.reshape(-1, 2).astype(np.float64)
        order = np.argsort(ids)
        h, w = grey.shape[:2]
        return BoardView(sensor_id, view_id, ids[order], uv[order], (w, h), _sharpness(grey, uv))


def _subpix_windows(ids: np.ndarray, uv: np.ndarray, nx: int, *, fraction: float = 0.1) -> np.ndarray:
    """Per-corner half-window: ``fraction`` of the corner's shortest neighbouring square side.

    The window must stay inside the white margin around the markers (1/8 of a square for the
    default board) in every direction, or the marker edges pull the corner: on tilted views a
    window sized from the median side drifted corners by 1-3 px along the foreshortened axis.
    """
    pos = {int(i): k for k, i in enumerate(ids)}
    side = np.full(len(ids), np.inf)
    for i, k in pos.items():
        for j in (i - 1, i + 1, i - nx, i + nx):
            if j in pos and (abs(j - i) == nx or j // nx == i // nx):
                side[k] = min(side[k], float(np.linalg.norm(uv[pos[j]] - uv[k])))
    side[~np.isfinite(side)] = float(np.median(side[np.isfinite(side)])) if np.isfinite(side).any() else 20.0
    return np.clip((side * fraction).astype(int), 2, 10)


def _sharpness(grey: np.ndarray, uv: np.ndarray) -> float:
    """Variance of the Laplacian inside the corners' convex hull (blurred views score low)."""
    hull = cv2.convexHull(uv.astype(np.float32)).astype(np.int32)
    mask = np.zeros(grey.shape[:2], np.uint8)
    cv2.fillConvexPoly(mask, hull, 1)
    if mask.sum() < 50:
        return 0.0
    lap = cv2.Laplacian(grey, cv2.CV_32F)
    return float(lap[mask > 0].var())
