"""Overlays for people: track-coloured 3D boxes drawn over camera images, and MP4 writing.

Boxes are BOX7 in the world; cameras are :class:`blinr.scene.Camera` (OpenCV frame).
"""

from __future__ import annotations

import colorsys
import contextlib
import io
import itertools
from collections.abc import Iterable, Sequence
from pathlib import Path

import cv2
import numpy as np

from blinr.frames import box7_corners, transform_points
from blinr.io import atomic_write_bytes
from blinr.scene import Camera

BOX_EDGES = [(0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7)]


def track_colour(track_id: int) -> tuple[int, int, int]:
    """A stable, distinct RGB colour (0-255) for a track id (golden-ratio hue walk)."""
    h = (int(track_id) * 0.618033988749895) % 1.0
    r, g, b = colorsys.hsv_to_rgb(h, 0.85, 1.0)
    return int(r * 255), int(g * 255), int(b * 255)


def draw_box(image: np.ndarray, camera: Camera, box: Sequence[float], colour: tuple[int, int, int], label: str = "",
             thickness: int = 2, near: float = 0.1) -> np.ndarray:
    """Draw one BOX7 as a wireframe on an RGB uint8 image (in place); edges behind the camera are clipped."""
    corners = transform_points(camera.T_world_to_cam, box7_corners(np.asarray(box)[None])[0])
    for a, b in BOX_EDGES:
        pa, pb = corners[a].copy(), corners[b].copy()
        if pa[2] < near and pb[2] < near:
            continue
        if pa[2] < near or pb[2] < near:  # clip the segment to the near plane
            t = (near - pa[2]) / (pb[2] - pa[2])
            q = pa + t * (pb - pa)
            pa, pb = (q, pb) if pa[2] < near else (pa, q)
        ua = camera.K @ pa
        ub = camera.K @ pb
        p0 = (int(round(ua[0] / ua[2])), int(round(ua[1] / ua[2])))
        p1 = (int(round(ub[0] / ub[2])), int(round(ub[1] / ub[2])))
        cv2.line(image, p0, p1, colour, thickness, cv2.LINE_AA)
    if label:
        top = corners[4:][corners[4:, 2] > near]
        if len(top):
            uv = (camera.K @ top.T).T
            uv = uv[:, :2] / uv[:, 2:3]
            put_label(image, label, (uv[:, 0].min(), uv[:, 1].min() - 4), colour)
    return image


def put_label(image: np.ndarray, text: str, xy: Sequence[float], colour: tuple[int, int, int], scale: float = 0.5) -> None:
    """Draw ``text`` (in place) with its lower left corner at ``xy`` in ``colour`` on a dark outline, moved as little
    as needed to lie wholly inside the image (a label of a box at the image's edge stays readable)."""
    thick = max(1, int(round(scale * 2)))
    (w, h), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, thick)
    pad = thick + 1
    x = int(round(min(max(float(xy[0]), pad), image.shape[1] - w - pad)))
    y = int(round(min(max(float(xy[1]), h + pad), image.shape[0] - base - pad)))
    cv2.putText(image, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), thick + 2, cv2.LINE_AA)
    cv2.putText(image, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, scale, colour, thick, cv2.LINE_AA)


def draw_tracks(image: np.ndarray, camera: Camera, tracks: Iterable[tuple[int, Sequence[float]]], thickness: int = 2
                ) -> np.ndarray:
    """Copy of ``image`` with every ``(track_id, box)`` drawn in its track colour and labelled with its id."""
    out = np.ascontiguousarray(image.copy())
    for track_id, box in tracks:
        draw_box(out, camera, box, track_colour(track_id), label=str(track_id), thickness=thickness)
    return out


def write_mp4(frames: Iterable[np.ndarray], path: str | Path, fps: float = 5.0) -> Path:
    """Write RGB uint8 frames (all the same size) as an MP4 (mp4v), atomically. ``frames`` may be
    any iterable (e.g. a generator reading them from disk), so a long video need not be held in memory."""
    path = Path(path)
    it = iter(frames)
    first = next(it, None)
    if first is None:
        raise ValueError(f"{path}: no frames to write")
    h, w = first.shape[:2]
    tmp = path.with_name(f".{path.stem}.tmp.mp4")
    writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    if not writer.isOpened():
        raise RuntimeError(f"{path}: OpenCV could not open an MP4 writer")
    try:
        for f in itertools.chain([first], it):
            if f.shape[:2] != (h, w):
                raise ValueError(f"{path}: frame size {f.shape[:2]} differs from the first frame's {(h, w)}")
            writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    finally:
        writer.release()
    data = tmp.read_bytes()
    tmp.unlink()
    return atomic_write_bytes(path, data)


#: nuScenes' camera layout for mosaics (front row, back row); other cameras follow in the given order
MOSAIC_ORDER = ("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT")


def tile_cameras(views: Sequence[tuple[str, np.ndarray]], columns: int = 3) -> np.ndarray:
    """One RGB image of ``(camera name, image)`` views, :data:`MOSAIC_ORDER` first, ``columns`` per row (cells
    as large as the largest view; smaller views sit top-left on black)."""
    if not views:
        raise ValueError("tile_cameras: no views")
    order = sorted(views, key=lambda nv: MOSAIC_ORDER.index(nv[0]) if nv[0] in MOSAIC_ORDER else len(MOSAIC_ORDER))
    h = max(v.shape[0] for _, v in order)
    w = max(v.shape[1] for _, v in order)
    cols = min(columns, len(order))
    rows = -(-len(order) // cols)
    out = np.zeros((rows * h, cols * w, 3), np.uint8)
    for k, (_, v) in enumerate(order):
        r, c = divmod(k, cols)
        out[r * h: r * h + v.shape[0], c * w: c * w + v.shape[1]] = v[..., :3]
    return out


@contextlib.contextmanager
def png_figure(figsize: tuple[float, float], dpi: int = 100):
    """A matplotlib (Agg) figure and axes to draw on; on leaving, ``out["png"]`` holds the figure as PNG bytes
    and the figure is closed (also on an error)::

        with png_figure((5, 5)) as (fig, ax, out):
            ax.plot(...)
        data = out["png"]
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=figsize, dpi=dpi)
    out = {"png": b""}
    try:
        yield fig, ax, out
        fig.tight_layout()
        buf = io.BytesIO()
        fig.savefig(buf, format="png")
        out["png"] = buf.getvalue()
    finally:
        plt.close(fig)
