"""``build_report``: a run folder -> a static, self-contained HTML report (``docs/report.md``).

OUT/index.html (summary, metrics, time per stage, track timeline, events, frame thumbnails),
OUT/frames/NNNNNN.html (camera mosaic, bird's-eye view, decisions, objects), OUT/assets/ (JPEG / PNG
thumbnails) and OUT/report.json (what was built from what). The report is built in a temporary folder
beside OUT and moved into place when complete, so OUT is never half-written; an existing OUT is
replaced only with ``overwrite`` and only if it is a blinr report.
"""

from __future__ import annotations

import datetime as _dt
import logging
import os
import shutil
import tempfile
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from blinr.explain import latent_distance, load_records
from blinr.io import OutputExistsError, atomic_write_bytes, atomic_write_json, atomic_write_text
from blinr.report import images, pages
from blinr.report.inputs import load_inputs
from blinr.report.timeline import build_timeline
from blinr.run import RunFolder

log = logging.getLogger(__name__)

MARKER = "report.json"
JPEG_QUALITY = 80


@dataclass
class Report:
    path: Path
    seconds: float
    bytes: int
    frames: int


def _jpeg(path: Path, rgb: np.ndarray, quality: int = JPEG_QUALITY) -> str:
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb[:, :, ::-1]), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError(f"{path}: JPEG encoding failed")
    atomic_write_bytes(path, buf.tobytes())
    return path.name


def _check_out(out: Path, overwrite: bool) -> None:
    if not out.exists() or (out.is_dir() and not any(out.iterdir())):
        return
    if not (out / MARKER).is_file():
        raise OutputExistsError(f"{out} exists and is not a blinr report (no {MARKER}); choose another --out folder")
    if not overwrite:
        raise OutputExistsError(f"{out} holds a report already; pass --overwrite to replace it or choose another --out folder")


def _patch(src: Path | None, dst: Path, size: int = 64, photo: Path | None = None, mask: Path | None = None) -> str | None:
    """A patch as a small JPEG; a render with its ``photo`` and ``mask`` is put over the photo (it was drawn on black)."""
    img = images.read_rgb(src) if src is not None else None
    if img is None:
        return None
    under = images.read_rgb(photo) if photo is not None else None
    m = cv2.imread(str(mask), cv2.IMREAD_GRAYSCALE) if mask is not None and mask.is_file() else None
    if under is not None and m is not None and under.shape == img.shape and m.shape == img.shape[:2]:
        a = m.astype(np.float32)[..., None] / 255.0
        img = (img * a + under * (1 - a) + 0.5).astype(np.uint8)
    return _jpeg(dst, cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA))


def _unmatched(rec: Mapping[str, Any], labels: tuple[str, ...] | None, min_score: float | None) -> list[tuple[int, str]]:
    taken = {t.get("detection_index") for t in rec.get("tracks", []) if t.get("state") in ("tracked", "new")}
    why: dict[int, list[str]] = {}
    for s in rec.get("skipped", []):
        why.setdefault(int(s["detection_index"]), []).append(str(s.get("reason", "")))
    out = []
    for i, d in enumerate(rec.get("detections", [])):
        if i in taken:
            continue
        if labels is not None and d.get("label") not in labels:
            continue  # other classes are not this tracker's business; listing them would drown the rest
        reasons = [r for r in why.get(i, []) if not r.startswith("not fitted")] or why.get(i, [])
        if not reasons and min_score is not None and float(d.get("score", 0.0)) < min_score:
            reasons = [f"score {float(d['score']):.3f} < min_score {min_score:g}: not tracked"]
        out.append((i, "; ".join(reasons) or "observed; no track matched above the accept threshold and none was born"))
    return out


def _track_reason(t: Mapping[str, Any], fitted: bool) -> str:
    state = t.get("state")
    if state == "removed":
        return f"ended: {t.get('removed_reason', '')}"
    if state == "lost":
        return f"no detection matched ({t.get('lost_count')} frame(s) lost)"
    own = "" if fitted or t.get("detection_index") is None else " (the detection's own box: it was not fitted)"
    if state == "new":
        return "born from an unmatched detection" + own
    return "matched" + own


