"""What a target-accuracy pass needs before it runs: renders, the wizard's rig, the child's gaze fit.

- Renders: the twin's shared cache (``drivers/twin/session.py`` ``cached_session``: rendered once,
  atomically, named by every parameter), rendered at nice 10.
- The rig: ``gazetable calibrate run --twin`` (the wizard: board views rendered through the twin's
  rig, intrinsics, extrinsics, verify, targets) run once per true rig; its ``rig.toml`` is what
  the daemon gets, not the rig the twin rendered with.
- The child's gaze model: until the live gaze calibration exists, "calibrated" is the wizard's
  offline fit (``calibration/gaze_procedure.py`` ``calibrate_gaze``, as ``gazetable calibrate
  gaze`` runs it) on the recordings the perception stages make of the same child (seed, face,
  relief) looking at the wizard's nine targets (the twin's ``gaze_calib`` scenario), cached by
  session, rig and the perception and calibration sources.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)

ROOT = Path(__file__).resolve().parent.parent
FPS = 30.0
CALIB_SCENARIO = "gaze_calib"
CALIB_HOLD_S = 1.5  # gaze_calib: each target is held this long, in the wizard's order below


def cache_root() -> Path:
    from gazetable.core.models import default_data_dir

    return default_data_dir() / "bench_cache" / "target_accuracy"


def _digest(*parts: bytes) -> str:
    h = hashlib.sha256()
    for p in parts:
        h.update(p)
    return h.hexdigest()[:12]


def render(scenario: str, *, rig_path: Path | None, seed: int, identity: str, depth_gain: float,
           seconds: float | None) -> Path:
    """The cached twin session (``gazetable twin cache``, rendered at nice 10 when missing)."""
    cmd = ["nice", "-n", "10", sys.executable, "-m", "gazetable", "twin", "cache", scenario, "--seed", str(seed),
           "--fps", str(FPS), "--identity", identity, "--relief", str(depth_gain)]
    cmd += (["--seconds", str(seconds)] if seconds is not None else []) + (["--rig", str(rig_path)] if rig_path else [])
    env = dict(os.environ, DEPTHAI_PROTOCOL="usb", DEPTHAI_TELEMETRY="0")
    done = subprocess.run(cmd, env=env, capture_output=True, text=True)
    path = Path(done.stdout.strip().splitlines()[-1]) if done.stdout.strip() else None
    if done.returncode != 0 or path is None or not (path / "manifest.json").is_file():
        raise RuntimeError(f"{' '.join(cmd)} failed ({done.returncode}): {done.stderr[-2000:]}")
    return path


def wizard_rig(true_rig_path: Path | None, *, seed: int = 0) -> Path:
    """``gazetable calibrate run --twin`` against the twin's rig, once; the path of the rig it wrote."""
    from gazetable.core.rig import default_rig, load_rig, rig_to_dict

    true = load_rig(true_rig_path) if true_rig_path else default_rig()
    src = b"".join(p.read_bytes() for p in sorted((ROOT / "calibration").glob("*.py")))
    key = _digest(json.dumps(rig_to_dict(true), sort_keys=True, default=str).encode(), src, str(seed).encode())
    work = cache_root() / f"wizard_s{seed}_{key}"
    rig = work / "rig.toml"
    if rig.is_file() and (work / ".complete").is_file():
        return rig
    work.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "gazetable", "calibrate", "run", "--twin", "--work", str(work), "--seed", str(seed),
           "--restart"] + (["--rig", str(true_rig_path)] if true_rig_path else [])
    env = dict(os.environ, DEPTHAI_PROTOCOL="usb", DEPTHAI_TELEMETRY="0")
    done = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if done.returncode != 0 or not rig.is_file():
        raise RuntimeError(f"gazetable calibrate run --twin failed ({done.returncode}): {done.stdout[-3000:]}"
                           f"{done.stderr[-2000:]}")
    (work / ".complete").write_text("ok\n")
    return rig


def _recordings(rows: list[dict], truths: list[dict], targets: dict[str, np.ndarray]) -> list[Any]:
    """The wizard's recording of each target: the frames of its 1.5 s (the saccade to it included)."""
    from bench import perception_twin as pt
    from gazetable.calibration.gaze_procedure import TargetRecording

    names, pos = list(targets), np.array(list(targets.values()))
    out = []
    t = np.array([pt.common(tr)["t_s"] for tr in truths])
    for j in range(int(round(t[-1] / CALIB_HOLD_S)) + 1):
        sel = np.flatnonzero((t >= j * CALIB_HOLD_S) & (t < (j + 1) * CALIB_HOLD_S))
        fix = [pt.common(truths[i])["gaze"] for i in sel if pt.common(truths[i]).get("gaze")]
        if not len(sel) or not fix:
            continue
        shown = np.asarray(fix[-1]["fixation_point_mm"], dtype=np.float64)
        k = int(np.argmin(np.linalg.norm(pos - shown, axis=1)))  # the wizard's target the child was shown
        rs = [rows[i] for i in sel]
        out.append(TargetRecording(names[k], pos[k], np.array([r["t_ns"] for r in rs], dtype=np.int64),
                                   np.array([r["h"] for r in rs]), np.array([r["v"] for r in rs]),
                                   np.array([r["origin"] for r in rs]), np.array([r["R"] for r in rs]),
                                   np.array([r["anchor"] for r in rs]), np.array([r["ray"] for r in rs])))
    return out


def child_fit(calib_session: Path, rig_path: Path, *, child: str) -> tuple[Any, dict[str, Any]]:
    """The wizard's offline gaze fit of the child in ``calib_session``, as the daemon's rig sees it."""
    from bench.gaze_calibration import replay
    from gazetable.calibration.gaze_model import DEFAULT_PARAMS, GazeModelParams
    from gazetable.calibration.gaze_procedure import calibrate_gaze, default_gaze_targets
    from gazetable.core.rig import load_rig

    src = b"".join(p.read_bytes() for d in ("calibration", "service/perception") for p in sorted((ROOT / d).glob("*.py")))
    key = _digest(calib_session.name.encode(), rig_path.read_bytes(), src)
    cached = cache_root() / f"fit_{calib_session.name}_{key}.json"
    if cached.is_file():
        d = json.loads(cached.read_text(encoding="utf-8"))
        return GazeModelParams.from_dict(d["params"], source=str(cached)), d["info"]
    rig = load_rig(rig_path)
    rows, truths = replay(rig, calib_session, DEFAULT_PARAMS)
    res = calibrate_gaze(_recordings(rows, truths, default_gaze_targets(rig)), child=child)
    info = {"residual_deg": res.residual_deg, "fixated": res.fixated, "missed": res.missed}
    cached.parent.mkdir(parents=True, exist_ok=True)
    tmp = cached.with_name(f".{cached.name}.{os.getpid()}")
    tmp.write_text(json.dumps({"params": res.params.to_dict(), "info": info}), encoding="utf-8")
    tmp.replace(cached)
    return res.params, info
