"""WebcamDevice on a video file written by the test, and its errors (drivers/webcam.py)."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from gazetable.drivers.base import DeviceError
from gazetable.drivers.capture import CaptureThread, FrameQueue
from gazetable.drivers.session_format import EndOfStream
from gazetable.drivers.webcam import WebcamDevice


def _video(path, n=20, size=(320, 240), fps=25.0):
    w = cv2.VideoWriter(str(path), cv2.CAP_OPENCV_MJPEG, cv2.VideoWriter_fourcc(*"MJPG"), fps, size)
    w.set(cv2.VIDEOWRITER_PROP_QUALITY, 95)
    imgs = []
    for k in range(n):
        img = np.full((size[1], size[0], 3), 40, np.uint8)
        cv2.rectangle(img, (10 * k, 50), (10 * k + 40, 120), (0, 200, 255), -1)
        w.write(img)
        imgs.append(img)
    w.release()
    return imgs


def test_reads_every_frame_of_a_file_then_ends(tmp_path):
    path = tmp_path / "clip.avi"
    imgs = _video(path)
    dev = WebcamDevice(str(path), sensor_id="face_left", realtime=False)
    dev.open()
    assert dev.streams()[0].width == 320 and dev.streams()[0].height == 240 and dev.streams()[0].fps == 25.0
    frames = []
    with pytest.raises(EndOfStream, match="clip.avi.*20 frames"):
        while True:
            frames += dev.read(1.0)
    dev.close()
    assert [f.seq for f in frames] == list(range(20)) and {f.sensor_id for f in frames} == {"face_left"}
    assert all(f.image.shape == (240, 320, 3) and f.image.dtype == np.uint8 for f in frames)
    err = [np.abs(f.image.astype(int) - im).mean() for f, im in zip(frames, imgs)]
    assert max(err) < 3.0  # MJPG at quality 95: the same pictures, in order
    stamps = np.array([f.t_ns for f in frames])
    assert np.all(np.diff(stamps) > 0) and abs(stamps[-1] - time.monotonic_ns()) < 5e9
    assert frames[0].device_t_ns == 0 and frames[5].device_t_ns == pytest.approx(5 / 25 * 1e9, abs=1e6)


def test_file_paced_at_its_fps_through_a_capture_thread(tmp_path):
    path = tmp_path / "clip.avi"
    _video(path, n=10)
    q = FrameQueue(maxlen=32)
    start = time.monotonic()
    t = CaptureThread(WebcamDevice(path.as_posix(), sensor_id="cam", loop=False), q.put)
    t._thread.join(5)
    elapsed = time.monotonic() - start
    assert t.ended and len(q) == 10
    assert 0.3 < elapsed < 2.0  # 10 frames at 25 fps: 0.36 s of video


def test_loop_restarts_file(tmp_path):
    path = tmp_path / "clip.avi"
    _video(path, n=5)
    dev = WebcamDevice(str(path), sensor_id="cam", realtime=False, loop=True)
    dev.open()
    frames = [f for _ in range(12) for f in dev.read(1.0)]
    dev.close()
    assert len(frames) == 12 and [f.seq for f in frames] == list(range(12))


@pytest.mark.parametrize("source, words", [
    ("/nonexistent/clip.avi", "video file does not exist"),
    ("/dev/v4l/by-id/usb-NoSuchCam-video-index0", "no such device path"),
    ("97", "OpenCV cannot open it"),  # an index with no camera behind it
])
def test_missing_sources_fail_with_their_name(tmp_path, source, words):
    with pytest.raises(DeviceError, match=words) as ei:
        WebcamDevice(source, sensor_id="face_right").open()
    assert source in str(ei.value) and "face_right" in str(ei.value)
    assert "\n" not in str(ei.value)  # one line


def test_unreadable_file_fails_clearly(tmp_path):
    bad = tmp_path / "junk.avi"
    bad.write_bytes(b"\x00" * 1000)
    with pytest.raises(DeviceError, match="junk.avi"):
        WebcamDevice(str(bad), sensor_id="cam").open()