def build_report(run_path: str | os.PathLike, out: str | os.PathLike, *, dataroot: str | os.PathLike | None = None,
                 overwrite: bool = False, progress: bool = False, mosaic_width: int | None = None,
                 rerun: bool = False) -> Report:
    """Build the report of the run folder ``run_path`` into ``out``. ``dataroot``: the nuScenes dataroot, when
    the run's own is not where it was (ground truth and metrics); ``mosaic_width``: pixels per camera (default: the
    page's width shared by up to 3 cameras a row; each mosaic links to one at the cameras' own size); ``rerun``: also
    write the run's rerun recording (``blinr.export.rerun``) as ``run.rrd`` and link it."""
    t0 = time.perf_counter()
    run_path, out = Path(run_path), Path(out)
    run = RunFolder.open(run_path)
    _check_out(out, overwrite)
    records = load_records(run_path)
    if not records:
        raise ValueError(f"{run_path}: the run has no frame records yet")
    tracker_cfg = run.meta.get("config", {}).get("tracker_config", {})
    labels = tuple(tracker_cfg["labels"]) if tracker_cfg.get("labels") else None
    inputs = load_inputs(run, records, Path(dataroot) if dataroot else None, label=(labels or ("car",))[0].lower())
    tl = build_timeline(records, inputs.gt, label=(labels or ("car",))[0].lower())
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.", suffix=".tmp"))
    try:
        _write_pages(tmp, run_path, records, tl, inputs, tracker_cfg, progress, mosaic_width)
        if rerun:
            from blinr.export.rerun import export_rerun

            export_rerun(run_path, tmp / "run.rrd", dataroot=dataroot)
        atomic_write_text(tmp / "index.html", pages.index_html(run.meta, tl, inputs.metrics, inputs.timings, inputs.gt_reason,
                                                               {f: f"assets/thumb_{f:06d}.jpg" for f in tl.frames},
                                                               report_s=time.perf_counter() - t0,
                                                               recording="run.rrd" if rerun else None))
        size = sum(p.stat().st_size for p in tmp.rglob("*") if p.is_file())
        seconds = time.perf_counter() - t0
        built = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
        atomic_write_json(tmp / MARKER, {"run": str(run_path.resolve()), "built": built, "seconds": round(seconds, 2),
                                         "bytes": size, "frames": len(tl.frames)}, indent=2)
        if out.exists():
            old = out.with_name(f".{out.name}.old-{os.getpid()}")
            out.rename(old)
            tmp.rename(out)
            shutil.rmtree(old)
        else:
            tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return Report(path=out, seconds=seconds, bytes=size, frames=len(tl.frames))


def _joint_rows(rec: Mapping[str, Any], run_path: Path, assets: Path, frame: int) -> list[dict[str, Any]]:
    """The frame's joint fits (docs/run_format.md ``joint_fits``) for :func:`pages.joint_html`, their strips copied."""
    rows = []
    for jf in rec.get("joint_fits", []):
        tid = int(jf["track_id"])
        src = images.asset_path(run_path, jf.get("strip"))
        img = images.read_rgb(src) if src else None
        res = [v["residual"] for v in jf.get("views") or [] if v.get("residual") is not None]
        rows.append({"track": tid, "frames": jf.get("frames", []), "views": len(jf.get("views") or []),
                     "residual": float(np.median(res)) if res else None, "fitted": jf.get("fitted", True),
                     "strip": None if img is None else "../assets/" + _jpeg(assets / f"joint_{frame:06d}_t{tid:04d}.jpg", img)})
    return rows


