"""udev rules: what `gazetable devices udev` writes, checked by a parser of udev's rule syntax
(and by `udevadm verify` where systemd is 253 or later)."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

from gazetable.cli.devices_assign import assign, rules_for
from gazetable.core.rig import default_rig
from gazetable.drivers.discovery.rules import RuleError, parse_rules
from tests.device_fixtures import recorded_listing

ROOT = Path(__file__).resolve().parents[2]
ASSIGN = {"face_left": "A1B2C3D4", "face_centre": "pci-0000:00:14.0-usb-0:2:1.0",
          "face_right": "pci-0000:00:14.0-usb-0:3:1.0", "oak_child": "14442C10D13EABCE00",
          "oak_table": "18443010B1D4F31200", "eventbox": "/dev/ttyACM0"}


def _rules() -> str:
    return rules_for(assign(recorded_listing(), default_rig(), given=ASSIGN, ask=None), source="fixtures")


def test_rules_name_each_device_by_serial_or_port() -> None:
    rules = parse_rules(_rules())
    by_name = {next(p.value for p in r if p.key == "SYMLINK"): r for r in rules if any(p.key == "SYMLINK" for p in r)}
    assert sorted(by_name) == ["gazetable-eventbox", "gazetable-face-centre", "gazetable-face-left",
                               "gazetable-face-right"]
    left = {(p.key, p.attr): p.value for p in by_name["gazetable-face-left"]}
    assert left[("ATTRS", "serial")] == "A1B2C3D4" and left[("ATTRS", "idVendor")] == "046d"
    assert left[("SUBSYSTEM", None)] == "video4linux" and left[("GROUP", None)] == "video"
    centre = {(p.key, p.attr): p.value for p in by_name["gazetable-face-centre"]}
    assert centre[("ENV", "ID_PATH")] == "pci-0000:00:14.0-usb-0:2:1.0" and ("ATTRS", "serial") not in centre
    box = {(p.key, p.attr): p.value for p in by_name["gazetable-eventbox"]}
    assert box[("SUBSYSTEM", None)] == "tty" and box[("ATTRS", "serial")] == "95530343834351A0D1C1"
    assert box[("GROUP", None)] == "dialout"
    assert any(p.value == "03e7" for r in rules for p in r)  # the OAKs' vendor rule


def test_the_shipped_generic_rules_parse() -> None:
    assert len(parse_rules((ROOT / "deploy" / "99-gazetable.rules").read_text())) == 1


@pytest.mark.parametrize("line, message", [
    ('SUBSYSTEM=="video4linux", FOO=="1", SYMLINK+="x"', "unknown key FOO"),
    ('SUBSYSTEM=="tty", ATTRS{serial}="1", SYMLINK+="x"', "ATTRS cannot be used with ="),
    ('SUBSYSTEM=="tty", GROUP=="dialout", SYMLINK+="x"', "GROUP cannot be used with =="),
    ('SUBSYSTEM=="tty", ATTRS=="1", SYMLINK+="x"', "ATTRS needs {attribute}"),
    ('SUBSYSTEM=="tty" SYMLINK+="x"', "expected ','"),
    ('SUBSYSTEM=="tty", SYMLINK+="x', "expected KEY"),
    ('SUBSYSTEM=="tty", KERNEL=="ttyACM*"', "at least one match and one assignment"),
])
def test_bad_syntax_is_refused_with_its_line(line: str, message: str) -> None:
    with pytest.raises(RuleError, match=message) as exc:
        parse_rules(f"# comment\n\n{line}\n")
    assert exc.value.line == 3


def test_continued_lines_are_one_rule() -> None:
    rules = parse_rules('SUBSYSTEM=="tty", \\\n  ATTRS{serial}=="1", \\\n  SYMLINK+="gazetable-eventbox"\n')
    assert len(rules) == 1 and [p.key for p in rules[0]] == ["SUBSYSTEM", "ATTRS", "SYMLINK"]


def _udevadm_verify() -> bool:
    if shutil.which("udevadm") is None:
        return False
    p = subprocess.run(["udevadm", "verify", "--help"], capture_output=True, text=True, check=False)
    return p.returncode == 0


@pytest.mark.skipif(not _udevadm_verify(), reason="udevadm verify needs systemd 253 or later (Debian 12 has 252)")
def test_udevadm_verify_accepts_them(tmp_path: Path) -> None:
    f = tmp_path / "99-gazetable.rules"
    f.write_text(_rules())
    p = subprocess.run(["udevadm", "verify", str(f)], capture_output=True, text=True, check=False)
    assert p.returncode == 0, p.stdout + p.stderr
