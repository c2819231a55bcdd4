"""Rasterization of packed meshes with one depth test per image, and attribute interpolation.

Design (see REFERENCE section 7): every face enumerates the pixel centres inside the screen bounding
box of its near-clipped polygon; each candidate is tested against the face with a ray/triangle test in
camera space (exact for faces crossing the near plane, no clipped geometry needed); visibility is one
``scatter_reduce(amin)`` over int64 keys ``depth_bits << 32 | face_id``; perspective-correct barycentrics
are then recomputed with autograd only for the covered pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

__all__ = ["Raster", "rasterize", "interpolate"]

_KEY_EMPTY = torch.iinfo(torch.int64).max


@dataclass
class Raster:
    """Per-pixel rasterization result for B images of size (H, W).

    face, object: (B, H, W) long, -1 = background. bary: (B, H, W, 3) perspective-correct barycentrics,
    differentiable w.r.t. the vertices. depth: (B, H, W) camera z (differentiable; 0 on background).
    mask: (B, H, W) bool. The packed fields (pix, pix_face, pix_bary) hold the same data for the covered
    pixels only (pix = flat index b * H * W + y * W + x), and are what :func:`interpolate` uses.
    """

    face: torch.Tensor
    object: torch.Tensor
    bary: torch.Tensor
    depth: torch.Tensor
    mask: torch.Tensor
    pix: torch.Tensor
    pix_face: torch.Tensor
    pix_bary: torch.Tensor
    K: torch.Tensor
    face_image: torch.Tensor
    face_object: torch.Tensor
    size: tuple[int, int]
    near: float

    @property
    def num_images(self) -> int:
        return self.face.shape[0]


def _as_batched_K(K: torch.Tensor, num_images: int | None, face_image: torch.Tensor) -> torch.Tensor:
    if K.dim() == 3:
        if num_images is not None and K.shape[0] != num_images:
            raise ValueError(f"rasterize: K has {K.shape[0]} images but num_images={num_images}")
        return K
    if K.shape != (3, 3):
        raise ValueError(f"rasterize: K must be (3, 3) or (B, 3, 3), got {tuple(K.shape)}")
    if num_images is None:
        num_images = int(face_image.max()) + 1 if face_image.numel() else 1
    return K.expand(num_images, 3, 3)


def _validate(verts: torch.Tensor, faces: torch.Tensor, face_image: torch.Tensor, face_object: torch.Tensor,
              K: torch.Tensor, size: tuple[int, int], near: float) -> None:
    if verts.dim() != 2 or verts.shape[-1] != 3:
        raise ValueError(f"rasterize: verts_cam must be (V, 3), got {tuple(verts.shape)}")
    if not verts.is_floating_point():
        raise ValueError("rasterize: verts_cam must be a floating point tensor")
    if faces.dim() != 2 or faces.shape[-1] != 3 or faces.is_floating_point():
        raise ValueError(f"rasterize: faces must be an integer (F, 3) tensor, got {tuple(faces.shape)} {faces.dtype}")
    nf = faces.shape[0]
    for name, t in (("face_image", face_image), ("face_object", face_object)):
        if t.shape != (nf,) or t.is_floating_point():
            raise ValueError(f"rasterize: {name} must be an integer ({nf},) tensor, got {tuple(t.shape)} {t.dtype}")
    h, w = size
    if int(h) <= 0 or int(w) <= 0:
        raise ValueError(f"rasterize: size must be positive (H, W), got {size}")
    if not near > 0:
        raise ValueError(f"rasterize: near must be > 0, got {near}")
    if not bool(torch.isfinite(K).all()) or bool((K[:, 0, 0] == 0).any()) or bool((K[:, 1, 1] == 0).any()):
        raise ValueError("rasterize: K must be finite with non-zero focal lengths")
    if nf:
        lo, hi = int(faces.min()), int(faces.max())
        if lo < 0 or hi >= verts.shape[0]:
            raise ValueError(f"rasterize: faces index out of range [0, {verts.shape[0]}): min {lo}, max {hi}")
        lo, hi = int(face_image.min()), int(face_image.max())
        if lo < 0 or hi >= K.shape[0]:
            raise ValueError(f"rasterize: face_image out of range [0, {K.shape[0]}) (one K per image): min {lo}, max {hi}")
    bad = ~torch.isfinite(verts).all(-1)
    if bool(bad.any()):
        idx = torch.nonzero(bad).flatten()[:5].tolist()
        raise ValueError(f"rasterize: verts_cam has non-finite values ({int(bad.sum())} vertices, e.g. {idx})")


def clipped_bbox(tri: torch.Tensor, K: torch.Tensor, near: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Screen bbox (lo (N, 2), hi (N, 2)) of the part of each triangle/segment (N, k, 3) with z >= near.

    K (N, 3, 3). Also returns ``any_front`` (N,) bool. Points behind are replaced by the near-plane
    intersections of the edges that cross it.
    """
    k = tri.shape[1]
    z = tri[..., 2]
    front = z >= near
    pts, ok = [tri], [front]
    pairs = [(0, 1)] if k == 2 else [(0, 1), (1, 2), (2, 0)]
    for i, j in pairs:
        zi, zj = z[:, i], z[:, j]
        cross = front[:, i] != front[:, j]
        t = ((near - zi) / torch.where(cross, zj - zi, torch.ones_like(zi))).clamp(0, 1)
        pts.append((tri[:, i] + t[:, None] * (tri[:, j] - tri[:, i]))[:, None])
        ok.append(cross[:, None])
    pts = torch.cat(pts, 1)
    ok = torch.cat(ok, 1)
    uvw = pts @ K.transpose(-1, -2)
    zz = uvw[..., 2:3].clamp_min(near * 0.5)
    uv = uvw[..., :2] / zz
    big = torch.finfo(uv.dtype).max
    lo = torch.where(ok[..., None], uv, big).amin(1)
    hi = torch.where(ok[..., None], uv, -big).amax(1)
    return lo, hi, front.any(1)


