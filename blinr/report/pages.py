"""The report's HTML: an index page (summary, timeline, events, frames) and one page per frame (camera
mosaic, bird's-eye view, decisions, objects). Plain static HTML and inline SVG, no script and no server:
the pages open from disk. Every value from a run is escaped."""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from html import escape
from typing import Any

from blinr.overlay import track_colour
from blinr.report.timeline import Event, Timeline

PAGE_WIDTH = 1400  # px: the pages' width; the camera mosaics and the timeline fill it

CSS = """
body{font:14px/1.4 system-ui,sans-serif;margin:1.5em;color:#222;max-width:1400px}
img.wide{width:100%;height:auto} svg.timeline{width:100%;height:auto}
h1,h2,h3{font-weight:600} table{border-collapse:collapse;margin:.5em 0}
td,th{border:1px solid #ccc;padding:2px 6px;text-align:left} th{background:#f3f3f3} img{max-width:100%}
.sw{display:inline-block;width:.9em;height:.9em;border-radius:2px;vertical-align:middle}
.ev-id_switch{color:#c00}.ev-fragmentation{color:#d60}.ev-false_track{color:#70c}.ev-end{color:#666}
nav a{margin-right:1em} .grid{display:flex;flex-wrap:wrap;gap:8px} .grid a{font-size:12px;text-align:center}
pre{background:#f7f7f7;padding:.5em;overflow:auto;max-height:20em} .obj{display:flex;gap:1em;align-items:center;margin:.4em 0}
"""
EVENT_MARK = {"birth": ("circle", "#2a2"), "end": ("rect", "#666"), "id_switch": ("diamond", "#c00"),
              "fragmentation": ("triangle", "#d60"), "false_track": ("cross", "#70c")}


def frame_page(frame: int) -> str:
    return f"frames/{frame:06d}.html"


def _page(title: str, body: str) -> str:
    return (f"<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>{escape(title)}</title>"
            f"<style>{CSS}</style></head><body>\n{body}\n</body></html>\n")


def _swatch(track_id: int) -> str:
    r, g, b = track_colour(track_id)
    return f'<span class="sw" style="background:rgb({r},{g},{b})"></span>'


def _table(rows: Iterable[Sequence[Any]], head: Sequence[str], raw: bool = False) -> str:
    """An HTML table; cells are escaped unless ``raw`` (cells built here from escaped parts)."""
    cell = (lambda v: str(v)) if raw else (lambda v: escape(_fmt(v)))
    hs = "".join(f"<th>{escape(h)}</th>" for h in head)
    body = "".join("<tr>" + "".join(f"<td>{cell(v)}</td>" for v in r) + "</tr>" for r in rows)
    return f"<table><tr>{hs}</tr>{body}</table>"


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def timeline_svg(tl: Timeline, prefix: str = "", width: int = PAGE_WIDTH, row: int = 14) -> str:
    """Track ids (rows) over frames (columns) across ``width`` pixels: a bar where a track is reported (faint where
    only alive), a mark per event linking to the frame's page (``prefix`` before the link, e.g. ``"../"``)."""
    tracks = sorted(tl.alive)
    col = {f: k for k, f in enumerate(tl.frames)}
    left, top = 44, 18
    px = (width - left - 8) / max(1, len(tl.frames))
    every = next(k for k in (1, 2, 5, 10, 20, 50, 100, 200, 500, 10**9) if k * px >= 28)  # frame numbers 28 px apart
    w, h = width, top + row * len(tracks) + 8
    parts = [f'<svg class="timeline" width="{w}" height="{h}" viewBox="0 0 {w} {h}" font-size="10">',
             '<text x="2" y="10">track</text>']
    for k, f in enumerate(tl.frames):
        if k % every == 0:
            parts.append(f'<a href="{prefix}{frame_page(f)}"><text x="{left + k * px:.1f}" y="12">{f}</text></a>')
    for r, tid in enumerate(tracks):
        y = top + r * row
        rgb = "rgb({},{},{})".format(*track_colour(tid))
        parts.append(f'<text x="2" y="{y + 10}">{tid}</text>')
        rep = set(tl.reported.get(tid, []))
        for f in tl.alive[tid]:
            opacity = 1.0 if f in rep else 0.25
            parts.append(f'<a href="{prefix}{frame_page(f)}#track-{tid}"><rect x="{left + col[f] * px:.1f}" y="{y + 1}" '
                         f'width="{max(1.0, px - 1):.1f}" height="{row - 3}" fill="{rgb}" opacity="{opacity}">'
                         f'<title>track {tid}, frame {f}{"" if f in rep else " (not reported)"}'
                         f'{" GT " + escape(tl.gt_of[(f, tid)][:8]) if (f, tid) in tl.gt_of else ""}</title></rect></a>')
    for r, tid in enumerate(tracks):
        for e in (e for e in tl.events if e.track_id == tid and e.kind != "birth"):
            parts.append(_mark(e, left + col[e.frame] * px + px / 2, top + r * row + row / 2 - 1, prefix))
    parts.append("</svg>")
    return "".join(parts)


