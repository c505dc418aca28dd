"""The real DREAM session end to end: `import-dream`, then `replay --fast` of the gaze session it
writes (its rays drive attention and episodes against the rig's targets), then the report.

Each command is its own process, as an operator runs them; the store is a real SQLite file.
Not a terminal, so the long steps report progress as log lines (one per 10 %).
"""

from __future__ import annotations

import re
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

from tests import procs
from tests.paths import DREAM_DIR as DREAM

pytestmark = pytest.mark.skipif(not (DREAM / "data_example.json").is_file(),
                                reason=f"DREAM sample not at {DREAM} (see ../shared/datasets/dream/README.md)")

FRAMES = 1780  # the sample's frames (README)


def _gazetable(*args: str, timeout_s: float = 180.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "gazetable", *args], capture_output=True, text=True,
                          timeout=timeout_s, env=procs.child_env())


@pytest.fixture(scope="module")
def imported(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """The sample imported once: the gaze session folder and the command's log."""
    out = tmp_path_factory.mktemp("dream") / "session"
    imp = _gazetable("import-dream", str(DREAM / "data_example.json"), "--out", str(out))
    assert imp.returncode == 0, imp.stderr
    return out, imp.stderr


def test_import_reports_progress_once_per_ten_percent(imported: tuple[Path, str]) -> None:
    log = imported[1]
    steps = re.findall(r"importing data_example\.json: (\d+)% \(\d+/1780 rays, [\d.]+ rays/s", log)
    assert [int(p) // 10 for p in steps] == list(range(10)), log
    assert re.search(r"importing data_example\.json: done, 1780 rays in \d+ s", log), log


def test_fast_replay_gives_attention_episodes_and_a_report(imported: tuple[Path, str], tmp_path: Path) -> None:
    cfg = tmp_path / "cfg.toml"
    cfg.write_text(f'data_dir = "{tmp_path / "data"}"\n', encoding="utf-8")
    rep = _gazetable("replay", str(imported[0]), "--fast", "--config", str(cfg))
    assert rep.returncode == 0, rep.stderr
    assert re.search(r"session 1 summary written: report \d+ kB, PDF \d+ kB", rep.stderr), rep.stderr[-2000:]
    with sqlite3.connect(tmp_path / "data" / "gazetable.db") as db:
        (code, state, reason), = db.execute("SELECT c.code, s.state, s.stop_reason FROM sessions s "
                                            "JOIN children c ON c.id = s.child_id").fetchall()
        targets = dict(db.execute("SELECT map_target, count(*) FROM attention GROUP BY 1").fetchall())
        t0, t1 = db.execute("SELECT min(t_ns), max(t_ns) FROM attention").fetchone()
        kinds = dict(db.execute("SELECT kind, count(*) FROM episodes GROUP BY 1").fetchall())
        (html_len, pdf), = db.execute("SELECT length(html), pdf FROM summaries WHERE session_id = 1").fetchall()
    assert (code, state, reason) == ("DREAM-37", "finished", "every device reached its end")
    assert sum(targets.values()) == FRAMES, targets  # every ray, none lost to a busy pipeline
    assert set(targets) <= {"robot", "therapist", "elsewhere"} and targets.get("robot", 0) > 0, targets
    assert (t1 - t0) / 1e9 == pytest.approx((FRAMES - 1) / 25.16, abs=0.2)  # the recorded timeline, not the replay's
    assert kinds.get("eye_contact", 0) > 0, kinds
    assert html_len > 10_000  # the summary written at the end: its PDF is the printable one
    assert bytes(pdf).startswith(b"%PDF") and 1 <= len(re.findall(rb"/Type\s*/Page\b", bytes(pdf))) <= 2

    out = _gazetable("report", "1", "--out", str(tmp_path / "r.html"), "--config", str(cfg))
    assert out.returncode == 0, out.stderr
    html = (tmp_path / "r.html").read_text(encoding="utf-8")
    assert "Child <b>DREAM-37</b>" in html and "Attention indices" in html and "Eye contact: <b>" in html


def test_a_gaze_session_needs_analysis(imported: tuple[Path, str], tmp_path: Path) -> None:
    cfg = tmp_path / "cfg.toml"
    cfg.write_text(f'data_dir = "{tmp_path / "data"}"\n', encoding="utf-8")
    r = _gazetable("replay", str(imported[0]), "--fast", "--no-analysis", "--config", str(cfg))
    assert r.returncode == 2 and "--no-analysis: a gaze session (DREAM import)" in r.stderr, r.stderr
