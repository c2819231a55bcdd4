"""Analytic silhouette coverage: vertex-position gradients at object/background and occlusion edges.

Contour edges are mesh edges between a front- and a back-facing face, and boundary edges. Every pixel
whose centre lies within half a pixel of a visible contour edge (distance to the segment, so polyline
corners have no gaps) gets the coverage ``c = clamp(0.5 + d, 0, 1)`` (d: signed distance in pixels,
positive on the object's side) and the colour ``c * S + (1 - c) * B``: S is the object's colour and B the
colour seen just across the edge (background, another farther object, or a farther part of the same
object), both read from the neighbouring pixels one step in / out and blended with the pixel's own
colour so that the image stays continuous when the edge crosses the pixel centre. An edge counts at a
pixel only if its inner neighbour shows the edge's object and its outer neighbour something behind the
edge (hidden edges and edges covered by an occluder drop out); the closest such edge wins. The image is
then a continuous, piecewise smooth function of the vertex positions and autograd gives the silhouette
terms of the gradient that a hard rasterizer misses.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .raster import _KEY_EMPTY, Raster, apply_matrix, expand, gather
from .shading import composite

__all__ = ["EdgeTopology", "edge_topology", "antialias"]


@dataclass
class EdgeTopology:
    """Unique undirected edges of a packed face list and the per-edge lookups :func:`antialias` reads.

    Build it once with :func:`edge_topology` while the faces stay the same and pass it to every
    :func:`antialias` call on those faces (the explicit cache: diffrender keeps no hidden one).

    Attributes:
        verts: (E, 2) long, the edge's two vertices.
        face_a, face_b: (E,) long, the first two faces adjacent to the edge (-1: none).
        sides: (2, E) long, indices into ``cat([facing, -facing])`` whose product is < 0 exactly at
            contour edges (a boundary edge pairs its face with its own negation).
        corners: (E, 7) long, the edge's two vertices, the third vertex of each adjacent face (the edge's
            first vertex if none), whether that third vertex exists (0 / 1), and face_a.
        num_faces: F, the number of faces it was built from.
    """

    verts: torch.Tensor
    face_a: torch.Tensor
    face_b: torch.Tensor
    sides: torch.Tensor
    corners: torch.Tensor
    num_faces: int


def _unique_edges(faces: torch.Tensor, face_image: torch.Tensor | None,
                  boundary_only: bool = False) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Unique undirected edges (E, 2) of long ``faces`` (F, 3) (``boundary_only``: those with one face only) and the
    entries (E,) of their first two faces each (entry 3 f + k: edge (k, k + 1) of face f; -1: none)."""
    nf = faces.shape[0]
    a, b = faces, faces.roll(-1, 1)  # the edges (0, 1), (1, 2), (2, 0) of every face, in that order
    nv = int(faces.max()) + 1 if nf else 1
    lo, hi = torch.minimum(a, b).view(-1), torch.maximum(a, b).view(-1)
    key = lo * nv + hi
    if face_image is not None and nf:
        key.view(nf, 3).add_(face_image.long()[:, None] * (nv * nv))
    skey, order = torch.sort(key)
    first = torch.ones_like(skey, dtype=torch.bool)
    torch.ne(skey[1:], skey[:-1], out=first[1:])
    start = torch.nonzero(first).flatten()
    nxt = (start + 1).clamp_max(max(skey.numel() - 1, 0))
    two = (skey.index_select(0, nxt) == skey.index_select(0, start)) & (nxt > start)
    if boundary_only:
        start = start[~two]
        entry_a = order.index_select(0, start)
        entry_b = torch.full_like(entry_a, -1)
    else:
        entry_a = order.index_select(0, start)  # the edge's first entry (no integer division to decode its vertices)
        entry_b = torch.where(two, order.index_select(0, nxt), -1)
    return torch.stack([lo.index_select(0, entry_a), hi.index_select(0, entry_a)], -1), entry_a, entry_b