def _mark(e: Event, x: float, y: float, prefix: str) -> str:
    shape, colour = EVENT_MARK[e.kind]
    s = 4.0
    if shape == "diamond":
        g = f'<polygon points="{x},{y - s} {x + s},{y} {x},{y + s} {x - s},{y}" fill="{colour}"/>'
    elif shape == "triangle":
        g = f'<polygon points="{x},{y - s} {x + s},{y + s} {x - s},{y + s}" fill="{colour}"/>'
    elif shape == "cross":
        g = (f'<path d="M{x - s},{y - s}L{x + s},{y + s}M{x - s},{y + s}L{x + s},{y - s}" stroke="{colour}" '
             f'stroke-width="2"/>')
    else:
        g = f'<rect x="{x - s / 2}" y="{y - s / 2}" width="{s}" height="{s}" fill="{colour}"/>'
    title = escape(f"{e.kind.replace('_', ' ')} at frame {e.frame}, track {e.track_id}: {e.detail}")
    return f'<a href="{prefix}{frame_page(e.frame)}#track-{e.track_id}"><g><title>{title}</title>{g}</g></a>'


def index_html(meta: Mapping[str, Any], tl: Timeline, metrics: Mapping[str, Any] | None, timings: Mapping[str, float],
               gt_note: str, thumbs: Mapping[int, str], report_s: float | None = None, recording: str | None = None) -> str:
    """The report's front page; ``recording``: the file name of the run's rerun recording in the report folder."""
    summary = [("command", " ".join(meta.get("command_line") or [meta.get("command", "")])),
               ("method / preset", f"{meta.get('method')} / {meta.get('preset')}"),
               ("dataset / sequence", f"{meta.get('dataset')} / {meta.get('sequence')}"),
               ("cameras", ", ".join(meta.get("cameras") or [])), ("created", meta.get("created")),
               ("blinr", meta.get("blinr_version")), ("frames", len(tl.frames)), ("tracks", len(tl.alive))]
    body = [f"<h1>blinr report: {escape(str(meta.get('sequence')))} ({escape(str(meta.get('method')))})</h1>",
            _table(summary, ("", "")),
            "<details><summary>config (run.json)</summary><pre>"
            + escape(json.dumps(meta.get("config", {}), indent=1, sort_keys=True)) + "</pre></details>"]
    body.append("<h2>Metrics</h2>")
    if metrics:
        keys = [k for k in ("amota", "amotp", "mota", "motp", "recall", "ids", "frag", "fp", "fn", "tp") if k in metrics]
        body.append(_table([[metrics[k] for k in keys]], keys))
        held, total = metrics.get("samples_scored"), metrics.get("samples_in_scenes")
        if isinstance(held, int) and isinstance(total, int) and held < total:
            from blinr.metrics.nuscenes import partial_note

            body.append(f'<p class="partial">{escape(partial_note(held, total))}.</p>')
    else:
        body.append(f"<p>No metrics: {escape(gt_note or 'no metrics.json and no ground truth')}.</p>")
    if timings:
        rows = [(k, f"{v:.1f} s") for k, v in sorted(timings.items())]
        body.append("<h2>Time per stage</h2>" + _table(rows, ("stage", "total over the computed frames")))
    if report_s is not None:
        body.append(f"<p>This report took {report_s:.1f} s to build.</p>")
    if recording:
        body.append(f'<p>The run in the rerun viewer: <a href="{escape(recording)}">{escape(recording)}</a> '
                    f"(open with <code>rerun {escape(recording)}</code>, rerun-sdk 0.46; docs/viewer.md).</p>")
    legend = ", ".join(f'<span style="color:{c}">{k.replace("_", " ")}</span>' for k, (_, c) in EVENT_MARK.items())
    body += [f"<h2>Track timeline</h2><p>Rows: track ids; bars: reported (faint: alive, not reported); marks: {legend}. "
             + ("" if tl.gt_of else f"No GT events ({escape(gt_note)}). ") + "Every bar and mark links to its frame.</p>",
             timeline_svg(tl)]
    events = [e for e in tl.events if e.kind != "birth"]
    if events:
        body.append("<h2>Events</h2>" + _table(
            [(f'<a href="{frame_page(e.frame)}#track-{e.track_id}">{e.frame}</a>', f"{_swatch(e.track_id)} {e.track_id}",
              f'<span class="ev-{e.kind}">{escape(e.kind.replace("_", " "))}</span>', escape(e.detail)) for e in events],
            ("frame", "track", "event", "detail"), raw=True))
    body.append("<h2>Frames</h2><div class=\"grid\">" + "".join(
        f'<a href="{frame_page(f)}"><img src="{thumbs[f]}" width="240" alt="frame {f}"><br>frame {f}</a>' for f in tl.frames)
        + "</div>")
    return _page(f"blinr report {meta.get('sequence')}", "\n".join(body))


