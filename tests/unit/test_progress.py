"""Progress of long work: one log line per 10 % when not on a terminal, a bar with the count,
rate and time left on one."""

from __future__ import annotations

import io
import logging

from gazetable.core.progress import Progress


def test_not_a_terminal_logs_one_line_per_ten_percent_and_the_end(caplog):
    log = logging.getLogger("test.progress")
    with caplog.at_level(logging.INFO, logger="test.progress"):
        with Progress("rendering twin scenario demo", log=log, stream=io.StringIO()) as bar:
            assert not bar.terminal
            for i in range(1, 1801):
                bar.update(i, 1800)
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 11, lines
    assert lines[0].startswith("rendering twin scenario demo: 0% (1/1800 frames, ")
    assert [int(line.split(": ")[1].split("%")[0]) for line in lines[:10]] == list(range(0, 100, 10))
    assert "frames/s" in lines[3] and "left)" in lines[3]
    assert lines[-1].startswith("rendering twin scenario demo: done, 1800 frames in ")


def test_nothing_to_do_says_nothing_and_a_failure_says_stopped(caplog):
    log = logging.getLogger("test.progress")
    with caplog.at_level(logging.INFO, logger="test.progress"):
        with Progress("cache", log=log, stream=io.StringIO()):
            pass  # a cache hit: no update, no line
        try:
            with Progress("import", log=log, unit="rays", stream=io.StringIO()) as bar:
                bar.update(5, 10)
                raise OSError("disk full")
        except OSError:
            pass
    lines = [r.getMessage() for r in caplog.records]
    assert lines[0].startswith("import: 50% (5/10 rays") and lines[-1].startswith("import: stopped, 5 rays in")


def test_a_terminal_gets_a_bar_with_count_rate_and_time_left():
    out = io.StringIO()
    with Progress("rendering", stream=out, terminal=True) as bar:
        for i in range(1, 51):
            bar.update(i, 100)
        bar._bar.refresh()
        text = out.getvalue()
    assert "rendering" in text and "50/100" in text and "/s" in text
