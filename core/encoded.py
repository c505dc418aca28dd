"""A camera image kept as its JPEG (MJPG frame) until a stage looks at it.

Webcams and the replayed sessions deliver MJPG. Decoding a 1280x720 frame costs 3-5 ms, and at
30 fps on three face cameras that was a third of a core in the capture threads, although in
tracking the face stage looks at one camera's frames (the others only at a periodic check) and
the 5 Hz table stages at one frame in six. An :class:`EncodedImage` decodes on first access,
once, in whichever thread asks (OpenCV releases the GIL), and keeps the result.
"""

from __future__ import annotations

import threading

import cv2
import numpy as np


class ImageDecodeError(ValueError):
    """A frame's JPEG is corrupt or not the size its stream declares (the message says which)."""


class EncodedImage:
    """JPEG bytes with the shape they must decode to; :meth:`decode` once, cached."""

    __slots__ = ("data", "shape", "source", "_img", "_lock")

    def __init__(self, data: np.ndarray | bytes, shape: tuple[int, int, int], *, source: str = "") -> None:
        buf = np.frombuffer(data, np.uint8) if isinstance(data, (bytes, bytearray)) else np.asarray(data, np.uint8)
        self.data = buf.reshape(-1)
        self.shape = (int(shape[0]), int(shape[1]), int(shape[2]))
        self.source = source  # e.g. "face_left frame 812", for the error message
        self._img: np.ndarray | None = None
        self._lock = threading.Lock()

    @property
    def decoded(self) -> bool:
        return self._img is not None

    def decode(self) -> np.ndarray:
        """The BGR image (H, W, 3) uint8; raises :class:`ImageDecodeError` naming the frame."""
        img = self._img
        if img is not None:
            return img
        with self._lock:  # two stages may ask for the same frame at once: decode it once
            if self._img is None:
                out = cv2.imdecode(self.data, cv2.IMREAD_COLOR) if self.data.size else None
                if out is None:
                    raise ImageDecodeError(f"{self.source or 'frame'}: JPEG of {self.data.size} bytes does not decode")
                if out.shape != self.shape:
                    raise ImageDecodeError(f"{self.source or 'frame'}: JPEG decodes to {out.shape[1]}x{out.shape[0]}, "
                                           f"the stream is {self.shape[1]}x{self.shape[0]}")
                self._img = out
            return self._img

    def __repr__(self) -> str:
        return (f"EncodedImage({self.source!r}, {self.shape[1]}x{self.shape[0]}, {self.data.size} bytes, "
                f"{'decoded' if self.decoded else 'encoded'})")
