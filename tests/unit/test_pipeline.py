"""The stage runner: truth stripped, exceptions isolated and counted, stages timed; StoreStage."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from gazetable.core.rig import default_rig
from gazetable.core.types import AttentionEstimate, Episode, Frame, FrameSet, GazeRay, TableObject
from gazetable.service.pipeline import Pipeline, StoreStage
from gazetable.service.stage import FrameContext
from gazetable.service.store import open_store


def _frameset(seq: int = 0) -> FrameSet:
    img = np.zeros((4, 6, 3), np.uint8)
    frames = {s: Frame(s, seq, 1000 + seq, img, None, {"gaze_target": "robot"}, 7) for s in ("face_left", "oak_child")}
    return FrameSet(seq, 1000 + seq * 33_000_000, frames, ("face_right",))


class Recorder:
    def __init__(self, name: str, log: list[str]) -> None:
        self.name = name
        self.log = log
        self.truths: list[object] = []
        self.closed = False
        self.last = 0

    def process(self, frameset: FrameSet, ctx: FrameContext) -> None:
        self.log.append(self.name)
        self.truths += [f.truth for f in frameset.frames.values()]
        self.truths += [f.truth for f in ctx.frameset.frames.values()]
        self.last = len(self.log)

    def close(self) -> None:
        self.closed = True
        self.log.append(f"close:{self.name}")


class Boom:
    name = "boom"

    def __init__(self) -> None:
        self.n = 0

    def process(self, frameset: FrameSet, ctx: FrameContext) -> None:
        self.n += 1
        if self.n % 2:
            raise ValueError(f"bad frame {frameset.seq}")
        raise KeyError("other")

    def close(self) -> None:
        raise RuntimeError("close fails too")


def test_truth_stripped_before_every_stage():
    log: list[str] = []
    a, b = Recorder("a", log), Recorder("b", log)
    fs = _frameset()
    ctx = Pipeline([a, b], rig=default_rig()).run(fs)
    assert a.truths and all(t is None for t in a.truths + b.truths)
    assert all(f.truth is not None for f in fs.frames.values())  # the caller's FrameSet is untouched
    f = ctx.frameset.frames["face_left"]
    assert (f.seq, f.t_ns, f.device_t_ns) == (0, 1000, 7) and ctx.frameset.missing == ("face_right",)


def test_exceptions_isolated_counted_logged_once(caplog):
    log: list[str] = []
    a, b = Recorder("a", log), Recorder("b", log)
    boom = Boom()
    p = Pipeline([a, boom, b], rig=default_rig(), log_every=1000)
    with caplog.at_level(logging.WARNING, logger="gazetable.service.pipeline"):
        for i in range(6):
            ctx = p.run(_frameset(i), session_id=3)
    assert log == ["a", "b"] * 6 and b.last == 12 and ctx.session_id == 3
    st = p.stage_stats()
    assert st["boom"]["errors"] == 6 and st["boom"]["calls"] == 6 and st["a"]["errors"] == 0
    assert p.stats["boom"].error_kinds == {"ValueError": 3, "KeyError": 3}
    assert "KeyError" in st["boom"]["last_error"]
    logged = [r for r in caplog.records if "stage boom failed" in r.getMessage()]
    assert len(logged) == 2  # once per exception type
    p.close()
    assert log[-2:] == ["close:b", "close:a"] and a.closed  # reverse order, despite boom's close


def test_stage_times_measured():
    class Busy:
        name = "busy"

        def process(self, frameset: FrameSet, ctx: FrameContext) -> None:
            np.linalg.svd(np.random.default_rng(0).random((120, 120)))

        def close(self) -> None:
            pass

    p = Pipeline([Busy(), Recorder("idle", [])], rig=default_rig())
    for i in range(5):
        p.run(_frameset(i))
    st = p.stage_stats()
    assert st["busy"]["cpu_s_total"] > st["idle"]["cpu_s_total"]
    assert st["busy"]["wall_ms_max"] >= st["busy"]["wall_ms_mean"] > 0


def test_duplicate_stage_names_refused():
    with pytest.raises(ValueError, match="repeated"):
        Pipeline([Recorder("x", []), Recorder("x", [])], rig=default_rig())


class Fill:
    """Puts results into the context as the gaze/attention/episode stages will."""

    name = "fill"

    def process(self, frameset: FrameSet, ctx: FrameContext) -> None:
        t = frameset.t_ref_ns
        ctx.gaze = GazeRay(t, (-650.0, 0.0, 300.0), (1.0, 0.0, 0.0), 0.8, "face_centre")
        ctx.attention = AttentionEstimate(t, {"robot": 0.9, "elsewhere": 0.1}, "robot", 0.9)
        if frameset.seq == 3:
            ctx.episodes.append(Episode("eye_contact", "robot", 0, t, t / 1e9, 0.9))
        ctx.objects = [TableObject("o1", "cup", (1.0, 2.0, 0.0), (5.0, 5.0, 5.0), (0.0, 0.0), 50.0, t)]

    def close(self) -> None:
        pass


def test_store_stage_writes_results(tmp_path):
    with open_store(tmp_path) as store:
        sid = store.start_session()
        stage = StoreStage(store, object_period_s=1.0)
        p = Pipeline([Fill(), stage], rig=default_rig())
        for i in range(40):  # 40 framesets at 30 Hz: ~1.3 s of objects
            p.run(_frameset(i), session_id=sid)
        p.run(_frameset(41), session_id=None)  # outside a session: nothing stored
        store.flush()
        assert store.count("gaze_samples", sid) == 40 and store.count("attention", sid) == 40
        assert [e.kind for e in store.episodes(sid)] == ["eye_contact"]
        assert [o.object_id for o in store.objects(sid)] == ["o1"]
        assert stage.written == 40 * 2 + 1 + 2 and stage.refused == 0
