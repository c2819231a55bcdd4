"""The synthetic benchmark's sequence folder (bpy-free reader/writer helpers).

Written by ``blinr synth`` (:mod:`blinr.blender.synth`); until the tracking side defines blinr's own
sequence format in ``blinr.datasets``, this is a documented JSON close to docs/architecture.md
(``docs/synth_format.md``)::

    OUT/
      sequence.json            # name, seed, layout, lighting, instances, frames (cameras, ego pose, annotations)
      images/<cam>/NNNNNN.png  # Cycles renders, 8-bit sRGB
      masks/<cam>/NNNNNN.png   # 16-bit instance masks: value = mask id of the instance (0 = none)
      depth/<cam>/NNNNNN.npy   # float32 planar depth in metres (inf = sky), with --depth

:func:`read_sequence` returns a :class:`blinr.datasets.types.Sequence` (absolute image paths).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from blinr.datasets.types import Annotation, Frame, Sequence
from blinr.scene import Camera

FORMAT = "blinr-synth"
FORMAT_VERSION = 1


def read_sequence(folder: str | Path) -> Sequence:
    folder = Path(folder)
    path = folder / "sequence.json"
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: missing (not a blinr synth sequence folder)") from None
    if doc.get("format") != FORMAT:
        raise ValueError(f"{path}: format {doc.get('format')!r} is not {FORMAT!r}")
    frames = []
    for f in doc["frames"]:
        cams = [Camera(c["name"], np.asarray(c["K"]), np.asarray(c["T_world_to_cam"]), int(c["width"]), int(c["height"]),
                       folder / c["image_path"] if c.get("image_path") else None) for c in f["cameras"]]
        anns = [Annotation(np.asarray(a["box"], float), a["label"], str(a["instance_id"]), int(a.get("num_pts", -1)),
                           int(a.get("visibility", -1))) for a in f["annotations"]]
        frames.append(Frame(int(f["index"]), float(f["timestamp"]), str(f["token"]), cams, np.asarray(f["T_ego_to_world"]), anns))
    return Sequence(doc["name"], frames)


def read_mask(folder: str | Path, frame: dict, camera: str) -> np.ndarray:
    """The (H, W) uint16 instance mask of ``camera`` in a frame entry of sequence.json."""
    import cv2

    c = next(c for c in frame["cameras"] if c["name"] == camera)
    m = cv2.imread(str(Path(folder) / c["mask_path"]), cv2.IMREAD_UNCHANGED)
    if m is None:
        raise FileNotFoundError(f"{Path(folder) / c['mask_path']}: missing or unreadable")
    return m
