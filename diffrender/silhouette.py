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

from dataclasses import dataclass, field

import torch

from .raster import _KEY_EMPTY, Raster, apply_matrix, expand, gather
from .shading import composite

__all__ = ["EdgeTopology", "edge_topology", "antialias"]


@dataclass
class EdgeTopology:
    """Unique undirected edges of a packed face list: verts (E, 2), the first two adjacent faces (E,) (-1: none)."""

    verts: torch.Tensor
    face_a: torch.Tensor
    face_b: torch.Tensor
    _tables: dict = field(default_factory=dict, repr=False, compare=False)  # per-faces lookup tables (antialias)


@torch.no_grad()
def edge_topology(faces: torch.Tensor, face_image: torch.Tensor | None = None) -> EdgeTopology:
    """Edges and face adjacency of ``faces`` (F, 3). Cache it when the topology is fixed over a fit.

    ``face_image`` (F,): faces of different images are never adjacent, even where they share vertex
    indices (one posed mesh drawn into several images, as the fitter's patches do). Non-manifold
    edges (more than two faces) keep their first two faces.
    """
    faces = faces.long()
    nf = faces.shape[0]
    e = faces[:, [0, 1, 1, 2, 2, 0]].view(nf * 3, 2)
    nv = int(faces.max()) + 1 if nf else 1
    key = torch.minimum(e[:, 0], e[:, 1]) * nv + torch.maximum(e[:, 0], e[:, 1])
    if face_image is not None and nf:
        key = key + face_image.long().repeat_interleave(3) * (nv * nv)
    skey, order = torch.sort(key)
    first = torch.ones_like(skey, dtype=torch.bool)
    first[1:] = skey[1:] != skey[:-1]
    start = torch.nonzero(first).flatten()
    uniq = skey[start]
    nxt = (start + 1).clamp_max(max(skey.numel() - 1, 0))
    two = (skey[nxt] == uniq) & (nxt > start)
    face_a = order[start] // 3
    face_b = torch.where(two, order[nxt] // 3, -1)
    return EdgeTopology(torch.stack([(uniq // nv) % nv, uniq % nv], -1), face_a, face_b)


_TOPOLOGY_CACHE: list = []  # [(faces copy, topology)] of the last call: fits often keep one topology


def _cached_topology(faces: torch.Tensor, face_image: torch.Tensor | None = None) -> tuple[EdgeTopology, torch.Tensor]:
    """edge_topology(faces, face_image), reusing the previous call's result when both are equal (O(F) checks).

    Also returns the faces the topology was built from (a private copy: its lookup tables stay valid).
    """
    if _TOPOLOGY_CACHE:
        f0, i0, topo = _TOPOLOGY_CACHE[0]
        if f0.shape == faces.shape and f0.device == faces.device and torch.equal(f0, faces):
            if (i0 is None and face_image is None) or (i0 is not None and face_image is not None and torch.equal(i0, face_image)):
                return topo, f0
    topo = edge_topology(faces, face_image)
    _TOPOLOGY_CACHE[:] = [(faces.clone(), None if face_image is None else face_image.clone(), topo)]
    return topo, _TOPOLOGY_CACHE[0][0]


@torch.no_grad()
def _edge_tables(topo: EdgeTopology, faces: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per edge lookups that depend on the topology only (cached on ``topo`` for these ``faces``).

    fab (2, E): indices into cat([facing, -facing]) whose product is < 0 exactly at contour edges (a boundary
    edge pairs its face with its negation). info (E, 7): the edge's two vertices, the third vertex of each
    adjacent face (the edge's first vertex if none), whether that third vertex exists (0 / 1), face_a.
    """
    key = (faces.data_ptr(), faces._version, tuple(faces.shape), str(faces.device))
    if topo._tables.get("key") == key:
        return topo._tables["fab"], topo._tables["info"]
    nf = faces.shape[0]
    ev = topo.verts
    fa, fb = topo.face_a, topo.face_b

    def third(fc):  # the vertex of face fc that is not on the edge (a degenerate or missing face: none)
        fv = faces[fc.clamp_min(0)]
        om = (fv != ev[:, :1]) & (fv != ev[:, 1:])
        ok = (om.sum(1) == 1) & (fc >= 0)
        return torch.where(ok, (fv * om).sum(1), ev[:, 0]), ok.long()

    ta, oka = third(fa)
    tb, okb = third(fb)
    fab = torch.stack([fa, torch.where(fb >= 0, fb, fa + nf)])
    info = torch.stack([ev[:, 0], ev[:, 1], ta, tb, oka, okb, fa], 1)
    topo._tables.clear()
    topo._tables.update(key=key, fab=fab, info=info)
    return fab, info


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

    ``rast`` from :func:`rasterize` with the same ``verts_cam``/``faces``; ``K`` defaults to ``rast.K``.
    ``background`` (broadcastable to color) replaces ``color`` where ``rast.mask`` is False (None: keep
    ``color`` there, e.g. when it is already composited). ``topology``: a cached :func:`edge_topology` (built
    with ``face_image`` when meshes share vertex indices across images; by default it is, for B > 1).
    Differentiable w.r.t. ``color`` and ``verts_cam`` (the edge positions).
    """
    nb, (h, w) = rast.num_images, rast.size
    c_dim = color.shape[-1]
    fresh = background is not None  # base is a new tensor: the blend may write into it
    if fresh and rast.pix.numel():
        # composite(color, rast.mask, background) as a fill and one scatter of the covered pixels (same values,
        # cheaper than a broadcasting where and its backward)
        bg = torch.as_tensor(background, dtype=color.dtype, device=color.device)
        flat = torch.empty((nb * h * w, c_dim), dtype=color.dtype, device=color.device)
        flat.view(color.shape).copy_(bg.expand_as(color))
        flat.index_put_((rast.pix,), gather(color.reshape(nb * h * w, c_dim), rast.pix))
        base = flat.view(color.shape)
    else:
        base = composite(color, rast.mask, background) if fresh else color
        flat = base.reshape(nb * h * w, c_dim)
    faces = faces.to(device=verts_cam.device, dtype=torch.long)
    if faces.shape[0] == 0 or rast.pix.numel() == 0:
        return base
    Kb = rast.K if K is None else (K.expand(nb, 3, 3) if K.dim() == 2 else K).to(verts_cam)
    if rast.Kinv is not None and (Kb is rast.K or (Kb.shape == rast.K.shape and torch.equal(Kb, rast.K))):
        Kinv = rast.Kinv
    else:
        Kinv = torch.linalg.inv(Kb.double()).to(verts_cam.dtype)
    near = rast.near
    if topology is None:
        per_image = rast.face_image if nb > 1 and rast.face_image.shape[0] == faces.shape[0] else None
        topo, faces_t = _cached_topology(faces, per_image)
    else:
        topo, faces_t = topology, faces
    fab, info = _edge_tables(topo, faces_t)
    face_image, face_object = rast.face_image, rast.face_object
    one_image = nb == 1

    with torch.no_grad():
        v = verts_cam.detach()
        if rast.facing is not None and rast.facing.shape[0] == faces.shape[0]:
            facing = rast.facing  # same verts as the rasterization
        else:
            tri = v[faces]
            facing = torch.sign((torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]) * tri[:, 0]).sum(-1))
        # contour edges: a front- and a back-facing face, or a boundary edge of a face not seen edge-on
        sab = torch.cat([facing, -facing])[fab]
        eid = torch.nonzero(sab[0] * sab[1] < 0).flatten()
        ci = info[eid]
        pts = gather(v, ci[:, :4])  # (Ec, 4, 3): the edge's endpoints, the adjacent faces' third vertices
        seg = pts[:, :2]
        fa_c = ci[:, 6]
        img = face_image[fa_c] if not one_image else fa_c  # (img is only read with nb > 1)
        m = torch.linalg.cross(seg[:, 0], seg[:, 1])  # normal of the plane through the camera and the edge
        m = m / m.norm(dim=-1, keepdim=True).clamp_min(1e-30)
        # signed distance of each adjacent face's third vertex to that plane (0 if degenerate or missing):
        # the object lies on the side of the third vertices (the same side for both at a fold); take the
        # face that is less edge-on, since a face seen edge-on has its third vertex on the plane
        x3 = pts[:, 2:]
        sd = torch.where(ci[:, 4:6] != 0, (m[:, None] * x3).sum(-1) / x3.norm(dim=-1).clamp_min(1e-30), 0)
        sda = sd.abs()
        side = torch.sign(torch.where(sda[:, 0] >= sda[:, 1], sd[:, 0], sd[:, 1]))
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
        b0 = torch.ceil(ab.amin(1) - 0.5).clamp(min=torch.zeros_like(wh), max=wh)
        b1 = torch.floor(ab.amax(1) + 0.5).clamp(min=-torch.ones_like(wh), max=wh - 1)
        bwh = torch.where(good[:, None], (b1 - b0 + 1).clamp_min(0), 0).long()
        # per edge: long (x0, y0, box width, image offset, step x, step y, object); float (a, dvec, 1/len^2, sgn,
        # 1/za, 1/zb). The step is one pixel along the axis closest to the inward normal
        n_in = perp * sgn[:, None]
        horiz = n_in[:, 0].abs() >= n_in[:, 1].abs()
        sxy = torch.where(torch.stack([horiz, ~horiz], -1), torch.sign(n_in), 0).long()
        el = torch.stack([b0[:, 0].long(), b0[:, 1].long(), bwh[:, 0],
                          img * (h * w) if not one_image else torch.zeros_like(bwh[:, 0]), sxy[:, 0], sxy[:, 1],
                          face_object[fa_c]])  # (7, Ec)
        ef = torch.stack([a[:, 0], a[:, 1], dvec[:, 0], dvec[:, 1], length, sgn, 1 / zab[:, 0], 1 / zab[:, 1]])  # (8, Ec)
        cand = []
        for e, local in expand(bwh[:, 0] * bwh[:, 1], chunk):
            le = el.index_select(1, e)
            fe = ef.index_select(1, e)
            px = le[0] + local % le[2]
            py = le[1] + local // le[2]
            qx, qy = px.to(v.dtype) - fe[0], py.to(v.dtype) - fe[1]
            len2 = fe[4].square()
            t = (qx * fe[2] + qy * fe[3]) / len2
            # signed distance to the segment (beyond an end: to that endpoint), times sgn (> 0 inside)
            perp = (fe[2] * qy - fe[3] * qx) / fe[4]
            rx, ry = qx - t.clamp(0, 1) * fe[2], qy - t.clamp(0, 1) * fe[3]
            rn = (rx.square() + ry.square() + 1e-12).sqrt()
            d = torch.where((t < 0) | (t > 1), torch.where(perp >= 0, rn, -rn), perp) * fe[5]
            keep = torch.nonzero(d.abs() < 0.5).flatten()
            cand.append((e[keep], torch.stack([px[keep], py[keep]], -1), d[keep], t[keep], le[:, keep].T, fe[:, keep].T))
        if not cand:
            return base
        e, pxy, d0, t, le, fe = cand[0] if len(cand) == 1 else (torch.cat(c) for c in zip(*cand, strict=True))
        px, py = pxy[:, 0], pxy[:, 1]
        pix = le[:, 3] + py * w + px
        # validity of every (pixel, edge) candidate: the pixel on the inside shows the edge's object, the one
        # on the outside (one step across the edge) shows the background or something behind the edge
        z_edge = 1.0 / ((1 - t) * fe[:, 6] + t * fe[:, 7])
        sxy = le[:, 4:6]
        inside = d0 >= 0
        npix = nb * h * w
        step = sxy[:, 1] * w + sxy[:, 0]
        wh_l = wh.long()
        fwd_xy, bwd_xy = pxy + sxy, pxy - sxy
        fwd_in = ((fwd_xy >= 0) & (fwd_xy < wh_l)).all(1)
        bwd_in = ((bwd_xy >= 0) & (bwd_xy < wh_l)).all(1)
        p_fwd = (pix + step).clamp(0, npix - 1)  # one step further into the object (read only where fwd_in)
        p_bwd = (pix - step).clamp(0, npix - 1)  # one step out
        face_flat, obj_flat = rast.face.reshape(-1), rast.object.reshape(-1)
        depth_flat, mask_flat = rast.depth_detached().reshape(-1), rast.mask.reshape(-1)
        e_v = gather(ci[:, :2], e)
        # inside: the edge's object (an occluder in front of a hidden edge fails the outside test)
        fwd_ok = fwd_in & mask_flat[p_fwd] & (obj_flat[p_fwd] == le[:, 6])
        # outside: background, or something behind the edge that is not the surface continuing past it
        fv = gather(faces, face_flat[p_bwd].clamp_min(0))
        touch = (fv[:, :, None] == e_v[:, None, :]).flatten(1).any(1)
        bwd_ok = bwd_in & (~mask_flat[p_bwd] | ((depth_flat[p_bwd] > z_edge * (1 + 1e-4)) & ~touch))
        # both neighbours across the edge must agree with it (object one step in, something behind one step out);
        # the pixel's own content does not enter, so validity does not flip when the edge crosses its centre
        ok = torch.nonzero(fwd_ok & bwd_ok).flatten()
        if ok.numel() == 0:
            return base
        # per pixel, the closest valid edge wins
        pix_ok = pix[ok]
        arange = torch.arange(ok.numel(), device=ok.device)
        key = (d0[ok].abs().float().view(torch.int32).long() << 32) | arange
        buf = torch.full((npix,), _KEY_EMPTY, dtype=torch.long, device=v.device)
        buf.scatter_reduce_(0, pix_ok, key, reduce="amin", include_self=True)
        win = ok[torch.nonzero((buf[pix_ok] & 0xFFFFFFFF) == arange).flatten()]
        pix, e, t_win, inside = pix[win], e[win], t[win], inside[win]
        pxy_f = pxy[win].to(verts_cam.dtype)
        sgn_w = fe[win, 5]
        end = torch.stack([t_win.clamp(0, 1), (t_win < 0) | (t_win > 1)], -1)  # the nearest segment point, beyond an end?
        sign_end = torch.where(d0[win] * sgn_w >= 0, sgn_w, -sgn_w)  # the end distances' sign (perp's side) times sgn
        idx3 = torch.stack([pix, p_fwd[win], p_bwd[win]], 1)
        # blend weights w = P0 + d P1 + d^2 P2 of (col(q), col(q + step), col(q - step)) (see below)
        poly = torch.tensor([[[-1.0, 1.0, 0.0], [2.0, 0.0, -2.0]], [[1.0, 0.0, -1.0], [2.0, -2.0, 0.0]]],
                            dtype=flat.dtype, device=flat.device)[inside.long()]
        ev_w = gather(ci[:, :2], e)
        img_w = gather(img, e) if not one_image else e

    # differentiable signed distance d (pixels, > 0 inside) of the winners; coverage c = 0.5 + d.
    # Pixel = c * S + (1 - c) * B with the object colour S and the colour behind B estimated so that the result
    # is continuous when the edge crosses the pixel centre (where the hard raster flips):
    #   inside  (d >= 0): S = 2d col(q) + (1 - 2d) col(q + step),  B = col(q - step)
    #   outside (d <  0): S = col(q + step),  B = -2d col(q) + (1 + 2d) col(q - step)
    # (at d = 0 both give (col(q + step) + col(q - step)) / 2; at |d| = 0.5 the hard colour col(q)). Expanded, the
    # weights of (col(q), col(q + step), col(q - step)) are (0, 1/2, 1/2) + d P1 + d^2 P2 with
    # inside P1 = (1, 0, -1), P2 = (2, -2, 0) and outside P1 = (-1, 1, 0), P2 = (2, 0, -2).
    ab_g, _ = _clip_project(gather(verts_cam, ev_w), Kb, img_w, near, clip, batched=True)
    a_g = ab_g[:, 0]
    d_g = ab_g[:, 1] - a_g
    q_g = pxy_f - a_g
    cr = d_g[:, 0] * q_g[:, 1] - d_g[:, 1] * q_g[:, 0]  # |d_g| x the signed distance to the line
    r = q_g - end[:, :1] * d_g  # to the nearest point of the segment (an endpoint beyond the ends)
    d_end = (r.square().sum(-1) + 1e-12).sqrt() * sign_end
    dist = torch.where(end[:, 1] != 0, d_end, cr * sgn_w / d_g.norm(dim=-1)).clamp(-0.5, 0.5)
    dist = dist.to(flat.dtype)[:, None]
    wts = torch.addcmul(poly[:, 0], poly[:, 1], dist).mul_(dist) + torch.tensor([0.0, 0.5, 0.5], dtype=flat.dtype,
                                                                                  device=flat.device)
    out = torch.bmm(wts[:, None, :], gather(flat, idx3))[:, 0]
    if fresh:
        return flat.index_put_((pix,), out).view(nb, h, w, c_dim)
    return flat.index_put((pix,), out).view(nb, h, w, c_dim)

