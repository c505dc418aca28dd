"""Device listings parsed from recordings of the tools' own output (tests/fixtures/devices)."""

from __future__ import annotations

import pytest

from gazetable.drivers.discovery.listing import Listing
from gazetable.drivers.discovery.udev import parse_properties, usb_identity
from gazetable.drivers.discovery.v4l2 import choose_mode, parse_formats
from tests.device_fixtures import FIXTURES, recorded_listing


def test_v4l2_format_lists_discrete_and_ranges() -> None:
    c920 = parse_formats((FIXTURES / "v4l2" / "video0.txt").read_text())
    assert [f.fourcc for f in c920] == ["YUYV", "MJPG"]
    mjpg = {(s.width, s.height): s for s in c920[1].sizes}
    assert len(mjpg) == 17 and mjpg[(1280, 720)].rates_fps[:2] == (30.0, 24.0)
    assert max(s.best_fps() for s in c920[0].sizes if (s.width, s.height) == (1280, 720)) == 10.0
    step = parse_formats((FIXTURES / "v4l2" / "stepwise.txt").read_text())
    yuyv, nv12 = step
    assert (yuyv.sizes[0].width, yuyv.sizes[0].max_width, yuyv.sizes[0].max_height) == (32, 1920, 1080)
    assert yuyv.sizes[0].rate_range and yuyv.sizes[0].offers_fps(30) and not yuyv.sizes[0].offers_fps(90)
    assert nv12.sizes[0].fits(1280, 720) and nv12.sizes[0].rates_fps == (1.0, 30.0)
    assert parse_formats((FIXTURES / "v4l2" / "video1.txt").read_text()) == []  # a metadata node


def test_choose_mode_prefers_mjpg_and_says_why_when_it_cannot() -> None:
    def mode(node: str):  # noqa: ANN202
        return choose_mode(parse_formats((FIXTURES / "v4l2" / f"{node}.txt").read_text()))
    assert mode("video0") == mode("video2") and mode("video0").fourcc == "MJPG" and not mode("video0").note
    m = mode("video6")
    assert (m.fourcc, m.width, m.height, m.fps) == ("YUYV", 640, 480, 30.0)
    assert "no MJPG" in m.note and "1280x720 only at 10 fps" in m.note
    assert choose_mode([]) is None


def test_udev_properties_give_the_usb_identity_and_links() -> None:
    props = parse_properties((FIXTURES / "udev" / "video0.txt").read_text())
    ident = usb_identity(props)
    assert (ident.vendor_id, ident.product_id, ident.serial) == ("046d", "082d", "A1B2C3D4")
    assert ident.model == "HD Pro Webcam C920" and ident.port_path == "pci-0000:00:14.0-usb-0:1:1.0"
    assert "/dev/v4l/by-id/usb-046d_HD_Pro_Webcam_C920_A1B2C3D4-video-index0" in ident.links
    old = usb_identity({k: v for k, v in props.items() if not k.startswith("ID_USB_")})  # systemd < 252
    assert (old.vendor_id, old.serial) == ("046d", "A1B2C3D4")


def test_listing_names_every_camera_stably_and_says_why() -> None:
    listing = recorded_listing()
    cams = {w.node: w for w in listing.webcams}
    assert sorted(cams) == ["/dev/video0", "/dev/video2", "/dev/video4", "/dev/video6", "/dev/video8"]  # no metadata nodes
    c920 = cams["/dev/video0"]
    assert not c920.by_port and c920.stable_path.startswith("/dev/v4l/by-id/") and c920.key == "A1B2C3D4"
    for node, other in (("/dev/video2", "/dev/video4"), ("/dev/video4", "/dev/video2")):  # one serial, two cameras
        w = cams[node]
        assert w.by_port and w.stable_path.startswith("/dev/v4l/by-path/") and w.key == w.port_path
        assert any(f"shared with {other}" in n for n in w.notes)
    assert cams["/dev/video6"].by_port and any("no MJPG" in n for n in cams["/dev/video6"].notes)
    assert any("no USB serial" in n for n in cams["/dev/video6"].notes)
    assert cams["/dev/video8"].formats == () and any("Cannot open device" in n for n in cams["/dev/video8"].notes)
    lite = next(o for o in listing.oaks if o.product == "OAK-D-LITE")
    assert lite.calibrated is False and any("no calibration" in n for n in lite.notes)
    assert any("USB 3" in n for n in lite.notes)
    assert [p.device for p in listing.serial_ports] == ["/dev/ttyACM0", "/dev/ttyUSB0"]
    assert listing.serial_ports[0].vendor_id == "2341" and listing.serial_ports[1].serial == ""


def test_listing_json_round_trip_and_bad_files() -> None:
    listing = recorded_listing()
    assert Listing.from_dict(listing.to_dict()).to_dict() == listing.to_dict()
    with pytest.raises(ValueError, match="not a device listing"):
        Listing.from_dict({"webcams": []}, source="x.json")
    bad = listing.to_dict()
    del bad["webcams"][0]["serial"]
    with pytest.raises(ValueError, match="x.json: malformed device listing"):
        Listing.from_dict(bad, source="x.json")
