"""The store survives SIGKILL of the writing process: session interrupted, <= 3 s of rows lost."""

from __future__ import annotations

import subprocess
import time

import pytest

from gazetable.service.store import open_store
from tests import procs

WRITER = r"""
import sys, time
from gazetable.core.types import GazeRay
from gazetable.service.store import open_store

store = open_store(sys.argv[1])
sid = store.start_session(table_id="kill-test", child_code="K1")
print(sid, flush=True)
i = 0
while True:  # 30 Hz gaze samples stamped with the shared host-monotonic clock
    t = time.monotonic_ns()
    store.add_gaze(sid, GazeRay(t, (-650.0, 0.0, 300.0), (1.0, 0.0, 0.0), 0.9, "face_centre"))
    i += 1
    if i == 30:
        print("written", flush=True)
    time.sleep(1 / 30)
"""


@pytest.mark.parametrize("run_s", [2.0, 4.5])
def test_sigkill_loses_at_most_three_seconds(tmp_path, run_s):
    with procs.python_script(WRITER, str(tmp_path), stdout=subprocess.PIPE, text=True,
                             env=procs.child_env(), reap_timeout_s=None) as proc:
        sid = int(proc.stdout.readline())
        assert proc.stdout.readline().strip() == "written"
        time.sleep(run_s)
        killed_ns = procs.sigkill(proc)
    with open_store(tmp_path) as store:  # a new writer: crash recovery runs here
        assert store.recovered_sessions == [sid]
        s = store.session(sid)
        assert s["state"] == "interrupted" and s["child_code"] == "K1"
        arr = store.gaze_arrays(sid)
        lost_s = (killed_ns - int(arr["t_ns"].max())) / 1e9
        assert lost_s <= 3.0, f"{lost_s:.2f} s of samples lost"
        assert s["end_ns"] == int(arr["t_ns"].max())
        # Everything before the loss window is there, in order, without gaps at 30 Hz.
        gaps_s = 1e-9 * (arr["t_ns"][1:] - arr["t_ns"][:-1])
        assert len(arr["t_ns"]) >= 30 * (run_s - 0.5) and float(gaps_s.max()) < 0.5
