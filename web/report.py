"""The session report: one self-contained HTML page with SVG plots embedded (matplotlib, Agg).

Sections: the attention indices, gaze-target timeline, dwell per object, eye contact (count,
total time), joint attention (success and latency per cue), the therapist's corrections and
notes, data quality (share of frames tracked per camera) and the calibration the session ran
with. Target colours are the colour-blind-safe palette of :mod:`gazetable.web.palette`. No
external files or scripts, so it can be mailed or archived as it is.
"""

from __future__ import annotations

import html
import io
import logging
import time

import matplotlib

matplotlib.use("Agg")  # headless; must precede pyplot
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from gazetable.web.indices import Indices, fmt, session_indices  # noqa: E402
from gazetable.web.palette import FIXED, OKABE_ITO, target_colours  # noqa: E402
from gazetable.web.sessiondata import MAX_FRAME_GAP_S, SessionData  # noqa: E402

logger = logging.getLogger(__name__)

_CSS = """body{font-family:sans-serif;max-width:60em;margin:2em auto;color:#222}
table{border-collapse:collapse}td,th{border:1px solid #ccc;padding:.2em .6em;text-align:right}
th{background:#eee}td:first-child,th:first-child{text-align:left}.note{color:#666}"""


def _svg(fig: plt.Figure) -> str:
    buf = io.StringIO()
    fig.savefig(buf, format="svg", bbox_inches="tight")
    plt.close(fig)
    text = buf.getvalue()
    return text[text.find("<svg"):]  # drop the XML prolog so it embeds inline


def _timeline(data: SessionData) -> str:
    if not data.valid().any():
        return '<p class="note">No attention decisions on a usable gaze stored.</p>'
    t = (data.att_t_ns - data.t0_ns()) / 1e9
    targets = sorted(set(data.att_target[data.valid()].astype(str)))
    colours = colours_of(data)
    fig, ax = plt.subplots(figsize=(9, 0.45 * len(targets) + 1.2))
    dt = np.append(np.diff(t), 0.0)
    dt[dt > MAX_FRAME_GAP_S] = 0.0
    for row, target in enumerate(targets):
        sel = (data.att_target.astype(str) == target) & data.valid()  # no gaze: a gap, not a look
        # Merge consecutive frames into bars: a run starts where the mask rises.
        edges = np.diff(np.concatenate([[0], sel.astype(np.int8), [0]]))
        starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1
        spans = [(t[s], t[e] - t[s] + dt[e]) for s, e in zip(starts, ends)]
        ax.broken_barh(spans, (row - 0.4, 0.8), color=colours.get(target, FIXED["elsewhere"]))
    for m in data.markers:
        ax.axvline((int(m["t_ns"]) - data.t0_ns()) / 1e9, color="k", lw=0.6, ls=":")
    ax.set_yticks(range(len(targets)), [data.label(x) for x in targets])
    ax.set_xlabel("time since start (s); dotted: trial markers")
    ax.set_title("Gaze target over time")
    return _svg(fig)


def _dwell(data: SessionData) -> str:
    dwell = data.dwell_s()
    if not dwell:
        return '<p class="note">No dwell data.</p>'
    items = sorted(dwell.items(), key=lambda kv: -kv[1])
    colours = colours_of(data)
    fig, ax = plt.subplots(figsize=(7, 0.4 * len(items) + 1.2))
    ax.barh([data.label(k) for k, _ in items][::-1], [v for _, v in items][::-1],
            color=[colours.get(k, FIXED["elsewhere"]) for k, _ in items][::-1])
    ax.set_xlabel("dwell (s)")
    ax.set_title("Dwell per target")
    rows = "".join(f"<tr><td>{html.escape(data.label(k))}</td><td>{v:.1f}</td></tr>" for k, v in items)
    return _svg(fig) + f"<table><tr><th>target</th><th>dwell (s)</th></tr>{rows}</table>"


def _eye_contact(data: SessionData) -> str:
    eps = data.episodes_of("eye_contact")
    total = sum(float(e.get("duration_s", 0.0)) for e in eps)
    by_target: dict[str, list[float]] = {}
    for e in eps:
        by_target.setdefault(str(e.get("target", "")), []).append(float(e.get("duration_s", 0.0)))
    rows = "".join(f"<tr><td>{html.escape(data.label(k))}</td><td>{len(v)}</td><td>{sum(v):.1f}</td></tr>"
                   for k, v in sorted(by_target.items()))
    return (f"<p>Eye contact: <b>{len(eps)}</b> episodes, <b>{total:.1f} s</b> in total.</p>"
            f"<table><tr><th>with</th><th>count</th><th>total (s)</th></tr>{rows}</table>")


