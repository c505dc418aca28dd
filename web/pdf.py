"""The session summary as a printable PDF for the child's file (two A4 pages, matplotlib's PdfPages).

Page 1: who and when, the attention indices, the gaze-target timeline and the share of time
per target. Page 2: eye contact and joint attention, the therapist's corrections and notes,
and the calibration the session ran with. Colours are the report's (colour-blind safe).
"""

from __future__ import annotations

import io
import textwrap

import matplotlib

matplotlib.use("Agg")  # headless; must precede pyplot
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.backends.backend_pdf import PdfPages  # noqa: E402

from gazetable.web.indices import Indices, fmt, session_indices  # noqa: E402
from gazetable.web.palette import FIXED  # noqa: E402
from gazetable.web.report import calibration_lines, colours_of, corrections_rows, state_note  # noqa: E402
from gazetable.web.sessiondata import MAX_FRAME_GAP_S, SessionData  # noqa: E402

A4_IN = (8.27, 11.69)
MAX_TABLE_ROWS = 18  # corrections listed on page 2 (the rest are counted)


def _text_block(fig: plt.Figure, y: float, lines: list[str], *, size: float = 10.0, width: int = 95) -> float:
    """Lines from ``y`` (figure fraction) down; returns where the next block starts."""
    for line in lines:
        for part in textwrap.wrap(line, width) or [""]:
            fig.text(0.07, y, part, fontsize=size, va="top")
            y -= 0.0165 * size / 10.0
    return y - 0.01


def _index_lines(ix: Indices) -> list[str]:
    if not ix.has_data:
        return ["No attention decisions stored: no indices."]
    share = ", ".join(f"{g} {fmt(v, percent=True)}" for g, v in ix.share.items())
    return [f"Share of time: {share}.",
            f"Eye contact: {ix.eye_contact_bouts} bouts, {fmt(ix.eye_contact_per_min)} per minute, "
            f"mean {fmt(ix.eye_contact_mean_s)} s.",
            f"Joint attention: {ix.ja_followed}/{ix.ja_cues} cues followed ({fmt(ix.ja_success_rate, percent=True)}), "
            f"mean latency {fmt(ix.ja_latency_s)} s.",
            f"Corrections by the therapist: {ix.corrections}."]


def _timeline(ax: plt.Axes, data: SessionData) -> None:
    ax.set_title("Gaze target over time", fontsize=11, loc="left")
    if not data.valid().any():
        ax.text(0.5, 0.5, "no attention decisions on a usable gaze stored", ha="center", va="center", transform=ax.transAxes)
        ax.set_axis_off()
        return
    t = (data.att_t_ns - data.t0_ns()) / 1e9
    dt = np.append(np.diff(t), 0.0)
    dt[dt > MAX_FRAME_GAP_S] = 0.0
    colours = colours_of(data)
    targets = sorted(set(data.att_target[data.valid()].astype(str)))
    for row, target in enumerate(targets):
        sel = (data.att_target.astype(str) == target) & data.valid()  # no gaze: a gap, not a look
        edges = np.diff(np.concatenate([[0], sel.astype(np.int8), [0]]))
        starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1
        ax.broken_barh([(t[a], t[b] - t[a] + dt[b]) for a, b in zip(starts, ends)], (row - 0.4, 0.8),
                       color=colours.get(target, FIXED["elsewhere"]))
    ax.set_yticks(range(len(targets)), [data.label(x) for x in targets], fontsize=8)
    ax.set_xlabel("time since start (s)", fontsize=8)
    ax.tick_params(axis="x", labelsize=8)


def _dwell(ax: plt.Axes, data: SessionData) -> None:
    ax.set_title("Time per target", fontsize=11, loc="left")
    dwell = sorted(data.dwell_s().items(), key=lambda kv: -kv[1])
    if not dwell:
        ax.set_axis_off()
        return
    colours = colours_of(data)
    ax.barh([data.label(k) for k, _ in dwell][::-1], [v for _, v in dwell][::-1],
            color=[colours.get(k, FIXED["elsewhere"]) for k, _ in dwell][::-1])
    ax.set_xlabel("seconds", fontsize=8)
    ax.tick_params(labelsize=8)


def render_pdf(data: SessionData) -> bytes:
    """The two-page A4 summary as PDF bytes."""
    ix = session_indices(data)
    s = data.session
    buf = io.BytesIO()
    with PdfPages(buf, metadata={"Title": f"gazetable session {data.session_id}", "Creator": "gazetable"}) as pdf:
        fig = plt.figure(figsize=A4_IN)
        fig.text(0.07, 0.96, f"Session {data.session_id}: child {s.get('child_code') or '-'}", fontsize=16,
                 weight="bold", va="top")
        y = _text_block(fig, 0.925, [f"Started {s.get('started') or '-'}, ended {s.get('ended') or '-'}; "
                                     f"{data.duration_s():.1f} s of data, {len(data.markers)} trial markers.",
                                     state_note(data)])
        y = _text_block(fig, y - 0.005, ["Attention indices"], size=12)
        y = _text_block(fig, y, _index_lines(ix))
        _timeline(fig.add_axes((0.22, 0.38, 0.72, max(0.12, y - 0.44))), data)
        _dwell(fig.add_axes((0.22, 0.06, 0.72, 0.25)), data)
        pdf.savefig(fig)
        plt.close(fig)

        fig = plt.figure(figsize=A4_IN)
        y = _text_block(fig, 0.96, ["Eye contact and joint attention"], size=12)
        eye = data.episodes_of("eye_contact")
        ja = data.episodes_of("joint_attention")
        y = _text_block(fig, y, [f"{len(eye)} eye-contact bouts, {sum(float(e.get('duration_s') or 0) for e in eye):.1f} s "
                                 f"in total; {sum(1 for e in ja if e.get('success'))} of {len(ja)} cues followed."])
        rows = corrections_rows(data)
        y = _text_block(fig, y, [f"Corrections ({len(rows)})"], size=12)
        lines = [f"{at}  {who}: system said {said}; {what}  [{made}]" for at, who, said, what, made in
                 rows[:MAX_TABLE_ROWS]] or ["No corrections."]
        if len(rows) > MAX_TABLE_ROWS:
            lines.append(f"... and {len(rows) - MAX_TABLE_ROWS} more (see the session page).")
        y = _text_block(fig, y, lines, size=9)
        y = _text_block(fig, y, ["Notes"], size=12)
        y = _text_block(fig, y, [f"{n['user']} ({n['created']}): {n['text']}" for n in data.notes] or ["No notes."],
                        size=9)
        y = _text_block(fig, y, ["Calibration"], size=12)
        _text_block(fig, y, calibration_lines(data), size=9)
        pdf.savefig(fig)
        plt.close(fig)
    return buf.getvalue()
