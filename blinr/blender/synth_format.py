"""The synthetic benchmark's sequence folder (bpy-free reader/writer helpers).

Written by ``blinr synth`` (:mod:`blinr.blender.synth`): blinr's sequence format
(``docs/sequence_format.md``, format name ``blinr-synth``) plus instance masks and scene
parameters (``docs/synth_format.md``)::

    OUT/
      sequence.json            # name, seed, layout, lighting, instances, frames (cameras, ego pose, annotations)
      images/<cam>/NNNNNN.png  # Cycles renders, 8-bit sRGB
      masks/<cam>/NNNNNN.png   # 16-bit instance masks: value = mask id of the instance (0 = none)
      depth/<cam>/NNNNNN.npy   # float32 planar depth in metres (inf = sky), with --depth

:func:`read_sequence` returns a :class:`blinr.datasets.types.Sequence` (absolute image paths).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from blinr.datasets.types import Sequence

FORMAT = "blinr-synth"
FORMAT_VERSION = 1


def read_sequence(folder: str | Path) -> Sequence:
    """The sequence of a synth folder (``blinr.datasets.sequence.read_sequence`` reads the
    ``blinr-synth`` format as a blinr sequence; this keeps only the sequence)."""
    from blinr.datasets.sequence import read_sequence as read_blinr_sequence

    return read_blinr_sequence(folder)[0]


def read_mask(folder: str | Path, frame: dict, camera: str) -> np.ndarray:
    """The (H, W) uint16 instance mask of ``camera`` in a frame entry of sequence.json."""
    import cv2

    c = next(c for c in frame["cameras"] if c["name"] == camera)
    m = cv2.imread(str(Path(folder) / c["mask_path"]), cv2.IMREAD_UNCHANGED)
    if m is None:
        raise FileNotFoundError(f"{Path(folder) / c['mask_path']}: missing or unreadable")
    return m
