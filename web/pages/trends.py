"""Trend plots across a child's sessions as small inline SVG (no script, prints as it is).

One point per session and series (``circle.pt`` with ``data-session``), joined where values
follow each other; a session without that index (no cues, no data) leaves a gap.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from gazetable.web.pages.layout import esc
from gazetable.web.palette import text_colour

W, H = 460, 210
LEFT, RIGHT, TOP, BOTTOM = 52, 12, 14, 44


@dataclass(frozen=True, slots=True)
class Series:
    name: str
    colour: str
    values: list[float | None]  # one per session, in session order


def _nice_max(v: float) -> float:
    if v <= 0 or not math.isfinite(v):
        return 1.0
    mag = 10 ** math.floor(math.log10(v))
    for step in (1, 2, 2.5, 5, 10):
        if v <= step * mag:
            return step * mag
    return 10 * mag


def trend_svg(title: str, sessions: list[tuple[int, str]], series: list[Series], *, unit: str = "",
              percent: bool = False, y_max: float | None = None) -> str:
    """A figure with a line chart: x = the sessions in order (labelled by ``sessions``' text)."""
    vals = [v for s in series for v in s.values if v is not None]
    top = y_max if y_max is not None else _nice_max(max(vals) * (100 if percent else 1) if vals else 1.0)
    n = len(sessions)
    pw, ph = W - LEFT - RIGHT, H - TOP - BOTTOM

    def x(i: int) -> float:
        return LEFT + (pw * (i + 0.5) / n if n else pw / 2)

    def y(v: float) -> float:
        return TOP + ph * (1 - min(max(v * (100 if percent else 1) / top, 0.0), 1.0))

    parts = [f'<svg class="trend" viewBox="0 0 {W} {H}" width="{W}" height="{H}" role="img" '
             f'aria-label="{esc(title)}">']
    for k in range(5):
        v = top * k / 4
        yy = TOP + ph * (1 - k / 4)
        parts.append(f'<line x1="{LEFT}" x2="{W - RIGHT}" y1="{yy:.1f}" y2="{yy:.1f}" stroke="#ddd"/>'
                     f'<text x="{LEFT - 6}" y="{yy + 4:.1f}" font-size="11" text-anchor="end">'
                     f'{v:g}{"%" if percent else ""}</text>')
    for i, (_, label) in enumerate(sessions):
        parts.append(f'<text x="{x(i):.1f}" y="{H - BOTTOM + 16}" font-size="11" text-anchor="middle">'
                     f'{esc(label)}</text>')
    parts.append(f'<text x="{LEFT + pw / 2}" y="{H - 6}" font-size="11" text-anchor="middle">session'
                 f'{(" (" + esc(unit) + ")") if unit else ""}</text>')
    for s in series:
        run: list[str] = []
        for i, v in enumerate(s.values):
            if v is None:
                if len(run) > 1:
                    parts.append(f'<polyline fill="none" stroke="{s.colour}" stroke-width="2" points="{" ".join(run)}"/>')
                run = []
                continue
            run.append(f"{x(i):.1f},{y(v):.1f}")
        if len(run) > 1:
            parts.append(f'<polyline fill="none" stroke="{s.colour}" stroke-width="2" points="{" ".join(run)}"/>')
        for i, v in enumerate(s.values):
            if v is not None:
                shown = f"{100 * v:.0f} %" if percent else f"{v:.2f}"
                parts.append(f'<circle class="pt" data-series="{esc(s.name)}" data-session="{sessions[i][0]}" '
                             f'data-value="{v:.4f}" cx="{x(i):.1f}" cy="{y(v):.1f}" r="4.5" fill="{s.colour}" '
                             f'stroke="#000" stroke-width=".6"><title>{esc(s.name)}, session {sessions[i][0]}: '
                             f'{shown}</title></circle>')
    parts.append("</svg>")
    legend = " ".join(f'<span class="pill" style="background:{s.colour};color:{text_colour(s.colour)}">{esc(s.name)}</span>'
                      for s in series) if len(series) > 1 else ""
    return f'<figure data-plot="{esc(title)}"><figcaption>{esc(title)}</figcaption>{"".join(parts)}<div>{legend}</div></figure>'