def _joint_attention(data: SessionData) -> str:
    eps = data.episodes_of("joint_attention")
    if not eps and not data.cues:
        return '<p class="note">No cues in this session.</p>'
    by_cue = {str(e.get("cue_id") or ""): e for e in eps}
    rows, lat, ok = [], [], []
    for c in data.cues or [{"cue_id": k, "target_id": e.get("target"), "who": ""} for k, e in by_cue.items()]:
        e = by_cue.get(str(c.get("cue_id") or ""))
        success = bool(e and e.get("success"))
        latency = e.get("latency_s") if e else None
        ok.append(success)
        lat.append(float(latency) if latency is not None and success else np.nan)
        rows.append(f"<tr><td>{html.escape(str(c.get('cue_id', '')))}</td><td>{html.escape(str(c.get('who', '')))}"
                    f"</td><td>{html.escape(data.label(str(c.get('target_id', ''))))}</td>"
                    f"<td>{'yes' if success else 'no'}</td>"
                    f"<td>{'' if latency is None else f'{float(latency):.2f}'}</td></tr>")
    n_ok = int(np.sum(ok))
    out = f"<p>Joint attention: <b>{n_ok}/{len(ok)}</b> cues followed"
    finite = np.asarray(lat)[np.isfinite(lat)]
    if finite.size:
        out += f", median latency <b>{np.median(finite):.2f} s</b>"
        fig, ax = plt.subplots(figsize=(7, 2.4))
        ax.bar(range(len(lat)), np.nan_to_num(lat), color=OKABE_ITO["bluish_green"])
        missed = [i for i, s in enumerate(ok) if not s]
        ax.scatter(missed, np.zeros(len(missed)), marker="x", s=80, color=OKABE_ITO["vermillion"], zorder=3,
                   clip_on=False)
        ax.set_xlabel("cue (in order; x: not followed)")
        ax.set_ylabel("latency (s)")
        ax.set_title("Joint attention latency per cue")
        out += ".</p>" + _svg(fig)
    else:
        out += ".</p>"
    return out + ("<table><tr><th>cue</th><th>by</th><th>target</th><th>followed</th><th>latency (s)</th></tr>"
                  + "".join(rows) + "</table>")


def _quality(data: SessionData) -> str:
    share = data.tracked_share()
    if not share:
        return '<p class="note">No gaze samples stored.</p>'
    items = sorted(share.items())
    fig, ax = plt.subplots(figsize=(7, 2.6))
    ax.bar([k for k, _ in items], [100 * v for _, v in items],
           color=[FIXED["elsewhere"] if k == "none" else OKABE_ITO["blue"] for k, _ in items])
    ax.set_ylabel("% of frames")
    ax.set_title("Which camera tracked the face")
    rows = "".join(f"<tr><td>{html.escape(k)}</td><td>{100 * v:.1f}</td></tr>" for k, v in items)
    tracked = 100 * (1.0 - share.get("none", 0.0))
    return (f"<p>Face tracked in <b>{tracked:.1f}%</b> of {data.gaze_t_ns.size} frames.</p>" + _svg(fig)
            + f"<table><tr><th>camera</th><th>% of frames</th></tr>{rows}</table>")


def colours_of(data: SessionData) -> dict[str, str]:
    """The palette colour of every target of the session (the dashboard assigns them alike)."""
    return target_colours([*data.labels, *set(data.att_target.astype(str))])


def _indices(ix: Indices, data: SessionData) -> str:
    if not ix.has_data:
        return '<p class="note">No attention decisions stored: no indices.</p>'
    share = "".join(f"<tr><td>{html.escape(g)}</td><td>{fmt(ix.share.get(g), percent=True)}</td></tr>"
                    for g in ix.share)
    looks = ", ".join(f"{html.escape(data.label(t))} {n}" for t, n in sorted(ix.looks.items(), key=lambda kv: -kv[1]))
    return (f"<table><tr><th>looking at</th><th>share of time</th></tr>{share}</table>"
            f"<p>Eye contact: <b>{ix.eye_contact_bouts}</b> bouts, {fmt(ix.eye_contact_per_min)} per minute, "
            f"mean {fmt(ix.eye_contact_mean_s)} s. Joint attention: <b>{ix.ja_followed}/{ix.ja_cues}</b> cues "
            f"followed ({fmt(ix.ja_success_rate, percent=True)}), mean latency {fmt(ix.ja_latency_s)} s. "
            f"Looks per object: {looks or '-'}. Corrections by the therapist: <b>{ix.corrections}</b>.</p>")


