"""Scores of what the service published against a rendered session's truth (bench/target_truth.py).

- frames: every scene frame's published target (the store's attention row for the FrameSet of
  that frame; a frame without one is ``no_output``, one whose gaze had no face at all is
  ``no_gaze``: both always errors, never skipped). Tracked object ids are named by the truth
  object they sat on (``other_object`` when none: an object the scenario does not script).
  Accuracy over all frames, balanced accuracy = mean recall over the truth classes present (the
  absent ones left out), the confusion matrix.
- eye contact as episodes: a published ``eye_contact`` episode matches a true bout of the same
  face when each covers >= 50 % of the other; precision over published bouts (those lying >= 50 %
  on a 5-deg near-miss are set aside and reported: the gaze error is larger than that), recall
  over true bouts; near-misses at 10 and 15 deg that drew a published bout are counted.
- joint attention per cue: published success against true success, and latency error.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Iterable

import numpy as np

from bench.perception_twin import camera_yaw_bin
from bench.target_truth import FACES, CueTruth, Interval, SessionTruth, camera_yaw_deg, eye_contact_bouts, near_misses

NO_OUTPUT, NO_GAZE, OTHER = "no_output", "no_gaze", "other_object"
TRACK_MATCH_MM = 60.0  # a track names the truth object whose centre is this close (plus its half size)
CHANGE_FRAMES = 4  # an error this near a change of the true target is a transition's (~130 ms at 30 fps)


def frame_index(truth: SessionTruth, start_ns: int) -> dict[int, int]:
    """Host-clock stamp of every sensor's frame -> scene frame index (the replay's shift)."""
    out: dict[int, int] = {}
    for st in truth.stamps_ns.values():
        for k, t in enumerate(st):
            out[int(start_ns + t - truth.t0_ns)] = k
    return out


def solve_start_ns(truth: SessionTruth, stamps_ns: Iterable[int]) -> int:
    """The replay's start from published stamps alone (a replay in another process)."""
    got = sorted(set(int(t) for t in stamps_ns))
    if not got:
        raise ValueError(f"{truth.path}: nothing published to align with the truth")
    offsets = sorted({int(t - truth.t0_ns) for st in truth.stamps_ns.values() for t in st[:90]})
    best, best_hits = 0, -1
    sample = set(got[:300])
    for first in got[:5]:
        for o in offsets:
            cand = first - o
            hits = sum((cand + int(t - truth.t0_ns)) in sample for st in truth.stamps_ns.values() for t in st[:400])
            if hits > best_hits:
                best, best_hits = cand, hits
    return best


def track_names(truth: SessionTruth, objects_msgs: list[tuple[int, list[dict[str, Any]]]],
                index: dict[int, int]) -> dict[str, str]:
    """Tracked object id -> the truth object it sat on most often (over the published ``objects``)."""
    votes: dict[str, Counter[str]] = {}
    ks = np.array(sorted(index))
    for t_ns, objs in objects_msgs:
        if not len(ks):
            break
        k = index[int(ks[min(np.searchsorted(ks, t_ns), len(ks) - 1)])]
        centres = truth.objects[k]
        for o in objs:
            if o.get("kind") != "object":
                continue
            c = np.asarray(o["centroid_mm"], dtype=np.float64)
            ext = 0.5 * float(max(o["extent_mm"][:2]))
            near = [(float(np.linalg.norm(c[:2] - v[:2])), oid) for oid, v in centres.items()]
            d, oid = min(near) if near else (np.inf, OTHER)
            votes.setdefault(o["object_id"], Counter())[oid if d <= TRACK_MATCH_MM + ext else OTHER] += 1
    return {tid: v.most_common(1)[0][0] for tid, v in votes.items()}