def frame_html(frame: int, frames: Sequence[int], mosaic: tuple[str, str | None], bev: str, decisions: str, objects: str
               ) -> str:
    """One frame's page (asset paths relative to the page); ``mosaic``: the cameras at the page's width and, if
    any, the same at the cameras' own size, which a click opens."""
    k = frames.index(frame)
    nav = ['<a href="../index.html">index</a>']
    if k > 0:
        nav.append(f'<a href="{frames[k - 1]:06d}.html">&larr; frame {frames[k - 1]}</a>')
    if k + 1 < len(frames):
        nav.append(f'<a href="{frames[k + 1]:06d}.html">frame {frames[k + 1]} &rarr;</a>')
    src, big = mosaic
    cams = f'<img class="wide" src="{src}" alt="cameras">'
    body = (f"<nav>{''.join(nav)}</nav><h1>Frame {frame}</h1>"
            "<h2>Cameras</h2><p>Fitted renders over the photos, reported tracks in their colours"
            + (" (click for full size)" if big else "") + ".</p>"
            + (f'<a href="{big}">{cams}</a>' if big else cams) +
            f'<h2>Bird\'s-eye view</h2><img src="{bev}" alt="bird\'s-eye view">'
            f"<h2>Decisions</h2>{decisions}<h2>Objects</h2>{objects}<nav>{''.join(nav)}</nav>")
    return _page(f"frame {frame}", body)


def decisions_html(rows: Sequence[Mapping[str, Any]], unmatched: Sequence[tuple[int, str]]) -> str:
    """Per track: state, matched detection, affinity terms, latent distance, the track's previous render beside
    the new photo patch, and why it ended; then every detection that no track took, with the reason."""
    head = ("track", "state", "detection", "iou", "latent", "latent cos", "centroid", "total", "latent dist",
            "track appearance | new patch", "reason")
    out = []
    for r in rows:
        tid = r["track_id"]
        imgs = "".join(f'<img src="{escape(p)}" width="64" alt="{escape(a)}" title="{escape(a)}"> '
                       for p, a in ((r.get("prev_render"), "track (previous fit render)"), (r.get("photo"), "new patch (photo)"))
                       if p)
        aff = r.get("affinity") or {}
        out.append([f'<span id="track-{tid}">{_swatch(tid)} {tid}</span>', escape(r["state"]), escape(_fmt(r.get("detection"))),
                    *(escape(_fmt(aff.get(k))) for k in ("iou", "latent", "latent_cosine", "centroid", "total")),
                    escape(_fmt(r.get("latent_distance"))), imgs, escape(r.get("reason") or "")])
    html = _table(out, head, raw=True) if out else "<p>No tracks.</p>"
    if unmatched:
        html += "<h3>Detections no track took</h3>" + _table(unmatched, ("detection", "reason"))
    return html


def objects_html(rows: Sequence[Mapping[str, Any]]) -> str:
    """Per fit: its optimisation strip and loss curve."""
    if not rows:
        return "<p>No fitted objects (AB3DMOT runs have boxes only).</p>"
    out = []
    for r in rows:
        strip = f'<img src="{escape(r["strip"])}" alt="optimisation strip">' if r.get("strip") else "(no patches)"
        out.append(f'<div class="obj" id="det-{r["detection"]}"><div>detection {r["detection"]}'
                   f'{" &rarr; track " + _swatch(r["track"]) + " " + str(r["track"]) if r.get("track") is not None else ""}'
                   f'<br>{escape(r.get("caption", ""))}</div>{strip}{r.get("loss_svg", "")}</div>')
    return "".join(out)


def joint_html(rows: Sequence[Mapping[str, Any]]) -> str:
    """Per joint fit of this frame (blinr.track.joint_window): the track, its window's frames and views, the median
    own-mask residual, and the strip of its views (photos above, the track's one fitted car over them below)."""
    if not rows:
        return ""
    out = ["<h3>Joint fits (a parked track's one car over its window of views)</h3>"]
    for r in rows:
        strip = f'<img src="{escape(r["strip"])}" alt="joint fit views">' if r.get("strip") else "(no strip)"
        what = (f"frames {', '.join(str(f) for f in r['frames'])}, {r['views']} views, median residual "
                f"{_fmt(r.get('residual'))}" if r.get("fitted", True) else "not fitted")
        out.append(f'<div class="obj" id="joint-{r["track"]}"><div>track {_swatch(r["track"])} {r["track"]}<br>'
                   f'{escape(what)}</div>{strip}</div>')
    return "".join(out)
