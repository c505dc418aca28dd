"""Replay a real DREAM session through the attention posterior and the episode tracker.

Input: ../shared/datasets/dream/data_example.json (DREAM format 1.0; a minimal reader here).
Per frame the ray origin is the skeleton head and the direction the eye gaze (``eye_gaze``;
``--use-head-gaze`` takes the head orientation instead). A frame has a valid gaze when both are
present and finite.

Frame transform (documented default): DREAM's coordinates are its sensor's camera frame (head
about 1 m along +z, gaze pointing back toward -z). They are taken as the camera frame of depth
unit 1 (``oak_child``, OpenCV axes) of the rig, then mapped into the table frame by that sensor's
pose. With the default rig this puts the mean head at about (-763, -13, 609) mm: behind the
child's edge of the table, a little high. ``--transform`` takes a JSON 4x4 matrix applied in
DREAM's frame first (e.g. to flip axes or shift the head), ``--sensor`` another rig sensor.

Targets: the rig's robot head and therapist, and three table areas (left, centre, right thirds
of the table top, from the child's view). Prints the share of valid-gaze frames, the decision
distribution, and eye-contact episodes (count, total seconds).
"""

from __future__ import annotations

import os

os.environ["DEPTHAI_PROTOCOL"] = "usb"
os.environ["DEPTHAI_TELEMETRY"] = "0"

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from collections import Counter  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from gazetable.core.geometry import Pose  # noqa: E402
from gazetable.core.rig import Rig, default_rig, load_rig  # noqa: E402
from gazetable.core.types import ELSEWHERE, GazeRay, TableObject  # noqa: E402
from gazetable.service.attention.episodes import EpisodeTracker  # noqa: E402
from gazetable.service.attention.posterior import TargetSet, posterior  # noqa: E402

DEFAULT_PATH = Path(__file__).resolve().parents[1].parent / "shared" / "datasets" / "dream" / "data_example.json"


def read_dream(path: Path) -> tuple[float, np.ndarray, np.ndarray]:
    """(fps, head (N, 3) mm, gaze dicts) with NaN where DREAM has null; errors name the field."""
    try:
        d = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise SystemExit(f"{path}: cannot read DREAM file: {exc}")

    def arr(obj: dict, where: str, keys: tuple[str, ...]) -> np.ndarray:
        try:
            cols = [np.array([np.nan if v is None else float(v) for v in obj[k]]) for k in keys]
        except (KeyError, TypeError, ValueError) as exc:
            raise SystemExit(f"{path}: {where}: missing or non-numeric field {exc}")
        return np.stack(cols, axis=1)

    fps = float(d.get("frame_rate") or 0)
    if fps <= 0:
        raise SystemExit(f"{path}: frame_rate: expected a positive number, got {d.get('frame_rate')!r}")
    head = arr(d.get("skeleton", {}).get("head", {}), "skeleton.head", ("x", "y", "z"))
    eye = arr(d.get("eye_gaze", {}), "eye_gaze", ("rx", "ry", "rz"))
    headg = arr(d.get("head_gaze", {}), "head_gaze", ("rx", "ry", "rz"))
    return fps, head, np.stack([eye, headg])


