"""MJPG frames kept encoded until looked at (core/encoded.py), through the replay driver and the
synchronizer's checks."""

from __future__ import annotations

import threading

import cv2
import numpy as np
import pytest

from gazetable.core.encoded import EncodedImage, ImageDecodeError
from gazetable.core.types import Frame, FrameSet
from gazetable.drivers.base import StreamInfo
from gazetable.drivers.capture import frame_problem
from gazetable.drivers.replay import ReplayDevice
from gazetable.drivers.session_format import SessionWriter


def _jpeg(img: np.ndarray) -> np.ndarray:
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    return buf.reshape(-1)


def _image(h: int = 48, w: int = 64, k: int = 0) -> np.ndarray:
    img = np.zeros((h, w, 3), np.uint8)
    img[:, :, 0] = np.arange(w, dtype=np.uint8)[None] * 3
    img[:, :, 1] = 40 * k
    img[h // 4:h // 2, w // 4:w // 2, 2] = 200
    return img


def test_decodes_once_on_first_access_and_the_frame_never_decodes_for_its_shape():
    img = _image()
    enc = EncodedImage(_jpeg(img), img.shape, source="cam frame 3")
    f = Frame("cam", 3, 1000, enc)
    assert f.image_shape == img.shape and not enc.decoded  # shape checks need no decode
    assert frame_problem(f, StreamInfo("cam", "face_cam", 64, 48, 30.0), None) is None and not enc.decoded
    assert "stream is 32x48" in frame_problem(f, StreamInfo("cam", "face_cam", 32, 48, 30.0), None)
    out = [None] * 4
    ts = [threading.Thread(target=lambda i=i: out.__setitem__(i, f.image)) for i in range(4)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    assert enc.decoded and all(o is out[0] for o in out)  # one decode, shared
    assert np.abs(out[0].astype(int) - img).mean() < 3.0
    # the truth-stripped copy keeps the encoded pixels (no decode forced by the stage runner)
    enc2 = EncodedImage(_jpeg(img), img.shape)
    fs = FrameSet(0, 1000, {"cam": Frame("cam", 0, 1000, enc2, None, {"k": 1})}).without_truth()
    assert fs.frames["cam"].truth is None and fs.frames["cam"].pixels is enc2 and not enc2.decoded


def test_a_corrupt_or_wrong_sized_jpeg_raises_naming_the_frame():
    img = _image()
    with pytest.raises(ImageDecodeError, match="face_left frame 9: JPEG of 100 bytes does not decode"):
        EncodedImage(np.full(100, 7, np.uint8), img.shape, source="face_left frame 9").decode()
    with pytest.raises(ImageDecodeError, match="decodes to 64x48, the stream is 64x96"):
        Frame("c", 0, 0, EncodedImage(_jpeg(img), (96, 64, 3), source="c frame 0")).image


def test_replay_hands_out_the_recorded_jpegs_encoded_and_they_decode_like_the_decoding_reader(tmp_path):
    info = StreamInfo("cam", "face_cam", 64, 48, 30.0)
    with SessionWriter(tmp_path / "s", rig=None, streams=[info]) as w:
        for k in range(6):
            w.write(Frame("cam", k, 10**9 + k * 33_333_333, _image(k=k)))
    plain = ReplayDevice(tmp_path / "s", realtime=False, timestamps="recorded")
    raw = ReplayDevice(tmp_path / "s", realtime=False, timestamps="recorded", encoded=True)
    plain.open()
    raw.open()
    try:
        for _ in range(6):
            (a,), (b,) = plain.read(), raw.read()
            assert isinstance(b.pixels, EncodedImage) and not b.pixels.decoded and isinstance(a.pixels, np.ndarray)
            assert (b.seq, b.t_ns) == (a.seq, a.t_ns)
            assert np.abs(b.image.astype(int) - a.image.astype(int)).max() <= 2  # same JPEG, same decoder family
    finally:
        plain.close()
        raw.close()
