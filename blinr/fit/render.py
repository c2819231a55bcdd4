"""Scene rendering for fitting: every object of a frame, in every camera, in ONE batched
diffrender call.

A *view* is one (object, camera) pair: an object-centred crop window of that camera's image
(the object's projected box, padded), rendered at the working resolution (``patch_size``)
through ``diffrender.crop_intrinsics``. Every view draws all objects visible in its camera
whose projected boxes overlap its window, so occlusions between objects are resolved by the
renderer's shared depth test (Eq. 2: each pixel goes to the nearest object covering it). The
photo patch is the same window of the photo (``diffrender.crop_image`` on an image pyramid
level chosen so that the resampling does not alias).

Transforms (Eq. 1, :meth:`blinr.scene.SceneObject.canonical_to_camera` in torch): a canonical
vertex v of object p goes to camera c as ``T_wc (R_p (s_p v) + t_p)``.

:func:`render_views` is the differentiable core used by the fitter; :func:`render_camera`
renders the composite of a whole camera image (any size) for inspection.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.weak import WeakIdKeyDictionary

import diffrender as dr
from blinr.frames import box7_corners, transform_points
from blinr.scene import Camera

NEAR = 0.3  # metres: objects with a box corner closer than this to a camera are not fitted in it
_PAIR_INDEX: WeakIdKeyDictionary = WeakIdKeyDictionary()  # mesh.faces -> (what else it was built from, _PairIndex)


@dataclass
class View:
    """One object-centred patch: object ``obj`` (index into the fitted objects) in camera ``cam``
    (index into the frame's cameras), window ``box`` = (x0, y0, x1, y1) outer edges in source
    pixels, ``draw`` = objects rendered into it (``obj`` first), ``visible_px`` = area of the
    projected box inside the image (source pixels)."""

    obj: int
    cam: int
    box: np.ndarray
    draw: list[int]
    visible_px: float = 0.0
    extent_px: float = 0.0  # larger side of the projected box inside the image (source pixels)
    inside_frac: float = 1.0  # share of the projected box's area inside the image (< 1: truncated)


@dataclass
class ViewSet:
    """All views of a frame with their fixed tensors (intrinsics, photo patches, validity)."""

    views: list[View]
    size: tuple[int, int]  # (H, W) of every patch
    K: torch.Tensor  # (B, 3, 3) crop intrinsics
    T_wc: torch.Tensor  # (C, 4, 4) world -> camera of every camera
    photo: torch.Tensor  # (B, 3, S, S)
    valid: torch.Tensor  # (B, 1, S, S)
    cam_of_view: torch.Tensor  # (B,)
    plate: torch.Tensor | None = None  # (B, 3, S, S) background estimate (see background_plate)
    pairs: list[tuple[int, int]] = field(default_factory=list)  # distinct (obj, cam) drawn
    view_pairs: list[list[int]] = field(default_factory=list)  # per view: pair indices drawn


def project_box(camera: Camera, box7: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel bounding box (x0, y0, x1, y1) of a BOX7's corners and their depths (8,)."""
    corners = box7_corners(np.asarray(box7, float)[None])[0]
    pc = transform_points(camera.T_world_to_cam, corners)
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (pc @ camera.K.T)[:, :2] / z[:, None]
    return np.array([uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()]), z


def visibility(camera: Camera, box7: np.ndarray, min_px: float = 6.0) -> tuple[np.ndarray | None, float, str]:
    """Projected box clipped to the image, its visible area, and why it is not usable ("" if it is)."""
    bb, z = project_box(camera, box7)
    if not (z > NEAR).all():
        return None, 0.0, "behind the camera" if (z <= NEAR).all() else "crosses the camera plane"
    W, H = camera.width, camera.height
    x0, y0 = max(bb[0], -0.5), max(bb[1], -0.5)
    x1, y1 = min(bb[2], W - 0.5), min(bb[3], H - 0.5)
    if x1 - x0 < min_px or y1 - y0 < min_px:
        return None, 0.0, "outside the image" if (x1 <= x0 or y1 <= y0) else "too small in the image"
    return bb, float((x1 - x0) * (y1 - y0)), ""


def end_on_angle(camera: Camera, box7: np.ndarray) -> float:
    """Angle (radians, in [0, pi/2]) between a BOX7's length axis and the camera's viewing ray to its
    centre, in the world's ground plane (x, y): 0 = seen from the front or back, pi/2 = broadside.
    Seen end-on, a turn of the car changes its outline by about its length per radian; broadside,
    by about its width."""
    b = np.asarray(box7, float)
    eye = camera.T_cam_to_world[:3, 3]
    ray = math.atan2(b[1] - eye[1], b[0] - eye[0])
    a = abs(math.remainder(b[6] - ray, math.pi))
    return float(a)


def clipped_extent(camera: Camera, bb: np.ndarray) -> float:
    """Larger side (pixels) of a projected box clipped to the image."""
    x0, y0 = max(bb[0], -0.5), max(bb[1], -0.5)
    x1, y1 = min(bb[2], camera.width - 0.5), min(bb[3], camera.height - 0.5)
    return float(max(x1 - x0, y1 - y0))


def crop_window(camera: Camera, bb: np.ndarray, pad_frac: float, pad_image_frac: float) -> np.ndarray:
    """Square window around a projected box: padded by ``pad_frac`` of its larger side plus
    ``pad_image_frac`` of the image width (REFERENCE section 2), then clipped to the image."""
    cx, cy = 0.5 * (bb[0] + bb[2]), 0.5 * (bb[1] + bb[3])
    half = 0.5 * max(bb[2] - bb[0], bb[3] - bb[1]) * (1.0 + 2.0 * pad_frac) + pad_image_frac * camera.width
    W, H = camera.width, camera.height
    x0, y0 = max(cx - half, -0.5), max(cy - half, -0.5)
    x1, y1 = min(cx + half, W - 0.5), min(cy + half, H - 0.5)
    return np.array([x0, y0, x1, y1], dtype=float)


def image_pyramid(image: torch.Tensor, levels: int) -> list[torch.Tensor]:
    """(H, W, 3) -> list of (1, 3, H/2^l, W/2^l) area-downsampled levels."""
    x = image.permute(2, 0, 1)[None]
    out = [x]
    for _ in range(levels - 1):
        if min(out[-1].shape[-2:]) < 4:
            break
        out.append(F.avg_pool2d(out[-1], 2, ceil_mode=True))
    return out


def crop_photo(pyramid: list[torch.Tensor], box: np.ndarray, size: int) -> torch.Tensor:
    """Photo patch (3, S, S) of window ``box`` (source px), sampled from the pyramid level whose
    pixels are 1-2 patch pixels wide (no aliasing), same convention as crop_intrinsics."""
    ratio = max(box[2] - box[0], box[3] - box[1]) / size
    level = min(int(math.floor(math.log2(ratio))) if ratio >= 2.0 else 0, len(pyramid) - 1)
    f = 2.0**level
    b = torch.tensor((np.asarray(box) + 0.5) / f - 0.5, dtype=pyramid[0].dtype)
    img = pyramid[level].permute(0, 2, 3, 1)
    return dr.crop_image(img, b[None], (size, size))[0].permute(2, 0, 1)


def background_plate(photo: torch.Tensor, known: torch.Tensor, levels: int = 6) -> torch.Tensor:
    """Smooth background estimate (B, 3, H, W) of each patch from its ``known`` pixels (B, 1, H, W)
    (those outside the object's projected box), filled inwards by pull-push interpolation.

    Rendered objects are composited over this plate: a render smaller than the photographed car
    then leaves plate (not car) pixels and a render larger than it covers background, so neither
    shrinking nor growing is free (compositing over the photo itself makes shrinking free)."""
    xs, ws = [photo * known], [known]
    for _ in range(levels):
        if min(xs[-1].shape[-2:]) <= 2:
            break
        xs.append(F.avg_pool2d(xs[-1], 2, ceil_mode=True))
        ws.append(F.avg_pool2d(ws[-1], 2, ceil_mode=True))
    w_top = ws[-1].sum(dim=(2, 3), keepdim=True)
    top = xs[-1].sum(dim=(2, 3), keepdim=True) / w_top.clamp_min(1e-6)
    est = torch.where(w_top > 0, top, photo.mean(dim=(2, 3), keepdim=True))
    est = est.expand_as(xs[-1])
    for x, w in zip(reversed(xs), reversed(ws), strict=True):
        up = F.interpolate(est, size=x.shape[-2:], mode="bilinear", align_corners=False)
        a = (4.0 * w).clamp(0.0, 1.0)
        est = a * (x / w.clamp_min(1e-6)) + (1.0 - a) * up
    return est


def build_views(
    cameras: list[Camera],
    boxes: list[np.ndarray],
    images: dict[str, torch.Tensor],
    size: int,
    pad_frac: float = 0.15,
    pad_image_frac: float = 0.005,
    min_px: float = 6.0,
    cameras_of: list[list[int]] | None = None,
) -> tuple[ViewSet, dict[int, str]]:
    """Views of every object in every camera that sees it. ``images`` maps camera name -> (H, W, 3)
    float tensor in [0, 1] (a camera without an image is not used). ``cameras_of`` optionally
    restricts the cameras each object may be fitted in. Returns the view set and, for objects
    with no view, the reason."""
    vis: dict[tuple[int, int], tuple[np.ndarray, float]] = {}
    reasons: dict[int, list[str]] = {i: [] for i in range(len(boxes))}
    for c, cam in enumerate(cameras):
        if cam.name not in images:
            continue
        for i, b in enumerate(boxes):
            if cameras_of is not None and c not in cameras_of[i]:
                continue
            bb, area, why = visibility(cam, b, min_px)
            if bb is None:
                reasons[i].append(f"{cam.name}: {why}")
            else:
                vis[(i, c)] = (bb, area)
    views: list[View] = []
    for (i, c), (bb, area) in sorted(vis.items()):
        win = crop_window(cameras[c], bb, pad_frac, pad_image_frac)
        draw = [i]
        for (j, c2), (bb2, _) in sorted(vis.items()):
            if c2 == c and j != i and bb2[0] < win[2] and bb2[2] > win[0] and bb2[1] < win[3] and bb2[3] > win[1]:
                draw.append(j)
        full = max((bb[2] - bb[0]) * (bb[3] - bb[1]), 1e-9)
        views.append(
            View(
                obj=i, cam=c, box=win, draw=draw, visible_px=area, extent_px=clipped_extent(cameras[c], bb),
                inside_frac=min(area / full, 1.0),
            )
        )
    no_view = {i: ("; ".join(r) if r else "no camera image") for i, r in reasons.items() if not any(v.obj == i for v in views)}
    pyramids = {name: image_pyramid(img, 6) for name, img in images.items()}
    dtype = torch.float32
    if views:
        K = torch.stack([torch.as_tensor(cameras[v.cam].K, dtype=dtype) for v in views])
        boxes_t = torch.tensor(np.stack([v.box for v in views]), dtype=dtype)
        Kc = dr.crop_intrinsics(K, boxes_t, (size, size))
        photo = torch.stack([crop_photo(pyramids[cameras[v.cam].name], v.box, size) for v in views]).to(dtype)
    else:
        Kc = torch.zeros(0, 3, 3, dtype=dtype)
        photo = torch.zeros(0, 3, size, size, dtype=dtype)
    valid = torch.ones(len(views), 1, size, size, dtype=dtype)
    # pixels outside the object's own projected box (grown by 5 %) are the plate's known pixels
    known = torch.ones(len(views), 1, size, size, dtype=dtype)
    for k, v in enumerate(views):
        bb = vis[(v.obj, v.cam)][0]
        gx, gy = 0.05 * (bb[2] - bb[0]), 0.05 * (bb[3] - bb[1])
        sx, sy = size / (v.box[2] - v.box[0]), size / (v.box[3] - v.box[1])
        x0 = int(np.clip(math.floor((bb[0] - gx - v.box[0]) * sx), 0, size))
        x1 = int(np.clip(math.ceil((bb[2] + gx - v.box[0]) * sx), 0, size))
        y0 = int(np.clip(math.floor((bb[1] - gy - v.box[1]) * sy), 0, size))
        y1 = int(np.clip(math.ceil((bb[3] + gy - v.box[1]) * sy), 0, size))
        known[k, :, y0:y1, x0:x1] = 0.0
    plate = background_plate(photo, known) if views else photo.clone()
    T_wc = torch.tensor(np.stack([c.T_world_to_cam for c in cameras]) if cameras else np.zeros((0, 4, 4)), dtype=dtype)
    pairs: list[tuple[int, int]] = []
    index: dict[tuple[int, int], int] = {}
    view_pairs = []
    for v in views:
        row = []
        for j in v.draw:
            key = (j, v.cam)
            if key not in index:
                index[key] = len(pairs)
                pairs.append(key)
            row.append(index[key])
        view_pairs.append(row)
    vs = ViewSet(
        views=views, size=(size, size), K=Kc, T_wc=T_wc, photo=photo, valid=valid, plate=plate,
        cam_of_view=torch.tensor([v.cam for v in views], dtype=torch.long), pairs=pairs, view_pairs=view_pairs,
    )
    return vs, no_view


def yaw_matrix(yaw: torch.Tensor) -> torch.Tensor:
    """(N,) -> (N, 3, 3) rotations about +z."""
    c, s = torch.cos(yaw), torch.sin(yaw)
    z, o = torch.zeros_like(yaw), torch.ones_like(yaw)
    return torch.stack([c, -s, z, s, c, z, z, z, o], -1).view(-1, 3, 3)


def so3_exp(w: torch.Tensor) -> torch.Tensor:
    """(N, 3) axis-angle -> (N, 3, 3) (Rodrigues, stable near 0)."""
    theta2 = (w * w).sum(-1, keepdim=True)
    theta = torch.sqrt(theta2 + 1e-12)
    K = torch.zeros(w.shape[0], 3, 3, dtype=w.dtype, device=w.device)
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 0] = -w[:, 2], w[:, 1], w[:, 2]
    K[:, 1, 2], K[:, 2, 0], K[:, 2, 1] = -w[:, 0], -w[:, 1], w[:, 0]
    small = theta2 < 1e-8
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)[..., None]
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / (theta2 + 1e-12))[..., None]
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand_as(K)
    return eye + a * K + b * (K @ K)


