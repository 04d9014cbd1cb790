"""The batch report: ``report.html``, one self-contained page (inline SVG charts, PNG thumbnails
in data URLs, no script, nothing fetched) that says how a folder's faces went.

``write_report(directory)`` streams ``manifest.jsonl`` once and keeps bounded state (fixed
histogram bins, the ``WORST`` worst faces, at most ``MAX_GROUPS`` failure groups and
``MAX_TIME_BINS`` time bins), so a manifest of millions of rows makes it neither slow nor large.
The page shows:

- the counts: ok (finished in the latest run), skipped (finished before it: rows whose ``t`` is
  earlier than config.json's ``started``), failed;
- the distribution of the RMSE as a share of the face's extent (``rmse_rel``), and of the
  held-out error (``holdout_rmse / extent``) where rows have it;
- the worst faces with thumbnails: their depth EXR read back (``io.exr.read``), else their
  preview PNG;
- the failures grouped by reason (numbers, quoted values and file names masked);
- the faces finished per second over the latest run (the rows' ``t``);
- the configuration (config.json).
"""

from __future__ import annotations

import base64
import copy
import heapq
import html
import io
import json
import math
import re
import time
from pathlib import Path

import numpy as np

from .._version import __version__
from ..config import ConfigError
from . import exr, manifest
from .atomic import write_bytes
from .preview import LIGHT, colour_map, round_ticks

NAME = "report.html"
WORST = 16
BINS_PER_DECADE = 100  # error histogram resolution: 2.3% steps, from 1e-9 to 1e3
LOW_DECADE, HIGH_DECADE = -9, 3
SHOWN_BARS = 40
MAX_GROUPS = 50
EXAMPLES = 5
MAX_TIME_BINS = 120
FACES_PER_BAR = 10  # the throughput chart merges bins until its bars hold this many on average
THUMBNAIL = 160  # pixels, the longer side
HELD_OUT = "holdout_rmse"  # a row's held-out RMSE, when its producer measured one
OTHER = "(other reasons)"


def write_report(directory: str | Path) -> Path:
    """Write ``directory/report.html`` (atomically) from its manifest.jsonl and config.json;
    returns its path. Raises ConfigError when the folder has no manifest."""
    directory = Path(directory)
    if not (directory / manifest.NAME).is_file():
        raise ConfigError(
            f"{directory} has no {manifest.NAME}: nothing to report (bezier-batch fit ... -o "
            f"{directory} writes one)"
        )
    config = _config(directory)
    tally = _Tally(_number(config.get("started")))
    for row in manifest.stream(directory):
        tally.add(row)
    page = _page(directory, config, tally)
    path = directory / NAME
    write_bytes(path, page.encode("utf-8"))
    return path


def _config(directory: Path) -> dict:
    """config.json as a dict ({} when missing or unreadable)."""
    try:
        config = json.loads((directory / "config.json").read_text(encoding="utf-8"))
    except (OSError, ValueError, RecursionError):
        return {}
    return config if isinstance(config, dict) else {}


def _number(value) -> float | None:
    """A finite JSON number as a float, else None."""
    if type(value) is not float:  # exact types: a bool is no number here
        if type(value) is not int:
            return None
        value = float(value)
    return value if math.isfinite(value) else None


class _Histogram:
    """Non-negative values counted in fixed log-spaced bins (values beyond the range go to the
    end bins), with their exact count, mean, minimum and maximum."""

    SIZE = (HIGH_DECADE - LOW_DECADE) * BINS_PER_DECADE

    def __init__(self):
        self.counts = np.zeros(self.SIZE, np.int64)
        self.pending: list[float] = []
        self.count, self.total = 0, 0.0
        self.low, self.high = math.inf, -math.inf

    def add(self, value: float) -> None:
        self.pending.append(value)
        if len(self.pending) >= 1 << 16:
            self.flush()

    def flush(self) -> None:
        if not self.pending:
            return
        values = np.asarray(self.pending)
        self.pending.clear()
        self.count += len(values)
        self.total += float(values.sum())
        self.low, self.high = min(self.low, values.min()), max(self.high, values.max())
        with np.errstate(divide="ignore"):
            index = np.floor((np.log10(values) - LOW_DECADE) * BINS_PER_DECADE)
        index = np.nan_to_num(index, neginf=0).clip(0, self.SIZE - 1).astype(np.int64)
        self.counts += np.bincount(index, minlength=self.SIZE)

    def edge(self, index: int) -> float:
        return 10.0 ** (LOW_DECADE + index / BINS_PER_DECADE)

    def quantile(self, q: float) -> float:
        """The smallest value that at least a share ``q`` of the values do not exceed (to a
        bin: 2.3%)."""
        rank = max(1, math.ceil(q * self.count))
        index = int(np.searchsorted(np.cumsum(self.counts), rank))
        middle = math.sqrt(self.edge(index) * self.edge(index + 1))
        return min(max(middle, self.low), self.high)

    def bars(self) -> tuple[list[float], list[int]]:
        """At most about SHOWN_BARS bars over the occupied bins: (edges, counts)."""
        occupied = np.flatnonzero(self.counts)
        first, last = int(occupied[0]), int(occupied[-1]) + 1
        group = max(1, math.ceil((last - first) / SHOWN_BARS))
        starts = list(range(first, last, group))
        counts = [int(self.counts[s : s + group].sum()) for s in starts]
        return [self.edge(s) for s in [*starts, starts[-1] + group]], counts


