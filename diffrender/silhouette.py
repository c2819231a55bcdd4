"""Analytic silhouette coverage: vertex-position gradients at object/background and occlusion edges.

Contour edges are mesh edges between a front- and a back-facing face, and boundary edges. Every pixel
whose centre lies within half a pixel of a visible contour edge gets the coverage
``c = clamp(0.5 + d, 0, 1)`` (d: signed distance in pixels, positive on the object's side) and the colour
``c * inside + (1 - c) * outside``, where the outside colour is what is seen just across the edge: the
background, another (farther) object, or a farther part of the same object. The image is then a
continuous, piecewise smooth function of the vertex positions, and autograd gives the silhouette terms
of the gradient that a hard rasterizer misses.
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
    topo = edge_topology(faces) if topology is None else topology
    face_image, face_object = rast.face_image, rast.face_object

    with torch.no_grad():
        v = verts_cam.detach()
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
        fverts = faces[fa_c]
        opp_mask = (fverts != ev[:, :1]) & (fverts != ev[:, 1:])
        opp = (fverts * opp_mask).sum(1)
        m = torch.linalg.cross(seg[:, 0], seg[:, 1])  # normal of the plane through the camera and the edge
        side = torch.sign((m * v[opp]).sum(-1))
        ab, _ = _clip_project(seg, Kb[img], near)
        a, b = ab[:, 0], ab[:, 1]
        dvec = b - a
        length = dvec.norm(dim=-1)
        perp = torch.stack([-dvec[:, 1], dvec[:, 0]], -1)
        q_test = torch.cat([a + perp, torch.ones_like(a[:, :1])], -1)
        ray = (torch.linalg.inv(Kb[img].double()).to(v.dtype) @ q_test[:, :, None])[:, :, 0]
        sgn = side * torch.sign((m * ray).sum(-1))
        good = (opp_mask.sum(1) == 1) & (length > 1e-6) & (sgn != 0) & torch.isfinite(ab).all(-1).all(-1)
        lo = torch.minimum(a, b) - 0.5
        hi = torch.maximum(a, b) + 0.5
        x0 = torch.ceil(lo[:, 0]).clamp(0, w).long()
        y0 = torch.ceil(lo[:, 1]).clamp(0, h).long()
        x1 = torch.where(good, torch.floor(hi[:, 0]).clamp(-1, w - 1).long(), x0 - 1)
        y1 = torch.floor(hi[:, 1]).clamp(-1, h - 1).long()
        buf = torch.full((nb * h * w,), _KEY_EMPTY, dtype=torch.long, device=v.device)
        for e, px, py in enumerate_boxes(x0, y0, x1, y1, chunk):
            q = torch.stack([px, py], -1).to(v.dtype) - a[e]
            de = dvec[e]
            t = (q * de).sum(-1) / length[e].square()
            d = (de[:, 0] * q[:, 1] - de[:, 1] * q[:, 0]) / length[e] * sgn[e]
            keep = (d.abs() < 0.5) & (t >= 0) & (t <= 1)
            e, px, py, d = e[keep], px[keep], py[keep], d[keep]
            key = (d.abs().float().view(torch.int32).long() << 32) | e
            buf.scatter_reduce_(0, img[e] * (h * w) + py * w + px, key, reduce="amin", include_self=True)
        pix = torch.nonzero(buf != _KEY_EMPTY).flatten()
        if pix.numel() == 0:
            return base
        e = buf[pix] & 0xFFFFFFFF
        rem = pix % (h * w)
        px, py = rem % w, rem // w
        # no-grad geometry of the winners: side of the pixel, neighbour across the edge, edge depth
        ae, de, le = a[e], dvec[e], length[e]
        qv = torch.stack([px, py], -1).to(v.dtype) - ae
        d0 = (de[:, 0] * qv[:, 1] - de[:, 1] * qv[:, 0]) / le * sgn[e]
        t = ((qv * de).sum(-1) / le.square()).clamp(0, 1)
        _, zab = _clip_project(seg[e], Kb[img[e]], near)
        z_edge = 1.0 / ((1 - t) / zab[:, 0] + t / zab[:, 1])
        n_in = perp[e] * sgn[e][:, None]
        horiz = n_in[:, 0].abs() >= n_in[:, 1].abs()
        sx = torch.where(horiz, torch.sign(n_in[:, 0]), torch.zeros_like(t)).long()
        sy = torch.where(horiz, torch.zeros_like(t), torch.sign(n_in[:, 1])).long()
        inside = d0 >= 0
        step = torch.where(inside, -1, 1)
        nx, ny = px + step * sx, py + step * sy
        in_bounds = (nx >= 0) & (nx < w) & (ny >= 0) & (ny < h)
        nbr = pix - rem + ny.clamp(0, h - 1) * w + nx.clamp(0, w - 1)
        p_in = torch.where(inside, pix, nbr)
        p_out = torch.where(inside, nbr, pix)
        face_flat, obj_flat = rast.face.reshape(-1), rast.object.reshape(-1)
        depth_flat, mask_flat = rast.depth.detach().reshape(-1), rast.mask.reshape(-1)
        e_v = ev[e]

        def touches(p):
            fv = faces[face_flat[p].clamp_min(0)]
            hit = ((fv == e_v[:, :1]) | (fv == e_v[:, 1:])).any(1)
            return hit & mask_flat[p]

        # inside: the edge's object (an occluder in front of a hidden edge fails the outside test below);
        # outside: background, or something behind the edge that is not the surface continuing past it
        ok_in = mask_flat[p_in] & (obj_flat[p_in] == face_object[fa_c[e]])
        ok_out = ~mask_flat[p_out] | ((depth_flat[p_out] > z_edge * (1 + 1e-4)) & ~touches(p_out))
        ok = in_bounds & ok_in & ok_out
        pix, e, p_in, p_out = pix[ok], e[ok], p_in[ok], p_out[ok]
        px, py = px[ok], py[ok]
        if pix.numel() == 0:
            return base
        sel_edges = eid[e]

    # differentiable signed distance for the winners
    seg_g = gather(verts_cam, gather(topo.verts, sel_edges))
    ab_g, _ = _clip_project(seg_g, Kb[img[e]], near)
    a_g, d_g = ab_g[:, 0], ab_g[:, 1] - ab_g[:, 0]
    q_g = torch.stack([px, py], -1).to(verts_cam.dtype) - a_g
    dist = (d_g[:, 0] * q_g[:, 1] - d_g[:, 1] * q_g[:, 0]) / d_g.norm(dim=-1) * sgn[e]
    cov = (0.5 + dist).clamp(0, 1)[:, None].to(flat.dtype)
    new = cov * gather(flat, p_in) + (1 - cov) * gather(flat, p_out)
    return flat.index_put((pix,), new).view(nb, h, w, c_dim)


def _filter(keep: torch.Tensor, *ts: torch.Tensor):
    return tuple(t[keep] for t in ts)
