"""The replay's decisions over time, without Blender (bpy-free): what :func:`blinr.blender.scene.build_scene`
keys into the animated scene.

For a run's frames (:class:`blinr.scene.Scene` each): the scene's frame rate from the timestamps, and per
object key (a track id, or ``("object", frame, object_id)`` for an untracked fit) its poses with the yaw
unwrapped over time (no spin of 2 pi between frames), the frames it is present in, which fitted mesh shows at
each frame (a track keeps its last mesh until a new fit brings another), its object-index pass and its colour.
World frame, metres, radians (``blinr.frames``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from blinr.scene import Scene, SceneObject

DEFAULT_FPS = 10.0  # a single frame, or timestamps that do not increase


def object_key(frame: Scene, obj: SceneObject):
    """The track id, or ``("object", frame index, object id)`` for an object of no track."""
    return int(obj.track_id) if obj.track_id is not None else ("object", frame.frame_index, obj.object_id)


def frame_rate(timestamps: Sequence[float], indices: Sequence[int]) -> float:
    """Frames per second of frames ``indices`` at ``timestamps`` (seconds): 1 / the mean step."""
    if len(timestamps) < 2:
        return DEFAULT_FPS
    dt = (timestamps[-1] - timestamps[0]) / max(1, indices[-1] - indices[0])
    return 1.0 / dt if dt > 0 else DEFAULT_FPS


@dataclass
class KeyTimeline:
    """One object key over the run: ``poses`` (frame, centre (3,), unwrapped yaw, scale) in frame order,
    ``present`` frames, ``mesh_frames`` the frames whose fit brings a new mesh (the same mesh object on later
    frames, a joint fit's car, is drawn on), ``shown[frame]`` the frame of the mesh visible then (absent: none
    yet), ``pass_index`` (object-index pass: 1 + track id or object id) and ``color_id`` (what the colour is
    derived from)."""

    key: object
    name: str
    tracked: bool
    first: SceneObject
    poses: list[tuple[int, np.ndarray, float, float]] = field(default_factory=list)
    present: set[int] = field(default_factory=set)
    mesh_frames: list[int] = field(default_factory=list)
    shown: dict[int, int] = field(default_factory=dict)
    pass_index: int = 0
    color_id: int = 0


@dataclass
class ReplayTimeline:
    frames: list[int]
    fps: int  # rounded, at least 1
    keys: list[KeyTimeline]

    @property
    def animated(self) -> bool:
        return len(self.frames) > 1


def replay_timeline(frames: Sequence[Scene], index_by: str = "auto") -> ReplayTimeline:
    """The timeline of ``frames`` (in order). ``index_by``: the pass index from the "track" id, the "object" id,
    or "auto" (the track id where there is one)."""
    if index_by not in ("auto", "track", "object"):
        raise ValueError(f"index_by must be 'auto', 'track' or 'object', got {index_by!r}")
    seen: dict = {}
    for f in frames:
        for o in f.objects:
            seen.setdefault(object_key(f, o), []).append((f.frame_index, o))
    keys = []
    for key, seq in seen.items():
        tracked = not isinstance(key, tuple)
        first = seq[0][1]
        k = KeyTimeline(key=key, name=f"track_{key:04d}" if tracked else f"object_f{key[1]:06d}_{key[2]:03d}",
                        tracked=tracked, first=first, present={fi for fi, _ in seq})
        yaws = np.unwrap([float(o.box[6]) for _, o in seq])
        k.poses = [(fi, np.asarray(o.box[:3], float), float(yaw), float(o.scale)) for (fi, o), yaw in zip(seq, yaws, strict=True)]
        current, drawn = None, None
        for fi, o in seq:
            if o.mesh is not None and o.mesh is not drawn:  # a new mesh (one drawn on: a joint fit's car, kept)
                current, drawn = fi, o.mesh
                k.mesh_frames.append(fi)
            if current is not None:
                k.shown[fi] = current
        by_object = index_by == "object" or (index_by == "auto" and not tracked)
        k.pass_index = 1 + int(first.object_id) if by_object or not tracked else 1 + int(key)
        k.color_id = int(key) if tracked else int(first.object_id)
        keys.append(k)
    fps = frame_rate([f.timestamp for f in frames], [f.frame_index for f in frames])
    return ReplayTimeline(frames=[f.frame_index for f in frames], fps=max(1, int(round(fps))), keys=keys)
