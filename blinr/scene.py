"""Object-centric scene graph (bpy-free, as in Kubric): cameras and objects of one frame.

The Blender layer (:mod:`blinr.blender`) and the differentiable renderer read the same graph.
Frames and box layout: see :mod:`blinr.frames` (world z up, OpenCV cameras, BOX7 boxes).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from blinr.frames import obj_to_world
from blinr.mesh import TexturedMesh


@dataclass
class Camera:
    """A pinhole camera: OpenCV intrinsics ``K`` (3, 3) in pixels (principal point in pixel
    coordinates with (0, 0) at the centre of the top-left pixel), ``T_world_to_cam`` (4, 4)
    mapping world points into the OpenCV camera frame, and the image size in pixels."""

    name: str
    K: np.ndarray
    T_world_to_cam: np.ndarray
    width: int
    height: int
    image_path: Path | None = None

    def __post_init__(self) -> None:
        self.K = np.asarray(self.K, dtype=float)
        self.T_world_to_cam = np.asarray(self.T_world_to_cam, dtype=float)
        where = f"camera {self.name!r}" + (f" ({self.image_path})" if self.image_path else "")
        if self.K.shape != (3, 3) or not np.isfinite(self.K).all() or self.K[0, 0] <= 0 or self.K[1, 1] <= 0:
            raise ValueError(f"{where}: field 'K' (intrinsics) must be a finite 3x3 matrix with positive focal lengths")
        if abs(np.linalg.det(self.K)) < 1e-9 * abs(self.K[0, 0] * self.K[1, 1]):
            raise ValueError(f"{where}: field 'K' (intrinsics) is singular: {self.K.tolist()}")
        if self.T_world_to_cam.shape != (4, 4) or not np.isfinite(self.T_world_to_cam).all():
            raise ValueError(f"{where}: T_world_to_cam must be a finite 4x4 matrix")
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"{where}: image size must be positive, got {self.width}x{self.height}")

    @property
    def T_cam_to_world(self) -> np.ndarray:
        return np.linalg.inv(self.T_world_to_cam)


_AS_GIVEN = object()


def camera_record(cam: Camera, image_path: str | None | object = _AS_GIVEN) -> dict:
    """The JSON record of a camera, the one layout of run folders, sequence folders and ``blinr synth``: ``name``,
    ``K`` (OpenCV, 3x3), ``T_world_to_cam`` (4x4), ``width``, ``height``, ``image_path`` (the camera's own, as a
    string, unless one is given: e.g. relative to the folder that holds the record)."""
    if image_path is _AS_GIVEN:
        image_path = None if cam.image_path is None else str(cam.image_path)
    return {"name": cam.name, "K": np.asarray(cam.K).tolist(), "T_world_to_cam": np.asarray(cam.T_world_to_cam).tolist(),
            "width": int(cam.width), "height": int(cam.height), "image_path": image_path}


@dataclass
class SceneObject:
    """One object: its BOX7 box in the world (centre, l, w, h, yaw), the scale ``scale`` that
    maps the prior's canonical (normalised) frame to metres, and the generator latents in W
    space. ``detection_index`` points at the detection it came from; ``track_id`` is set by
    the tracker."""

    object_id: int
    box: np.ndarray
    scale: float = 1.0
    w_shape: np.ndarray | None = None
    w_texture: np.ndarray | None = None
    label: str = "car"
    score: float = 1.0
    detection_index: int | None = None
    track_id: int | None = None
    mesh: TexturedMesh | None = None

    def __post_init__(self) -> None:
        self.box = np.asarray(self.box, dtype=float)
        if self.box.shape != (7,) or not np.isfinite(self.box).all():
            raise ValueError(f"object {self.object_id}: box must be 7 finite numbers (x, y, z, l, w, h, yaw)")
        if (self.box[3:6] <= 0).any():
            raise ValueError(f"object {self.object_id}: box size (l, w, h) must be positive, got {self.box[3:6]}")

    @property
    def T_obj_to_world(self) -> np.ndarray:
        return obj_to_world(self.box)

    def canonical_to_camera(self, camera: Camera) -> np.ndarray:
        """4x4 map from the prior's canonical frame to ``camera`` (inverse of the paper's
        T_cp = diag(1/s) T_p T_c^-1, Eq. 1)."""
        return camera.T_world_to_cam @ self.T_obj_to_world @ np.diag([self.scale, self.scale, self.scale, 1.0])


@dataclass
class Scene:
    """All cameras and objects of one frame (timestamp in seconds)."""

    frame_index: int
    timestamp: float
    cameras: list[Camera] = field(default_factory=list)
    objects: list[SceneObject] = field(default_factory=list)

    def camera(self, name: str) -> Camera:
        for cam in self.cameras:
            if cam.name == name:
                return cam
        raise KeyError(f"frame {self.frame_index}: no camera named {name!r} (have {[c.name for c in self.cameras]})")
