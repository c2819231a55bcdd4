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

from .raster import _KEY_EMPTY, Raster, enumerate_boxes, gather
from .shading import composite

__all__ = ["EdgeTopology", "edge_topology", "antialias"]


@dataclass
class EdgeTopology:
    """Unique undirected edges of a packed face list: verts (E, 2), the first two adjacent faces (E,) (-1: none)."""

    verts: torch.Tensor
    face_a: torch.Tensor
    face_b: torch.Tensor


@torch.no_grad()
def edge_topology(faces: torch.Tensor) -> EdgeTopology:
    """Edges and face adjacency of ``faces`` (F, 3). Cache it when the topology is fixed over a fit.

    Non-manifold edges (more than two faces) keep their first two faces.
    """
    faces = faces.long()
    nf = faces.shape[0]
    e = faces[:, [0, 1, 1, 2, 2, 0]].view(nf * 3, 2)
    nv = int(faces.max()) + 1 if nf else 1
    key = torch.minimum(e[:, 0], e[:, 1]) * nv + torch.maximum(e[:, 0], e[:, 1])
    skey, order = torch.sort(key)
    first = torch.ones_like(skey, dtype=torch.bool)
    first[1:] = skey[1:] != skey[:-1]
    start = torch.nonzero(first).flatten()
    uniq = skey[start]
    nxt = (start + 1).clamp_max(max(skey.numel() - 1, 0))
    two = (skey[nxt] == uniq) & (nxt > start)
    face_a = order[start] // 3
    face_b = torch.where(two, order[nxt] // 3, -1)
    return EdgeTopology(torch.stack([uniq // nv, uniq % nv], -1), face_a, face_b)


_TOPOLOGY_CACHE: list = []  # [(faces copy, topology)] of the last call: fits often keep one topology


def _cached_topology(faces: torch.Tensor) -> EdgeTopology:
    """edge_topology(faces), reusing the previous call's result when ``faces`` is equal (an O(F) check)."""
    if _TOPOLOGY_CACHE:
        f0, topo = _TOPOLOGY_CACHE[0]
        if f0.shape == faces.shape and f0.device == faces.device and torch.equal(f0, faces):
            return topo
    topo = edge_topology(faces)
    _TOPOLOGY_CACHE[:] = [(faces.clone(), topo)]
    return topo


def _clip_project(seg: torch.Tensor, K: torch.Tensor, near: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Clip segments (E, 2, 3) to z >= near (at least one endpoint in front) and project -> (E, 2, 2), depth (E, 2)."""
    p0, p1 = seg[:, 0], seg[:, 1]
    z0, z1 = p0[:, 2:3], p1[:, 2:3]
    dz = z1 - z0
    dz = torch.where(dz.abs() < 1e-12, torch.ones_like(dz), dz)
    q0 = torch.where(z0 < near, p0 + ((near - z0) / dz).clamp(0, 1) * (p1 - p0), p0)
    q1 = torch.where(z1 < near, p1 + ((near - z1) / -dz).clamp(0, 1) * (p0 - p1), p1)
    q = torch.stack([q0, q1], 1)
    uvw = q @ K.transpose(-1, -2)
    z = uvw[..., 2].clamp_min(near * 0.5)
    return uvw[..., :2] / z[..., None], q[..., 2].clamp_min(near * 0.5)


def antialias(color: torch.Tensor, rast: Raster, verts_cam: torch.Tensor, faces: torch.Tensor,
              K: torch.Tensor | None = None, background=None, *, topology: EdgeTopology | None = None,
              chunk: int = 1 << 20) -> torch.Tensor:
    """Blend ``color`` (B, H, W, C) across visible contour edges -> (B, H, W, C).

    ``rast`` from :func:`rasterize` with the same ``verts_cam``/``faces``; ``K`` defaults to ``rast.K``.
    ``background`` (broadcastable to color) replaces ``color`` where ``rast.mask`` is False (None: keep
    ``color`` there, e.g. when it is already composited). ``topology``: a cached :func:`edge_topology`.
    Differentiable w.r.t. ``color`` and ``verts_cam`` (the edge positions).
    """
    nb, (h, w) = rast.num_images, rast.size
    c_dim = color.shape[-1]
    base = composite(color, rast.mask, background) if background is not None else color
    flat = base.reshape(nb * h * w, c_dim)
    faces = faces.to(device=verts_cam.device, dtype=torch.long)
    if faces.shape[0] == 0 or not bool(rast.mask.any()):
        return base
    Kb = rast.K if K is None else (K.expand(nb, 3, 3) if K.dim() == 2 else K).to(verts_cam)
    near = rast.near
    topo = _cached_topology(faces) if topology is None else topology
    face_image, face_object = rast.face_image, rast.face_object

    with torch.no_grad():
        v = verts_cam.detach()
        if rast.facing is not None and rast.facing.shape[0] == faces.shape[0]:
            facing = rast.facing  # same verts as the rasterization
        else:
            tri = v[faces]
            facing = torch.sign((torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]) * tri[:, 0]).sum(-1))
        fa, fb = topo.face_a, topo.face_b
        sa = facing[fa]
        sb = torch.where(fb >= 0, facing[fb.clamp_min(0)], torch.zeros_like(sa))
        contour = ((fb < 0) & (sa != 0)) | (sa * sb < 0)
        eid = torch.nonzero(contour).flatten()
        ev = topo.verts[eid]
        seg = v[ev]
        eid, ev, seg = _filter(seg[..., 2].amax(1) >= near, eid, ev, seg)
        fa_c = fa[eid]
        img = face_image[fa_c]
        m = torch.linalg.cross(seg[:, 0], seg[:, 1])  # normal of the plane through the camera and the edge
        m = m / m.norm(dim=-1, keepdim=True).clamp_min(1e-30)

        def opposite_side(fc):  # signed distance of the face's third vertex to that plane (0 if degenerate)
            fv = faces[fc.clamp_min(0)]
            om = (fv != ev[:, :1]) & (fv != ev[:, 1:])
            x = v[(fv * om).sum(1)]
            sd = (m * x).sum(-1) / x.norm(dim=-1).clamp_min(1e-30)
            return torch.where((om.sum(1) == 1) & (fc >= 0), sd, torch.zeros_like(sd))

        # the object lies on the side of the adjacent faces' third vertices (the same side for both at a fold);
        # take the face that is less edge-on, since a face seen edge-on has its third vertex on the plane
        sd_a, sd_b = opposite_side(fa_c), opposite_side(fb[eid])
        side = torch.sign(torch.where(sd_a.abs() >= sd_b.abs(), sd_a, sd_b))
        agree = (sd_a * sd_b >= 0) | (fb[eid] < 0)
        ab, _ = _clip_project(seg, Kb[img], near)
        a, b = ab[:, 0], ab[:, 1]
        dvec = b - a
        length = dvec.norm(dim=-1)
        perp = torch.stack([-dvec[:, 1], dvec[:, 0]], -1)
        q_test = torch.cat([a + perp, torch.ones_like(a[:, :1])], -1)
        ray = (torch.linalg.inv(Kb[img].double()).to(v.dtype) @ q_test[:, :, None])[:, :, 0]
        sgn = side * torch.sign((m * ray).sum(-1))
        good = agree & (length > 1e-6) & (sgn != 0) & torch.isfinite(ab).all(-1).all(-1)
        lo = torch.minimum(a, b) - 0.5
        hi = torch.maximum(a, b) + 0.5
        x0 = torch.ceil(lo[:, 0]).clamp(0, w).long()
        y0 = torch.ceil(lo[:, 1]).clamp(0, h).long()
        x1 = torch.where(good, torch.floor(hi[:, 0]).clamp(-1, w - 1).long(), x0 - 1)
        y1 = torch.floor(hi[:, 1]).clamp(-1, h - 1).long()
        cand = []
        for e, px, py in enumerate_boxes(x0, y0, x1, y1, chunk):
            q = torch.stack([px, py], -1).to(v.dtype) - a[e]
            de = dvec[e]
            t = (q * de).sum(-1) / length[e].square()
            d = _segment_distance(q, de, length[e], t) * sgn[e]
            keep = d.abs() < 0.5
            cand.append((e[keep], px[keep], py[keep], d[keep], t[keep]))
        if not cand:
            return base
        e, px, py, d0, t = (torch.cat(c) for c in zip(*cand, strict=True))
        pix = img[e] * (h * w) + py * w + px
        # validity of every (pixel, edge) candidate: the pixel on the inside shows the edge's object, the one
        # on the outside (one step across the edge) shows the background or something behind the edge
        _, zab = _clip_project(seg[e], Kb[img[e]], near)
        z_edge = 1.0 / ((1 - t) / zab[:, 0] + t / zab[:, 1])
        n_in = perp[e] * sgn[e][:, None]
        horiz = n_in[:, 0].abs() >= n_in[:, 1].abs()
        sx = torch.where(horiz, torch.sign(n_in[:, 0]), torch.zeros_like(t)).long()
        sy = torch.where(horiz, torch.zeros_like(t), torch.sign(n_in[:, 1])).long()
        inside = d0 >= 0

        def neighbour(sign):
            nx, ny = px + sign * sx, py + sign * sy
            ok = (nx >= 0) & (nx < w) & (ny >= 0) & (ny < h)
            return pix - py * w - px + ny.clamp(0, h - 1) * w + nx.clamp(0, w - 1), ok

        p_fwd, fwd_in = neighbour(1)  # one step further into the object
        p_bwd, bwd_in = neighbour(-1)  # one step out
        face_flat, obj_flat = rast.face.reshape(-1), rast.object.reshape(-1)
        depth_flat, mask_flat = rast.depth_detached().reshape(-1), rast.mask.reshape(-1)
        e_v = ev[e]
        e_obj = face_object[fa_c[e]]

        def shows_object(p):  # the edge's object (an occluder in front of a hidden edge fails shows_behind)
            return mask_flat[p] & (obj_flat[p] == e_obj)

        def shows_behind(p):  # background, or something behind the edge that is not the surface continuing past it
            fv = faces[face_flat[p].clamp_min(0)]
            touch = ((fv == e_v[:, :1]) | (fv == e_v[:, 1:])).any(1)
            return ~mask_flat[p] | ((depth_flat[p] > z_edge * (1 + 1e-4)) & ~touch)

        fwd_ok = fwd_in & shows_object(p_fwd)
        bwd_ok = bwd_in & shows_behind(p_bwd)
        # both neighbours across the edge must agree with it (object one step in, something behind one step out);
        # the pixel's own content does not enter, so validity does not flip when the edge crosses its centre
        valid = fwd_ok & bwd_ok
        ok = torch.nonzero(valid).flatten()
        if ok.numel() == 0:
            return base
        # per pixel, the closest valid edge wins
        key = (d0[ok].abs().float().view(torch.int32).long() << 32) | torch.arange(ok.numel(), device=ok.device)
        buf = torch.full((nb * h * w,), _KEY_EMPTY, dtype=torch.long, device=v.device)
        buf.scatter_reduce_(0, pix[ok], key, reduce="amin", include_self=True)
        win = ok[buf[torch.unique(pix[ok])] & 0xFFFFFFFF]
        pix, e, px, py, t_win = pix[win], e[win], px[win], py[win], t[win]
        p_fwd, p_bwd, inside = p_fwd[win], p_bwd[win], inside[win]
        sel_edges = eid[e]

    # differentiable signed distance d (pixels, > 0 inside) of the winners; coverage c = 0.5 + d.
    # Pixel = c * S + (1 - c) * B with the object colour S and the colour behind B estimated so that the result
    # is continuous when the edge crosses the pixel centre (where the hard raster flips):
    #   inside  (d >= 0): S = 2d col(q) + (1 - 2d) col(q + step),  B = col(q - step)
    #   outside (d <  0): S = col(q + step),  B = -2d col(q) + (1 + 2d) col(q - step)
    # (at d = 0 both give (col(q + step) + col(q - step)) / 2; at |d| = 0.5 the hard colour col(q)).
    seg_g = gather(verts_cam, gather(topo.verts, sel_edges))
    ab_g, _ = _clip_project(seg_g, Kb[img[e]], near)
    a_g, d_g = ab_g[:, 0], ab_g[:, 1] - ab_g[:, 0]
    q_g = torch.stack([px, py], -1).to(verts_cam.dtype) - a_g
    dist = (_segment_distance(q_g, d_g, d_g.norm(dim=-1), t_win) * sgn[e]).clamp(-0.5, 0.5)
    dist = dist.to(flat.dtype)[:, None]
    a1 = torch.where(inside[:, None], 2 * dist, 0 * dist)
    a2 = torch.where(inside[:, None], 0 * dist, -2 * dist)
    col_q = gather(flat, pix)
    S = a1 * col_q + (1 - a1) * gather(flat, p_fwd)
    B = a2 * col_q + (1 - a2) * gather(flat, p_bwd)
    cov = 0.5 + dist
    return flat.index_put((pix,), cov * S + (1 - cov) * B).view(nb, h, w, c_dim)


def _segment_distance(q: torch.Tensor, dvec: torch.Tensor, length: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Distance of points q (relative to the segment start) to segments ``dvec``, signed by the side of the line.

    Beyond an end (t outside [0, 1]) it is the distance to that endpoint, so that coverage has no gaps at the
    vertices of the silhouette polyline. ``t`` (the foot-point parameter) only selects the branch.
    """
    perp = (dvec[:, 0] * q[:, 1] - dvec[:, 1] * q[:, 0]) / length
    sign = torch.where(perp >= 0, 1.0, -1.0).to(q.dtype)
    d0 = (q.square().sum(-1) + 1e-12).sqrt()
    d1 = ((q - dvec).square().sum(-1) + 1e-12).sqrt()
    return torch.where(t < 0, sign * d0, torch.where(t > 1, sign * d1, perp))


def _filter(keep: torch.Tensor, *ts: torch.Tensor):
    return tuple(t[keep] for t in ts)