class _Times:
    """Counts of timestamps in bins of ``width`` seconds from ``origin`` (the first timestamp
    when None), 1 ms at first; the width doubles whenever more than MAX_TIME_BINS bins would be
    needed from the origin (or the earliest timestamp) to the latest one."""

    def __init__(self, origin: float | None):
        self.origin, self.width = origin, 0.001
        self.counts: dict[int, int] = {}
        self.first = self.last = origin

    def add(self, t: float) -> None:
        if self.origin is None:
            self.origin = self.first = self.last = t
        self.first, self.last = min(self.first, t), max(self.last, t)
        while (self.last - self.first) / self.width >= MAX_TIME_BINS - 1:
            self.merge()
        key = math.floor((t - self.origin) / self.width)
        self.counts[key] = self.counts.get(key, 0) + 1

    def merge(self) -> None:
        """Double the bins' width."""
        self.width *= 2
        merged: dict[int, int] = {}
        for k, n in self.counts.items():
            merged[k // 2] = merged.get(k // 2, 0) + n
        self.counts = merged


class _Tally:
    """Everything the page shows, gathered row by row in bounded memory."""

    def __init__(self, started: float | None):
        self.started = started
        self.rows = self.ok = self.skipped = self.failed = self.other = 0
        self.errors, self.held_out = _Histogram(), _Histogram()
        self.worst: list[tuple[float, int, dict]] = []  # a min-heap of the WORST largest
        self.groups: dict[str, dict] = {}
        self.times = _Times(started)

    def add(self, row: dict) -> None:
        self.rows += 1
        status, t = row.get("status"), _number(row.get("t"))
        earlier = t is None or (self.started is not None and t < self.started)
        if not earlier:
            self.times.add(t)
        if status == "ok":
            self.skipped += earlier
            self.ok += not earlier
            self._measure(row)
        elif status == "failed":
            self.failed += 1
            self._group(row)
        else:
            self.other += 1

    def latest_run(self) -> tuple[float, float, int]:
        """The latest run's start (unix time: config.json's, else its first finish), its
        seconds up to the last finish and its faces finished (needs a timed row)."""
        times = self.times
        return times.first, max(times.last - times.first, 0.0), sum(times.counts.values())

    def _measure(self, row: dict) -> None:
        share = _number(row.get("rmse_rel"))
        if share is not None and share >= 0:
            self.errors.add(share)
            if len(self.worst) < WORST or share > self.worst[0][0]:
                keep = {k: row.get(k) for k in ("id", "rmse", "max_error", "files")}
                entry = (share, self.rows, {**keep, "rmse_rel": share})
                if len(self.worst) < WORST:
                    heapq.heappush(self.worst, entry)
                else:
                    heapq.heapreplace(self.worst, entry)
        if HELD_OUT in row:
            held, extent = _number(row[HELD_OUT]), _number(row.get("extent"))
            if held is not None and held >= 0 and extent:
                self.held_out.add(held / extent)

    def _group(self, row: dict) -> None:
        reason = str(row.get("reason") or "no reason given")
        key = reason_group(reason)
        if key not in self.groups and len(self.groups) >= MAX_GROUPS:
            key = OTHER
        group = self.groups.setdefault(key, {"count": 0, "ids": [], "example": reason})
        group["count"] += 1
        if len(group["ids"]) < EXAMPLES:
            group["ids"].append(str(row.get("id")))


_PATH = re.compile(
    r"(?:[\w.~-]*[/\\])+[\w.-]+|[\w.-]+\.(?:npy|npz|csv|json|jsonl|parquet|png|jpe?g|exr)\b",
    re.IGNORECASE,
)
_QUOTED = re.compile(r"'(?:[^'\\]|\\.)*'|\"(?:[^\"\\]|\\.)*\"")
_LIST = re.compile(r"\[[^\[\]]*\]")
_NUMBER = re.compile(r"(?<![\w.])[-+]?(?:\d+\.?\d*|\.\d+)(?:e[-+]?\d+)?(?![\w])", re.IGNORECASE)


def reason_group(reason: str) -> str:
    """A failure reason with what varies from face to face masked: quoted values become '…',
    lists […], file names FILE, numbers N (so one cause is one group)."""
    masked = _LIST.sub("[…]", _QUOTED.sub("'…'", reason))
    masked = _PATH.sub("FILE", masked)
    masked = _NUMBER.sub("N", masked)
    return " ".join(masked.split())


# The page -------------------------------------------------------------------------------------

STYLE = """
body{font:15px/1.45 system-ui,-apple-system,"Segoe UI",Roboto,"DejaVu Sans",sans-serif;
  margin:0;background:#f4f5f7;color:#1f2328}
main{max-width:1120px;margin:0 auto;padding:24px 28px 48px}
h1{font-size:26px;margin:0 0 4px}
h2{font-size:19px;margin:34px 0 10px;padding-bottom:4px;border-bottom:1px solid #d5d9de}
.sub{color:#57606a;margin:0}
.cards{display:flex;gap:14px;flex-wrap:wrap;margin-top:18px}
.card{background:#fff;border-radius:8px;padding:14px 20px;min-width:150px;
  box-shadow:0 1px 2px rgba(0,0,0,.08);border-top:4px solid #8c959f}
.card .n{font-size:32px;font-weight:650;font-variant-numeric:tabular-nums}
.card .what{color:#57606a}
.ok{border-top-color:#2da44e}.failed{border-top-color:#cf222e}.skipped{border-top-color:#8c959f}
.total{border-top-color:#0969da}
.panel{background:#fff;border-radius:8px;padding:14px 18px;box-shadow:0 1px 2px rgba(0,0,0,.08)}
table{border-collapse:collapse;width:100%;background:#fff}
th,td{text-align:left;padding:6px 10px;border-bottom:1px solid #eaeef2;vertical-align:top}
th{background:#f6f8fa;font-weight:600}
td.num{text-align:right;font-variant-numeric:tabular-nums;white-space:nowrap}
.run{color:#57606a;margin:12px 0 0}.run b{color:#1f2328}
table.stats{margin-top:8px}th.num{text-align:right}
.faces{display:grid;grid-template-columns:repeat(auto-fill,minmax(200px,1fr));gap:14px}
.face{background:#fff;border-radius:8px;padding:10px;box-shadow:0 1px 2px rgba(0,0,0,.08)}
.face img{display:block;margin:0 auto 6px;max-width:100%;image-rendering:auto}
.face .id{font-weight:600;word-break:break-all}
.face .m{color:#57606a;font-size:13px;font-variant-numeric:tabular-nums}
.face .none{height:120px;display:flex;align-items:center;justify-content:center;
  color:#8c959f;background:#f6f8fa;border-radius:4px;margin-bottom:6px;font-size:13px}
.rank{color:#8c959f;font-weight:400}
code,pre{font-family:ui-monospace,"DejaVu Sans Mono",Menlo,Consolas,monospace;font-size:13px}
pre{background:#fff;padding:12px 16px;border-radius:8px;overflow:auto;max-height:520px;
  box-shadow:0 1px 2px rgba(0,0,0,.08)}
.muted{color:#57606a}
svg text{font:12px system-ui,"DejaVu Sans",sans-serif;fill:#3d444d}
"""


def _page(directory: Path, config: dict, tally: _Tally) -> str:
    tally.errors.flush()
    tally.held_out.flush()
    made = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
    software = html.escape(str(config.get("software", "bezier-batch")))
    total = tally.ok + tally.skipped + tally.failed + tally.other
    cards = [
        ("ok", tally.ok, "ok", "finished in the latest run"),
        ("skipped", tally.skipped, "skipped", "finished before it"),
        ("failed", tally.failed, "failed", "see the reasons below"),
        ("total", total, "faces", "rows of manifest.jsonl"),
    ]
    card_html = "".join(
        f'<div class="card {kind}"><div class="n" id="count-{kind}">{n:,}</div>'
        f'<div class="what"><b>{label}</b>: {note}</div></div>'
        for kind, n, label, note in cards
    )
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        f"<title>bezier-batch report: {html.escape(directory.name)}</title>",
        '<meta name="viewport" content="width=device-width,initial-scale=1">',
        f"<style>{STYLE}</style></head><body><main>",
        "<h1>bezier-batch report</h1>",
        f'<p class="sub"><code>{html.escape(str(directory.resolve()))}</code> · {software} · '
        f"made {made}</p>",
        f'<div class="cards">{card_html}</div>',
        _run_line(tally),
        "<h2>Fitting error</h2>",
        _errors_section(tally),
        "<h2>Throughput</h2>",
        _throughput_section(tally),
        f"<h2>The {len(tally.worst)} worst {_faces(len(tally.worst))}</h2>"
        if tally.worst
        else "<h2>Worst faces</h2>",
        _worst_section(directory, tally),
        "<h2>Failures by reason</h2>",
        _failures_section(tally),
        "<h2>Configuration</h2>",
        _config_section(config),
        f'<p class="muted">Made by bezier-batch {html.escape(__version__)}; remake it with '
        f"<code>bezier-batch report {html.escape(str(directory))}</code>.</p>",
        "</main></body></html>",
    ]
    return "\n".join(parts) + "\n"


