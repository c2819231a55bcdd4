"""A fitted car's texture from its photos: every view of a track projected onto its mesh's UV atlas.

The prior draws a car in a few materials; the photos show *this* car, with its lights, glass, dirt and the light
of the scene. Once a track has one mesh (its joint fit's latents, drawn in every frame), each texel of that mesh's
atlas is a point on the car's surface in its canonical frame (object frame: x forward, z up, :mod:`blinr.frames`),
and each frame that saw the car says what colour it has (multi-view texture projection, as photogrammetry tools
bake textures). A view gives a texel its photo's colour where

- the point lies in front of the camera and inside the photo;
- it is the nearest surface along its pixel's ray: a depth test against the car itself and its occluders (the
  other fitted cars of that frame), rasterized with :mod:`diffrender` on a crop around the car;
- it is not at the car's outline in that view (``edge_px``): there the fitted silhouette and the real car disagree
  by a few pixels and the background would bleed in;
- it is not seen at a grazing angle (``min_cos``).

Views are blended by weight: the texel's cos^2 times the view's resolution at the car, (pixels per metre)^2 raised
to ``sharpness``. One resolution per view keeps a texel's blend from changing facet by facet, and the power lets the
nearest view dominate where the fitted poses of a track's frames differ by a few pixels (a plain mean blurs an edge
over all of them; in PSNR the two are the same within the noise, docs/benchmarks.md). Frames whose heading is a
half turn from the track's are left out (:func:`heading_agrees`). A car is left-right symmetric (the canonical y axis): a texel
that no view saw takes the colour of its mirror point (x, -y, z) where a view saw that, and otherwise keeps the
prior's colour.

The baked colours hold the scene's light as the photos did: the baked mesh is ``emissive``, and renderers draw it
unlit (the Blender layer as an emission material). Frames: each view's ``canonical_to_camera`` maps the mesh's
frame (with the fit's scale) into the OpenCV camera frame (x right, y down, z forward), metres.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, replace
from typing import NamedTuple

import numpy as np
import torch

from blinr.mesh import TexturedMesh, welded_vertex_normals
from blinr.scene import Camera, Scene, SceneObject


@dataclass(frozen=True)
class PhotoView:
    """One photo of the object: ``photo`` (H, W, 3) RGB, uint8 or float in [0, 1]; ``K`` (3, 3) OpenCV intrinsics
    of the photo; ``canonical_to_camera`` (4, 4) the mesh's frame -> camera frame (metres, the fit's scale
    included); ``occluders``: meshes that may hide the object in this view, each (vertices (N, 3) in this camera's
    frame, faces (M, 3))."""

    photo: np.ndarray
    K: np.ndarray
    canonical_to_camera: np.ndarray
    occluders: tuple[tuple[np.ndarray, np.ndarray], ...] = ()

    def __post_init__(self) -> None:
        if self.photo.ndim != 3 or self.photo.shape[2] != 3:
            raise ValueError(f"PhotoView.photo must be an RGB image (H, W, 3), got shape {self.photo.shape}")
        if np.shape(self.K) != (3, 3) or np.shape(self.canonical_to_camera) != (4, 4):
            raise ValueError("PhotoView: K must be 3x3 and canonical_to_camera 4x4")


@dataclass(frozen=True)
class BakeConfig:
    """``min_cos``: a view counts for a texel only where the surface faces it at least this much (cosine);
    ``edge_px``: nor within this many photo pixels of the object's outline in that view; ``depth_tol`` (m) and
    ``depth_tol_rel`` (of the range): how far behind the nearest surface a texel may lie and still be that surface;
    ``max_raster``: the visibility crop is rasterized at most this many pixels wide or high (scaled down beyond);
    ``mirror``: fill texels no view saw from their mirror point (x, -y, z); ``sharpness``: the power of each view's
    resolution at the car in its weight (0: every view alike, a plain mean, which blurs an edge over views whose
    fitted poses disagree by a few pixels; higher: the nearest view dominates)."""

    min_cos: float = 0.25
    edge_px: float = 3.0
    depth_tol: float = 0.08
    depth_tol_rel: float = 0.01
    max_raster: int = 400
    mirror: bool = True
    sharpness: float = 3.0

    def __post_init__(self) -> None:
        ok = (0.0 <= self.min_cos < 1.0 and self.edge_px > 0 and self.depth_tol >= 0 and self.depth_tol_rel >= 0
              and isinstance(self.max_raster, int) and self.max_raster >= 2 and self.sharpness >= 0)
        if not ok:
            raise ValueError(f"BakeConfig: need 0 <= min_cos < 1, edge_px > 0, depth tolerances >= 0, an integer "
                             f"max_raster >= 2 and sharpness >= 0; got {self}")


@dataclass(frozen=True)
class BakeStats:
    """What a bake did: the share of the atlas's covered texels whose colour came from a photo directly
    (``seen``) and from their mirror point (``mirrored``); the rest kept the prior's; ``views``: the views that
    gave a texel its colour."""

    seen: float
    mirrored: float
    views: int


class Surface(NamedTuple):
    """The covered texels of a mesh's atlas: ``rows``, ``cols`` (N,), their surface ``points`` (N, 3, the mesh's
    frame) and smooth unit ``normals`` (N, 3), and ``filled`` (S, S) the covered texels."""

    rows: np.ndarray
    cols: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    filled: np.ndarray


def atlas_surface(mesh: TexturedMesh) -> Surface:
    """The :class:`Surface` of ``mesh``'s atlas (what every view of a bake samples)."""
    from blinr.prior.export import texel_points

    if mesh.uvs is None or mesh.texture is None:
        raise ValueError(f"{mesh.name}: a photo texture needs a mesh with UVs and a texture atlas")
    tx = texel_points(mesh.vertices, mesh.faces, mesh.uvs, mesh.texture.shape[0])
    # smooth normals (one per position across UV seams): a face-wise normal would switch views face by face
    n = np.einsum("nk,nkc->nc", tx.bary, welded_vertex_normals(mesh.vertices, mesh.faces)[mesh.faces[tx.face]])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    return Surface(tx.rows, tx.cols, tx.points, n, tx.filled)