@dataclass(slots=True)
class FrameScore:
    n: int = 0
    correct: int = 0
    confusion: Counter = field(default_factory=Counter)   # (truth, predicted) -> frames
    no_output: int = 0
    no_gaze: int = 0
    errors_near_change: int = 0  # wrong frames within CHANGE_FRAMES of a change of the true target
    errors_in_saccade: int = 0   # of them, frames inside a saccade (the truth: elsewhere)
    by_yaw: dict[str, list[int]] = field(default_factory=dict)  # camera-relative yaw bin -> [n, correct]

    def add(self, other: "FrameScore") -> None:
        self.n += other.n
        self.correct += other.correct
        self.confusion.update(other.confusion)
        self.no_output += other.no_output
        self.no_gaze += other.no_gaze
        self.errors_near_change += other.errors_near_change
        self.errors_in_saccade += other.errors_in_saccade
        for b, (n, c) in other.by_yaw.items():
            cur = self.by_yaw.setdefault(b, [0, 0])
            cur[0] += n
            cur[1] += c

    @property
    def accuracy(self) -> float:
        return self.correct / self.n if self.n else float("nan")

    def recalls(self) -> dict[str, float]:
        per: Counter[str] = Counter()
        hit: Counter[str] = Counter()
        for (t, p), c in self.confusion.items():
            per[t] += c
            hit[t] += c if t == p else 0
        return {t: hit[t] / per[t] for t in per if per[t]}

    @property
    def balanced(self) -> float:
        r = self.recalls()
        return float(np.mean(list(r.values()))) if r else float("nan")


def score_frames(truth: SessionTruth, rows: list[Any], index: dict[int, int], names: dict[str, str], *,
                 camera_poses: dict[str, Any], until_s: float | None = None) -> FrameScore:
    """Every scene frame (up to ``until_s``) against the attention row of its FrameSet."""
    by_frame: dict[int, Any] = {}
    for r in rows:
        k = index.get(int(r.t_ns))
        if k is not None:
            by_frame[k] = r
    sc = FrameScore()
    change = np.flatnonzero([a != b for a, b in zip(truth.looked_at, truth.looked_at[1:])]) + 0.5
    for k, t in enumerate(truth.t_s):
        if until_s is not None and t >= until_s:
            break
        true = truth.looked_at[k]
        r = by_frame.get(k)
        if r is None:
            pred = NO_OUTPUT
        elif r.gaze_confidence <= 0 and truth.present[k]:
            pred = NO_GAZE
        else:
            pred = r.map_target if r.map_target in FACES or r.map_target == "elsewhere" else names.get(r.map_target, OTHER)
        ok = pred == true
        sc.n += 1
        sc.correct += ok
        sc.errors_near_change += not ok and len(change) > 0 and float(np.min(np.abs(change - k))) <= CHANGE_FRAMES
        sc.errors_in_saccade += not ok and truth.present[k] and not np.all(np.isfinite(truth.fixation_mm[k]))
        sc.no_output += pred == NO_OUTPUT
        sc.no_gaze += pred == NO_GAZE
        sc.confusion[(true, pred)] += 1
        cam = camera_poses.get(r.sensor_id) if r is not None else None
        if cam is not None and truth.present[k] and np.all(np.isfinite(truth.head_R[k])):
            b = sc.by_yaw.setdefault(camera_yaw_bin(camera_yaw_deg(truth, k, cam)), [0, 0])
            b[0] += 1
            b[1] += ok
    return sc


def gaze_errors(truth: SessionTruth, rays: list[Any], index: dict[int, int], *,
                camera_poses: dict[str, Any]) -> dict[str, list[tuple[float, float]]]:
    """Published rays on a fixation (not in a saccade) against the true gaze: (|yaw|, |pitch|)
    differences in degrees, by camera-relative yaw bin of the ray's camera."""
    from gazetable.core.geometry import yaw_pitch_deg

    out: dict[str, list[tuple[float, float]]] = {}
    for r in rays:
        k = index.get(int(r.t_ns))
        cam = camera_poses.get(r.sensor_id)
        if k is None or cam is None or r.source != "face" or not np.all(np.isfinite(truth.fixation_mm[k])):
            continue
        got = np.array(yaw_pitch_deg(np.asarray(r.direction, dtype=np.float64)), dtype=np.float64)
        true = np.array(yaw_pitch_deg(truth.gaze_dir[k]), dtype=np.float64)
        d = np.abs(got - true)
        out.setdefault(camera_yaw_bin(camera_yaw_deg(truth, k, cam)), []).append((float(d[0]), float(d[1])))
    return out