def _run_line(tally: _Tally) -> str:
    if not tally.times.counts:
        return '<p class="muted">No row of the latest run carries a finish time.</p>'
    start, seconds, finished = tally.latest_run()
    rate = f" (<b>{_amount(finished / seconds)}</b> faces/s)" if seconds > 0 else ""
    return (
        f'<p class="run">Latest run: <b>{finished:,}</b> {_faces(finished)} finished (ok or '
        "failed) in "
        f"<b>{_duration(seconds)}</b>{rate}; started "
        f"{time.strftime('%Y-%m-%d %H:%M:%S UTC', time.gmtime(start))}.</p>"
    )


def _faces(count: int) -> str:
    return "face" if count == 1 else "faces"


def _duration(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.3g} s"
    if seconds < 7200:
        return f"{seconds / 60:.1f} min"
    return f"{seconds / 3600:.1f} h"


def _percent(share: float) -> str:
    return f"{100 * share:.3g}%"


def _errors_section(tally: _Tally) -> str:
    errors = tally.errors
    if not errors.count:
        return '<p class="muted">No ok face with an RMSE.</p>'
    series = [("RMSE", errors, "#0969da")]
    if tally.held_out.count:
        series.append(("held-out RMSE", tally.held_out, "#bc4c00"))
    rows = []
    for label, histogram, colour in series:
        cells = [
            f"{histogram.count:,}",
            _percent(histogram.total / histogram.count),
            _percent(histogram.low),
            "≈ " + _percent(histogram.quantile(0.5)),
            "≈ " + _percent(histogram.quantile(0.95)),
            _percent(histogram.high),
        ]
        rows.append(
            f'<tr><td><span style="color:{colour}">■</span> {label}</td>'
            + "".join(f'<td class="num">{c}</td>' for c in cells)
            + "</tr>"
        )
    head = "".join(
        f'<th class="num">{h}</th>' for h in ("faces", "mean", "min", "median", "95%", "max")
    )
    return (
        f'<div class="panel">{_histogram_svg(series)}<table class="stats" id="errors">'
        f"<tr><th>share of the face's extent</th>{head}</tr>{''.join(rows)}</table></div>"
    )


