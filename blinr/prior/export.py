"""Export of generated cars: xatlas UVs, texture baked from the texture field, GLB and OBJ/MTL/PNG.

GET3D's export path: parametrise the extracted mesh with xatlas, rasterise the UV triangles into a
texture image, query the texture field at the 3-D point of every covered texel, dilate the colours
into the empty texels (nearest filled texel), then write through trimesh. OBJ side files are named
after the OBJ (``NAME.mtl``, ``NAME.png``, material ``NAME``), so several exports can share a folder
(trimesh's defaults ``material.mtl`` / ``material_0.png`` would collide).
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

from blinr.mesh import TexturedMesh


def uv_unwrap(vertices: np.ndarray, faces: np.ndarray):
    """xatlas parametrisation: (vmapping (V',), faces (F, 3), uvs (V', 2) in [0, 1])."""
    import xatlas

    vmapping, indices, uvs = xatlas.parametrize(np.asarray(vertices, np.float32), np.asarray(faces, np.uint32))
    return vmapping.astype(np.int64), indices.astype(np.int64), uvs.astype(np.float32)


def rasterize_uv(uvs: np.ndarray, faces: np.ndarray, size: int):
    """Triangle index (H, W) (-1 = empty) and barycentrics (H, W, 3) of every texel centre.

    Texel (row, col) has centre u = (col + 0.5) / W, v = 1 - (row + 0.5) / H (v up, row 0 at the top)."""
    import cv2

    H = W = int(size)
    tri_img = np.full((H, W), -1, np.int32)
    px = np.stack([uvs[:, 0] * W - 0.5, (1.0 - uvs[:, 1]) * H - 0.5], 1)  # continuous texel coordinates
    shift = 4
    pts = np.round(px * (1 << shift)).astype(np.int32)
    for i, f in enumerate(faces):
        cv2.fillConvexPoly(tri_img, pts[f], int(i), lineType=cv2.LINE_8, shift=shift)
    rows, cols = np.nonzero(tri_img >= 0)
    t = tri_img[rows, cols]
    a, b, c = px[faces[t, 0]], px[faces[t, 1]], px[faces[t, 2]]
    p = np.stack([cols, rows], 1).astype(np.float64)
    v0, v1, v2 = b - a, c - a, p - a
    d00, d01, d11 = (v0 * v0).sum(1), (v0 * v1).sum(1), (v1 * v1).sum(1)
    d20, d21 = (v2 * v0).sum(1), (v2 * v1).sum(1)
    den = d00 * d11 - d01 * d01
    den = np.where(np.abs(den) < 1e-12, 1e-12, den)
    w1 = (d11 * d20 - d01 * d21) / den
    w2 = (d00 * d21 - d01 * d20) / den
    bary = np.clip(np.stack([1 - w1 - w2, w1, w2], 1), 0, 1)
    bary /= bary.sum(1, keepdims=True)
    out = np.zeros((H, W, 3), np.float32)
    out[rows, cols] = bary
    return tri_img, out


class Texels(NamedTuple):
    """The covered texels of a square atlas: ``filled`` (H, W) bool; ``rows``, ``cols``, ``face`` (N,) each texel's
    position and triangle; ``bary`` (N, 3) its barycentrics; ``points`` (N, 3) float32 its surface point in the
    mesh's own frame."""

    filled: np.ndarray
    rows: np.ndarray
    cols: np.ndarray
    face: np.ndarray
    bary: np.ndarray
    points: np.ndarray


def texel_points(vertices: np.ndarray, faces: np.ndarray, uvs: np.ndarray, size: int) -> Texels:
    """The surface point of every covered texel of a ``size`` x ``size`` atlas (:class:`Texels`)."""
    tri_img, bary = rasterize_uv(uvs, faces, size)
    filled = tri_img >= 0
    rows, cols = np.nonzero(filled)
    t = tri_img[rows, cols]
    b = bary[rows, cols]
    pos = np.einsum("nk,nkc->nc", b, np.asarray(vertices, np.float32)[faces[t]]).astype(np.float32)
    return Texels(filled, rows, cols, t, b, pos)


def dilate(image: np.ndarray, filled: np.ndarray) -> np.ndarray:
    """Fill empty texels with the colour of the nearest filled texel."""
    from scipy.ndimage import distance_transform_edt

    if filled.all() or not filled.any():
        return image
    _, (ri, ci) = distance_transform_edt(~filled, return_indices=True)
    return image[ri, ci]


def _generated(G, w_s: torch.Tensor, w_t: torch.Tensor, name: str):
    """(latents as (1, D) on G's device, vertices, faces, vertex colours) of one generated car."""
    w_s = w_s.reshape(1, -1).to(G.device)
    w_t = w_t.reshape(1, -1).to(G.device)
    v, f, c = (x.cpu().numpy() for x in G.generate(w_s, w_t).object_mesh(0))
    if len(f) == 0:
        raise ValueError(f"{name}: the generator produced an empty mesh")
    return w_s, w_t, v, f, c


