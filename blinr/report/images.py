"""The report's pictures, from frame records (``docs/run_format.md``) and the patches a run folder holds.

- :func:`camera_mosaic`: every camera of a frame, the fitted renders composited over the photo and the
  reported tracks' 3D boxes in their track colours (the paper's Fig. 5);
- :func:`bev_png`: a bird's-eye view (world x / y, metres) with GT, detections, fitted boxes and tracks
  with their history (matplotlib);
- :func:`object_strip`: one fit's photo patch beside its renders at each optimisation stage;
- :func:`loss_svg`: a fit's total loss per step as a small inline SVG.

Images are RGB uint8 arrays; boxes BOX7 in the world; cameras OpenCV (``blinr.scene.Camera``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import cv2
import numpy as np

from blinr.frames import box7_corners
from blinr.overlay import draw_tracks, png_figure, tile_cameras, track_colour
from blinr.scene import Camera

RENDER_ALPHA = 0.85  # opacity of a fitted render over the photo


def read_rgb(path: Path) -> np.ndarray | None:
    """An image file as RGB uint8, or None when it is missing or unreadable."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR) if path.is_file() else None
    return None if img is None else np.ascontiguousarray(img[:, :, ::-1])


def asset_path(run_path: Path, rel: str | None) -> Path | None:
    """A path stored in a frame record: absolute as it is, else relative to the run folder."""
    if not rel:
        return None
    p = Path(rel)
    return p if p.is_absolute() else run_path / p