def _histogram_svg(series: list[tuple[str, _Histogram, str]]) -> str:
    """Bars of each histogram on one log-scaled axis of the share (%)."""
    width, height, left, right, top, bottom = 1040, 280, 78, 20, 14, 46
    low = min(h.edge(int(np.flatnonzero(h.counts)[0])) for _, h, _ in series)
    high = max(h.edge(int(np.flatnonzero(h.counts)[-1]) + 1) for _, h, _ in series)
    low, high = math.log10(low), math.log10(high)
    span = max(high - low, 1e-9)

    def x(value: float) -> float:
        return left + (math.log10(value) - low) / span * (width - left - right)

    bars = [(label, colour, *h.bars()) for label, h, colour in series]
    peak = max(max(counts) for *_, counts in bars)

    def y(count: float) -> float:
        return top + (1 - count / peak) * (height - top - bottom)

    svg = [_svg_open(width, height, "histogram of the RMSE as a share of the face's extent")]
    for tick in round_ticks(0, peak, 4, integer=True):
        svg.append(_hline(left, width - right, y(tick)))
        svg.append(_text(left - 8, y(tick) + 4, f"{tick:,.0f}", "end"))
    for n, (_, colour, edges, counts) in enumerate(bars):
        opacity = 0.85 if n == 0 else 0.55
        for a, b, count in zip(edges, edges[1:], counts, strict=False):
            if count:
                svg.append(
                    f'<rect x="{x(a) + 0.5:.1f}" y="{y(count):.1f}" '
                    f'width="{max(x(b) - x(a) - 1, 1):.1f}" height="{y(0) - y(count):.1f}" '
                    f'fill="{colour}" fill-opacity="{opacity}"><title>{_percent(a)} to '
                    f"{_percent(b)}: {count:,} faces</title></rect>"
                )
    svg.append(_hline(left, width - right, y(0), "#57606a"))
    for tick in _log_ticks(10**low, 10**high):
        svg.append(f'<line x1="{x(tick):.1f}" x2="{x(tick):.1f}" y1="{y(0):.1f}" '
                   f'y2="{y(0) + 5:.1f}" stroke="#57606a"/>')  # fmt: skip
        svg.append(_text(x(tick), y(0) + 19, _percent(tick), "middle"))
    svg.append(
        _text(
            (left + width - right) / 2,
            height - 4,
            "RMSE as a share of the face's extent (log scale)",
            "middle",
        )
    )
    svg.append(_text(16, (top + height - bottom) / 2, "faces", "middle", rotate=True))
    svg.append("</svg>")
    return "".join(svg)