def face_parts(G, w_s: torch.Tensor, v: np.ndarray, f: np.ndarray) -> dict:
    """``face_parts`` and ``part_names`` (TexturedMesh fields) of one generated car: each face's part is the
    largest of its corners' mean soft part weights (the prior's part field at w_S). Empty for a prior without a
    part field over the procedural cars' parts (:data:`blinr.prior.procedural.PARTS`)."""
    from blinr.prior.generator import has_part_field
    from blinr.prior.procedural import PARTS

    if not has_part_field(G) or len(f) == 0:
        return {}
    pts = torch.as_tensor(v, device=G.device)
    weights = torch.softmax(G.part_logits(pts, torch.zeros(len(pts), dtype=torch.long, device=G.device), w_s), -1)
    per_face = weights.cpu().numpy()[f].mean(1)  # (F, P)
    return {"face_parts": per_face.argmax(1).astype(np.int32), "part_names": PARTS}


@torch.no_grad()
def to_coloured_mesh(G, w_s: torch.Tensor, w_t: torch.Tensor, name: str = "car") -> TexturedMesh:
    """One generated car with per-vertex colours only (no UVs, no baked texture: fast, for viewers), and its faces'
    parts (:func:`face_parts`)."""
    w_s, _, v, f, c = _generated(G, w_s, w_t, name)
    return TexturedMesh(v, f, vertex_colors=np.clip(c, 0, 1), name=name, smooth=True, **face_parts(G, w_s, v, f))


@torch.no_grad()
def to_textured_mesh(G, w_s: torch.Tensor, w_t: torch.Tensor, texture_size: int = 512, name: str = "car") -> TexturedMesh:
    """One generated car as a ``blinr.mesh.TexturedMesh`` in the prior's normalised canonical frame:
    xatlas UVs, texture baked from the texture field, per-vertex colours, its faces' parts (:func:`face_parts`)."""
    w_s, w_t, v, f, c = _generated(G, w_s, w_t, name)
    vmap, faces, uvs = uv_unwrap(v, f)
    verts = v[vmap]
    filled, rows, cols, _, _, pos = texel_points(verts, faces, uvs, texture_size)
    tex = np.zeros((texture_size, texture_size, 3), np.float32)
    pts = torch.as_tensor(pos, device=G.device)
    cols_rgb = G.colors_at(pts, torch.zeros(len(pts), dtype=torch.long, device=G.device), w_s, w_t).cpu().numpy()
    tex[rows, cols] = cols_rgb
    tex = dilate(tex, filled)
    texture = (np.clip(tex, 0, 1) * 255).round().astype(np.uint8)
    return TexturedMesh(verts, faces, uvs=uvs, texture=texture, vertex_colors=c[vmap], name=name, smooth=True,
                        **face_parts(G, w_s, verts, faces))


def _trimesh(mesh: TexturedMesh, material_name: str):
    import trimesh
    from PIL import Image

    if mesh.uvs is not None and mesh.texture is not None:
        material = trimesh.visual.material.SimpleMaterial(image=Image.fromarray(mesh.texture), name=material_name)
        visual = trimesh.visual.TextureVisuals(uv=mesh.uvs, image=Image.fromarray(mesh.texture), material=material)
        visual.material.name = material_name
    elif mesh.vertex_colors is not None:
        visual = trimesh.visual.ColorVisuals(vertex_colors=(np.clip(mesh.vertex_colors, 0, 1) * 255).round().astype(np.uint8))
    else:
        visual = None
    return trimesh.Trimesh(mesh.vertices, mesh.faces, visual=visual, process=False)


def write_glb(mesh: TexturedMesh, path, overwrite: bool = False) -> Path:
    """Binary glTF with the baked texture (or vertex colours)."""
    from blinr.io import atomic_write_bytes, check_new_output

    path = check_new_output(Path(path), overwrite)
    return atomic_write_bytes(path, _trimesh(mesh, path.stem).export(file_type="glb"))


def write_obj(mesh: TexturedMesh, path, overwrite: bool = False) -> list[Path]:
    """OBJ + NAME.mtl + NAME.png (side files named after the OBJ, so exports can share a folder)."""
    from trimesh.exchange.obj import export_obj

    from blinr.io import atomic_write_bytes, atomic_write_text, check_new_output

    path = Path(path)
    stem = path.stem
    text, files = export_obj(_trimesh(mesh, stem), include_texture=True, return_texture=True, mtl_name=f"{stem}.mtl")
    targets = [path] + [path.with_name(k) for k in files]
    for t in targets:
        check_new_output(t, overwrite)
    for name, data in files.items():
        atomic_write_bytes(path.with_name(name), data)
    atomic_write_text(path, text)
    return targets