def _overlap(a: Interval, b: Interval) -> float:
    return max(0.0, min(a.end_s, b.end_s) - max(a.start_s, b.start_s))


@dataclass(slots=True)
class EyeContactScore:
    true_bouts: int = 0
    published: int = 0
    matched_true: int = 0
    matched_published: int = 0
    set_aside_5deg: int = 0       # published bouts lying on a 5-deg near-miss
    near_miss_hits: Counter = field(default_factory=Counter)  # band -> near-misses that drew a bout
    near_misses: Counter = field(default_factory=Counter)     # band -> near-misses

    def add(self, o: "EyeContactScore") -> None:
        for f in ("true_bouts", "published", "matched_true", "matched_published", "set_aside_5deg"):
            setattr(self, f, getattr(self, f) + getattr(o, f))
        self.near_miss_hits.update(o.near_miss_hits)
        self.near_misses.update(o.near_misses)

    @property
    def precision(self) -> float:
        n = self.published - self.set_aside_5deg
        return self.matched_published / n if n else float("nan")

    @property
    def recall(self) -> float:
        return self.matched_true / self.true_bouts if self.true_bouts else float("nan")


def score_eye_contact(truth: SessionTruth, published: list[Interval], *, end_s: float) -> EyeContactScore:
    """Published eye-contact bouts (scene times) against the truth; bouts cut by the clip's end
    (within 0.5 s of it: an open episode is published only when it ends) are left out."""
    true = [b for b in eye_contact_bouts(truth) if b.end_s < end_s - 0.5]
    pub = [b for b in published if b.end_s < end_s - 0.5]
    misses = [m for m in near_misses(truth) if m.end_s < end_s - 0.5]
    sc = EyeContactScore(true_bouts=len(true), published=len(pub))
    used_t: set[int] = set()
    for p in pub:
        m = next((i for i, t in enumerate(true) if i not in used_t and t.target == p.target
                  and _overlap(p, t) >= 0.5 * t.duration_s and _overlap(p, t) >= 0.5 * p.duration_s), None)
        if m is not None:
            used_t.add(m)
            sc.matched_published += 1
        elif any(n.band == 5 and _overlap(p, n) >= 0.5 * p.duration_s for n in misses):
            sc.set_aside_5deg += 1
    sc.matched_true = len(used_t)
    for n in misses:
        sc.near_misses[n.band] += 1
        sc.near_miss_hits[n.band] += any(_overlap(p, n) >= 0.5 * n.duration_s for p in pub)
    return sc


@dataclass(slots=True)
class JointAttentionScore:
    cues: int = 0
    agree: int = 0
    missing: int = 0  # cues with no published joint_attention episode
    latency_err_ms: list[float] = field(default_factory=list)
    rows: list[tuple[str, bool, bool | None, float | None, float | None]] = field(default_factory=list)

    def add(self, o: "JointAttentionScore") -> None:
        self.cues += o.cues
        self.agree += o.agree
        self.missing += o.missing
        self.latency_err_ms += o.latency_err_ms
        self.rows += o.rows

    @property
    def agreement(self) -> float:
        return self.agree / self.cues if self.cues else float("nan")

    @property
    def p95_ms(self) -> float:
        return float(np.percentile(np.abs(self.latency_err_ms), 95)) if self.latency_err_ms else float("nan")


def score_joint_attention(cues: list[CueTruth], episodes: list[dict[str, Any]]) -> JointAttentionScore:
    """Published joint-attention episodes (by cue id) against each cue's truth (the episode names
    the table's target id; the cue id ties it to the scripted cue)."""
    by_cue = {e.get("cue_id"): e for e in episodes if e.get("kind") == "joint_attention"}
    sc = JointAttentionScore()
    for c in cues:
        e = by_cue.get(c.cue_id)
        sc.cues += 1
        got = None if e is None else bool(e.get("success"))
        lat = None if e is None or e.get("latency_s") is None else float(e["latency_s"])
        sc.missing += e is None
        sc.agree += got == c.success
        if got and c.success and lat is not None and c.latency_s is not None:
            sc.latency_err_ms.append(1e3 * (lat - c.latency_s))
        sc.rows.append((c.cue_id, c.success, got, c.latency_s, lat))
    return sc