def _log_ticks(low: float, high: float) -> list[float]:
    """Round values in [low, high] for a log axis: 1, 2 and 5 times powers of ten (powers of
    ten alone, every few, on a wide axis), or evenly spaced ones on an axis too narrow to hold
    three of those."""
    powers = range(math.floor(math.log10(low)), math.ceil(math.log10(high)) + 1)
    for digits, every in (((1, 2, 5), 1), ((1,), 1), ((1,), 3)):
        ticks = [d * 10.0**p for p in powers[::every] for d in digits if low <= d * 10.0**p <= high]
        if len(ticks) <= 9:
            break
    return ticks if len(ticks) >= 3 else round_ticks(low, high, 6)


def _throughput_section(tally: _Tally) -> str:
    """Faces finished per second in bins over the latest run (the last bin's over the part of
    it that the run lasted, merged into the one before when that is short), with the mean rate
    dashed."""
    times = tally.times
    if not times.counts:
        return '<p class="muted">No face finished in the latest run.</p>'
    times, count = copy.deepcopy(times), sum(times.counts.values())

    def bars() -> int:  # from 0, the origin, on
        return max(times.counts) - min(0, min(times.counts)) + 1

    while bars() > 1 and count / bars() < FACES_PER_BAR:
        times.merge()
    width, height, left, right, top, bottom = 1040, 240, 78, 20, 14, 46
    keys = range(min(0, min(times.counts)), max(times.counts) + 1)  # from the origin
    start, end = keys[0] * times.width, times.last - times.origin
    spans = [[k * times.width, (k + 1) * times.width, times.counts.get(k, 0)] for k in keys]
    spans[-1][1] = max(end, spans[-1][0] + 1e-9)  # the run ended inside its last bin
    if len(spans) > 1 and spans[-1][1] - spans[-1][0] < times.width / 4:  # too short
        _, stop, count = spans.pop()
        spans[-1][1], spans[-1][2] = stop, spans[-1][2] + count
    bars = [(a, b, count / (b - a)) for a, b, count in spans]
    end = bars[-1][1]
    _, seconds, finished = tally.latest_run()
    mean = finished / seconds if seconds > 0 else None
    peak = 1.12 * max(max(rate for *_, rate in bars), mean or 0)  # room for the mean's label

    def x(seconds: float) -> float:
        return left + (seconds - start) / max(end - start, 1e-9) * (width - left - right)

    def y(rate: float) -> float:
        return top + (1 - rate / peak) * (height - top - bottom)

    svg = [_svg_open(width, height, "faces finished per second over the latest run")]
    for tick in round_ticks(0, peak, 4):
        svg.append(_hline(left, width - right, y(tick)))
        svg.append(_text(left - 8, y(tick) + 4, _amount(tick), "end"))
    points = [(start, 0.0)] + [p for a, b, rate in bars for p in ((a, rate), (b, rate))]
    points.append((end, 0.0))
    svg.append(
        '<polygon points="'
        + " ".join(f"{x(a):.1f},{y(r):.1f}" for a, r in points)
        + '" fill="#2da44e" fill-opacity="0.25" stroke="#2da44e" stroke-width="1.5"/>'
    )
    if mean is not None:
        svg.append(
            f'<line x1="{left}" x2="{width - right}" y1="{y(mean):.1f}" y2="{y(mean):.1f}" '
            'stroke="#1f2328" stroke-dasharray="5 4"/>'
        )
        svg.append(_text(left + 6, y(mean) - 6, f"mean {_amount(mean)} faces/s", "start"))
    svg.append(_hline(left, width - right, y(0), "#57606a"))
    for tick in round_ticks(start, end, 8):
        svg.append(_text(x(tick), y(0) + 19, f"{tick:,.4g}", "middle"))
    since = "the run started" if tally.started is not None else "the first face finished"
    label = f"seconds since {since} (bins of {times.width:.3g} s)"
    svg.append(_text((left + width - right) / 2, height - 4, label, "middle"))
    svg.append(_text(16, (top + height - bottom) / 2, "faces/s", "middle", rotate=True))
    svg.append("</svg>")
    return f'<div class="panel">{"".join(svg)}</div>'


