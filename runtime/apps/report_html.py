"""The HTML and SVG pieces of sparse4d-report (runtime.apps.report): pages, tables, numbers, charts, the style sheet.

Everything is static: no script, no external resource, so a page opens from file:// as it is.
Every number taken from metrics.json is written as `<span data-key="detection/mAP">0.1739</span>`
(or an SVG <text> with the same attribute), so what a page shows can be checked against the file.
"""

from __future__ import annotations

import html
import math
from collections.abc import Iterable, Sequence

from runtime.draw import track_color

LABEL_PX = 12  # the smallest text of the timeline (track ids, frame numbers)
COUNT_KEYS = {"IDS", "FRAG", "TP", "FP", "FN", "ids", "frag", "tp", "fp", "fn", "gt", "mt", "ml"}
COUNT_KEYS |= {"confident", "duplicates"}  # metrics.json's duplicate_rate (sparse4d-eval)
# Colours of the distance thresholds in the PR plots (metres -> CSS colour).
THRESHOLD_COLORS = {0.5: "#d62728", 1.0: "#ff7f0e", 2.0: "#2ca02c", 4.0: "#1f77b4"}

CSS = """
:root { --fg: #1d2430; --muted: #5d6675; --line: #d9dee6; --bg: #f6f7f9; --card: #fff; --accent: #2160c4; --bad: #c62828; }
* { box-sizing: border-box; }
body { margin: 0; font: 14px/1.45 system-ui, -apple-system, "Segoe UI", Roboto, "DejaVu Sans", sans-serif;
       color: var(--fg); background: var(--bg); }
header { background: #1d2430; color: #fff; padding: 14px 24px; }
header h1 { margin: 0; font-size: 20px; font-weight: 600; }
header p { margin: 4px 0 0; color: #c8cfda; font-size: 13px; }
header a { color: #9cc2ff; }
main { max-width: 1400px; margin: 0 auto; padding: 8px 24px 40px; }
section { background: var(--card); border: 1px solid var(--line); border-radius: 6px; padding: 12px 18px; margin: 16px 0; }
h2 { font-size: 17px; margin: 4px 0 10px; }
h3 { font-size: 15px; margin: 14px 0 6px; }
p.note { color: var(--muted); margin: 6px 0; }
p.warn { color: var(--bad); font-weight: 600; }
table { border-collapse: collapse; margin: 6px 0; }
th, td { padding: 3px 10px; border-bottom: 1px solid var(--line); text-align: left; vertical-align: top; }
th { background: #eef1f5; font-weight: 600; }
td.n, th.n { text-align: right; font-variant-numeric: tabular-nums; }
table.kv th { background: none; color: var(--muted); font-weight: 500; width: 190px; }
.cards { display: flex; flex-wrap: wrap; gap: 10px; margin: 6px 0 10px; }
.card { border: 1px solid var(--line); border-radius: 6px; padding: 5px 12px; min-width: 92px; background: #fbfcfd; }
.card .label { color: var(--muted); font-size: 12px; }
.card .value { font-size: 22px; font-weight: 600; font-variant-numeric: tabular-nums; }
.charts { display: flex; flex-wrap: wrap; gap: 8px; }
.charts svg { border: 1px solid var(--line); border-radius: 4px; background: #fff; }
svg text { font-family: system-ui, "DejaVu Sans", sans-serif; }
figure { margin: 8px 0 14px; }
figure img { max-width: 100%; height: auto; display: block; border: 1px solid var(--line); }
figcaption { color: var(--muted); font-size: 13px; margin: 3px 0; }
a { color: var(--accent); text-decoration: none; }
a:hover { text-decoration: underline; }
.timeline { overflow-x: auto; }
.bad { color: var(--bad); font-weight: 600; }
nav.crumbs { margin: 10px 0 0; }
"""


def esc(value) -> str:
    """HTML-escaped text of any value."""
    return html.escape(str(value), quote=True)


def fmt(value, key: str = "", digits: int = 4) -> str:
    """A metric as the report shows it: counts (a key path with a part in COUNT_KEYS, such as
    "tracking/per_class/ids/car") as integers, other numbers with `digits` decimals, NaN as "nan",
    a missing value as "n/a"."""
    if value is None:
        return "n/a"
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return str(value)
    if isinstance(value, float) and math.isnan(value):
        return "nan"
    if COUNT_KEYS & set(key.split("/")) and float(value).is_integer():
        return str(int(value))
    return f"{value:.{digits}f}"


def num(value, key: str, digits: int = 4) -> str:
    """A number from metrics.json, tagged with its key path (checked by the tests)."""
    return f'<span data-key="{esc(key)}">{esc(fmt(value, key, digits))}</span>'


def card(label: str, value_html: str) -> str:
    return f'<div class="card"><div class="label">{esc(label)}</div><div class="value">{value_html}</div></div>'


