"""Pre-rendering a scenario into a recorded session folder (the foundation's format).

Truth goes into each sensor's ``.jsonl`` via :class:`SessionWriter`; the per-pixel id buffers,
which JSON cannot hold sensibly, are written as 16-bit PNGs ``<sensor>.ids/NNNNNN.png`` next to
the depth folders, and the truth names that file in ``id_buffer_png``.
"""

from __future__ import annotations

import dataclasses
import logging
import os
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from gazetable.core.rig import Rig
from gazetable.core.types import Frame
from gazetable.drivers.session_format import SessionWriter
from gazetable.drivers.twin.head import DEPTH_GAIN, IDENTITIES
from gazetable.drivers.twin.scenario import Scenario, load_scenario
from gazetable.drivers.twin.world import TwinWorld

logger = logging.getLogger(__name__)

T0_NS = 1_000_000_000  # host time of the first capture in a pre-rendered session


def render_session(scenario: Scenario | str | Path, out_dir: str | Path, *, rig: Rig, seed: int = 0,
                   seconds: float | None = None, fps: float | None = None, codec: str = "MJPG",
                   with_ids: bool = True, sensor_ids: list[str] | None = None,
                   progress: Callable[[int, int], None] | None = None, identity: str | None = None,
                   depth_gain: float | None = None) -> Path:
    """Render ``seconds`` (default: the scenario's duration) at ``fps`` into ``out_dir``.

    ``identity`` replaces the scenario's face (head.IDENTITIES), ``depth_gain`` the head's relief
    (default head.DEPTH_GAIN). Returns the session folder. ``progress(done, total)`` is called
    after every frameset.
    """
    sc = _with_identity(scenario if isinstance(scenario, Scenario) else load_scenario(scenario, rig=rig), identity)
    fps = float(fps or sc.fps)
    seconds = float(seconds if seconds is not None else sc.duration_s)
    if fps <= 0 or seconds <= 0:
        raise ValueError(f"render_session: fps {fps} and seconds {seconds} must be > 0")
    n = max(1, int(round(seconds * fps)))
    out = Path(out_dir)
    world = TwinWorld(sc, rig=rig, seed=seed, sensor_ids=sensor_ids, with_ids=with_ids, depth_gain=depth_gain)
    from gazetable.drivers.base import StreamInfo
    streams = [StreamInfo(sid, rig.sensor(sid).role, rig.sensor(sid).camera.width, rig.sensor(sid).camera.height, fps,
                          rig.sensor(sid).has_depth) for sid in world.sensor_ids]
    meta = {"source": "twin", "scenario": sc.name, "seed": seed, "fps": fps, "seconds": seconds,
            "identity": sc.identity, "depth_gain": DEPTH_GAIN if depth_gain is None else float(depth_gain),
            "ids_folders": {sid: f"{sid}.ids" for sid in world.sensor_ids} if with_ids else {}}
    try:
        with SessionWriter(out, rig=rig, streams=streams, codec=codec, meta=meta) as writer:  # type: ignore[arg-type]
            if with_ids:
                for sid in world.sensor_ids:
                    (out / f"{sid}.ids").mkdir(exist_ok=True)
            period_ns = 1e9 / fps
            for k in range(n):
                t_s = (k / fps) % sc.duration_s
                for f in world.frames(t_s, seq=k, capture_ns=T0_NS + int(round(k * period_ns))):
                    writer.write(_stored(f, out, k))
                if progress is not None:
                    progress(k + 1, n)
    finally:
        world.close()
    logger.info("rendered %s (seed %d): %d framesets at %.1f fps into %s", sc.name, seed, n, fps, out)
    return out


def _with_identity(sc: Scenario, identity: str | None) -> Scenario:
    if identity is None or identity == sc.identity:
        return sc
    if identity not in IDENTITIES:
        raise ValueError(f"unknown face identity {identity!r}; known: {list(IDENTITIES)}")
    return dataclasses.replace(sc, identity=identity)


def _stored(f: Frame, out: Path, k: int) -> Frame:
    """The frame with its id buffer moved from the truth into a PNG beside the depth folder."""
    truth = dict(f.truth or {})
    ids = truth.pop("id_buffer", None)
    if isinstance(ids, np.ndarray):
        rel = f"{f.sensor_id}.ids/{k:06d}.png"
        if not cv2.imwrite(str(out / rel), np.ascontiguousarray(ids), [cv2.IMWRITE_PNG_COMPRESSION, 1]):
            raise OSError(f"{out / rel}: cannot write id buffer PNG")
        truth["id_buffer_png"] = rel
    return Frame(f.sensor_id, f.seq, f.t_ns, f.image, f.depth_mm, truth, f.device_t_ns)


def load_id_buffer(session_dir: str | Path, truth: dict) -> np.ndarray:
    """The id buffer a stored truth record points to (uint16)."""
    p = Path(session_dir) / str(truth["id_buffer_png"])
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise OSError(f"{p}: missing or unreadable id buffer PNG")
    return img


def cached_session(scenario: str | Path, *, rig: Rig, seed: int = 0, seconds: float | None = None,
                   fps: float | None = None, with_ids: bool = False, cache_dir: Path | None = None,
                   progress: Callable[[int, int], None] | None = None, identity: str | None = None,
                   depth_gain: float | None = None) -> Path:
    """A pre-rendered session of ``scenario``, rendered once and reused (``make demo``, benchmarks).

    The key covers the scenario text, the rig, the seed, fps, length, identity, relief and the
    twin's sources, so any change renders afresh; the folder's name spells the parameters out; a
    half-written render is never reused (rendered beside, renamed).
    """
    import hashlib
    import json
    import shutil

    from gazetable.core.models import default_data_dir
    from gazetable.core.rig import rig_to_dict

    sc = _with_identity(load_scenario(scenario, rig=rig), identity)
    gain = DEPTH_GAIN if depth_gain is None else float(depth_gain)
    src = Path(__file__).parent
    h = hashlib.sha256()
    h.update(Path(sc.source).read_bytes() if Path(sc.source).is_file() else
             (src / sc.source).read_bytes() if (src / sc.source).is_file() else sc.name.encode())
    h.update(json.dumps(rig_to_dict(rig), sort_keys=True, default=str).encode())
    h.update(f"{seed}|{fps}|{seconds}|{with_ids}|{sc.identity}|{gain}".encode())
    for f in sorted(src.glob("*.py")) + sorted((src / "assets").glob("*.npz")):
        h.update(f.read_bytes())
    root = Path(cache_dir) if cache_dir else default_data_dir() / "twin_cache"
    length = "all" if seconds is None else f"{seconds:g}s"
    out = root / (f"{sc.name}_s{seed}_{sc.identity}_relief{gain:g}_f{fps or sc.fps:g}_{length}"
                  f"{'_ids' if with_ids else ''}_{h.hexdigest()[:12]}")
    if (out / "manifest.json").is_file() and (out / ".complete").is_file():
        return out
    tmp = root / f".{out.name}.{os.getpid()}.partial"  # two processes may render the same key at once
    shutil.rmtree(tmp, ignore_errors=True)
    root.mkdir(parents=True, exist_ok=True)
    render_session(sc, tmp, rig=rig, seed=seed, seconds=seconds, fps=fps, with_ids=with_ids, progress=progress,
                   depth_gain=depth_gain)
    (tmp / ".complete").write_text("ok\n")
    if (out / ".complete").is_file():  # the other one finished first: keep its render
        shutil.rmtree(tmp, ignore_errors=True)
        return out
    shutil.rmtree(out, ignore_errors=True)
    tmp.rename(out)
    return out
