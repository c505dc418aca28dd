"""The ChArUco calibration board: its spec, its geometry and a PDF printed at exact scale.

Board frame (OpenCV's): origin at the board's top-left square corner, x along the squares'
columns, y along the rows (down the printed page), z into the board. Corner ``k`` of the chess
grid sits at ``((k % (sx-1)) + 1, (k // (sx-1)) + 1) * square_mm``.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from gazetable.calibration.errors import CalibrationError

logger = logging.getLogger(__name__)

PAPER_MM = {"A4": (297.0, 210.0), "A3": (420.0, 297.0), "A2": (594.0, 420.0)}  # landscape


@dataclass(frozen=True, slots=True)
class BoardSpec:
    """A ChArUco board. Defaults fit A3 landscape and are large enough for the overhead OAK."""

    squares_x: int = 7
    squares_y: int = 5
    square_mm: float = 56.0
    marker_mm: float = 42.0
    dictionary: str = "DICT_4X4_100"
    paper: str = "A3"

    def __post_init__(self) -> None:
        if self.squares_x < 3 or self.squares_y < 3:
            raise CalibrationError(f"board: squares {self.squares_x}x{self.squares_y} too few",
                                   todo="use at least 3x3 squares (default 7x5) in [calibration.board]")
        if not 0 < self.marker_mm < self.square_mm:
            raise CalibrationError(f"board: marker_mm {self.marker_mm} must be in (0, square_mm={self.square_mm})",
                                   todo="set marker_mm to about 0.75 * square_mm")
        if not hasattr(cv2.aruco, self.dictionary):
            raise CalibrationError(f"board: unknown ArUco dictionary {self.dictionary!r}",
                                   todo="use an OpenCV name such as DICT_4X4_100 or DICT_5X5_250")
        if self.paper not in PAPER_MM:
            raise CalibrationError(f"board: unknown paper {self.paper!r}", todo=f"use one of {sorted(PAPER_MM)}")
        pw, ph = PAPER_MM[self.paper]
        if self.width_mm > pw - 10 or self.height_mm > ph - 10:
            raise CalibrationError(
                f"board: {self.width_mm:.0f}x{self.height_mm:.0f} mm does not fit {self.paper} ({pw:.0f}x{ph:.0f} mm)"
                " with 5 mm margins", todo="use a larger paper or smaller square_mm")

    @property
    def width_mm(self) -> float:
        return self.squares_x * self.square_mm

    @property
    def height_mm(self) -> float:
        return self.squares_y * self.square_mm

    @property
    def n_corners(self) -> int:
        return (self.squares_x - 1) * (self.squares_y - 1)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict[str, Any], *, source: str = "[calibration.board]") -> "BoardSpec":
        known = {"squares_x", "squares_y", "square_mm", "marker_mm", "dictionary", "paper"}
        extra = set(d) - known
        if extra:
            raise CalibrationError(f"{source}: unknown field(s) {sorted(extra)}", todo=f"use only {sorted(known)}")
        try:
            return BoardSpec(**{k: (int(v) if k.startswith("squares") else float(v) if k.endswith("_mm") else str(v))
                                for k, v in d.items()})
        except (TypeError, ValueError) as exc:
            raise CalibrationError(f"{source}: bad value: {exc}", todo="fix the board fields in the config") from None


def make_board(spec: BoardSpec) -> cv2.aruco.CharucoBoard:
    """The OpenCV board object for ``spec``."""
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, spec.dictionary))
    return cv2.aruco.CharucoBoard((spec.squares_x, spec.squares_y), spec.square_mm, spec.marker_mm, dictionary)


def corner_points_mm(spec: BoardSpec) -> np.ndarray:
    """Chess corners (n_corners, 3) in the board frame, indexed by ChArUco corner id."""
    k = np.arange(spec.n_corners)
    nx = spec.squares_x - 1
    return np.stack([(k % nx + 1) * spec.square_mm, (k // nx + 1) * spec.square_mm, np.zeros(k.size)], axis=1)


def board_texture(spec: BoardSpec, *, px_per_mm: float, margin_mm: float = 0.0) -> np.ndarray:
    """The board as a grey image (white paper margin ``margin_mm`` around it), ``px_per_mm`` scale."""
    w = int(round(spec.width_mm * px_per_mm))
    h = int(round(spec.height_mm * px_per_mm))
    img = make_board(spec).generateImage((w, h), marginSize=0, borderBits=1)
    m = int(round(margin_mm * px_per_mm))
    return cv2.copyMakeBorder(img, m, m, m, m, cv2.BORDER_CONSTANT, value=255) if m else img


def write_board_pdf(spec: BoardSpec, path: str | Path, *, dpi: int = 600) -> Path:
    """Write the board at exact scale (1 mm on paper = 1 mm of the spec) with its spec printed.

    Prints must be made at 100 % ("actual size"); the page carries a 100 mm ruler to check it.
    """
    import matplotlib
    matplotlib.use("Agg")
    from matplotlib.backends.backend_pdf import PdfPages
    from matplotlib.figure import Figure

    out = Path(path)
    pw, ph = PAPER_MM[spec.paper]
    px_per_mm = dpi / 25.4
    tex = board_texture(spec, px_per_mm=px_per_mm)
    fig = Figure(figsize=(pw / 25.4, ph / 25.4))
    left = (pw - spec.width_mm) / 2.0
    bottom = (ph - spec.height_mm) / 2.0 + 4.0  # room for the spec line underneath
    # Axes in figure fractions, so the board spans exactly width_mm x height_mm of the page.
    ax = fig.add_axes((left / pw, bottom / ph, spec.width_mm / pw, spec.height_mm / ph))
    ax.imshow(tex, cmap="gray", vmin=0, vmax=255, interpolation="nearest", aspect="auto")
    ax.set_axis_off()
    text = (f"gazetable ChArUco {spec.squares_x}x{spec.squares_y} squares, square {spec.square_mm:g} mm, "
            f"marker {spec.marker_mm:g} mm, {spec.dictionary}, {spec.paper} landscape. Print at 100 % (actual size).")
    fig.text(left / pw, (bottom - 7.0) / ph, text, fontsize=7, va="top")
    ruler = fig.add_axes((left / pw, (bottom - 12.0) / ph, 100.0 / pw, 1.0 / ph))
    ruler.set_xlim(0, 100)
    ruler.set_ylim(0, 1)
    ruler.fill_between([0, 100], 0, 1, color="black")
    ruler.set_axis_off()
    fig.text((left + 102.0) / pw, (bottom - 11.5) / ph, "<- 100 mm", fontsize=6, va="center")
    out.parent.mkdir(parents=True, exist_ok=True)
    with PdfPages(out) as pdf:
        pdf.savefig(fig)
    logger.info("board PDF written to %s (%s, %d corners)", out, spec.paper, spec.n_corners)
    return out