def enumerate_boxes(x0: torch.Tensor, y0: torch.Tensor, x1: torch.Tensor, y1: torch.Tensor, chunk: int):
    """Yield (ids, px, py) for all integer pixels in inclusive boxes, in chunks of about ``chunk`` candidates.

    Boxes with x1 < x0 or y1 < y0 are empty. ids index the boxes.
    """
    bw = (x1 - x0 + 1).clamp_min(0)
    bh = (y1 - y0 + 1).clamp_min(0)
    counts = bw * bh
    nz = torch.nonzero(counts > 0).flatten()
    if nz.numel() == 0:
        return
    counts = counts[nz]
    csum = torch.cumsum(counts, 0)
    total = int(csum[-1])
    if total <= chunk:
        bounds = [(0, nz.numel())]
    else:
        cuts = torch.searchsorted(csum, torch.arange(chunk, total, chunk, device=csum.device), right=True).tolist()
        edges = sorted(set([0] + [c for c in cuts if 0 < c < nz.numel()] + [nz.numel()]))
        bounds = list(zip(edges[:-1], edges[1:], strict=False))
    for s, e in bounds:
        ids = nz[s:e]
        cnt = counts[s:e]
        rep = torch.repeat_interleave(torch.arange(e - s, device=ids.device), cnt)
        start = torch.cumsum(cnt, 0) - cnt
        local = torch.arange(rep.numel(), device=ids.device) - start[rep]
        w = bw[ids][rep]
        yield ids[rep], x0[ids][rep] + local % w, y0[ids][rep] + local // w