def table_areas(rig: Rig, t_ns: int) -> list[TableObject]:
    lx, ly = rig.table_size_mm
    out = []
    for name, y in (("table_left", ly / 3), ("table_centre", 0.0), ("table_right", -ly / 3)):
        out.append(TableObject(name, name.replace("_", " "), (0.0, y, 0.0), (lx, ly / 3, 20.0), (0.0, 0.0),
                               float(np.hypot(lx, ly / 3)), t_ns, "area"))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="the whole sample is small; same as full")
    ap.add_argument("--data", default=str(DEFAULT_PATH))
    ap.add_argument("--rig", default=None)
    ap.add_argument("--sensor", default="oak_child", help="rig sensor whose camera frame DREAM's frame is")
    ap.add_argument("--transform", default=None, help="JSON 4x4 applied in DREAM's frame first")
    ap.add_argument("--use-head-gaze", action="store_true")
    a = ap.parse_args()
    rig = load_rig(a.rig) if a.rig else default_rig()
    T = rig.sensor(a.sensor).T_table_sensor
    if a.transform:
        m = np.asarray(json.loads(a.transform), dtype=float)
        if m.shape != (4, 4):
            raise SystemExit(f"--transform: expected a 4x4 matrix, got shape {m.shape}")
        T = T @ Pose.from_matrix(m)
    fps, head, gazes = read_dream(Path(a.data))
    gaze = gazes[1] if a.use_head_gaze else gazes[0]
    n = head.shape[0]
    t0 = time.perf_counter()
    origin = T.apply(head)
    direction = T.rotate(gaze)
    norm = np.linalg.norm(direction, axis=1)
    valid = np.all(np.isfinite(origin), axis=1) & np.isfinite(norm) & (norm > 0.5)
    objs = [TableObject(t.target_id, t.label, tuple(float(x) for x in t.position_mm), tuple(float(x) for x in t.size_mm),
                        (0.0, 0.0), float(np.linalg.norm(t.size_mm)), 0, t.kind) for t in rig.targets.values()]
    objs += table_areas(rig, 0)
    ts = TargetSet(tuple(o.object_id for o in objs), np.array([o.centroid_mm for o in objs]),
                   np.array([0.5 * max(o.extent_mm) for o in objs]), np.ones(len(objs)), np.ones(len(objs)))
    by_id = {o.object_id: o for o in objs}
    tracker = EpisodeTracker()
    decisions: Counter[str] = Counter()
    episodes = []
    frame_ns = int(1e9 / fps)
    for i in range(n):  # one posterior per frame, as the daemon does
        t_ns = i * frame_ns
        ray = None
        if valid[i]:
            d = direction[i] / norm[i]
            ray = GazeRay(t_ns, tuple(origin[i]), tuple(d), 0.8, "dream", head_yaw_deg=float(
                np.degrees(np.arctan2(d[1], d[0]))))
        est = posterior(ray, ts)
        if ray is not None:
            decisions[est.map_target] += 1
        episodes += tracker.update(est, t_ns, by_id, valid=bool(valid[i]))
    episodes += tracker.flush(n * frame_ns, by_id)
    dt = time.perf_counter() - t0
    n_valid = int(valid.sum())
    eye = [e for e in episodes if e.kind == "eye_contact"]
    non_else = sum(v for k, v in decisions.items() if k != ELSEWHERE)
    print(f"{a.data}: {n} frames at {fps} fps ({n / fps:.1f} s); replayed in {dt * 1e3:.0f} ms"
          f" ({n / max(dt, 1e-9):.0f} frames/s, {n / fps / max(dt, 1e-9):.0f}x real time)")
    print(f"mean head in the table frame: {np.round(np.nanmean(origin, axis=0)).tolist()} mm (via {a.sensor})")
    print(f"valid gaze: {n_valid}/{n} = {n_valid / n:.3f}")
    for k, v in decisions.most_common():
        print(f"  decided {k:13s} {v:5d} ({v / max(n_valid, 1):.3f} of valid frames)")
    kinds = Counter(e.kind for e in episodes)
    print(f"episodes: {dict(kinds)}; eye contact {len(eye)} episodes, {sum(e.duration_s for e in eye):.1f} s"
          f" ({Counter(e.target for e in eye)})")
    print(json.dumps({"valid_gaze_share": round(n_valid / n, 4),
                      "decided_share_non_elsewhere": round(non_else / max(n_valid, 1), 4),
                      "eye_contact_episodes": len(eye),
                      "eye_contact_s": round(sum(e.duration_s for e in eye), 2)}))


if __name__ == "__main__":
    main()
