"""Board spec, geometry and the printed PDF."""

from __future__ import annotations

import re

import numpy as np
import pytest

from gazetable.calibration.board import BoardSpec, corner_points_mm, make_board, write_board_pdf
from gazetable.calibration.errors import CalibrationError


def test_corner_points_match_opencv_board() -> None:
    spec = BoardSpec()
    ours = corner_points_mm(spec)
    theirs = np.asarray(make_board(spec).getChessboardCorners())
    assert ours.shape == (spec.n_corners, 3)
    np.testing.assert_allclose(ours, theirs, atol=1e-9)


@pytest.mark.parametrize("kw, field", [({"marker_mm": 60.0}, "marker_mm"), ({"dictionary": "DICT_NOPE"}, "dictionary"),
                                       ({"squares_x": 2}, "squares"), ({"square_mm": 80.0, "marker_mm": 60.0}, "fit")])
def test_bad_spec_is_named(kw: dict, field: str) -> None:
    with pytest.raises(CalibrationError) as e:
        BoardSpec(**kw)
    assert field in str(e.value) and e.value.todo


def test_from_dict_rejects_unknown_field() -> None:
    with pytest.raises(CalibrationError, match="squares"):
        BoardSpec.from_dict({"squares": 7})
    assert BoardSpec.from_dict({"squares_x": 6, "square_mm": 50, "marker_mm": 38}).squares_x == 6


def test_pdf_is_exact_paper_size(tmp_path) -> None:
    spec = BoardSpec()
    out = write_board_pdf(spec, tmp_path / "b.pdf", dpi=150)
    data = out.read_bytes()
    assert data.startswith(b"%PDF")
    box = [float(x) for x in re.search(rb"/MediaBox\s*\[\s*([\d.\s]+)\]", data).group(1).split()]
    # A3 landscape in points (1 pt = 25.4/72 mm)
    assert box[2] * 25.4 / 72 == pytest.approx(420.0, abs=0.1)
    assert box[3] * 25.4 / 72 == pytest.approx(297.0, abs=0.1)