def _face_planes(tri: torch.Tensor, Kinv: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per face: G (F, 3, 3) with rows (t1, t2, tn) as linear functions of the pixel (u, v, 1), and n.V0 (F,).

    For the ray d = Kinv (u, v, 1): b1 = t1 / tn, b2 = t2 / tn, b0 = 1 - b1 - b2 (perspective-correct,
    exact 3D barycentrics of the ray/plane hit) and depth = nV0 / tn.
    """
    v0, v1, v2 = tri[:, 0], tri[:, 1], tri[:, 2]
    e1, e2 = v1 - v0, v2 - v0
    c1 = torch.linalg.cross(e2, v0)
    c2 = torch.linalg.cross(v0, e1)
    n = torch.linalg.cross(e1, e2)
    C = torch.stack([c1, c2, n], 1)  # (F, 3, 3): rows are 3D vectors
    G = C @ Kinv  # row r: (Kinv^T c_r)^T, i.e. t_r = c_r . (Kinv p) = (c_r^T Kinv) p
    return G, (n * v0).sum(-1)


def rasterize(verts_cam: torch.Tensor, faces: torch.Tensor, face_image: torch.Tensor, face_object: torch.Tensor,
              K: torch.Tensor, size: tuple[int, int], near: float = 0.05, *, num_images: int | None = None,
              chunk: int = 1 << 20, check: bool = True) -> Raster:
    """Rasterize packed meshes into B images with one shared depth test per image.

    verts_cam (V, 3) float in the OpenCV camera frame of the image each vertex is drawn in; faces (F, 3)
    long (global vertex indices); face_image (F,) image of each face; face_object (F,) object id of each
    face (any integers >= 0); K (B, 3, 3) or (3, 3) (then B = num_images or max(face_image) + 1);
    size (H, W). Faces are two-sided; the parts closer than ``near`` are clipped (exactly, per pixel);
    zero-area faces are skipped. ``chunk`` bounds the candidate pixels processed at once (memory).
    Raises ValueError on malformed or non-finite input (``check=False`` skips those checks).
    """
    h, w = int(size[0]), int(size[1])
    device, dtype = verts_cam.device, verts_cam.dtype
    faces = faces.to(device=device, dtype=torch.long)
    face_image = face_image.to(device=device, dtype=torch.long)
    face_object = face_object.to(device=device, dtype=torch.long)
    K = _as_batched_K(K.to(device=device, dtype=dtype), num_images, face_image)
    if check:
        _validate(verts_cam, faces, face_image, face_object, K, (h, w), near)
    nb = K.shape[0]
    npix = nb * h * w
    Kinv = torch.linalg.inv(K.double()).to(dtype)

    with torch.no_grad():
        buf = torch.full((npix,), _KEY_EMPTY, dtype=torch.long, device=device)
        if faces.shape[0]:
            tri = verts_cam.detach()[faces]
            Kf = K[face_image]
            G, nv0 = _face_planes(tri, Kinv[face_image])
            n = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
            area = n.norm(dim=-1)
            scale = (tri - tri.mean(1, keepdim=True)).norm(dim=-1).amax(1)
            lo, hi, any_front = clipped_bbox(tri, Kf, near)
            ok = any_front & (area > 1e-10 * scale.square().clamp_min(1e-30))
            x0 = torch.ceil(lo[:, 0]).clamp(0, w).long()
            y0 = torch.ceil(lo[:, 1]).clamp(0, h).long()
            x1 = torch.floor(hi[:, 0]).clamp(-1, w - 1).long()
            y1 = torch.floor(hi[:, 1]).clamp(-1, h - 1).long()
            x1 = torch.where(ok, x1, x0 - 1)
            for fid, px, py in enumerate_boxes(x0, y0, x1, y1, chunk):
                g = G[fid]
                pu, pv = px.to(dtype), py.to(dtype)
                t = g[:, :, 0] * pu[:, None] + g[:, :, 1] * pv[:, None] + g[:, :, 2]
                tn = t[:, 2]
                tn_safe = torch.where(tn == 0, torch.ones_like(tn), tn)
                b1, b2 = t[:, 0] / tn_safe, t[:, 1] / tn_safe
                z = nv0[fid] / tn_safe
                inside = (tn != 0) & (b1 >= 0) & (b2 >= 0) & (b1 + b2 <= 1) & (z >= near) & torch.isfinite(z)
                if not bool(inside.any()):
                    continue
                fid, px, py, z = fid[inside], px[inside], py[inside], z[inside]
                key = (z.float().view(torch.int32).long() << 32) | fid
                lin = face_image[fid] * (h * w) + py * w + px
                buf.scatter_reduce_(0, lin, key, reduce="amin", include_self=True)
        covered = buf != _KEY_EMPTY
        pix = torch.nonzero(covered).flatten()
        pix_face = buf[pix] & 0xFFFFFFFF
        face = torch.full((npix,), -1, dtype=torch.long, device=device)
        face[pix] = pix_face
        obj = torch.full((npix,), -1, dtype=torch.long, device=device)
        obj[pix] = face_object[pix_face]

    # differentiable part: only covered pixels
    if pix.numel():
        tri = verts_cam[faces]
        G, nv0 = _face_planes(tri, Kinv[face_image])
        rem = pix % (h * w)
        p = torch.stack([(rem % w).to(dtype), (rem // w).to(dtype), torch.ones(pix.numel(), dtype=dtype, device=device)], -1)
        t = (G[pix_face] * p[:, None, :]).sum(-1)
        tn = t[:, 2]
        b1, b2 = t[:, 0] / tn, t[:, 1] / tn
        pix_bary = torch.stack([1 - b1 - b2, b1, b2], -1)
        pix_depth = nv0[pix_face] / tn
    else:
        zero = verts_cam.sum() * 0 if verts_cam.numel() else verts_cam.new_zeros(())
        pix_bary = verts_cam.new_zeros((0, 3)) + zero
        pix_depth = verts_cam.new_zeros((0,)) + zero
    bary = pix_bary.new_zeros((npix, 3)).index_copy(0, pix, pix_bary)
    depth = pix_depth.new_zeros((npix,)).index_copy(0, pix, pix_depth)
    return Raster(face=face.view(nb, h, w), object=obj.view(nb, h, w), bary=bary.view(nb, h, w, 3),
                  depth=depth.view(nb, h, w), mask=covered.view(nb, h, w), pix=pix, pix_face=pix_face,
                  pix_bary=pix_bary, K=K, face_image=face_image, face_object=face_object, size=(h, w), near=near)


def interpolate(attr: torch.Tensor, rast: Raster, faces: torch.Tensor) -> torch.Tensor:
    """Interpolate vertex attributes ``attr`` (V, C) over the covered pixels -> (B, H, W, C), 0 on background.

    Differentiable w.r.t. ``attr`` and (through the barycentrics) the vertices.
    """
    if attr.dim() == 1:
        attr = attr[:, None]
    nb, (h, w) = rast.num_images, rast.size
    faces = faces.to(device=attr.device, dtype=torch.long)
    a = attr[faces[rast.pix_face]]  # (M, 3, C)
    vals = (a * rast.pix_bary[:, :, None].to(attr.dtype)).sum(1)
    out = vals.new_zeros((nb * h * w, attr.shape[-1])).index_copy(0, rast.pix, vals)
    return out.view(nb, h, w, attr.shape[-1])