def _amount(value: float) -> str:
    """A rate or count for a label: whole above 100 (with thousands separators), else 3
    significant digits."""
    return f"{value:,.0f}" if abs(value) >= 100 else f"{value:.3g}"


def _worst_section(directory: Path, tally: _Tally) -> str:
    if not tally.worst:
        return '<p class="muted">No ok face.</p>'
    cards = []
    for rank, (_, _, row) in enumerate(sorted(tally.worst, reverse=True), start=1):
        files = [f for f in row.get("files") or [] if isinstance(f, str) and _inside(f)]
        picture = _thumbnail(directory, files)
        image = (
            f'<img alt="{html.escape(str(row["id"]))}" src="data:image/png;base64,'
            f'{base64.b64encode(picture).decode()}">'
            if picture
            else '<div class="none">no map or preview to show</div>'
        )
        links = ", ".join(f'<a href="{html.escape(f)}">{html.escape(f)}</a>' for f in files)
        rmse, max_error = _number(row.get("rmse")), _number(row.get("max_error"))
        cards.append(
            f'<div class="face">{image}<div class="id"><span class="rank">#{rank}</span> '
            f"{html.escape(str(row['id']))}</div>"
            f'<div class="m">RMSE {_percent(row["rmse_rel"])} of the extent'
            + (f" ({rmse:.4g})" if rmse is not None else "")
            + (f", max error {max_error:.4g}" if max_error is not None else "")
            + "</div>"
            + (f'<div class="m">{links}</div>' if links else "")
            + "</div>"
        )
    return f'<div class="faces">{"".join(cards)}</div>'


def _inside(name: str) -> bool:
    """Whether a manifest's file name stays inside its folder (a relative path, no ``..``)."""
    path = Path(name)
    return bool(name) and not path.is_absolute() and ".." not in path.parts


def _thumbnail(directory: Path, files: list[str]) -> bytes | None:
    """A small PNG of a face: its depth map read back from its EXR and shaded, else its preview
    PNG scaled down; None when it has neither (or they cannot be read)."""
    from PIL import Image

    for name in (f for f in files if f.endswith(".exr") and (directory / f).is_file()):
        try:
            channels, _ = exr.read(directory / name)
        except Exception:  # noqa: BLE001 (any unreadable file: try the next)
            continue
        depth = next((channels[c] for c in ("Y", "Z", "depth.Z") if c in channels), None)
        if depth is not None:
            mask = next((channels[c] for c in ("A", "mask.A") if c in channels), None)
            image = _relief(np.asarray(depth, np.float64), mask)
            if image is not None:
                return _png(image)
    for name in (f for f in files if f.endswith(".png")):
        try:
            with Image.open(directory / name) as opened:
                image = opened.convert("RGB")
        except Exception:  # noqa: BLE001 (any unreadable file: try the next)
            continue
        image.thumbnail((2 * THUMBNAIL, 2 * THUMBNAIL))
        return _png(image)
    return None