def table(headers: Sequence[str], rows: Iterable[Sequence[str]], numeric: Sequence[int] = (), cls: str = "") -> str:
    """A table of already-escaped cells; the columns in `numeric` are right-aligned."""
    nums = set(numeric)
    head = "".join(f'<th class="n">{esc(h)}</th>' if i in nums else f"<th>{esc(h)}</th>" for i, h in enumerate(headers))
    body = []
    for row in rows:
        cells = "".join(f'<td class="n">{c}</td>' if i in nums else f"<td>{c}</td>" for i, c in enumerate(row))
        body.append(f"<tr>{cells}</tr>")
    klass = f' class="{cls}"' if cls else ""
    return f"<table{klass}><thead><tr>{head}</tr></thead><tbody>{''.join(body)}</tbody></table>"


def kv_table(pairs: Iterable[tuple[str, str]]) -> str:
    """A two-column table of (label, already-escaped value)."""
    rows = "".join(f"<tr><th>{esc(k)}</th><td>{v}</td></tr>" for k, v in pairs)
    return f'<table class="kv"><tbody>{rows}</tbody></table>'


def page(title: str, subtitle_html: str, body: str, css_href: str) -> str:
    """A whole HTML document: no script, no external resource (the favicon is an empty data URL)."""
    return (
        "<!DOCTYPE html>\n"
        '<html lang="en"><head><meta charset="utf-8">'
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        f"<title>{esc(title)}</title>"
        '<link rel="icon" href="data:,">'
        f'<link rel="stylesheet" href="{esc(css_href)}"></head>\n'
        f"<body><header><h1>{esc(title)}</h1><p>{subtitle_html}</p></header>\n<main>\n{body}\n</main></body></html>\n"
    )


def hex_color(bgr: tuple[int, int, int]) -> str:
    """'#rrggbb' of an OpenCV BGR colour."""
    b, g, r = bgr
    return f"#{r:02x}{g:02x}{b:02x}"


def bars_svg(items: Sequence[tuple[str, float | None, str]], title: str, max_value: float = 1.0) -> str:
    """Horizontal bars [(label, value, metrics key)], 0..max_value, the value written at each bar's end."""
    row, label_w, bar_w, top = 22, 170, 300, 28
    height = top + row * len(items) + 20
    width = label_w + bar_w + 70
    out = [
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" viewBox="0 0 {width} {height}" '
        f'role="img" aria-label="{esc(title)}">',
        f'<text x="8" y="18" font-size="13" font-weight="600">{esc(title)}</text>',
    ]
    for frac in (0.25, 0.5, 0.75, 1.0):
        x = label_w + bar_w * frac
        out.append(f'<line x1="{x:.1f}" y1="{top - 4}" x2="{x:.1f}" y2="{height - 16}" stroke="#e3e7ee"/>')
        out.append(
            f'<text x="{x:.1f}" y="{height - 4}" font-size="9" fill="#7b8494" text-anchor="middle">'
            f"{max_value * frac:g}</text>"
        )
    for i, (label, value, key) in enumerate(items):
        y = top + i * row
        v = 0.0 if value is None or (isinstance(value, float) and math.isnan(value)) else float(value)
        w = bar_w * min(max(v / max_value, 0.0), 1.0)
        out.append(f'<text x="{label_w - 6}" y="{y + 14}" font-size="12" text-anchor="end">{esc(label)}</text>')
        out.append(f'<rect x="{label_w}" y="{y + 3}" width="{w:.1f}" height="14" fill="#2160c4" rx="2"/>')
        out.append(
            f'<text x="{label_w + w + 5:.1f}" y="{y + 14}" font-size="12" data-key="{esc(key)}">'
            f"{esc(fmt(value, key))}</text>"
        )
    out.append("</svg>")
    return "".join(out)