def _crop(uv: np.ndarray, width: int, height: int, max_raster: int) -> tuple[np.ndarray, tuple[int, int]] | None:
    """The crop box (x0, y0, x1, y1, outer pixel edges) of the projected points inside the photo and its raster
    size (H, W), at most ``max_raster`` wide or high; None if nothing is inside."""
    x0, y0 = np.floor(uv.min(0)) - 2
    x1, y1 = np.ceil(uv.max(0)) + 3
    x0, y0, x1, y1 = max(x0, 0.0), max(y0, 0.0), min(x1, float(width)), min(y1, float(height))
    if x1 - x0 < 2 or y1 - y0 < 2:
        return None
    s = min(1.0, max_raster / max(x1 - x0, y1 - y0))
    size = (max(2, int(round((y1 - y0) * s))), max(2, int(round((x1 - x0) * s))))
    return np.array([x0 - 0.5, y0 - 0.5, x1 - 0.5, y1 - 0.5]), size


def _visibility(view: PhotoView, verts_cam: np.ndarray, faces: np.ndarray, cfg: BakeConfig
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The object and its occluders rasterized in ``view``: (crop intrinsics (3, 3), nearest depth (h, w), each
    pixel's distance to the object's visible outline in photo pixels (h, w), 0 off the object); None when the
    object is not in the photo."""
    import cv2

    import diffrender as dr

    front = verts_cam[:, 2] > 0.1
    if not front.any():
        return None
    h, w = view.photo.shape[:2]
    uv = verts_cam[front, :2] / verts_cam[front, 2:3] * np.diag(view.K)[:2] + view.K[:2, 2]
    crop = _crop(uv, w, h, cfg.max_raster)
    if crop is None:
        return None
    box, size = crop
    vs, fs, obj = [verts_cam], [faces], [np.zeros(len(faces), np.int64)]
    base = len(verts_cam)
    for k, (ov, of) in enumerate(view.occluders, start=1):
        vs.append(np.asarray(ov, float))
        fs.append(np.asarray(of, np.int64) + base)
        obj.append(np.full(len(of), k, np.int64))
        base += len(ov)
    Kc = dr.crop_intrinsics(torch.as_tensor(view.K, dtype=torch.float32), torch.as_tensor(box, dtype=torch.float32), size)
    f_all = torch.as_tensor(np.concatenate(fs))
    rast = dr.rasterize(torch.as_tensor(np.concatenate(vs), dtype=torch.float32), f_all,
                        torch.zeros(len(f_all), dtype=torch.long), torch.as_tensor(np.concatenate(obj)), Kc, size)
    own = np.pad((rast.object[0] == 0).numpy().astype(np.uint8), 1)
    scale = size[1] / max(box[2] - box[0], 1e-6)  # crop pixels per photo pixel
    inner = cv2.distanceTransform(own, cv2.DIST_L2, 3)[1:-1, 1:-1] / scale  # photo pixels to the outline
    return Kc.numpy().astype(float), rast.depth_detached()[0].numpy(), inner


def _sample(photo: np.ndarray, px: np.ndarray) -> np.ndarray:
    """Bilinear RGB (N, 3) in [0, 1] of ``photo`` at continuous pixel coordinates ``px`` (N, 2)."""
    import cv2

    img = photo.astype(np.float32) / (255.0 if photo.dtype == np.uint8 else 1.0)
    n, width = len(px), 4096  # remap's maps are images: at most 32767 a side
    m = np.zeros((-(-n // width) * width, 2), np.float32)
    m[:n] = px
    m = m.reshape(-1, width, 2)
    out = cv2.remap(img, m[..., 0], m[..., 1], interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(-1, 3)[:n]


def _project_view(view: PhotoView, pts: np.ndarray, normals: np.ndarray, vis: tuple[np.ndarray, np.ndarray, np.ndarray],
                  cfg: BakeConfig
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(weight (N,), colour (N, 3)) of the surface points ``pts`` (canonical) in one view; weight 0 where the view
    does not see them (the module's rules)."""
    Kc, depth, inner = vis
    M = np.asarray(view.canonical_to_camera, float)
    p = pts @ M[:3, :3].T + M[:3, 3]
    z = p[:, 2]
    ok = z > 0.1
    zs = np.where(ok, z, 1.0)
    n = normals @ M[:3, :3].T
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    cos = np.abs((n * -p).sum(1)) / np.maximum(np.linalg.norm(p, axis=1), 1e-9)  # either winding
    q = p[:, :2] / zs[:, None]
    cx = np.rint(q[:, 0] * Kc[0, 0] + Kc[0, 2]).astype(int)
    cy = np.rint(q[:, 1] * Kc[1, 1] + Kc[1, 2]).astype(int)
    h, w = inner.shape
    ok &= (cx >= 0) & (cx < w) & (cy >= 0) & (cy < h) & (cos >= cfg.min_cos)
    cxs, cys = np.clip(cx, 0, w - 1), np.clip(cy, 0, h - 1)
    edge = inner[cys, cxs]
    ok &= (edge > cfg.edge_px) & (z <= depth[cys, cxs] + cfg.depth_tol + cfg.depth_tol_rel * zs)
    px = q * np.diag(view.K)[:2] + view.K[:2, 2]
    # soft at the rules' edges (the outline, the grazing angle): neighbouring texels do not switch views abruptly
    fade = np.clip((edge - cfg.edge_px) / cfg.edge_px, 0, 1) * np.clip((cos - cfg.min_cos) / 0.2, 0, 1)
    # the view's resolution at the car (one number per view, so that a texel's blend does not change facet by
    # facet) raised to ``sharpness``, times the texel's own cos^2
    centre = float(np.linalg.norm(M[:3, 3]))
    weight = np.where(ok, fade * cos**2 * ((view.K[0, 0] / max(centre, 0.1)) ** 2) ** cfg.sharpness, 0.0)
    colour = np.zeros((len(pts), 3), np.float32)
    if ok.any():
        colour[ok] = _sample(view.photo, px[ok])
    return weight, colour


class ViewSamples(NamedTuple):
    """One view's evidence for every texel of a :class:`Surface`: ``weight`` (N,) and ``colour`` (N, 3) of the
    texels' own points, and of their mirror points (``mirror_weight``, ``mirror_colour``; zero weights without the
    mirror fill). Weight 0: the view does not see the point."""

    weight: np.ndarray
    colour: np.ndarray
    mirror_weight: np.ndarray
    mirror_colour: np.ndarray


@torch.no_grad()
def sample_view(mesh: TexturedMesh, surface: Surface, view: PhotoView, config: BakeConfig | None = None
                ) -> ViewSamples | None:
    """What ``view`` says of each texel of ``surface`` (``mesh``'s atlas; the module's rules); None when the
    object is not in the photo."""
    cfg = config or BakeConfig()
    M = np.asarray(view.canonical_to_camera, float)
    vis = _visibility(view, mesh.vertices @ M[:3, :3].T + M[:3, 3], mesh.faces.astype(np.int64), cfg)
    if vis is None:
        return None
    w, c = _project_view(view, surface.points, surface.normals, vis, cfg)
    if not cfg.mirror:
        return ViewSamples(w, c, np.zeros_like(w), np.zeros_like(c))
    flip = np.array([1.0, -1.0, 1.0])
    return ViewSamples(w, c, *_project_view(view, surface.points * flip, surface.normals * flip, vis, cfg))


def blend(mesh: TexturedMesh, surface: Surface, samples: Iterable[ViewSamples | None]) -> tuple[TexturedMesh, BakeStats]:
    """``mesh`` with the texels of ``surface`` coloured by the weighted mean of the views' samples: their own
    point's where a view saw it, else their mirror point's, else the mesh's own colour. Returns the new mesh (same
    vertices, faces and UVs; ``emissive`` and no parts, so a renderer draws it in one material, unlit: the photo
    already shows glass, paint, tyres and the scene's light) and what the bake did."""
    from blinr.prior.export import dilate

    n = len(surface.points)
    acc = [np.zeros(n), np.zeros((n, 3)), np.zeros(n), np.zeros((n, 3))]
    used = 0
    for smp in samples:
        if smp is None:
            continue
        acc[0] += smp.weight
        acc[1] += smp.weight[:, None] * smp.colour
        acc[2] += smp.mirror_weight
        acc[3] += smp.mirror_weight[:, None] * smp.mirror_colour
        used += int((smp.weight > 0).any())
    tex = mesh.texture.astype(np.float32) / 255.0
    direct, mirrored = acc[0] > 0, (acc[2] > 0) & (acc[0] <= 0)
    for sel, wsum, csum in ((direct, acc[0], acc[1]), (mirrored, acc[2], acc[3])):
        tex[surface.rows[sel], surface.cols[sel]] = csum[sel] / wsum[sel, None]
    texture = (np.clip(dilate(tex, surface.filled), 0, 1) * 255).round().astype(np.uint8)  # into the seams' margins
    stats = BakeStats(seen=float(direct.sum() / max(n, 1)), mirrored=float(mirrored.sum() / max(n, 1)), views=used)
    # the photo holds the glass's and the paint's look: no per-part materials on top of it (blinr.blender.mesh)
    return replace(mesh, texture=texture, name=f"{mesh.name}_photo", face_parts=None, part_names=None, emissive=True), stats


def bake_photo_texture(mesh: TexturedMesh, views: Sequence[PhotoView], config: BakeConfig | None = None
                       ) -> tuple[TexturedMesh, BakeStats]:
    """``mesh`` with its texture atlas replaced by its photos' colours (:func:`sample_view` of every view, then
    :func:`blend`); texels no view saw keep the mesh's own."""
    surface = atlas_surface(mesh)
    return blend(mesh, surface, (sample_view(mesh, surface, v, config) for v in views))


@torch.no_grad()
def render_view(mesh: TexturedMesh, view: PhotoView, config: BakeConfig | None = None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The mesh drawn with its texture atlas (unlit: the colours as they are) in ``view``, on the crop the bake's
    visibility uses: (render (h, w, 3) in [0, 1], the object's own pixels away from its outline and not hidden by
    the occluders (h, w) bool, the photo resampled to the crop (h, w, 3) in [0, 1]); None when the object is not in
    the photo. For checking a bake against a view it did not use."""
    import diffrender as dr

    cfg = config or BakeConfig()
    M = np.asarray(view.canonical_to_camera, float)
    verts_cam = mesh.vertices @ M[:3, :3].T + M[:3, 3]
    vis = _visibility(view, verts_cam, mesh.faces.astype(np.int64), cfg)
    if vis is None or mesh.uvs is None or mesh.texture is None:
        return None
    Kc, _, inner = vis
    size = inner.shape
    faces = torch.as_tensor(mesh.faces.astype(np.int64))
    zeros = torch.zeros(len(faces), dtype=torch.long)
    rast = dr.rasterize(torch.as_tensor(verts_cam, dtype=torch.float32), faces, zeros, zeros,
                        torch.as_tensor(Kc, dtype=torch.float32), size)
    uv = dr.interpolate(torch.as_tensor(mesh.uvs), rast, faces)
    tex = torch.as_tensor(mesh.texture.astype(np.float32) / 255.0)[None]
    rgb = (dr.texture(tex, uv, 0) * rast.mask[..., None])[0].numpy()
    # the photo on the same crop: pixel (r, c) of the crop is at K K_crop^-1 (c, r, 1) of the photo
    A = view.K @ np.linalg.inv(Kc)
    cc, rr = np.meshgrid(np.arange(size[1], dtype=float), np.arange(size[0], dtype=float))
    px = np.stack([cc, rr, np.ones_like(cc)], -1).reshape(-1, 3) @ A.T
    photo = _sample(view.photo, px[:, :2] / px[:, 2:3]).reshape(*size, 3)
    return rgb, (inner > cfg.edge_px) & rast.mask[0].numpy(), photo


def in_photo(obj: SceneObject, camera: Camera) -> bool:
    """Whether ``obj``'s box reaches into ``camera``'s image (its corners in front of the camera, as the bake's
    crop takes them): a cheap test before a view's photo is read and its occluders are built."""
    from blinr.frames import box7_corners, project_points

    uv, z = project_points(camera.K, camera.T_world_to_cam, box7_corners(obj.box[None])[0])
    if not (z > 0.1).any():
        return False
    u, v = uv[z > 0.1].T
    return bool(u.max() >= 0 and u.min() < camera.width and v.max() >= 0 and v.min() < camera.height)


def track_mesh_views(scenes: Sequence[Scene]) -> dict[tuple[int, int], list[tuple[Scene, SceneObject, Camera]]]:
    """(track id, id of its mesh) -> every (scene, object, camera) whose camera sees the object (:func:`in_photo`),
    of a track drawn with one textured mesh and seen in two or more frames (a joint fit's car:
    :func:`blinr.blender.runs.load_run`)."""
    groups: dict[tuple[int, int], list] = {}
    for s in scenes:
        for o in s.objects:
            if o.mesh is not None and o.mesh.uvs is not None and o.mesh.texture is not None and o.track_id is not None:
                groups.setdefault((o.track_id, id(o.mesh)), []).extend((s, o, c) for c in s.cameras if in_photo(o, c))
    return {k: v for k, v in groups.items() if len({s.frame_index for s, _, _ in v}) >= 2}


def _occluder(obj: SceneObject, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """(vertices in ``camera``'s frame, faces) of what ``obj`` hides: its mesh, or its box where it has none."""
    if obj.mesh is not None:
        m = obj.canonical_to_camera(camera)
        return obj.mesh.vertices @ m[:3, :3].T + m[:3, 3], obj.mesh.faces
    from diffrender.primitives import box

    v, f = box(tuple(float(x) for x in obj.box[3:6]))
    m = camera.T_world_to_cam @ obj.T_obj_to_world
    return v.numpy().astype(float) @ m[:3, :3].T + m[:3, 3], f.numpy()


def object_view(scene: Scene, obj: SceneObject, camera: Camera, photo: np.ndarray) -> PhotoView:
    """``obj`` seen by ``camera`` in ``photo``, the scene's other objects in that photo as occluders (their meshes,
    or their boxes where they have none)."""
    occ = tuple(_occluder(x, camera) for x in scene.objects if x is not obj and in_photo(x, camera))
    return PhotoView(photo, camera.K, obj.canonical_to_camera(camera), occ)


def heading_agrees(members: Sequence[tuple[Scene, SceneObject, Camera]]) -> list[bool]:
    """Per view, whether its object's heading is within 90 deg of the track's (the majority direction): a detection
    whose heading flipped by a half turn would paint the car's rear onto its front."""
    yaw = np.array([o.box[6] for _, o, _ in members], float)
    axis = 0.5 * np.angle(np.exp(2j * yaw).sum())  # the heading's line, either direction
    ref = axis if np.cos(yaw - axis).sum() >= 0 else axis + np.pi
    return list(np.cos(yaw - ref) > 0)


def bake_tracks(scenes: Sequence[Scene], photo: Callable[[Camera], np.ndarray | None], config: BakeConfig | None = None
                ) -> dict[int, BakeStats]:
    """Every track drawn with one mesh over several frames (:func:`track_mesh_views`) gets the texture of its photos
    (``photo(camera)``, None: no photo): every camera of every frame it is in whose heading agrees with the track's
    (:func:`heading_agrees`), the other objects of that frame as occluders; its objects then share the baked mesh.
    Returns track id -> what its bake did (tracks no photo showed keep their mesh and are left out)."""
    stats = {}
    for (tid, _), members in track_mesh_views(scenes).items():
        mesh = members[0][1].mesh
        surface = atlas_surface(mesh)
        views = ((s, o, cam, photo(cam)) for (s, o, cam), ok in zip(members, heading_agrees(members), strict=True) if ok)
        # one view at a time: every view's occluders and samples at once would be large
        baked, st = blend(mesh, surface, (sample_view(mesh, surface, object_view(s, o, cam, img), config)
                                          for s, o, cam, img in views if img is not None))
        if st.views:
            for _, o, _ in members:
                o.mesh = baked
            stats[tid] = st
    return stats