@dataclass
class Rendered:
    """Output of :func:`render_views` (B views, H x W): ``rgb`` (B, 3, S, S) composited over
    ``background``; ``alpha`` (B, 1, S, S) soft union of all object masks; ``instance`` (B, S, S)
    long index of the object seen at each pixel (-1 = none), ``own`` (B, S, S) bool: the view's
    own object; ``depth`` (B, S, S)."""

    rgb: torch.Tensor
    alpha: torch.Tensor
    instance: torch.Tensor
    own: torch.Tensor
    depth: torch.Tensor
    raster: dr.Raster | None = None  # with keep_raster: the raster, its faces and, per rasterized vertex,
    faces: torch.Tensor | None = None  # the mesh vertex it is (``vert_index``): colour = interpolate(colors[vert_index])
    vert_index: torch.Tensor | None = None
    shade: torch.Tensor | None = None  # (B, S, S, 1) the Lambert factor the albedo was multiplied by (shading > 0)
    surface: tuple | None = None  # with a light: per covered pixel (packed) world normals, view directions, specular, camera
    n_faces: int = 0  # faces rasterized (after culling)


def _object_ranges(index: torch.Tensor, n: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Sort order, counts and starts of a per-element object index (V,) over n objects."""
    order = torch.argsort(index, stable=True)
    counts = torch.bincount(index, minlength=n)
    starts = torch.cumsum(counts, 0) - counts
    return order, counts, starts


def _blocks(counts: torch.Tensor, starts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """For blocks of ``counts`` (K,) elements read from ``starts`` (K,): the block of every element and its source
    index (``starts[block] + rank within the block``)."""
    dev = counts.device
    block = torch.repeat_interleave(torch.arange(counts.numel(), device=dev), counts)
    first = torch.cumsum(counts, 0) - counts
    return block, starts[block] + (torch.arange(block.numel(), device=dev) - first[block])


@dataclass
class _PairIndex:
    """What the (object, camera) pairs of a view set draw, from the mesh's topology alone (not the pose): per pair
    vertex the mesh vertex (``vert_index``) and its pair, per pair the object and camera; the faces of
    every pair in pair-vertex indices (pair by pair, each object's faces in the mesh's order) and their pair; per
    drawn (view, pair) entry of ``vs.view_pairs`` its view and pair."""

    vert_index: torch.Tensor  # (Vp,)
    vert_pair: torch.Tensor  # (Vp,)
    p_obj: torch.Tensor  # (P,)
    p_cam: torch.Tensor  # (P,)
    faces: torch.Tensor  # (Fq, 3) into the pair vertices
    face_pair: torch.Tensor  # (Fq,)
    vp_view: torch.Tensor  # (D,)
    vp_pair: torch.Tensor  # (D,)


def _pair_index(mesh, n_obj: int, vs: ViewSet) -> _PairIndex:
    """:class:`_PairIndex` of ``mesh`` (its ``faces``, ``vert_object``, ``face_object``) drawn by ``vs``."""
    dev = mesh.verts.device
    vobj = mesh.vert_object.long()
    v_order, v_count, v_start = _object_ranges(vobj, n_obj)
    # local vertex index of every vertex within its object (after sorting)
    rank = torch.empty_like(v_order)
    rank[v_order] = torch.arange(v_order.numel(), device=dev)
    faces_local = (rank - v_start[vobj])[mesh.faces.long()]  # (F, 3), sorted-object-local indices
    p_obj = torch.tensor([p[0] for p in vs.pairs], dtype=torch.long, device=dev)
    p_cam = torch.tensor([p[1] for p in vs.pairs], dtype=torch.long, device=dev)
    vert_pair, src_v = _blocks(v_count[p_obj], v_start[p_obj])
    pv_start = torch.cumsum(v_count[p_obj], 0) - v_count[p_obj]
    f_order, f_count, f_start = _object_ranges(mesh.face_object.long(), n_obj)
    face_pair, src_f = _blocks(f_count[p_obj], f_start[p_obj])
    faces = faces_local.index_select(0, f_order[src_f]) + pv_start[face_pair][:, None]
    vp_view = torch.tensor([vi for vi, row in enumerate(vs.view_pairs) for _ in row], dtype=torch.long, device=dev)
    vp_pair = torch.tensor([k for row in vs.view_pairs for k in row], dtype=torch.long, device=dev)
    return _PairIndex(vert_index=v_order[src_v], vert_pair=vert_pair, p_obj=p_obj, p_cam=p_cam, faces=faces,
                      face_pair=face_pair, vp_view=vp_view, vp_pair=vp_pair)


def _cached_pair_index(mesh, n_obj: int, vs: ViewSet) -> _PairIndex:
    """:func:`_pair_index`, reused while the same ``faces`` tensor (with the same ``vert_object`` and ``face_object``
    tensors) is drawn by the same pairs and views: a fit's pose-only steps and final render draw one extracted
    geometry many times. The entry lives as long as the faces tensor (meshes' faces are never changed in place)."""
    key = (mesh.vert_object, mesh.face_object, n_obj, list(vs.pairs), [list(r) for r in vs.view_pairs], mesh.verts.device)
    hit = _PAIR_INDEX.get(mesh.faces)
    if hit is not None and hit[0][0] is key[0] and hit[0][1] is key[1] and hit[0][2:] == key[2:]:
        return hit[1]
    ix = _pair_index(mesh, n_obj, vs)
    _PAIR_INDEX[mesh.faces] = (key, ix)
    return ix


@dataclass
class _PairGeometry:
    """The vertices of every (object, camera) pair in that camera's frame, and their faces per view."""

    verts_cam: torch.Tensor  # (Vp, 3) camera frame (OpenCV)
    colors: torch.Tensor | None  # (Vp, 3); None until :func:`_with_colours` (after rasterizing)
    vert_index: torch.Tensor  # (Vp,) index into the packed mesh's vertices
    faces: torch.Tensor  # (Fp, 3) into verts_cam
    face_image: torch.Tensor  # (Fp,) view index
    face_object: torch.Tensor  # (Fp,) object index


def _front_faces(verts_cam: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """(F,) True for the faces turned towards the camera (n . v0 < 0 with n = e1 x e2: CCW seen from outside)."""
    with torch.no_grad():
        tri = verts_cam.detach().index_select(0, faces.reshape(-1)).view(-1, 3, 3)  # (cheaper than [faces])
        d = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]) * tri[:, 0]
        return d[:, 0] + d[:, 1] + d[:, 2] < 0  # (the sum of 3 on columns: CPU reductions over a size-3 axis are slow)


def _pair_geometry(mesh, R: torch.Tensor, t: torch.Tensor, s: torch.Tensor, vs: ViewSet, backfaces: bool) -> _PairGeometry:
    """:class:`_PairGeometry` of the view set: every object's vertices posed (object -> world: ``s R x + t``) into each
    camera that sees it (world -> camera: ``vs.T_wc``); each view draws the faces of the pairs in ``vs.view_pairs``.
    ``backfaces``: without the back faces of the closed, outward-oriented meshes (tested once per pair: a pair's
    faces are the same in every view that draws it)."""
    ix = _cached_pair_index(mesh, R.shape[0], vs)
    T = vs.T_wc.to(R.device, R.dtype)
    A = T[ix.p_cam, :3, :3] @ R[ix.p_obj] * s[ix.p_obj, None, None]  # (P, 3, 3)
    b = (T[ix.p_cam, :3, :3] @ t[ix.p_obj, :, None])[..., 0] + T[ix.p_cam, :3, 3]  # (P, 3)
    verts_cam = torch.einsum("vij,vj->vi", A[ix.vert_pair], mesh.verts.index_select(0, ix.vert_index)) + b[ix.vert_pair]
    faces, face_pair = ix.faces, ix.face_pair
    if backfaces:
        front = torch.nonzero(_front_faces(verts_cam, faces)).flatten()
        faces, face_pair = faces.index_select(0, front), face_pair.index_select(0, front)
    count = torch.bincount(face_pair, minlength=len(vs.pairs))  # face_pair is sorted: the pairs' blocks of faces
    start = torch.cumsum(count, 0) - count
    owner, src = _blocks(count[ix.vp_pair], start[ix.vp_pair])
    return _PairGeometry(
        verts_cam=verts_cam, colors=None, vert_index=ix.vert_index,
        faces=faces.index_select(0, src), face_image=ix.vp_view[owner], face_object=ix.p_obj[ix.vp_pair][owner],
    )


def _cull_outside(g: _PairGeometry, vs: ViewSet) -> _PairGeometry:
    """Drop the faces wholly beyond one side of their view's window (:func:`_outside_window`)."""
    Hs, Ws = vs.size
    keep = torch.nonzero(~_outside_window(g.verts_cam.detach(), g.faces, g.face_image,
                                          vs.K.to(g.verts_cam.device, g.verts_cam.dtype), Hs, Ws)).flatten()
    return dataclasses.replace(g, faces=g.faces.index_select(0, keep), face_image=g.face_image.index_select(0, keep),
                               face_object=g.face_object.index_select(0, keep))


def _with_colours(g: _PairGeometry, mesh, rast) -> _PairGeometry:
    """``g`` with the colours of its vertices. ``mesh.colors`` is (V, 3), or a colour field: a callable that maps
    mesh vertex indices (U,) to their colours (U, 3) (:func:`blinr.fit.fitter._generate`). A field is evaluated
    only at the vertices of the faces that cover a pixel of ``rast``: the only colours the render reads (the
    others are zeros)."""
    if not callable(mesh.colors):
        return dataclasses.replace(g, colors=mesh.colors.index_select(0, g.vert_index))
    used = torch.zeros(mesh.verts.shape[0], dtype=torch.bool, device=g.faces.device)
    used[g.vert_index.index_select(0, g.faces.index_select(0, rast.pix_face).reshape(-1))] = True
    idx = torch.nonzero(used).flatten()
    c = mesh.colors(idx)
    return dataclasses.replace(g, colors=c.new_zeros(len(used), c.shape[1]).index_copy(0, idx, c).index_select(0, g.vert_index))


def _shaded_colour(g: _PairGeometry, rast, shading: float, light_dir) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor]:
    """(albedo x shading, the shading factor or None, coverage) per covered pixel (M, .) (packed, the order of
    ``rast.pix``): the vertex colours (and normals) interpolated; with ``shading`` > 0 a two-sided Lambert factor
    ``1 - shading + shading |n . l|``."""
    attr = g.colors
    if shading > 0:
        attr = torch.cat([g.colors, dr.vertex_normals(g.verts_cam, g.faces)], -1)
    col = dr.interpolate(torch.cat([attr, torch.ones_like(attr[:, :1])], -1), rast, g.faces, packed=True)  # (M, C+1)
    rgb, shade = col[..., :3], None
    if shading > 0:
        light = -torch.as_tensor(light_dir, dtype=col.dtype, device=col.device)
        shade = dr.shade_lambert(torch.ones_like(col[..., :1]), col[..., 3:6], light, ambient=1.0 - shading, diffuse=shading,
                                 two_sided=True)
        rgb = rgb * shade
    return rgb, shade, col[..., -1:]