def _placeholder(width: int, height: int, text: str) -> np.ndarray:
    img = np.full((height, width, 3), 60, np.uint8)
    cv2.putText(img, text, (8, height // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (230, 230, 230), 1, cv2.LINE_AA)
    return img


def composite_fits(photo: np.ndarray, fits: Sequence[Mapping], run_path: Path) -> np.ndarray:
    """``photo`` with each fit's render (its ``patch_render`` where its ``mask`` is set) pasted into its
    ``patch_box`` (x0, y0, x1, y1 in the photo's pixels)."""
    out = photo.copy()
    h, w = out.shape[:2]
    for fit in fits:
        render, mask, box = asset_path(run_path, fit.get("patch_render")), asset_path(run_path, fit.get("mask")), \
            fit.get("patch_box")
        if render is None or mask is None or box is None:
            continue
        rgb, m = read_rgb(render), cv2.imread(str(mask), cv2.IMREAD_GRAYSCALE) if mask.is_file() else None
        if rgb is None or m is None:
            continue
        x0, y0, x1, y1 = (float(v) for v in box)
        if x1 - x0 < 2 or y1 - y0 < 2:
            continue
        # the patch covers the window [x0, x1) x [y0, y1); paste the part inside the photo
        size = (max(1, int(round(x1 - x0))), max(1, int(round(y1 - y0))))
        rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_LINEAR)
        a = cv2.resize(m, size, interpolation=cv2.INTER_LINEAR).astype(np.float32)[..., None] / 255.0 * RENDER_ALPHA
        ix0, iy0 = int(round(x0)), int(round(y0))
        sx0, sy0 = max(0, -ix0), max(0, -iy0)
        dx0, dy0 = max(0, ix0), max(0, iy0)
        dx1, dy1 = min(w, ix0 + size[0]), min(h, iy0 + size[1])
        if dx1 <= dx0 or dy1 <= dy0:
            continue
        sl = (slice(dy0, dy1), slice(dx0, dx1))
        src = (slice(sy0, sy0 + dy1 - dy0), slice(sx0, sx0 + dx1 - dx0))
        out[sl] = (out[sl] * (1 - a[src]) + rgb[src] * a[src]).astype(np.uint8)
    return out


def camera_view(rec: Mapping, cam: Mapping, run_path: Path, width: int) -> np.ndarray:
    """One camera of a frame record at ``width`` pixels: photo, fitted renders, reported track boxes."""
    height = max(1, int(round(width * cam["height"] / cam["width"])))
    path = Path(cam["image_path"]) if cam.get("image_path") else None
    photo = read_rgb(path) if path is not None else None
    if photo is None:
        return _placeholder(width, height, f"{cam['name']}: image not found")
    fits = [f for f in rec.get("fits", []) if f.get("camera") == cam["name"]]
    img = composite_fits(photo, fits, run_path)
    s = width / img.shape[1]
    img = cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)
    K = np.asarray(cam["K"], float).copy()
    K[:2] *= s
    K[:2, 2] += 0.5 * s - 0.5  # pixel centres: (0, 0) is the centre of the top-left pixel at both sizes
    small = Camera(cam["name"], K, np.asarray(cam["T_world_to_cam"], float), width, height)
    tracks = [(int(t["track_id"]), t["box"]) for t in rec.get("tracks", []) if t.get("reported")]
    img = draw_tracks(img, small, tracks, thickness=1 + width // 2400)  # thin: outline the car, not hide it
    (tw, th), _ = cv2.getTextSize(cam["name"], cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)
    cv2.rectangle(img, (2, 2), (10 + tw, 8 + th), (0, 0, 0), -1)
    cv2.putText(img, cam["name"], (6, 4 + th), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def camera_mosaic(rec: Mapping, run_path: Path, width: int = 400, columns: int = 3) -> np.ndarray:
    """Every camera of ``rec`` (nuScenes' layout first, :data:`blinr.overlay.MOSAIC_ORDER`), ``width`` pixels
    each, ``columns`` per row."""
    cams = rec.get("cameras", [])
    if not cams:
        return _placeholder(width, width // 2, "no cameras in this record")
    return tile_cameras([(c["name"], camera_view(rec, c, run_path, width)) for c in cams], columns)


def _outline(ax, box, **kw) -> None:
    c = box7_corners(np.asarray(box, float)[None])[0][:4, :2]
    ax.plot(np.r_[c[:, 0], c[:1, 0]], np.r_[c[:, 1], c[:1, 1]], **kw)


def sigma_ellipse(centre: Sequence[float], cov_xy: Sequence[Sequence[float]], k: float = 2.0, n: int = 48) -> np.ndarray:
    """(n, 2) points of the k-sigma ellipse of a bird's-eye covariance (m^2) about ``centre``: every point has
    squared Mahalanobis distance k^2."""
    w, v = np.linalg.eigh(np.asarray(cov_xy, dtype=float))
    a = np.linspace(0.0, 2.0 * np.pi, n)
    unit = np.stack([np.cos(a), np.sin(a)], 1)
    return np.asarray(centre, dtype=float)[:2] + k * (unit * np.sqrt(np.clip(w, 0.0, None))) @ v.T


def bev_frame(rec: Mapping, centre: np.ndarray, radius: float = 50.0, margin: float = 6.0) -> tuple[np.ndarray, float]:
    """The square (centre, half size in metres) a bird's-eye view shows: the camera and the reported tracks and fits,
    with ``margin`` around; the detections when there are none; never more than ``radius`` around the camera."""
    boxes = [t["box"] for t in rec.get("tracks", []) if t.get("reported")] + [f["box"] for f in rec.get("fits", [])]
    if not boxes:
        boxes = [d["box"] for d in rec.get("detections", [])]
    pts = [np.asarray(centre, float)]
    pts += [np.asarray(b[:2], float) for b in boxes if np.hypot(*(np.asarray(b[:2], float) - centre)) <= radius]
    pts = np.array(pts)
    lo, hi = pts.min(0) - margin, pts.max(0) + margin
    half = min(radius, max(10.0, float((hi - lo).max()) / 2))
    return (lo + hi) / 2, half


def bev_title(rec: Mapping, frame: int, gt: Sequence | None) -> str:
    """The bird's-eye view's title: what it draws, and only that."""
    reported = [t for t in rec.get("tracks", []) if t.get("reported")]
    drawn = [("GT black", bool(gt)), ("detections grey", bool(rec.get("detections"))), ("fits dashed", bool(rec.get("fits"))),
             ("tracks coloured", bool(reported))]
    title = f"frame {frame}: " + ", ".join([k for k, on in drawn if on] + ["camera red"])
    if any(t.get("motion") for t in reported):
        title += "\nfused centres: 2-sigma ellipses, P = parked; x: each track's detections"
    return title


def track_trail(records: Mapping[int, Mapping], frames: Sequence[int], track_id: int) -> tuple[np.ndarray, np.ndarray]:
    """A track's bird's-eye trail over ``frames``: its reported centres (N, 2) and the centres of the detections it
    was matched to (M, 2): the refined trajectory beside what the detector said."""
    path, seen = [], []
    for i in frames:
        rec = records[i]
        t = next((u for u in rec.get("tracks", []) if int(u["track_id"]) == track_id), None)
        if t is None:
            continue
        path.append(np.asarray(t["box"][:2], float))
        det = t.get("detection_index")
        if det is not None and 0 <= int(det) < len(rec.get("detections", [])):
            seen.append(np.asarray(rec["detections"][int(det)]["box"][:2], float))
    return np.array(path).reshape(-1, 2), np.array(seen).reshape(-1, 2)


def bev_png(records: Mapping[int, Mapping], frame: int, gt: Sequence[tuple[str, np.ndarray]] | None = None,
            history: int = 10, radius: float = 50.0, dpi: int = 100) -> bytes:
    """PNG bird's-eye view of ``frame``, framed on its tracks and fits (:func:`bev_frame`, at most ``radius`` metres
    around the first camera): GT (black), detections (grey), fitted boxes (dashed) and reported tracks in their
    colours with their last ``history`` centres and the detections they were matched to (x, :func:`track_trail`),
    the 2-sigma ellipse of each fused centre and P on parked ones (``tracks[].motion``); the title names what is
    drawn."""
    rec = records[frame]
    cams = rec.get("cameras", [])
    camera = np.linalg.inv(np.asarray(cams[0]["T_world_to_cam"], float))[:2, 3] if cams else np.zeros(2)
    centre, half = bev_frame(rec, camera, radius)
    with png_figure((6, 6), dpi) as (_, ax, out):
        for _, box in gt or []:
            _outline(ax, box, color="black", lw=1.0)
        for d in rec.get("detections", []):
            _outline(ax, d["box"], color="0.6", lw=0.6)
        track_of_det = {t.get("detection_index"): int(t["track_id"]) for t in rec.get("tracks", [])
                        if t.get("detection_index") is not None}
        for f in rec.get("fits", []):
            tid = track_of_det.get(f.get("detection_index"))
            col = "0.3" if tid is None else np.array(track_colour(tid)) / 255.0
            _outline(ax, f["box"], color=col, lw=0.8, ls="--")
        earlier = [i for i in sorted(records) if i <= frame][-history:]
        for t in rec.get("tracks", []):
            if not t.get("reported"):
                continue
            tid = int(t["track_id"])
            col = np.array(track_colour(tid)) / 255.0
            _outline(ax, t["box"], color=col, lw=1.6)
            path, seen = track_trail(records, earlier, tid)
            if len(path) > 1:
                ax.plot(*path.T, color=col, lw=1.0, alpha=0.7)
            if len(seen):
                ax.plot(*seen.T, ls="none", marker="x", ms=3.5, mew=0.8, color=col, alpha=0.7)
            motion = t.get("motion") or {}
            if motion.get("centre_cov_xy"):
                ax.plot(*sigma_ellipse(t["box"][:2], motion["centre_cov_xy"]).T, color=col, lw=0.7, alpha=0.8)
            label = f"{tid} P" if motion.get("mode") == "parked" else str(tid)
            ax.text(t["box"][0], t["box"][1], label, color=col, fontsize=7, clip_on=True)
        ax.plot(*camera, marker="^", color="red", ms=7)
        ax.set_xlim(centre[0] - half, centre[0] + half)
        ax.set_ylim(centre[1] - half, centre[1] + half)
        ax.set_aspect("equal")
        ax.set_xlabel("world x (m)")
        ax.set_ylabel("world y (m)")
        ax.set_title(bev_title(rec, frame, gt), fontsize=9)
    return out["png"]


def object_strip(fit: Mapping, run_path: Path, size: int = 96) -> np.ndarray | None:
    """The photo patch, then the render at each recorded optimisation stage (``patch_stages`` with
    ``stage_labels``; runs without them: the final render), each ``size`` pixels, labelled below."""
    tiles: list[tuple[str, np.ndarray]] = []
    photo = asset_path(run_path, fit.get("patch_photo"))
    img = read_rgb(photo) if photo else None
    if img is None:
        return None
    tiles.append(("photo", img))
    stages = asset_path(run_path, fit.get("patch_stages"))
    strip = read_rgb(stages) if stages else None
    labels = list(fit.get("stage_labels") or [])
    if strip is not None and labels:
        w = strip.shape[1] // len(labels)
        tiles += [(lab, strip[:, k * w:(k + 1) * w]) for k, lab in enumerate(labels)]
    else:
        final = asset_path(run_path, fit.get("patch_render"))
        rgb = read_rgb(final) if final else None
        if rgb is not None:
            tiles.append(("final", rgb))
    bar = 14
    out = np.full((size + bar, size * len(tiles), 3), 255, np.uint8)
    for k, (lab, t) in enumerate(tiles):
        out[:size, k * size:(k + 1) * size] = cv2.resize(t, (size, size), interpolation=cv2.INTER_AREA)
        cv2.putText(out, lab[:20], (k * size + 2, size + bar - 3), cv2.FONT_HERSHEY_SIMPLEX, 0.27, (0, 0, 0), 1, cv2.LINE_AA)
    return out


def loss_svg(values: Sequence[float], width: int = 300, height: int = 110) -> str:
    """Inline SVG line chart of ``values`` (a fit's total loss before each step and of the returned parameters),
    with axes: loss (its lowest and highest value) against the step."""
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], float)
    if len(v) < 2:
        return ""
    lo, hi = float(v.min()), float(v.max())
    span = hi - lo or 1.0
    x0, x1, y0, y1 = 46, width - 8, 8, height - 26  # plot area: left, right, top, bottom

    def xy(k: int, x: float) -> tuple[float, float]:
        return x0 + k * (x1 - x0) / (len(v) - 1), y1 - (x - lo) / span * (y1 - y0)

    pts = " ".join("{:.1f},{:.1f}".format(*xy(k, x)) for k, x in enumerate(v))
    mid = (y0 + y1) / 2
    ticks = "".join(f'<text x="{xy(k, lo)[0]:.1f}" y="{y1 + 12}" text-anchor="middle">{k}</text>' for k in range(len(v)))
    return (f'<svg class="loss" width="{width}" height="{height}" viewBox="0 0 {width} {height}" font-size="10">'
            f'<title>total loss per step: {v[0]:.3f} -> {v[-1]:.3f}</title>'
            f'<path d="M{x0},{y0}V{y1}H{x1}" fill="none" stroke="#444" stroke-width="1"/>'
            f'<text x="{x0 - 3}" y="{y0 + 4}" text-anchor="end">{hi:.3g}</text>'
            f'<text x="{x0 - 3}" y="{y1}" text-anchor="end">{lo:.3g}</text>'
            f'<text x="10" y="{mid:.0f}" transform="rotate(-90 10 {mid:.0f})" text-anchor="middle">loss</text>'
            f'{ticks}<text x="{(x0 + x1) / 2:.0f}" y="{height - 2}" text-anchor="middle">step</text>'
            f'<polyline fill="none" stroke="#c33" stroke-width="1.5" points="{pts}"/></svg>')
