"""Shared test set-up. depthai's environment is fixed here, before anything imports depthai."""

from __future__ import annotations

import os

os.environ["DEPTHAI_PROTOCOL"] = "usb"
os.environ["DEPTHAI_TELEMETRY"] = "0"
os.environ.setdefault("DEPTHAI_SEARCH_TIMEOUT", "1500")
os.environ.setdefault("DEPTHAI_LEVEL", "warn")

import pytest  # noqa: E402


@pytest.fixture
def data_dir(tmp_path, monkeypatch):
    """A private data directory; the model is taken from the user's verified copy."""
    from gazetable.core.models import default_data_dir

    d = tmp_path / "data"
    (d / "models").mkdir(parents=True)
    src = default_data_dir() / "models" / "face_landmarker.task"
    if src.exists():
        (d / "models" / "face_landmarker.task").symlink_to(src)
    monkeypatch.setenv("GAZETABLE_DATA_DIR", str(d))
    return d
