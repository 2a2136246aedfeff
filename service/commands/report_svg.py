"""Plots for the shift report as inline SVG: a time-series chart (lines, a min–max band, step lines for
setpoints and limits) and a timeline (bars per row, marks for events). Hand-written, no dependency: the
report is one HTML file that any browser opens offline, and a plotting library would be a dependency of
the service's install for four kinds of shape (matplotlib: 40 MB and a font cache at first use)."""

from __future__ import annotations

import html
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

WIDTH, HEIGHT = 900, 220
LEFT, RIGHT, TOP, BOTTOM = 64, 16, 14, 30
PALETTE = ("#1f4e79", "#c0504d", "#4f8a3c", "#7f5fa8", "#d08b1c", "#2b8a9e", "#8a5a44")


@dataclass
class Series:
    """One line: points (t, value or None for a gap); `step` draws it as a staircase (setpoints, limits)."""

    name: str
    points: list[tuple[float, float | None]]
    color: str
    width: float = 1.5
    step: bool = False
    dash: str | None = None


@dataclass
class Band:
    """A filled band between two curves (a bucket's min and max)."""

    name: str
    points: list[tuple[float, float | None, float | None]]
    color: str


@dataclass
class Chart:
    title: str
    unit: str = ""
    series: list[Series] = field(default_factory=list)
    bands: list[Band] = field(default_factory=list)
    y_range: tuple[float, float] | None = None


def ticks(low: float, high: float, count: int = 5) -> list[float]:
    """Round tick values covering [low, high]."""
    if not high > low:
        return [low]
    raw = (high - low) / count
    step = 10 ** math.floor(math.log10(raw))
    for mult in (1, 2, 2.5, 5, 10):
        if raw <= mult * step:
            step *= mult
            break
    first = math.ceil(low / step) * step
    return [first + i * step for i in range(int((high - first) / step + 1e-9) + 1)]


def _fmt(v: float) -> str:
    return f"{v:.4g}"


# Tick steps of a time axis, s: whole seconds, minutes, hours, days.
TIME_STEPS = (1, 2, 5, 10, 15, 30, 60, 120, 300, 600, 900, 1800, 3600, 7200, 10800, 21600, 43200, 86400)


def time_ticks(t0: float, t1: float, count: int = 8) -> list[float]:
    """Ticks at whole seconds, minutes or hours covering [t0, t1], about `count` of them."""
    span = max(t1 - t0, 1.0)
    step = next((s for s in TIME_STEPS if span / s <= count), 86400 * math.ceil(span / 86400 / count))
    first = math.ceil(t0 / step) * step
    return [first + i * step for i in range(int((t1 - first) / step + 1e-9) + 1)]


def _time_label(t: float) -> str:
    """Plant time as h:mm, or h:mm:ss where the seconds matter."""
    hours, rest = divmod(round(t), 3600)
    minutes, seconds = divmod(rest, 60)
    return f"{hours}:{minutes:02d}" + (f":{seconds:02d}" if seconds else "")


class _Frame:
    """Maps data to the plot area."""

    def __init__(self, t0: float, t1: float, y0: float, y1: float) -> None:
        self.t0, self.t1 = t0, t1 if t1 > t0 else t0 + 1.0
        pad = 0.05 * (y1 - y0) if y1 > y0 else max(abs(y0) * 0.05, 1e-3)
        self.y0, self.y1 = y0 - pad, y1 + pad

    def x(self, t: float) -> float:
        return LEFT + (t - self.t0) / (self.t1 - self.t0) * (WIDTH - LEFT - RIGHT)

    def y(self, v: float) -> float:
        return TOP + (self.y1 - v) / (self.y1 - self.y0) * (HEIGHT - TOP - BOTTOM)


def _axes(frame: _Frame, unit: str) -> list[str]:
    out = [f'<rect x="{LEFT}" y="{TOP}" width="{WIDTH - LEFT - RIGHT}" height="{HEIGHT - TOP - BOTTOM}" '
           'fill="#f4f4f4" stroke="#999"/>']
    for v in ticks(frame.y0, frame.y1):
        y = frame.y(v)
        out.append(f'<line x1="{LEFT}" x2="{WIDTH - RIGHT}" y1="{y:.1f}" y2="{y:.1f}" stroke="#ddd"/>')
        out.append(f'<text x="{LEFT - 6}" y="{y + 4:.1f}" text-anchor="end" class="tick">{_fmt(v)}</text>')
    for t in time_ticks(frame.t0, frame.t1):
        x = frame.x(t)
        out.append(f'<line x1="{x:.1f}" x2="{x:.1f}" y1="{HEIGHT - BOTTOM}" y2="{HEIGHT - BOTTOM + 4}" stroke="#666"/>')
        out.append(f'<text x="{x:.1f}" y="{HEIGHT - BOTTOM + 16}" text-anchor="middle" class="tick">'
                   f'{_time_label(t)}</text>')
    if unit:
        out.append(f'<text x="12" y="{TOP + 10}" class="tick">{html.escape(unit)}</text>')
    out.append(f'<text x="{WIDTH - RIGHT}" y="{HEIGHT - 2}" text-anchor="end" class="tick">plant time h:mm</text>')
    return out