def _third_vertex(faces: torch.Tensor, ev: torch.Tensor, entry: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The vertex of the face of ``entry`` (E,) (see :func:`_unique_edges`) that is not on its edge ``ev`` (E, 2), and
    1 where it exists (a degenerate or missing face has none: the edge's first vertex, 0). The edge is the entry's
    own (k, k + 1), so that vertex can only be its corner k + 2."""
    e = entry.clamp_min(0)
    corner = e + torch.where(e % 3 == 0, 2, -1)  # 3 f + (k + 2) % 3
    third = faces.reshape(-1).index_select(0, corner)
    ok = (third != ev[:, 0]) & (third != ev[:, 1]) & (entry >= 0)
    return torch.where(ok, third, ev[:, 0]), ok.long()


@torch.no_grad()
def edge_topology(faces: torch.Tensor, face_image: torch.Tensor | None = None, *,
                  boundary_only: bool = False) -> EdgeTopology:
    """Edges, face adjacency and antialias lookups of ``faces`` (F, 3); build it once while the faces are fixed.

    ``face_image`` (F,): faces of different images are never adjacent, even where they share vertex
    indices (one posed mesh drawn into several images, as the fitter's patches do). Non-manifold
    edges (more than two faces) keep their first two faces. ``boundary_only``: only the edges with one face,
    in the same order: where every face is turned towards the camera (back faces culled before rasterizing)
    those are the only contours, so :func:`antialias` gives the same image and gradients with less to build.
    """
    faces = faces.long()
    nf = faces.shape[0]
    ev, entry_a, entry_b = _unique_edges(faces, face_image, boundary_only)
    fa, fb = entry_a // 3, torch.where(entry_b >= 0, entry_b // 3, -1)
    ta, oka = _third_vertex(faces, ev, entry_a)
    tb, okb = _third_vertex(faces, ev, entry_b)
    sides = torch.stack([fa, torch.where(fb >= 0, fb, fa + nf)])
    corners = torch.stack([ev[:, 0], ev[:, 1], ta, tb, oka, okb, fa], 1)
    return EdgeTopology(ev, fa, fb, sides, corners, nf)


def _clip_project(seg: torch.Tensor, K: torch.Tensor, img: torch.Tensor, near: float, clip: bool = True,
                  batched: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """Clip segments (E, 2, 3) to z >= near (at least one endpoint in front) and project -> (E, 2, 2), depth (E, 2).

    K (B, 3, 3), img (E,) the image of each segment. ``clip=False``: the caller knows no endpoint is behind.
    ``batched``: see :func:`apply_matrix`.
    """
    if clip:
        other = seg.flip(1)
        z = seg[..., 2]
        dz = other[..., 2] - z
        dz = torch.where(dz.abs() < 1e-12, torch.ones_like(dz), dz)
        t = torch.where(z < near, ((near - z) / dz).clamp(0, 1), 0)
        seg = seg + t[..., None] * (other - seg)
    uvw = apply_matrix(seg, K, img, batched)
    z = uvw[..., 2:].clamp_min(near * 0.5) if clip else uvw[..., 2:]
    return uvw[..., :2] / z, (seg[..., 2].clamp_min(near * 0.5) if clip else seg[..., 2])


def antialias(color: torch.Tensor, rast: Raster, verts_cam: torch.Tensor, faces: torch.Tensor,
              K: torch.Tensor | None = None, background=None, *, topology: EdgeTopology | None = None,
              chunk: int = 1 << 20) -> torch.Tensor:
    """Blend ``color`` (B, H, W, C) across visible contour edges -> (B, H, W, C).

    ``color`` may also be packed, (M, C) for the covered pixels ``rast.pix`` (``interpolate(..., packed=True)``
    and shading on it): then ``background`` is required and fills the rest.

    ``rast`` from :func:`rasterize` with the same ``verts_cam``/``faces``; ``K`` defaults to ``rast.K``.
    ``background`` (broadcastable to color) replaces ``color`` where ``rast.mask`` is False (None: keep
    ``color`` there, e.g. when it is already composited). ``topology``: the :func:`edge_topology` of ``faces``
    (built with ``face_image`` when meshes share vertex indices across images); build it once while the faces
    are fixed and pass it to every call. Without it each call builds its own (with ``rast.face_image`` for
    B > 1), as nvdiffrast does without a topology hash. Differentiable w.r.t. ``color`` and ``verts_cam``
    (the edge positions).
    """
    _check_color(color, rast, background)
    faces = faces.to(device=verts_cam.device, dtype=torch.long)
    if faces.shape[0] == 0 or rast.pix.numel() == 0:
        return _base_image(color, rast, background)[0]
    Kb, Kinv = _intrinsics(rast, K, verts_cam)
    topo = _topology_of(rast, faces, topology)
    with torch.no_grad():
        v = verts_cam.detach()
        edges = _edge_frames(_contour_corners(rast, v, faces, topo), v, Kb, Kinv, rast)
        cand = _edge_pixels(edges, chunk, v.dtype)
        win = None if cand is None else _winning_edges(cand, edges, rast, faces, verts_cam.dtype)
    if win is None:
        return _base_image(color, rast, background)[0]
    dist = _winner_distance(verts_cam, Kb, rast.near, edges.clip, win).to(color.dtype)[:, None]
    if background is not None and torch.is_tensor(background) and background.requires_grad:
        base, flat, fresh = _base_image(color, rast, background)  # autograd through the composite (to the background)
        return _blend(flat, dist, win, fresh, base.shape)
    return _composite_blend(color, rast, background, dist, win)


@dataclass
class _Edges:
    """The visible candidates among the contour edges (Ec of them), one column per edge.

    corners (Ec, 7): rows of :attr:`EdgeTopology.corners`; image (Ec,): the image of each edge (its index when
    B == 1, never read then); clip: some endpoint is behind the near plane; boxes (Ec, 2) long: the width and
    height of the box of pixels within half a pixel of the segment (0 for edges that are skipped); longs (7, Ec):
    x0, y0 of that box, its width, the image's flat pixel offset, the inward one-pixel step (x, y), the object;
    floats (8, Ec): the projected start a (x, y), the direction (x, y), the length, the side sign, 1 / depth at
    both ends; wh: (W, H) as a float tensor.
    """

    corners: torch.Tensor
    image: torch.Tensor
    clip: bool
    boxes: torch.Tensor
    longs: torch.Tensor
    floats: torch.Tensor
    wh: torch.Tensor


@dataclass
class _Candidates:
    """(pixel, edge) pairs within half a pixel of a segment: the edge (index into the contour edges), the pixel
    (x, y), its signed distance (pixels, > 0 on the object's side), the segment parameter t of its foot and the
    edge's columns of :attr:`_Edges.longs` and :attr:`_Edges.floats` (as rows)."""

    edge: torch.Tensor
    pxy: torch.Tensor
    dist: torch.Tensor
    t: torch.Tensor
    longs: torch.Tensor
    floats: torch.Tensor


@dataclass
class _Winners:
    """The closest valid edge of each pixel it blends: flat pixel index, the three pixels blended (the pixel,
    one step in, one step out) (N, 3), whether the pixel is inside, its centre (x, y) in the vertices' dtype,
    the edge's side sign, the nearest segment point (t clamped, beyond an end?) and the end distances' sign,
    and the edge's vertices (N, 2) and image (N,)."""

    pix: torch.Tensor
    idx3: torch.Tensor
    inside: torch.Tensor
    pxy: torch.Tensor
    sgn: torch.Tensor
    end: torch.Tensor
    sign_end: torch.Tensor
    edge_verts: torch.Tensor
    edge_image: torch.Tensor


def _check_color(color: torch.Tensor, rast: Raster, background) -> None:
    fresh = background is not None
    if color.dim() == 2 and (not fresh or color.shape[0] != rast.pix.numel()):
        raise ValueError(f"antialias: a packed color must be (M, C) with M = {rast.pix.numel()} covered pixels and "
                         f"needs a background, got {tuple(color.shape)}, background {'set' if fresh else 'None'}")


def _base_image(color: torch.Tensor, rast: Raster, background) -> tuple[torch.Tensor, torch.Tensor, bool]:
    """The image before blending (``color`` over ``background``), its (B * H * W, C) view and whether it is a new
    tensor (then the blend may write into it)."""
    nb, (h, w) = rast.num_images, rast.size
    c_dim = color.shape[-1]
    fresh = background is not None
    is_packed = color.dim() == 2
    _check_color(color, rast, background)
    shape = torch.Size((nb, h, w, c_dim))
    if fresh and (rast.pix.numel() or is_packed):
        # composite(color, rast.mask, background) as a fill and one scatter of the covered pixels (same values,
        # cheaper than a broadcasting where and its backward)
        bg = torch.as_tensor(background, dtype=color.dtype, device=color.device)
        flat = _over_background(color if is_packed else gather(color.reshape(nb * h * w, c_dim), rast.pix), rast.pix,
                                bg, shape)
        return flat.view(shape), flat, fresh
    base = composite(color, rast.mask, background) if fresh else color
    return base, base.reshape(nb * h * w, c_dim), fresh


def _over_background(packed: torch.Tensor, pix: torch.Tensor, bg: torch.Tensor, shape: torch.Size) -> torch.Tensor:
    """(B * H * W, C): ``bg`` everywhere, the covered pixels ``pix`` set to ``packed`` (M, C)."""
    flat = torch.empty((shape.numel() // shape[-1], shape[-1]), dtype=packed.dtype, device=packed.device)
    flat.view(shape).copy_(bg.expand(shape))
    return flat.index_put_((pix,), packed)


def _intrinsics(rast: Raster, K: torch.Tensor | None, verts_cam: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """K (B, 3, 3) of the call (``rast.K`` by default) and its inverse (the raster's when K is the same)."""
    nb = rast.num_images
    Kb = rast.K if K is None else (K.expand(nb, 3, 3) if K.dim() == 2 else K).to(verts_cam)
    if rast.Kinv is not None and (Kb is rast.K or (Kb.shape == rast.K.shape and torch.equal(Kb, rast.K))):
        return Kb, rast.Kinv
    return Kb, torch.linalg.inv(Kb.double()).to(verts_cam.dtype)


def _topology_of(rast: Raster, faces: torch.Tensor, topology: EdgeTopology | None) -> EdgeTopology:
    """The caller's topology (checked against ``faces``), or one built for this call."""
    if topology is None:
        per_image = rast.face_image if rast.num_images > 1 and rast.face_image.shape[0] == faces.shape[0] else None
        return edge_topology(faces, per_image)
    if topology.num_faces != faces.shape[0]:
        raise ValueError(f"antialias: topology was built from {topology.num_faces} faces, faces has {faces.shape[0]}")
    return topology


@torch.no_grad()
def _contour_corners(rast: Raster, v: torch.Tensor, faces: torch.Tensor, topo: EdgeTopology) -> torch.Tensor:
    """Rows of ``topo.corners`` (Ec, 7) of the contour edges: between a front- and a back-facing face, or a
    boundary edge of a face not seen edge-on."""
    if rast.facing is not None and rast.facing.shape[0] == faces.shape[0]:
        facing = rast.facing  # same verts as the rasterization
    else:
        tri = v[faces]
        facing = torch.sign((torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]) * tri[:, 0]).sum(-1))
    sides, corners = topo.sides.to(v.device), topo.corners.to(v.device)
    sab = torch.cat([facing, -facing])[sides]
    return corners[torch.nonzero(sab[0] * sab[1] < 0).flatten()]


@torch.no_grad()
def _object_side(pts: torch.Tensor, has_third: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Which side of each edge the object lies on, from the edges with their adjacent faces' third vertices
    ``pts`` (Ec, 4, 3) and whether those exist ``has_third`` (Ec, 2).

    Returns the unit normal m (Ec, 3) of the plane through the camera and the edge, the signed distances
    sd (Ec, 2) of the third vertices to it (0 if degenerate or missing) and the side (Ec,): that of the third
    vertices (the same side for both at a fold), taken from the face that is less edge-on, since a face seen
    edge-on has its third vertex on the plane.
    """
    seg = pts[:, :2]
    m = torch.linalg.cross(seg[:, 0], seg[:, 1])
    m = m / m.norm(dim=-1, keepdim=True).clamp_min(1e-30)
    x3 = pts[:, 2:]
    sd = torch.where(has_third != 0, (m[:, None] * x3).sum(-1) / x3.norm(dim=-1).clamp_min(1e-30), 0)
    sda = sd.abs()
    return m, sd, torch.sign(torch.where(sda[:, 0] >= sda[:, 1], sd[:, 0], sd[:, 1]))


@torch.no_grad()
def _edge_frames(ci: torch.Tensor, v: torch.Tensor, Kb: torch.Tensor, Kinv: torch.Tensor, rast: Raster) -> _Edges:
    """Project the contour edges ``ci`` (rows of :attr:`EdgeTopology.corners`), find the object's side of each
    and the box of pixels it may blend (:class:`_Edges`)."""
    nb, (h, w), near = rast.num_images, rast.size, rast.near
    one_image = nb == 1
    pts = gather(v, ci[:, :4])  # (Ec, 4, 3): the edge's endpoints, the adjacent faces' third vertices
    seg = pts[:, :2]
    fa_c = ci[:, 6]
    img = rast.face_image[fa_c] if not one_image else fa_c  # (img is only read with nb > 1)
    m, sd, side = _object_side(pts, ci[:, 4:6])
    zs = seg[..., 2]
    clip = bool((zs < near).any())
    ab, zab = _clip_project(seg, Kb, img, near, clip)
    a = ab[:, 0]
    dvec = ab[:, 1] - a
    length = dvec.norm(dim=-1)
    perp = torch.stack([-dvec[:, 1], dvec[:, 0]], -1)
    # which side of the image line is the object's: the plane's image line l = m^T Kinv, tested at a + perp
    lk = apply_matrix(m, Kinv.transpose(1, 2), img)
    sgn = side * torch.sign((lk[:, :2] * (a + perp)).sum(-1) + lk[:, 2])
    good = ((sd[:, 0] * sd[:, 1] >= 0) & (length > 1e-6) & (sgn != 0) & torch.isfinite(ab).flatten(1).all(1)
            & (zs.amax(1) >= near))
    # the boxes of pixels within half a pixel of the segments
    wh = torch.tensor([w, h], dtype=ab.dtype, device=ab.device)
    b0 = torch.ceil(torch.minimum(ab[:, 0], ab[:, 1]) - 0.5).clamp(min=torch.zeros_like(wh), max=wh)
    b1 = torch.floor(torch.maximum(ab[:, 0], ab[:, 1]) + 0.5).clamp(min=-torch.ones_like(wh), max=wh - 1)
    bwh = torch.where(good[:, None], (b1 - b0 + 1).clamp_min(0), 0).long()
    # the step is one pixel along the axis closest to the inward normal
    n_in = perp * sgn[:, None]
    horiz = n_in[:, 0].abs() >= n_in[:, 1].abs()
    sxy = torch.where(torch.stack([horiz, ~horiz], -1), torch.sign(n_in), 0).long()
    el = torch.stack([b0[:, 0].long(), b0[:, 1].long(), bwh[:, 0],
                      img * (h * w) if not one_image else torch.zeros_like(bwh[:, 0]), sxy[:, 0], sxy[:, 1],
                      rast.face_object[fa_c]])  # (7, Ec)
    ef = torch.stack([a[:, 0], a[:, 1], dvec[:, 0], dvec[:, 1], length, sgn, 1 / zab[:, 0], 1 / zab[:, 1]])  # (8, Ec)
    return _Edges(ci, img, clip, bwh, el, ef, wh)


@torch.no_grad()
def _box_pixel_distances(le: torch.Tensor, fe: torch.Tensor, local: torch.Tensor, dtype: torch.dtype):
    """Pixels ``local`` (N,) of the edges' boxes (their columns ``le``, ``fe`` of :class:`_Edges`; the first 3 and 6
    rows are enough): x, y, the signed distance to the segment (beyond an end: to that endpoint) times the side sign
    (> 0 inside), and the segment parameter t of the pixel's foot on the edge's line."""
    px = le[0] + local % le[2]
    py = le[1] + local // le[2]
    qx, qy = px.to(dtype) - fe[0], py.to(dtype) - fe[1]
    len2 = fe[4].square()
    t = (qx * fe[2] + qy * fe[3]) / len2
    perp = (fe[2] * qy - fe[3] * qx) / fe[4]
    rx, ry = qx - t.clamp(0, 1) * fe[2], qy - t.clamp(0, 1) * fe[3]
    rn = (rx.square() + ry.square() + 1e-12).sqrt()
    d = torch.where((t < 0) | (t > 1), torch.where(perp >= 0, rn, -rn), perp) * fe[5]
    return px, py, d, t


@torch.no_grad()
def _edge_pixels(edges: _Edges, chunk: int, dtype: torch.dtype) -> _Candidates | None:
    """Every (pixel, edge) pair with the pixel centre within half a pixel of the segment (None: no pair)."""
    el, ef, bwh = edges.longs, edges.floats, edges.boxes
    cand = []
    for e, local in expand(bwh[:, 0] * bwh[:, 1], chunk):
        # the columns the distances read for every box pixel; all of them for the pairs kept only
        px, py, d, t = _box_pixel_distances(el[:3].index_select(1, e), ef[:6].index_select(1, e), local, dtype)
        keep = torch.nonzero(d.abs() < 0.5).flatten()
        ek = e[keep]
        cand.append((ek, torch.stack([px[keep], py[keep]], -1), d[keep], t[keep], el.index_select(1, ek).T,
                     ef.index_select(1, ek).T))
    if not cand:
        return None
    return _Candidates(*(cand[0] if len(cand) == 1 else (torch.cat(c) for c in zip(*cand, strict=True))))


@torch.no_grad()
def _winning_edges(cand: _Candidates, edges: _Edges, rast: Raster, faces: torch.Tensor,
                   dtype: torch.dtype) -> _Winners | None:
    """The closest valid edge of each pixel (None: no valid pair).

    A pair is valid when the pixel one step inside shows the edge's object and the one a step outside (across the
    edge) the background or something behind the edge; the pixel's own content does not enter, so validity does
    not flip when the edge crosses its centre.
    """
    nb, (h, w) = rast.num_images, rast.size
    e, pxy, d0, t, le, fe = cand.edge, cand.pxy, cand.dist, cand.t, cand.longs, cand.floats
    pix = le[:, 3] + pxy[:, 1] * w + pxy[:, 0]
    z_edge = 1.0 / ((1 - t) * fe[:, 6] + t * fe[:, 7])
    sxy = le[:, 4:6]
    npix = nb * h * w
    step = sxy[:, 1] * w + sxy[:, 0]
    wh_l = edges.wh.long()
    fwd_xy, bwd_xy = pxy + sxy, pxy - sxy
    fwd_in, bwd_in = (fwd_xy >= 0) & (fwd_xy < wh_l), (bwd_xy >= 0) & (bwd_xy < wh_l)
    fwd_in, bwd_in = fwd_in[:, 0] & fwd_in[:, 1], bwd_in[:, 0] & bwd_in[:, 1]  # (no reduction over a short axis)
    p_fwd = (pix + step).clamp(0, npix - 1)  # one step further into the object (read only where fwd_in)
    p_bwd = (pix - step).clamp(0, npix - 1)  # one step out
    face_flat, obj_flat = rast.face.reshape(-1), rast.object.reshape(-1)
    depth_flat, mask_flat = rast.depth_detached().reshape(-1), rast.mask.reshape(-1)
    e_v = gather(edges.corners[:, :2], e)
    # inside: the edge's object (an occluder in front of a hidden edge fails the outside test)
    fwd_ok = fwd_in & mask_flat[p_fwd] & (obj_flat[p_fwd] == le[:, 6])
    # outside: background, or something behind the edge that is not the surface continuing past it
    fv = gather(faces, face_flat[p_bwd].clamp_min(0))
    touch = (fv == e_v[:, :1]) | (fv == e_v[:, 1:])
    touch = touch[:, 0] | touch[:, 1] | touch[:, 2]
    bwd_ok = bwd_in & (~mask_flat[p_bwd] | ((depth_flat[p_bwd] > z_edge * (1 + 1e-4)) & ~touch))
    ok = torch.nonzero(fwd_ok & bwd_ok).flatten()
    if ok.numel() == 0:
        return None
    win = _closest(ok, pix, d0, npix)
    t_win, sgn_w = t[win], fe[win, 5]
    e_win = e[win]
    return _Winners(
        pix=pix[win], idx3=torch.stack([pix[win], p_fwd[win], p_bwd[win]], 1), inside=(d0 >= 0)[win],
        pxy=pxy[win].to(dtype), sgn=sgn_w,
        end=torch.stack([t_win.clamp(0, 1), (t_win < 0) | (t_win > 1)], -1),  # the nearest segment point, beyond an end?
        sign_end=torch.where(d0[win] * sgn_w >= 0, sgn_w, -sgn_w),  # the end distances' sign (perp's side) times sgn
        edge_verts=gather(edges.corners[:, :2], e_win), edge_image=gather(edges.image, e_win) if nb > 1 else e_win,
    )


@torch.no_grad()
def _closest(ok: torch.Tensor, pix: torch.Tensor, dist: torch.Tensor, npix: int) -> torch.Tensor:
    """The entries of ``ok`` (indices of valid pairs) that are the closest valid pair of their pixel."""
    pix_ok = pix[ok]
    arange = torch.arange(ok.numel(), device=ok.device)
    key = (dist[ok].abs().float().view(torch.int32).long() << 32) | arange
    buf = torch.full((npix,), _KEY_EMPTY, dtype=torch.long, device=pix.device)
    buf.scatter_reduce_(0, pix_ok, key, reduce="amin", include_self=True)
    return ok[torch.nonzero((buf[pix_ok] & 0xFFFFFFFF) == arange).flatten()]


def _winner_distance(verts_cam: torch.Tensor, Kb: torch.Tensor, near: float, clip: bool, win: _Winners) -> torch.Tensor:
    """Differentiable signed distance d (N,) (pixels, > 0 inside, clamped to [-0.5, 0.5]) of each winner's pixel
    centre to its edge (beyond an end: to that endpoint)."""
    ab_g, _ = _clip_project(gather(verts_cam, win.edge_verts), Kb, win.edge_image, near, clip, batched=True)
    a_g = ab_g[:, 0]
    d_g = ab_g[:, 1] - a_g
    q_g = win.pxy - a_g
    cr = d_g[:, 0] * q_g[:, 1] - d_g[:, 1] * q_g[:, 0]  # |d_g| x the signed distance to the line
    r = q_g - win.end[:, :1] * d_g  # to the nearest point of the segment (an endpoint beyond the ends)
    d_end = (r.square().sum(-1) + 1e-12).sqrt() * win.sign_end
    return torch.where(win.end[:, 1] != 0, d_end, cr * win.sgn / d_g.norm(dim=-1)).clamp(-0.5, 0.5)


def _blend(flat: torch.Tensor, dist: torch.Tensor, win: _Winners, fresh: bool, shape: torch.Size) -> torch.Tensor:
    """The image ``flat`` (B * H * W, C) with each winner's pixel blended across its edge -> ``shape``.

    Coverage c = 0.5 + d (``dist`` (N, 1)). Pixel = c * S + (1 - c) * B with the object colour S and the colour
    behind B estimated so that the result is continuous when the edge crosses the pixel centre (where the hard
    raster flips):
      inside  (d >= 0): S = 2d col(q) + (1 - 2d) col(q + step),  B = col(q - step)
      outside (d <  0): S = col(q + step),  B = -2d col(q) + (1 + 2d) col(q - step)
    (at d = 0 both give (col(q + step) + col(q - step)) / 2; at |d| = 0.5 the hard colour col(q)). Expanded, the
    weights of (col(q), col(q + step), col(q - step)) are (0, 1/2, 1/2) + d P1 + d^2 P2 with
    inside P1 = (1, 0, -1), P2 = (2, -2, 0) and outside P1 = (-1, 1, 0), P2 = (2, 0, -2).
    ``fresh``: ``flat`` is antialias's own tensor and is written in place.
    """
    wts = _blend_weights(dist, win.inside)[0]
    out = torch.bmm(wts[:, None, :], gather(flat, win.idx3))[:, 0]
    if fresh:
        return flat.index_put_((win.pix,), out).view(shape)
    return flat.index_put((win.pix,), out).view(shape)


def _blend_weights(dist: torch.Tensor, inside: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The weights (N, 3) of (col(q), col(q + step), col(q - step)) at coverage 0.5 + ``dist`` (N, 1) (see
    :func:`_blend`) and their derivative in dist (N, 3)."""
    poly = torch.tensor([[[-1.0, 1.0, 0.0], [2.0, 0.0, -2.0]], [[1.0, 0.0, -1.0], [2.0, -2.0, 0.0]]],
                        dtype=dist.dtype, device=dist.device)[inside.long()]
    wts = torch.addcmul(poly[:, 0], poly[:, 1], dist).mul_(dist) + torch.tensor([0.0, 0.5, 0.5], dtype=dist.dtype,
                                                                                  device=dist.device)
    return wts, torch.addcmul(poly[:, 0], poly[:, 1], dist, value=2.0)


def _composite_blend(color: torch.Tensor, rast: Raster, background, dist: torch.Tensor, win: _Winners) -> torch.Tensor:
    """``_blend(_base_image(color, rast, background), dist, win)`` as one autograd node (:class:`_BlendFn`; the
    background gets no gradient)."""
    nb, (h, w) = rast.num_images, rast.size
    c_dim = color.shape[-1]
    shape = torch.Size((nb, h, w, c_dim))
    if background is None:
        return _BlendFn.apply(color.reshape(nb * h * w, c_dim), dist, None, rast.pix, win, shape)
    bg = torch.as_tensor(background, dtype=color.dtype, device=color.device)
    src = color if color.dim() == 2 else gather(color.reshape(nb * h * w, c_dim), rast.pix)
    return _BlendFn.apply(src, dist, bg, rast.pix, win, shape)


class _BlendFn(torch.autograd.Function):
    """The base image (``src``: the packed covered pixels over ``bg``, or with ``bg`` None the whole (B H W, C)
    image) with the winners' pixels blended across their edges (:func:`_blend`), differentiable w.r.t. ``src`` and
    ``dist``: one node instead of the scatters' and the blend's."""

    @staticmethod
    def forward(ctx, src, dist, bg, pix, win, shape):
        flat = src.clone() if bg is None else _over_background(src, pix, bg, shape)
        wts, dwts = _blend_weights(dist, win.inside)
        col3 = gather(flat, win.idx3)  # (N, 3, C)
        out = col3[:, 0] * wts[:, :1]  # (mul, add in this order: the rounding of a (1, 3) x (3, C) bmm)
        out += col3[:, 1] * wts[:, 1:2]
        out += col3[:, 2] * wts[:, 2:]
        flat.index_put_((win.pix,), out)
        ctx.save_for_backward(pix, win.pix, win.idx3, wts, dwts, col3)
        ctx.packed = bg is not None
        return flat.view(shape)

    @staticmethod
    def backward(ctx, g):
        pix, wpix, idx3, wts, dwts, col3 = ctx.saved_tensors
        c_dim = g.shape[-1]
        g = g.reshape(-1, c_dim)
        g_out = g.index_select(0, wpix)  # (N, C)
        g_src = g_dist = None
        if ctx.needs_input_grad[0]:
            gf = g.index_fill(0, wpix, 0)
            gf.index_add_(0, idx3.reshape(-1), (wts[:, :, None] * g_out[:, None, :]).reshape(-1, c_dim))
            g_src = gf.index_select(0, pix) if ctx.packed else gf
        if ctx.needs_input_grad[1]:
            g_dist = (torch.bmm(col3, g_out[:, :, None])[:, :, 0] * dwts).sum(1, keepdim=True)
        return g_src, g_dist, None, None, None, None