def _relief(depth: np.ndarray, mask: np.ndarray | None):
    """A depth map (H, W) colour-mapped by depth and shaded by its slopes; white outside the
    mask; a PIL image THUMBNAIL pixels on its longer side (None: nothing finite inside)."""
    from PIL import Image

    with np.errstate(all="ignore"):
        inside = np.isfinite(depth) & (True if mask is None else np.asarray(mask) > 0.5)
        if not inside.any():
            return None
        low, high = depth[inside].min(), depth[inside].max()
        span = max(high - low, 1e-12)
        filled = np.where(inside, depth, low)
        rows, cols = np.gradient(filled / span)
        h, w = depth.shape
        normal = np.stack([-cols * w, rows * h, np.full_like(rows, 2.0)], axis=-1)
        normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
        shade = (normal @ LIGHT).clip(0, 1)
        rgb = colour_map("viridis", (filled - low) / span) * (0.45 + 0.55 * shade)[..., None]
    rgb = np.where(inside[..., None], rgb, 255).astype(np.uint8)
    image = Image.fromarray(rgb)
    scale = THUMBNAIL / max(h, w)
    return image.resize((max(1, round(w * scale)), max(1, round(h * scale))), Image.BILINEAR)


def _png(image) -> bytes:
    """PNG bytes of a PIL image (about 20 KB a thumbnail; a palette would band the shading)."""
    buffer = io.BytesIO()
    image.save(buffer, format="PNG", optimize=True)
    return buffer.getvalue()


def _failures_section(tally: _Tally) -> str:
    if not tally.groups:
        return '<p class="muted">No face failed.</p>'
    rows = []
    for key, group in sorted(tally.groups.items(), key=lambda item: -item[1]["count"]):
        ids = ", ".join(html.escape(i) for i in group["ids"])
        more = group["count"] - len(group["ids"])
        ids += f" and {more:,} more" if more > 0 else ""
        rows.append(
            f'<tr><td class="num">{group["count"]:,}</td><td><b>{html.escape(key)}</b><br>'
            f'<span class="muted">e.g. {html.escape(group["example"])}</span></td>'
            f"<td>{ids}</td></tr>"
        )
    return (
        "<table id=\"failures\"><tr><th>faces</th><th>reason (numbers N, values '…', files "
        "FILE)</th><th>faces, for example</th></tr>" + "".join(rows) + "</table>"
    )


def _config_section(config: dict) -> str:
    if not config:
        return '<p class="muted">No readable config.json.</p>'
    fit, outputs = config.get("fit") or {}, config.get("outputs") or {}
    facts = [
        ("backends", ", ".join(map(str, config.get("backends") or []))),
        ("outputs", ", ".join(map(str, outputs.get("outputs") or [])) or "none (metrics only)"),
        ("map grid", "x".join(map(str, outputs.get("grid") or []))),
        ("parameterisation", fit.get("param")),
        ("patches", "x".join(map(str, fit.get("patches") or []))),
        ("degree", "x".join(map(str, fit.get("degree") or []))),
        ("blend", fit.get("blend")),
    ]
    rows = "".join(
        f"<tr><th>{name}</th><td>{html.escape(str(value))}</td></tr>"
        for name, value in facts
        if value not in (None, "")
    )
    whole = html.escape(json.dumps(config, indent=2))
    return (
        f'<table style="width:auto;min-width:50%">{rows}</table>'
        f"<details><summary>config.json</summary><pre>{whole}</pre></details>"
    )


def _svg_open(width: int, height: int, label: str) -> str:
    return (
        f'<svg viewBox="0 0 {width} {height}" width="100%" role="img" '
        f'aria-label="{html.escape(label)}">'
    )


def _hline(x0: float, x1: float, y: float, colour: str = "#eaeef2") -> str:
    return f'<line x1="{x0}" x2="{x1}" y1="{y:.1f}" y2="{y:.1f}" stroke="{colour}"/>'


def _text(x: float, y: float, text: str, anchor: str, rotate: bool = False) -> str:
    turn = f' transform="rotate(-90 {x:.1f} {y:.1f})"' if rotate else ""
    return f'<text x="{x:.1f}" y="{y:.1f}" text-anchor="{anchor}"{turn}>{html.escape(text)}</text>'