def corrections_rows(data: SessionData) -> list[tuple[str, str, str, str, str]]:
    """(time into the session, by whom, what the system said, the correction, made when) per correction."""
    t0 = data.t0_ns()
    out = []
    for c in data.corrections:
        said = "wrong" if c["kind"] == "wrong" else f"was {data.label(str(c['target']))}"
        out.append((f"{(int(c['t_ns']) - t0) / 1e9:.1f} s", str(c["user"]), data.label(str(c["system_target"])),
                    said + (" (live)" if c.get("live") else ""), str(c["created"])))
    return out


def _corrections(data: SessionData) -> str:
    rows = corrections_rows(data)
    if not rows:
        return '<p class="note">No corrections.</p>'
    body = "".join("<tr>" + "".join(f"<td>{html.escape(v)}</td>" for v in r) + "</tr>" for r in rows)
    return ("<table><tr><th>at</th><th>by</th><th>system said</th><th>correction</th><th>made</th></tr>"
            + body + "</table>")


def calibration_lines(data: SessionData) -> list[str]:
    """The calibration the session ran with, as lines of text."""
    cal = data.calibration
    if not cal:
        return ["No calibration recorded with this session."]
    lines = [f"Rig {cal.get('rig_name') or '-'} of {cal.get('rig_date') or '-'}."]
    for sid, s in sorted((cal.get("sensors") or {}).items()):
        rms = s.get("rms_px")
        lines.append(f"{sid} ({s.get('role', '')}): reprojection {'-' if not rms else f'{float(rms):.2f} px'}, "
                     f"calibrated {s.get('date') or '-'}")
    gm = cal.get("gaze_model")
    lines.append(f"Child's gaze model fitted {gm.get('date', '-')}." if isinstance(gm, dict)
                 else "No gaze model fitted for this child (population model).")
    return lines


def _calibration(data: SessionData) -> str:
    return "".join(f"<p>{html.escape(line)}</p>" for line in calibration_lines(data))


def _notes(data: SessionData) -> str:
    if not data.notes:
        return '<p class="note">No notes.</p>'
    return "".join(f"<p><b>{html.escape(str(n['user']))}</b> ({html.escape(str(n['created']))}): "
                   f"{html.escape(str(n['text']))}</p>" for n in data.notes)


def state_note(data: SessionData) -> str:
    """A sentence on how the session ended, and whether it has data."""
    s = data.session
    state = str(s.get("state") or "")
    reason = str((s.get("extra") or {}).get("stop_reason") or s.get("stop_reason") or "")
    words = {"running": "Still running.", "finished": "Finished.",
             "interrupted": "Interrupted: the service stopped unexpectedly; the data up to then is kept."}
    out = words.get(state, state)
    if reason and state != "interrupted":
        out += f" ({reason})"
    if data.att_t_ns.size == 0 and data.gaze_t_ns.size == 0:
        out += " No data was stored in this session."
    return out


def render_report(data: SessionData) -> str:
    """The whole report as one HTML string."""
    t0 = time.perf_counter()
    s = data.session
    ix = session_indices(data)
    head = (f"<h1>Session {data.session_id}</h1><p>Child <b>{html.escape(str(s.get('child_code') or '-'))}</b>, "
            f"started {html.escape(str(s.get('started') or '-'))}, state {html.escape(str(s.get('state') or '-'))}, "
            f"{data.duration_s():.1f} s of data, {len(data.markers)} markers.</p>"
            f"<p>{html.escape(state_note(data))}</p>")
    body = "".join([head, "<h2>Attention indices</h2>", _indices(ix, data), "<h2>Gaze target timeline</h2>",
                    _timeline(data), "<h2>Dwell per object</h2>", _dwell(data), "<h2>Eye contact</h2>",
                    _eye_contact(data), "<h2>Joint attention</h2>", _joint_attention(data),
                    "<h2>Corrections</h2>", _corrections(data), "<h2>Notes</h2>", _notes(data),
                    "<h2>Data quality</h2>", _quality(data), "<h2>Calibration</h2>", _calibration(data)])
    logger.debug("report for session %s rendered in %.2f s", data.session_id, time.perf_counter() - t0)
    return (f'<!doctype html><html><head><meta charset="utf-8"><title>gazetable session {data.session_id}</title>'
            f"<style>{_CSS}</style></head><body>{body}</body></html>")
