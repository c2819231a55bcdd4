"""In-memory textured triangle mesh: what the prior exports and the Blender layer imports."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class TexturedMesh:
    """A triangle mesh with one UV set and one texture image.

    ``vertices`` (V, 3) float32 in the object's canonical frame (x forward, z up, metres or
    normalised units as the producer documents); ``faces`` (F, 3) int32 indices into
    ``vertices``; ``uvs`` (V, 2) float32 in [0, 1] with v up (OpenGL/Blender convention),
    one per vertex (seams are split vertices); ``texture`` (H, W, 3) uint8 RGB, row 0 at the top.
    ``vertex_colors`` (V, 3) float32 in [0, 1] is optional. ``face_parts`` (F,) int, optional: each face's part,
    an index into ``part_names`` (the generative prior's parts, e.g. paint, glass, tyre; renderers give each part
    its material). ``smooth``: the faces sample a smooth surface (a generated car), so renderers shade them with
    interpolated vertex normals; False for flat-sided meshes (boxes). ``emissive``: the texture already holds the
    scene's light (a photo texture, :mod:`blinr.photo_texture`), so renderers draw its colours as they are
    (emission), not lit a second time.
    """

    vertices: np.ndarray
    faces: np.ndarray
    uvs: np.ndarray | None = None
    texture: np.ndarray | None = None
    vertex_colors: np.ndarray | None = None
    name: str = "mesh"
    face_parts: np.ndarray | None = None
    part_names: tuple[str, ...] | None = None
    smooth: bool = False
    emissive: bool = False

    def __post_init__(self) -> None:
        self.vertices = np.asarray(self.vertices, dtype=np.float32)
        self.faces = np.asarray(self.faces, dtype=np.int32)
        if self.vertices.ndim != 2 or self.vertices.shape[1] != 3:
            raise ValueError(f"{self.name}: vertices must be (V, 3), got {self.vertices.shape}")
        if self.faces.ndim != 2 or self.faces.shape[1] != 3:
            raise ValueError(f"{self.name}: faces must be (F, 3), got {self.faces.shape}")
        if len(self.faces) and (self.faces.min() < 0 or self.faces.max() >= len(self.vertices)):
            raise ValueError(f"{self.name}: face index out of range [0, {len(self.vertices)})")
        if self.uvs is not None:
            self.uvs = np.asarray(self.uvs, dtype=np.float32)
            if self.uvs.shape != (len(self.vertices), 2):
                raise ValueError(f"{self.name}: uvs must be (V, 2) = ({len(self.vertices)}, 2), got {self.uvs.shape}")
        if (self.face_parts is None) != (self.part_names is None):
            raise ValueError(f"{self.name}: face_parts and part_names go together")
        if self.face_parts is not None:
            self.face_parts = np.asarray(self.face_parts, dtype=np.int32)
            self.part_names = tuple(self.part_names)
            if self.face_parts.shape != (len(self.faces),) or (
                    len(self.faces) and not 0 <= self.face_parts.min() <= self.face_parts.max() < len(self.part_names)):
                raise ValueError(f"{self.name}: face_parts must be (F,) = ({len(self.faces)},) indices into "
                                 f"{len(self.part_names)} part names")
        if self.texture is not None:
            self.texture = np.asarray(self.texture)
            if self.texture.ndim != 3 or self.texture.shape[2] != 3 or self.texture.dtype != np.uint8:
                raise ValueError(f"{self.name}: texture must be (H, W, 3) uint8, got {self.texture.shape} {self.texture.dtype}")


def welded_vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) unit normals of a smooth surface whose vertices may be split at UV seams: area-weighted face normals
    summed over every copy of a position (positions equal to 1e-6), so that copies on both sides of a seam get
    the same normal and the seam does not show as a crease."""
    v = np.asarray(vertices, np.float64)
    unique, pos = np.unique(np.round(v, 6), axis=0, return_inverse=True)
    pos = pos.reshape(-1)
    f = np.asarray(faces, np.int64)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # area-weighted
    acc = np.zeros((len(unique), 3))
    for k in range(3):
        np.add.at(acc, pos[f[:, k]], fn)
    n = acc[pos]
    return (n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)).astype(np.float32)