def pr_svg(name: str, curves: dict, aps: dict, ap_key_prefix: str) -> str:
    """One class's precision/recall curves, one per distance threshold.

    curves: {"0.5": {"recall": [101], "precision": [101]}, ...} (runtime.apps.eval.pr_curves);
    aps: {"0.5": AP, ...} (metrics.json AP_by_distance of the class), shown in the legend.
    """
    w, h, left, bottom, top, right = 316, 190, 34, 26, 22, 112
    pw, ph = w - left - right, h - top - bottom

    def xy(r, p):
        return left + pw * r, top + ph * (1.0 - p)

    out = [
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" viewBox="0 0 {w} {h}" role="img" '
        f'aria-label="PR curves of {esc(name)}">',
        f'<text x="{left}" y="15" font-size="12" font-weight="600">{esc(name)}</text>',
        f'<rect x="{left}" y="{top}" width="{pw}" height="{ph}" fill="none" stroke="#9aa3b1"/>',
    ]
    for t in (0.25, 0.5, 0.75):
        x, _ = xy(t, 0)
        _, y = xy(0, t)
        out.append(f'<line x1="{x:.1f}" y1="{top}" x2="{x:.1f}" y2="{top + ph}" stroke="#eef0f4"/>')
        out.append(f'<line x1="{left}" y1="{y:.1f}" x2="{left + pw}" y2="{y:.1f}" stroke="#eef0f4"/>')
    for t in (0.0, 0.5, 1.0):
        x, _ = xy(t, 0)
        _, y = xy(0, t)
        out.append(f'<text x="{x:.1f}" y="{top + ph + 12}" font-size="9" text-anchor="middle">{t:g}</text>')
        out.append(f'<text x="{left - 4}" y="{y + 3:.1f}" font-size="9" text-anchor="end">{t:g}</text>')
    out.append(f'<text x="{left + pw / 2}" y="{h - 2}" font-size="10" text-anchor="middle">recall</text>')
    out.append(
        f'<text x="10" y="{top + ph / 2}" font-size="10" text-anchor="middle" '
        f'transform="rotate(-90 10 {top + ph / 2})">precision</text>'
    )
    for i, th in enumerate(sorted(curves, key=float)):
        color = THRESHOLD_COLORS.get(float(th), "#555")
        rec, prec = curves[th]["recall"], curves[th]["precision"]
        last = max((k for k, p in enumerate(prec) if p > 0), default=-1)
        if last >= 0:
            pts = " ".join("{:.1f},{:.1f}".format(*xy(r, p)) for r, p in zip(rec[: last + 1], prec[: last + 1]))
            out.append(f'<polyline points="{pts}" fill="none" stroke="{color}" stroke-width="1.6"/>')
        ly = top + 10 + 14 * i
        ap = aps.get(th)
        lx = left + pw + 8
        out.append(f'<line x1="{lx}" y1="{ly - 4}" x2="{lx + 12}" y2="{ly - 4}" stroke="{color}" stroke-width="2"/>')
        out.append(
            f'<text x="{lx + 16}" y="{ly}" font-size="10">{float(th):g} m: AP '
            f'<tspan data-key="{esc(ap_key_prefix)}/{esc(th)}">{esc(fmt(ap))}</tspan></text>'
        )
    out.append("</svg>")
    return "".join(out)


def timeline_svg(
    frames: int, ids_per_frame: Sequence[Sequence[int]], switches: Sequence[dict], max_rows: int = 300
) -> tuple[str, int]:
    """Track timeline: one row per track id (sorted numerically), one column per frame, coloured as the
    pictures (runtime.draw.track_color); an ID change is a red dot on the new id's row. Every label
    is at least LABEL_PX pixels.

    ids_per_frame: the ids drawn in each frame; switches: [{"frame", "instance", "old", "new"}].
    Returns (svg, rows left out past max_rows).
    """
    first: dict[int, int] = {}
    present: dict[int, list[int]] = {}
    for f, ids in enumerate(ids_per_frame):
        for t in ids:
            first.setdefault(int(t), f)
            present.setdefault(int(t), []).append(f)
    order = sorted(first)
    hidden = max(0, len(order) - max_rows)
    order = order[:max_rows]
    cw = min(28.0, max(6.0, 900.0 / max(frames, 1)))
    rh, top = LABEL_PX + 4, LABEL_PX + 14
    left = 12 + int(0.62 * LABEL_PX * max([len(str(t)) for t in order] + [len("id")]))
    width = int(left + cw * frames + 10)
    height = int(top + rh * max(len(order), 1) + 8)
    row_of = {t: i for i, t in enumerate(order)}
    out = [
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" viewBox="0 0 {width} {height}" '
        'role="img" aria-label="track timeline">',
        f'<text x="4" y="{LABEL_PX}" font-size="{LABEL_PX}" fill="#5d6675">id \\ frame</text>',
    ]
    step = max(1, int(math.ceil(0.62 * LABEL_PX * (len(str(max(frames - 1, 0))) + 1) / cw)))
    for f in range(0, frames, step):
        out.append(
            f'<text x="{left + cw * f + cw / 2:.1f}" y="{top - 4}" font-size="{LABEL_PX}" text-anchor="middle">{f}</text>'
        )
    for t in order:
        y = top + rh * row_of[t]
        out.append(f'<text x="{left - 4}" y="{y + rh - 4}" font-size="{LABEL_PX}" text-anchor="end">{t}</text>')
        color = hex_color(track_color(t))
        segments, fs = [], present[t]
        start = prev = fs[0]
        for f in fs[1:]:
            if f != prev + 1:
                segments.append((start, prev))
                start = f
            prev = f
        segments.append((start, prev))
        for a, b in segments:
            out.append(
                f'<rect x="{left + cw * a:.1f}" y="{y + 1}" width="{cw * (b - a + 1) - 1:.1f}" '
                f'height="{rh - 2}" fill="{color}"><title>id {t}: frames {a}-{b}</title></rect>'
            )
    for s in switches:
        if s["new"] not in row_of:
            continue
        cx = left + cw * s["frame"] + cw / 2
        cy = top + rh * row_of[s["new"]] + rh / 2
        out.append(
            f'<circle class="switch" cx="{cx:.1f}" cy="{cy:.1f}" r="3.6" fill="#d00000" stroke="#fff" stroke-width="1">'
            f"<title>ID change (report's count) at frame {s['frame']}: object {esc(s['instance'][:8])} went from id "
            f"{s['old']} to id {s['new']}</title></circle>"
        )
    out.append("</svg>")
    return "".join(out), hidden