def _lit_colour(g: _PairGeometry, rast, vs: ViewSet, light, specular: torch.Tensor | None):
    """(colour, coverage, surface) per covered pixel (M, .) (packed) under ``light`` (:class:`blinr.fit.light.SunSky`):
    the vertex colours, camera-frame normals and positions and the ``specular`` weights (V, 1) of the packed mesh
    (None: the light's constant) interpolated; normals and view directions turned into the world. ``surface`` =
    (normals, view directions, specular weights or None, camera) of every pixel, what the light needs to shade it."""
    attr = [g.colors, dr.vertex_normals(g.verts_cam, g.faces), g.verts_cam]
    if specular is not None:
        attr.append(specular[g.vert_index])
    col = dr.interpolate(torch.cat([*attr, torch.ones_like(g.colors[:, :1])], -1), rast, g.faces, packed=True)
    H, W = rast.size
    cam = vs.cam_of_view.to(col.device)[rast.pix // (H * W)]
    R = vs.T_wc.to(col.device, col.dtype)[cam, :3, :3]  # world -> camera; its transpose turns camera into world
    normals = (R.transpose(1, 2) @ col[:, 3:6, None])[..., 0]
    view_dirs = -(R.transpose(1, 2) @ col[:, 6:9, None])[..., 0]
    spec = col[:, 9:10] if specular is not None else None
    surface = (normals, view_dirs, spec, cam)
    return light.shade(col[:, :3], *surface), col[:, -1:], surface


def render_views(
    mesh,
    R: torch.Tensor,
    t: torch.Tensor,
    s: torch.Tensor,
    vs: ViewSet,
    background: torch.Tensor | None = None,
    shading: float = 0.0,
    light_dir=(0.3, -1.0, -0.4),
    cull_backfaces: bool = False,
    cull_outside: bool = True,
    keep_raster: bool = False,
    light=None,
    specular: torch.Tensor | None = None,
) -> Rendered:
    """Render every view in one rasterize call.

    ``mesh``: the prior's packed output (``verts`` (V, 3) canonical, ``faces`` (F, 3) global,
    ``vert_object`` (V,), ``face_object`` (F,), ``colors`` (V, 3) or a colour field, see :func:`_with_colours`);
    ``R`` (N, 3, 3), ``t`` (N, 3)
    world, ``s`` (N,) per object; ``background`` (B, 3, S, S) drawn where no object is (default
    black). ``shading`` in [0, 1] blends Lambertian shading (camera-space light ``light_dir``)
    into the albedo. ``cull_backfaces`` drops faces turned away from the camera before rasterizing
    (for closed meshes with outward normals, as the prior's DMTet and procedural meshes are).
    ``cull_outside`` drops faces lying wholly beyond one side of their view's window by more than
    1.5 px (in front of the camera): they cover no pixel and their edges' antialiasing band reaches
    none, so the image and gradients are unchanged (~1/3 of the faces of a crowded frame's patches).
    ``keep_raster`` returns the raster with the result (:class:`Rendered`). ``light`` (a
    :class:`blinr.fit.light.SunSky`) shades the albedo with a world-space sun and sky, the cameras' gains and the
    per-vertex ``specular`` weights (V, 1) instead (``shading`` is then unused)."""
    Hs, Ws = vs.size
    B = len(vs.views)
    dev, dtype = R.device, R.dtype
    if background is None:
        background = torch.zeros(B, 3, Hs, Ws, dtype=dtype, device=dev)
    g = _pair_geometry(mesh, R, t, s, vs, cull_backfaces)
    if cull_outside:
        g = _cull_outside(g, vs)
    K = vs.K.to(dev, dtype)
    rast = dr.rasterize(g.verts_cam, g.faces, g.face_image, g.face_object, K, size=(Hs, Ws), num_images=B)
    g = _with_colours(g, mesh, rast)
    shade = surface = None
    if light is not None:
        rgb, cov, surface = _lit_colour(g, rast, vs, light, specular)
    else:
        rgb, shade, cov = _shaded_colour(g, rast, shading, light_dir)  # on the covered pixels only (packed)
    bg = background.permute(0, 2, 3, 1)
    img = torch.cat([rgb + (1.0 - cov) * bg.reshape(-1, 3)[rast.pix], cov], -1)
    bg4 = torch.cat([bg, torch.zeros_like(bg[..., :1])], -1)  # where uncovered
    # built per call (the culling changes the faces); with the back faces culled, every face drawn is turned towards
    # the camera and the contours are the boundary edges alone
    topology = dr.edge_topology(g.faces, g.face_image if B > 1 else None, boundary_only=cull_backfaces)
    img = dr.antialias(img, rast, g.verts_cam, g.faces, K, bg4, topology=topology).permute(0, 3, 1, 2)
    if shade is not None and keep_raster:  # as an image; uncovered pixels: the ambient term alone (zero normal)
        shade = shade.new_full((B * Hs * Ws, 1), 1.0 - shading).index_put_((rast.pix,), shade).view(B, Hs, Ws, 1)
    own = rast.object == torch.tensor([v.obj for v in vs.views], device=dev)[:, None, None]
    kept = dict(raster=rast, faces=g.faces, vert_index=g.vert_index, shade=shade, surface=surface) if keep_raster else {}
    return Rendered(rgb=img[:, :3], alpha=img[:, 3:4], instance=rast.object, own=own & rast.mask, depth=rast.depth,
                    n_faces=int(g.faces.shape[0]), **kept)


@torch.no_grad()
def _outside_window(verts_cam: torch.Tensor, faces: torch.Tensor, face_image: torch.Tensor, K: torch.Tensor, H: int, W: int,
                    margin: float = 1.5) -> torch.Tensor:
    """(F,) True for faces whose three vertices are in front of the camera and beyond the same side of
    their image's pixel-centre window [0, W-1] x [0, H-1] by more than ``margin`` pixels."""
    tri = verts_cam.index_select(0, faces.reshape(-1)).view(-1, 3, 3)  # (F, 3, 3) camera frame
    z = tri[..., 2]
    ahead = (z[:, 0] > 1e-3) & (z[:, 1] > 1e-3) & (z[:, 2] > 1e-3)
    k = K.reshape(-1, 9).index_select(0, face_image)  # (F, 9): rows of each face's K, elementwise (a bmm: ~1.6 x slower)
    zc = z.clamp_min(1e-3)
    u = (tri[..., 0] * k[:, 0:1] + tri[..., 1] * k[:, 1:2] + tri[..., 2] * k[:, 2:3]) / zc
    v = (tri[..., 0] * k[:, 3:4] + tri[..., 1] * k[:, 4:5] + tri[..., 2] * k[:, 5:6]) / zc
    # minima and maxima over the 3 corners as elementwise ops (CPU reductions over a size-3 axis are slow)
    u0, u1 = torch.minimum(torch.minimum(u[:, 0], u[:, 1]), u[:, 2]), torch.maximum(torch.maximum(u[:, 0], u[:, 1]), u[:, 2])
    v0, v1 = torch.minimum(torch.minimum(v[:, 0], v[:, 1]), v[:, 2]), torch.maximum(torch.maximum(v[:, 0], v[:, 1]), v[:, 2])
    return ahead & ((u1 < -margin) | (u0 > W - 1 + margin) | (v1 < -margin) | (v0 > H - 1 + margin))


@torch.no_grad()
def render_camera(mesh, R, t, s, camera: Camera, objects: list[int], size: tuple[int, int] | None = None, light=None,
                  specular: torch.Tensor | None = None):
    """Composite RGB (H, W, 3), instance mask (H, W) (object index, -1 background) of a whole camera
    image at ``size`` = (H, W) (default: the camera's size) with the given objects (under ``light``, a
    one-camera :class:`blinr.fit.light.SunSky`, with ``specular`` weights, as :func:`render_views`)."""
    H, W = size or (camera.height, camera.width)
    box = np.array([-0.5, -0.5, camera.width - 0.5, camera.height - 0.5])
    K0 = torch.as_tensor(camera.K, dtype=torch.float32)[None]
    K = dr.crop_intrinsics(K0, torch.tensor(box, dtype=torch.float32)[None], (H, W))
    vs = ViewSet(
        views=[View(obj=objects[0] if objects else 0, cam=0, box=box, draw=list(objects))], size=(H, W), K=K,
        T_wc=torch.tensor(camera.T_world_to_cam, dtype=torch.float32)[None], photo=torch.zeros(1, 3, H, W),
        valid=torch.ones(1, 1, H, W), cam_of_view=torch.zeros(1, dtype=torch.long), pairs=[(j, 0) for j in objects],
        view_pairs=[list(range(len(objects)))],
    )
    out = render_views(mesh, R, t, s, vs, light=light, specular=specular)
    return out.rgb[0].permute(1, 2, 0).numpy(), out.instance[0].numpy()