def _path(frame: _Frame, points: Sequence[tuple[float, float | None]], step: bool) -> str:
    """An SVG path, broken at gaps (None)."""
    parts, pen, last_y = [], "M", None
    for t, v in points:
        if v is None or not math.isfinite(v):
            pen, last_y = "M", None
            continue
        x, y = frame.x(t), frame.y(v)
        if step and last_y is not None:
            parts.append(f"L{x:.1f},{last_y:.1f}")
        parts.append(f"{pen}{x:.1f},{y:.1f}")
        pen, last_y = "L", y
    return " ".join(parts)


def chart_svg(chart: Chart, t0: float, t1: float) -> str:
    """The chart over plant time [t0, t1], its legend below it (outside the plot, never over the data)."""
    values = [v for s in chart.series for _, v in s.points if v is not None and math.isfinite(v)]
    values += [v for b in chart.bands for _, lo, hi in b.points for v in (lo, hi) if v is not None]
    if chart.y_range is not None:
        low, high = chart.y_range
    else:
        low, high = (min(values), max(values)) if values else (0.0, 1.0)
    frame = _Frame(t0, t1, low, high)
    out = _axes(frame, chart.unit)
    # The data is drawn inside the plot area only (a value beyond a fixed range is cut at its edge).
    clip = f"clip{abs(hash((chart.title, t0, t1))) % 10**8}"
    out.append(f'<clipPath id="{clip}"><rect x="{LEFT}" y="{TOP}" width="{WIDTH - LEFT - RIGHT}" '
               f'height="{HEIGHT - TOP - BOTTOM}"/></clipPath><g clip-path="url(#{clip})">')
    for band in chart.bands:
        pts = [(t, lo, hi) for t, lo, hi in band.points if lo is not None and hi is not None]
        if len(pts) > 1:
            upper = " ".join(f"{frame.x(t):.1f},{frame.y(hi):.1f}" for t, _, hi in pts)
            lower = " ".join(f"{frame.x(t):.1f},{frame.y(lo):.1f}" for t, lo, _ in reversed(pts))
            out.append(f'<polygon class="band" points="{upper} {lower}" fill="{band.color}" fill-opacity="0.18" '
                       'stroke="none"/>')
    for s in chart.series:
        d = _path(frame, s.points, s.step)
        if d:
            dash = f' stroke-dasharray="{s.dash}"' if s.dash else ""
            out.append(f'<path class="series" data-name="{html.escape(s.name)}" d="{d}" fill="none" '
                       f'stroke="{s.color}" stroke-width="{s.width}"{dash}/>')
    out.append("</g>")
    legend = "".join(f'<span class="key"><i style="background:{s.color}"></i>{html.escape(s.name)}</span>'
                     for s in chart.series)
    legend += "".join(f'<span class="key"><i style="background:{b.color};opacity:.3"></i>{html.escape(b.name)}'
                      "</span>" for b in chart.bands)
    return (f'<figure class="chart"><figcaption>{html.escape(chart.title)}</figcaption>'
            f'<svg viewBox="0 0 {WIDTH} {HEIGHT}" width="{WIDTH}" height="{HEIGHT}" role="img" '
            f'aria-label="{html.escape(chart.title)}">{"".join(out)}</svg><div class="legend">{legend}</div></figure>')


@dataclass
class Lane:
    """One row of the timeline: intervals [start, end) with a colour each, and instants with a label."""

    name: str
    intervals: list[tuple[float, float, str, str]] = field(default_factory=list)  # start, end, colour, tooltip
    marks: list[tuple[float, str, str]] = field(default_factory=list)  # t, colour, tooltip


def timeline_svg(title: str, lanes: list[Lane], t0: float, t1: float) -> str:
    """Bars per lane (an alarm's states, the mode) and marks (events), over plant time [t0, t1]."""
    row = 22
    height = TOP + BOTTOM + row * max(len(lanes), 1)
    left = 230
    span = (t1 - t0) if t1 > t0 else 1.0

    def x(t: float) -> float:
        return left + (min(max(t, t0), t1) - t0) / span * (WIDTH - left - RIGHT)

    out = [f'<rect x="{left}" y="{TOP}" width="{WIDTH - left - RIGHT}" height="{row * len(lanes)}" fill="#f4f4f4" '
           'stroke="#999"/>']
    for i, lane in enumerate(lanes):
        y = TOP + i * row
        out.append(f'<text x="{left - 6}" y="{y + 15}" text-anchor="end" class="tick">{html.escape(lane.name)}</text>')
        for start, end, color, tip in lane.intervals:
            out.append(f'<rect class="bar" x="{x(start):.1f}" y="{y + 4}" width="{max(x(end) - x(start), 1.5):.1f}" '
                       f'height="{row - 8}" fill="{color}"><title>{html.escape(tip)}</title></rect>')
        for t, color, tip in lane.marks:
            out.append(f'<circle class="mark" cx="{x(t):.1f}" cy="{y + row / 2}" r="4" fill="{color}">'
                       f'<title>{html.escape(tip)}</title></circle>')
    for t in time_ticks(t0, t1):
        out.append(f'<text x="{x(t):.1f}" y="{height - BOTTOM + 16}" text-anchor="middle" class="tick">'
                   f'{_time_label(t)}</text>')
    return (f'<figure class="chart"><figcaption>{html.escape(title)}</figcaption>'
            f'<svg viewBox="0 0 {WIDTH} {height}" width="{WIDTH}" height="{height}" role="img" '
            f'aria-label="{html.escape(title)}">{"".join(out)}</svg></figure>')
