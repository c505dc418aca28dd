"""The face landmarker through mediapipe's public API vs called directly (service/perception/mp_direct.py).

Both paths run the same pinned model on the same face crops (the astronaut photo from
scikit-image, moved a little each frame so VIDEO mode tracks), alone and beside a busy Python
thread that holds the GIL (as the analysis and mapping threads do in the daemon). Figures are
wall milliseconds per detect, p50 / p95; the ratio is API / direct. Landmarks are checked equal.

    python bench/mp_direct.py [--quick] [--frames N]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from pathlib import Path

os.environ["DEPTHAI_PROTOCOL"] = "usb"
os.environ["DEPTHAI_TELEMETRY"] = "0"

import cv2  # noqa: E402
import mediapipe as mp  # noqa: E402
import numpy as np  # noqa: E402
from mediapipe.tasks.python import BaseOptions, vision  # noqa: E402

from gazetable.core.models import require_model  # noqa: E402
from gazetable.service.perception import mp_direct  # noqa: E402


def _crops(n: int) -> list[np.ndarray]:
    import skimage.data

    face = cv2.resize(cv2.cvtColor(skimage.data.astronaut(), cv2.COLOR_RGB2BGR)[0:300, 100:370], None, fx=0.9, fy=0.9)
    out = []
    for k in range(n):
        img = np.full((440, 440, 3), 90, np.uint8)
        dx, dy = int(8 * np.sin(k / 9.0)), int(5 * np.cos(k / 7.0))
        y0, x0 = 220 - face.shape[0] // 2 + dy, 220 - face.shape[1] // 2 + dx
        img[y0:y0 + face.shape[0], x0:x0 + face.shape[1]] = face
        out.append(np.ascontiguousarray(cv2.cvtColor(img, cv2.COLOR_BGR2RGB)))
    return out


def _landmarker(model: Path) -> vision.FaceLandmarker:
    return vision.FaceLandmarker.create_from_options(vision.FaceLandmarkerOptions(
        base_options=BaseOptions(model_asset_path=str(model)), running_mode=vision.RunningMode.VIDEO,
        num_faces=1, output_facial_transformation_matrixes=True))


def _api(lm: vision.FaceLandmarker, rgb: np.ndarray, ts: int) -> np.ndarray | None:
    res = lm.detect_for_video(mp.Image(image_format=mp.ImageFormat.SRGB, data=rgb), ts)
    return np.array([[p.x, p.y, p.z] for p in res.face_landmarks[0]]) if res.face_landmarks else None


def _direct(lm: vision.FaceLandmarker, rgb: np.ndarray, ts: int) -> np.ndarray | None:
    return mp_direct.detect_for_video(lm, rgb, ts)[0]


def _busy(stop: threading.Event) -> None:
    x = 0
    while not stop.is_set():
        for i in range(2000):  # pure Python: holds the GIL between switch intervals
            x += i


def run(path: str, model: Path, crops: list[np.ndarray], *, contended: bool, rounds: int) -> tuple[dict, list]:
    fn = _api if path == "api" else _direct
    stop = threading.Event()
    th = threading.Thread(target=_busy, args=(stop,), daemon=True) if contended else None
    walls, cpu, out = [], 0.0, []
    with _landmarker(model) as lm:
        if th is not None:
            th.start()
        ts = 1
        try:
            for _ in range(rounds):
                for rgb in crops:
                    ts += 33
                    t0, c0 = time.perf_counter(), time.thread_time()
                    out.append(fn(lm, rgb, ts))
                    walls.append(time.perf_counter() - t0)
                    cpu += time.thread_time() - c0
        finally:
            stop.set()
            if th is not None:
                th.join()
    w = np.array(walls[10:]) * 1e3  # the first calls warm XNNPACK up
    return {"p50": float(np.median(w)), "p95": float(np.percentile(w, 95)), "mean": float(w.mean()),
            "caller_cpu_ms": 1e3 * cpu / len(walls)}, out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer frames (< 60 s)")
    ap.add_argument("--frames", type=int, default=None, help="detects per run (default 600; quick 150)")
    a = ap.parse_args(argv)
    n = a.frames or (150 if a.quick else 600)
    model = require_model()
    crops = _crops(60)
    rounds = max(1, n // len(crops))
    print(f"load average before: {os.getloadavg()[0]:.2f}; {rounds * len(crops)} detects per run")
    res: dict[str, dict] = {}
    outs = {}
    for contended in (False, True):
        for path in ("api", "direct", "api", "direct"):  # interleaved: drift hits both alike
            key = f"{path}_{'contended' if contended else 'alone'}"
            r, o = run(path, model, crops, contended=contended, rounds=max(1, rounds // 2))
            outs.setdefault(path, o)
            prev = res.get(key)
            res[key] = r if prev is None else {k: 0.5 * (prev[k] + r[k]) for k in r}
    same = all((x is None and y is None) or (x is not None and y is not None and np.array_equal(x, y))
               for x, y in zip(outs["api"], outs["direct"]))
    for k, r in res.items():
        print(f"{k:18s} p50 {r['p50']:6.2f}  p95 {r['p95']:6.2f}  mean {r['mean']:6.2f} ms wall; "
              f"caller thread CPU {r['caller_cpu_ms']:.2f} ms")
    ratio_c = res["api_contended"]["p95"] / res["direct_contended"]["p95"]
    ratio_a = res["api_alone"]["p95"] / res["direct_alone"]["p95"]
    print(f"p95 API / direct: alone {ratio_a:.2f}x, beside a busy Python thread {ratio_c:.2f}x; "
          f"landmarks identical: {same}; load average after: {os.getloadavg()[0]:.2f}")
    print(json.dumps({"api_p95_ms_contended": round(res["api_contended"]["p95"], 2),
                      "direct_p95_ms_contended": round(res["direct_contended"]["p95"], 2),
                      "api_p95_ms_alone": round(res["api_alone"]["p95"], 2),
                      "direct_p95_ms_alone": round(res["direct_alone"]["p95"], 2),
                      "ratio_p95_contended": round(ratio_c, 3), "ratio_p95_alone": round(ratio_a, 3),
                      "identical": same}))
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