def _write_pages(root: Path, run_path: Path, records: Mapping[int, Mapping], tl, inputs, tracker_cfg: Mapping[str, Any],
                 progress: bool, mosaic_width: int | None) -> None:
    labels = tuple(tracker_cfg["labels"]) if tracker_cfg.get("labels") else None
    min_score = tracker_cfg.get("min_score")
    assets = root / "assets"
    assets.mkdir(parents=True)
    (root / "frames").mkdir()
    last_fit: dict[int, tuple[int, Mapping]] = {}  # track id -> (frame, fit) of its last match
    written: dict[tuple[int, int], dict[str, str | None]] = {}  # (frame, detection) -> asset names of its patches
    frames = tl.frames
    it = frames
    if progress:
        from tqdm import tqdm

        it = tqdm(frames, desc="report", unit="frame")
    for f in it:
        rec = records[f]
        cams = rec.get("cameras", [])
        full = max((int(c["width"]) for c in cams), default=0)  # the cameras' own size
        per = mosaic_width or min(pages.PAGE_WIDTH // max(1, min(3, len(cams))), full or pages.PAGE_WIDTH)
        mosaic = images.camera_mosaic(rec, run_path, width=per)
        _jpeg(assets / f"mosaic_{f:06d}.jpg", mosaic)
        if full > per:  # a click opens the cameras at their own size
            _jpeg(assets / f"mosaic_full_{f:06d}.jpg", images.camera_mosaic(rec, run_path, width=full), quality=70)
        thumb_w = 240
        _jpeg(assets / f"thumb_{f:06d}.jpg", cv2.resize(mosaic, (thumb_w, max(1, mosaic.shape[0] * thumb_w // mosaic.shape[1])),
                                                         interpolation=cv2.INTER_AREA), quality=70)
        gt = None if inputs.gt is None else inputs.gt.get(f)
        atomic_write_bytes(assets / f"bev_{f:06d}.png", images.bev_png(records, f, gt))
        fit_of = {fit.get("detection_index"): fit for fit in rec.get("fits", [])}
        track_of = {t.get("detection_index"): int(t["track_id"]) for t in rec.get("tracks", [])
                    if t.get("detection_index") is not None}
        objects = []
        for det, fit in sorted(fit_of.items(), key=lambda kv: kv[0]):
            stem = f"{f:06d}_d{int(det):03d}"
            strip = images.object_strip(fit, run_path)
            losses = [x.get("total") if isinstance(x, dict) else x for x in fit.get("losses") or []]
            photo, mask = images.asset_path(run_path, fit.get("patch_photo")), images.asset_path(run_path, fit.get("mask"))
            written[(f, det)] = {"render": _patch(images.asset_path(run_path, fit.get("patch_render")),
                                                  assets / f"render_{stem}.jpg", photo=photo, mask=mask),
                                 "photo": _patch(photo, assets / f"photo_{stem}.jpg")}
            caption = (f"{len(losses) - 1} steps, loss {losses[0]:.3f} -> {losses[-1]:.3f}" if len(losses) > 1 and
                       None not in (losses[0], losses[-1]) else "")
            objects.append({"detection": det, "track": track_of.get(det), "caption": caption, "loss_svg": images.loss_svg(losses),
                            "strip": None if strip is None else "../assets/" + _jpeg(assets / f"strip_{stem}.jpg", strip)})
        rows = []
        for t in rec.get("tracks", []):
            tid, det = int(t["track_id"]), t.get("detection_index")
            fit = fit_of.get(det) if det is not None else None
            prev = last_fit.get(tid)
            row = {"track_id": tid, "state": t.get("state", "-"), "detection": det, "affinity": t.get("affinity"),
                   "reason": _track_reason(t, fit is not None),
                   "latent_distance": latent_distance(fit, prev[1]) if fit and prev else None}
            prev_render = written[(prev[0], prev[1]["detection_index"])]["render"] if prev is not None else None
            photo = written[(f, det)]["photo"] if fit is not None else None
            row.update({k: f"../assets/{v}" for k, v in (("prev_render", prev_render), ("photo", photo)) if v})
            rows.append(row)
            if fit is not None and t.get("state") in ("tracked", "new"):
                last_fit[tid] = (f, fit)
        big = f"../assets/mosaic_full_{f:06d}.jpg" if (assets / f"mosaic_full_{f:06d}.jpg").is_file() else None
        html = pages.frame_html(f, frames, (f"../assets/mosaic_{f:06d}.jpg", big), f"../assets/bev_{f:06d}.png",
                                pages.decisions_html(rows, _unmatched(rec, labels, min_score)),
                                pages.objects_html(objects) + pages.joint_html(_joint_rows(rec, run_path, assets, f)))
        atomic_write_text(root / pages.frame_page(f), html)
