"""Rasterization of packed meshes with one depth test per image, and attribute interpolation.

Design (see REFERENCE section 7): every face enumerates the pixel centres inside the screen bounding
box of its near-clipped polygon; each candidate is tested against the face with a ray/triangle test in
camera space (exact for faces crossing the near plane, no clipped geometry needed); visibility is one
``scatter_reduce(amin)`` over int64 keys ``depth_bits << 32 | face_id``; perspective-correct barycentrics
are then recomputed for the covered pixels only, from the scan's plane rows, as one autograd node with an
analytic backward (as are interpolation, vertex normals, Lambert shading and the antialias blend).
"""

from __future__ import annotations

from dataclasses import dataclass, field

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
    mask: torch.Tensor
    pix: torch.Tensor
    pix_face: torch.Tensor
    pix_bary: torch.Tensor
    K: torch.Tensor
    face_image: torch.Tensor
    face_object: torch.Tensor
    size: tuple[int, int]
    near: float
    facing: torch.Tensor | None = None  # (F,) sign of n . v0 per face (-1 towards the camera for CCW-outward meshes)
    pix_depth: torch.Tensor | None = None  # (M,) camera z of the covered pixels (differentiable)
    Kinv: torch.Tensor | None = None  # (B, 3, 3) inverse of K (reused by antialias)
    _dense: dict = field(default_factory=dict, repr=False, compare=False)

    def _scatter(self, name: str, packed: torch.Tensor) -> torch.Tensor:
        # the dense (B, H, W, ...) views are built on first use only (a fit's pipeline reads the packed fields)
        if name not in self._dense:
            nb, (h, w) = self.face.shape[0], self.size
            out = packed.new_zeros((nb * h * w, *packed.shape[1:])).index_put_((self.pix,), packed)
            self._dense[name] = out.view(nb, h, w, *packed.shape[1:])
        return self._dense[name]

    @property
    def bary(self) -> torch.Tensor:
        """(B, H, W, 3) perspective-correct barycentrics (0 on background), differentiable."""
        return self._scatter("bary", self.pix_bary)

    @property
    def depth(self) -> torch.Tensor:
        """(B, H, W) camera z (0 on background), differentiable."""
        return self._scatter("depth", self.pix_depth)

    def depth_detached(self) -> torch.Tensor:
        """``depth`` without autograd (what visibility tests need)."""
        return self._scatter("depth_nograd", self.pix_depth.detach())

    @property
    def num_images(self) -> int:
        return self.face.shape[0]


def gather(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``x[idx]`` along dim 0 via index_select (a faster backward on CPU than advanced indexing)."""
    return x.index_select(0, idx.reshape(-1)).view(*idx.shape, *x.shape[1:])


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
    # all value checks in one host sync: K ok, verts finite, faces / face_image ranges
    stats = [torch.isfinite(K).all() & (K.diagonal(dim1=1, dim2=2)[:, :2] != 0).all(), torch.isfinite(verts).all()]
    if nf:
        stats += [*torch.aminmax(faces), *torch.aminmax(face_image)]
    stats = torch.stack(stats).tolist()
    if not stats[0]:
        raise ValueError("rasterize: K must be finite with non-zero focal lengths")
    if nf:
        lo, hi = stats[2], stats[3]
        if lo < 0 or hi >= verts.shape[0]:
            raise ValueError(f"rasterize: faces index out of range [0, {verts.shape[0]}): min {lo}, max {hi}")
        lo, hi = stats[4], stats[5]
        if lo < 0 or hi >= K.shape[0]:
            raise ValueError(f"rasterize: face_image out of range [0, {K.shape[0]}) (one K per image): min {lo}, max {hi}")
    if not stats[1]:
        bad = ~torch.isfinite(verts).all(-1)
        idx = torch.nonzero(bad).flatten()[:5].tolist()
        raise ValueError(f"rasterize: verts_cam has non-finite values ({int(bad.sum())} vertices, e.g. {idx})")


def apply_matrix(x: torch.Tensor, M: torch.Tensor, idx: torch.Tensor, batched: bool = False) -> torch.Tensor:
    """Rows ``x`` (N, 3) or (N, k, 3) times ``M[idx]^T`` (M (B, 3, 3), idx (N,)).

    One plain matmul when B == 1, unless ``batched``: then always a bmm, whose rounding does not depend on B
    (differentiable values must not change when an image is rendered alone or in a batch).
    """
    if M.shape[0] == 1 and not batched:
        return x @ M[0].transpose(0, 1)
    # (a row-major M: index_select of a transposed one, such as LAPACK's inverse, is ~20 x slower)
    Mi = M.expand(x.shape[0], 3, 3) if M.shape[0] == 1 else gather(M.contiguous(), idx)
    if x.dim() == 2:
        return torch.bmm(Mi, x[:, :, None])[:, :, 0]
    return torch.bmm(x, Mi.transpose(-1, -2))


def _clipped_bbox_slow(tri: torch.Tensor, K: torch.Tensor, near: float) -> tuple[torch.Tensor, torch.Tensor]:
    z = tri[..., 2]
    front = z >= near
    pts, ok = [tri], [front]
    pairs = [(0, 1)] if tri.shape[1] == 2 else [(0, 1), (1, 2), (2, 0)]
    for i, j in pairs:
        zi, zj = z[:, i], z[:, j]
        cross = front[:, i] != front[:, j]
        t = ((near - zi) / torch.where(cross, zj - zi, torch.ones_like(zi))).clamp(0, 1)
        pts.append((tri[:, i] + t[:, None] * (tri[:, j] - tri[:, i]))[:, None])
        ok.append(cross[:, None])
    pts = torch.cat(pts, 1)
    ok = torch.cat(ok, 1)
    uvw = pts @ K.transpose(-1, -2)
    uv = uvw[..., :2] / uvw[..., 2:3].clamp_min(near * 0.5)
    big = torch.finfo(uv.dtype).max
    return torch.where(ok[..., None], uv, big).amin(1), torch.where(ok[..., None], uv, -big).amax(1)


def _min_max_rows(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``x.amin(1), x.amax(1)`` of a (N, k, ...) tensor with a small k, as k - 1 elementwise minima and maxima (the
    same values: CPU reductions over a short axis are several times slower)."""
    lo, hi = x[:, 0], x[:, 0]
    for i in range(1, x.shape[1]):
        lo, hi = torch.minimum(lo, x[:, i]), torch.maximum(hi, x[:, i])
    return lo, hi


def clipped_bbox(tri: torch.Tensor, K: torch.Tensor, near: float,
                 idx: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Screen bbox (lo (N, 2), hi (N, 2)) of the part of each triangle/segment (N, k, 3) with z >= near.

    K (N, 3, 3), or (B, 3, 3) with ``idx`` (N,) the image of each primitive. Also returns ``any_front``
    (N,) bool. Points behind are replaced by the near-plane intersections of the edges that cross it
    (only computed for the primitives that cross it).
    """
    z = tri[..., 2]
    front = z >= near
    uvw = tri @ K.transpose(-1, -2) if idx is None else apply_matrix(tri, K, idx)
    uv = uvw[..., :2] / uvw[..., 2:3].clamp_min(near * 0.5)
    lo, hi = _min_max_rows(uv)
    # any / all over the k corners as elementwise ops (CPU reductions over a short axis are slow)
    any_front, all_front = front[:, 0], front[:, 0]
    for i in range(1, front.shape[1]):
        any_front, all_front = any_front | front[:, i], all_front & front[:, i]
    crossing = torch.nonzero(any_front & ~all_front).flatten()
    if crossing.numel():
        Kc = K[crossing] if idx is None else gather(K, idx[crossing])
        clo, chi = _clipped_bbox_slow(tri[crossing], Kc, near)
        lo, hi = lo.index_put((crossing,), clo), hi.index_put((crossing,), chi)
    return lo, hi, any_front


def expand(counts: torch.Tensor, chunk: int):
    """Yield (ids, local) enumerating ``local`` in [0, counts[id]) for every id, about ``chunk`` items at a time.

    ``counts`` (N,) >= 0; ids with a zero count yield nothing (no compaction needed: repeat_interleave skips them).
    """
    if counts.numel() == 0:
        return
    csum = torch.cumsum(counts, 0)
    total = int(csum[-1])
    if total == 0:
        return
    if total <= chunk:
        ids = torch.repeat_interleave(counts, output_size=total)
        yield ids, torch.arange(total, device=counts.device) - (csum - counts)[ids]
        return
    n = counts.numel()
    cuts = torch.searchsorted(csum, torch.arange(chunk, total, chunk, device=csum.device), right=True).tolist()
    edges = sorted({0, n, *[c for c in cuts if 0 < c < n]})
    for a, b in zip(edges[:-1], edges[1:], strict=False):
        cnt = counts[a:b]
        cs = torch.cumsum(cnt, 0)
        m = int(cs[-1])
        if m == 0:
            continue
        loc = torch.repeat_interleave(cnt, output_size=m)
        yield loc + a, torch.arange(m, device=cnt.device) - (cs - cnt)[loc]


def _plane_rows(tri: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per face (F, 3, 3) vertices: C (F, 3, 3) with rows (c1, c2, n) = (e2 x v0, v0 x e1, e1 x e2), and n . v0 (F,).

    For a ray d (any scale): b1 = c1.d / n.d, b2 = c2.d / n.d, b0 = 1 - b1 - b2 (perspective-correct, exact 3D
    barycentrics of the ray/plane hit) and the hit is (n.v0 / n.d) d. One cross product of (v0, e1, e2) rolled.
    """
    y = torch.cat([tri[:, :1], tri[:, 1:] - tri[:, :1]], 1)  # (v0, e1, e2)
    C = torch.linalg.cross(torch.roll(y, 1, 1), y, dim=-1)  # (e2 x v0, v0 x e1, e1 x e2)
    return C, (C[:, 2] * tri[:, 0]).sum(-1)


def rasterize(verts_cam: torch.Tensor, faces: torch.Tensor, face_image: torch.Tensor, face_object: torch.Tensor,
              K: torch.Tensor, size: tuple[int, int], near: float = 0.05, *, num_images: int | None = None,
              chunk: int = 1 << 20, check: bool = True, cull_backfaces: bool = False) -> Raster:
    """Rasterize packed meshes into B images with one shared depth test per image.

    verts_cam (V, 3) float in the OpenCV camera frame of the image each vertex is drawn in; faces (F, 3)
    long (global vertex indices); face_image (F,) image of each face; face_object (F,) object id of each
    face (any integers >= 0); K (B, 3, 3) or (3, 3) (then B = num_images or max(face_image) + 1);
    size (H, W). Faces are two-sided; the parts closer than ``near`` are clipped (exactly, per pixel);
    zero-area faces are skipped. ``chunk`` bounds the candidate pixels processed at once (memory).
    Raises ValueError on malformed or non-finite input (``check=False`` skips those checks). The barycentrics'
    backward reads ``verts_cam`` itself: change it in place before the backward and autograd refuses.
    ``cull_backfaces``: skip the faces whose counter-clockwise side faces away from the camera (n . v0 >= 0):
    for closed meshes with outward (CCW) winding the image is the same and about half the faces are skipped
    (``antialias`` still finds the contours: ``facing`` keeps every face's side). Default: two-sided faces.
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
    Kinv = torch.linalg.inv(K.double()).to(dtype)
    with torch.no_grad():
        buf = torch.full((nb * h * w,), _KEY_EMPTY, dtype=torch.long, device=device)
        facing = torch.zeros(faces.shape[0], dtype=dtype, device=device)
        if faces.shape[0]:
            tri = gather(verts_cam.detach(), faces)
            n = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # the last plane row of every face
            d = n * tri[:, 0]  # n . v0 (culling and the contours need it for all of them; the sum of 3 on columns)
            nv0 = d[:, 0] + d[:, 1] + d[:, 2]
            facing = torch.sign(nv0)
            rows = _face_rows(tri, n, nv0, facing, face_image, K, Kinv, (h, w), near, cull_backfaces)
            _scan_rows(rows, buf, chunk, w, near)
        covered, pix, pix_face, face, obj = _resolve(buf, face_object)
    pix_bary, pix_depth = _barycentrics(verts_cam, faces, face_image, Kinv, pix, pix_face, nb, (h, w),
                                        rows if faces.shape[0] else None)
    return Raster(face=face.view(nb, h, w), object=obj.view(nb, h, w), mask=covered.view(nb, h, w), pix=pix,
                  pix_face=pix_face, pix_bary=pix_bary, K=K, face_image=face_image, face_object=face_object,
                  size=(h, w), near=near, facing=facing, pix_depth=pix_depth, Kinv=Kinv)


@dataclass
class _FaceRows:
    """The faces to scan as per-face row constants (F' faces: all, or the front faces when culling).

    table (F', 20): see :func:`_row_table`; rows (F',) long: the pixel rows each face spans (0: skipped);
    rowbase (F',) long: the flat pixel index of (x = 0, first row); E (F', 3, 3): the sign-normalised edge
    functions of the pixel (u, v, 1), flat_edge (F', 3): which of them are horizontal, has_flat: any is;
    gid (F',): the global face id of each scanned face (None: all faces, in order; _face_rows always sets it);
    G (F', 3, 3): the plane rows C Kinv of each face (see :func:`_plane_rows`), nv0 (F',) its n . v0 (what the
    barycentrics reuse).
    """

    table: torch.Tensor
    rows: torch.Tensor
    rowbase: torch.Tensor
    E: torch.Tensor
    flat_edge: torch.Tensor
    has_flat: bool
    gid: torch.Tensor | None
    G: torch.Tensor | None = None
    nv0: torch.Tensor | None = None


@torch.no_grad()
def _face_rows(tri: torch.Tensor, n: torch.Tensor, nv0: torch.Tensor, sgn: torch.Tensor, face_image: torch.Tensor,
               K: torch.Tensor, Kinv: torch.Tensor, size: tuple[int, int], near: float, cull_backfaces: bool) -> _FaceRows:
    """Select the faces to scan (all, or those facing the camera) and set up their rows (:class:`_FaceRows`).

    ``tri`` (F, 3, 3) camera-frame vertices, ``n`` (F, 3), ``nv0`` (F,) their normal e1 x e2 and n . v0 (the last
    of their :func:`_plane_rows`, which are computed for the faces that may cover a pixel only), ``sgn`` the sign of nv0
    (F,). Zero-area faces
    (|n| = 2 area, relative to the squared edge length), faces seen edge-on and faces wholly behind ``near`` span
    no row.
    """
    h, w = size
    fimg, gid = face_image, None
    if cull_backfaces:
        gid = torch.nonzero(sgn < 0).flatten()
        tri, n, nv0, sgn, fimg = tri[gid], n[gid], nv0[gid], sgn[gid], face_image[gid]
    lo, hi, any_front = clipped_bbox(tri, K, near, fimg)
    size2 = (tri[:, 1:] - tri[:, :1]).square().sum((1, 2))
    n2 = n.square()
    ok = any_front & (n2[:, 0] + n2[:, 1] + n2[:, 2] > 1e-14 * size2.square()) & (sgn != 0)
    y0 = torch.ceil(lo[:, 1]).clamp(0, h)
    rows = (torch.floor(hi[:, 1]).clamp(-1, h - 1) - y0 + 1).clamp_min(0)
    # only the faces whose box holds a pixel centre get row constants: the rest (most faces of a finely meshed car
    # at patch resolution) cover no pixel; the x test is the spans' own (a 1e-4 px tolerance), so none is lost
    xs = lo[:, 0].clamp(-1, w), hi[:, 0].clamp(-1, w)
    x_any = torch.ceil(xs[0] - 1e-4).clamp_min(0) <= torch.floor(xs[1] + 1e-4).clamp_max(w - 1)
    keep = torch.nonzero(ok & (rows > 0) & x_any).flatten()
    gid = keep if gid is None else gid.index_select(0, keep)
    sgn, nv0, fimg, lo, hi, y0, rows = (x.index_select(0, keep) for x in (sgn, nv0, fimg, lo, hi, y0, rows))
    rows = rows.long()
    G = apply_matrix(_plane_rows(tri.index_select(0, keep))[0], Kinv.transpose(1, 2), fimg)  # C @ Kinv per face
    E, flat_edge = _edge_functions(G, sgn)
    inv_z = G[:, 2] / torch.where(sgn != 0, nv0, torch.ones_like(nv0))[:, None]
    table = _row_table(E, flat_edge, lo[:, :1].clamp(-1, w), hi[:, :1].clamp(-1, w), y0, inv_z)
    rowbase = fimg * (h * w) + y0.long() * w  # flat index of (x = 0, y0) per face
    return _FaceRows(table, rows, rowbase, E, flat_edge, bool(flat_edge.any()), gid, G, nv0)


def _edge_functions(G: torch.Tensor, sgn: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The 3 sign-normalised homogeneous edge functions E (F, 3, 3) of each face's pixel p = (u, v, 1), and which
    are horizontal (F, 3), from its plane rows ``G`` = C Kinv (F, 3, 3) (rows t1, t2, tn: linear in the pixel) and
    side ``sgn`` (F,).

    The part of a face with z > 0 is {p : E p >= 0}; a horizontal edge (a = 0 in E_k = a u + b v + c) puts a
    whole row in or out.
    """
    g1, g2, gn = G[:, 0], G[:, 1], G[:, 2]
    E = torch.stack([g1, g2, gn - g1 - g2], 1) * sgn[:, None, None]
    a_ = E[:, :, 0]
    return E, a_.abs() <= 1e-7 * E[:, :, :2].abs().amax(-1)


def _row_table(E: torch.Tensor, flat_edge: torch.Tensor, xlo: torch.Tensor, xhi: torch.Tensor, y0: torch.Tensor,
               inv_z: torch.Tensor) -> torch.Tensor:
    """Per-face row constants (F, 20) from the edge functions, the x range [xlo, xhi] (F, 1) of the face's box,
    its first row y0 (F,) and 1/depth = inv_z . (u, v, 1) (F, 3).

    Per row v a face covers a span u in [lower, upper]: E_k = a u + b v + c >= 0 gives u >= -(b v + c) / a if
    a > 0, u <= ... if a < 0. Columns: 8 bounds as (slope, intercept) of maxima [lower edges, x >= xlo, -upper
    edges, -x >= -xhi] (unused edges: -inf): slopes 0-7, intercepts 8-15; then y0 (16) and inv_z (17-19).
    """
    a_ = E[:, :, 0]
    a_safe = torch.where(flat_edge, torch.ones_like(a_), a_)
    slope, icpt = -E[:, :, 1] / a_safe, -E[:, :, 2] / a_safe  # u_k(v) = slope v + icpt
    is_lower = (a_ > 0) & ~flat_edge
    is_upper = (a_ < 0) & ~flat_edge
    inf = float("inf")
    zero3 = torch.zeros_like(slope)
    return torch.cat([torch.where(is_lower, slope, zero3), torch.zeros_like(xlo),
                      torch.where(is_upper, -slope, zero3), torch.zeros_like(xlo),
                      torch.where(is_lower, icpt, -inf), xlo, torch.where(is_upper, -icpt, -inf), -xhi,
                      y0[:, None], inv_z], 1)


@torch.no_grad()
def _scan_rows(fr: _FaceRows, buf: torch.Tensor, chunk: int, w: int, near: float) -> None:
    """The depth test: every covered pixel centre of every row of every face into ``buf`` (min of
    ``depth_bits << 32 | face_id`` per pixel), about ``chunk`` rows and then pixels at a time."""
    dtype, device = fr.table.dtype, fr.table.device
    clamp_lo = torch.tensor([0.0, 1.0 - w], dtype=dtype, device=device)
    clamp_hi = torch.tensor([float(w), 1.0], dtype=dtype, device=device)
    for fid, dy in expand(fr.rows, chunk):
        zr, lr, span = _row_spans(fr, fid, dy, w, clamp_lo, clamp_hi)
        for pid, dx in expand(span, chunk):
            _depth_keys(buf, zr, lr, pid, dx, 1.0 / near)


@torch.no_grad()
def _row_spans(fr: _FaceRows, fid: torch.Tensor, dy: torch.Tensor, w: int, clamp_lo: torch.Tensor,
               clamp_hi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """For rows ``dy`` of faces ``fid`` (N,): 1/depth at the span start and its x slope (N, 2), the flat index of
    the span start and the global face id (N, 2) long, and the span's pixel count (N,) (clamped to the image)."""
    inf = float("inf")
    tr = gather(fr.table, fid)
    yy = tr[:, 16] + dy
    q = torch.addcmul(tr[:, 8:16], tr[:, :8], yy[:, None]).view(-1, 2, 4)
    lu = torch.maximum(torch.maximum(q[:, :, 0], q[:, :, 1]), torch.maximum(q[:, :, 2], q[:, :, 3]))  # (lower, -upper)
    if fr.has_flat:  # rows outside a horizontal edge's half-plane are empty
        e_ = gather(fr.E, fid)
        bad = (fr.flat_edge[fid] & (e_[:, :, 1] * yy[:, None] + e_[:, :, 2] < 0)).any(1)
        lu[:, 1] = torch.where(bad, inf, lu[:, 1])
    # degenerate (sliver) faces can give inf - inf = NaN bounds: make those spans empty
    lu = torch.nan_to_num(lu, nan=inf, posinf=inf, neginf=-inf)
    xs = torch.ceil(lu - 1e-4).clamp(clamp_lo, clamp_hi)  # (xl, -xr)
    xl = xs[:, 0]
    span = (1 - (xs[:, 0] + xs[:, 1])).clamp_min(0).long()
    zr = torch.stack([torch.addcmul(tr[:, 19], tr[:, 17], xl).addcmul_(tr[:, 18], yy), tr[:, 17]], 1)
    lr = torch.stack([gather(fr.rowbase, fid) + dy * w + xl.long(), fid if fr.gid is None else gather(fr.gid, fid)], 1)
    return zr, lr, span


@torch.no_grad()
def _depth_keys(buf: torch.Tensor, zr: torch.Tensor, lr: torch.Tensor, pid: torch.Tensor, dx: torch.Tensor,
                zinv_max: float) -> None:
    """Pixels ``dx`` of spans ``pid`` (rows of :func:`_row_spans`' ``zr``, ``lr``) into ``buf``: keys
    ``depth_bits << 32 | face_id`` kept where 1/depth is in (0, 1/near]."""
    zp, lp = gather(zr, pid), gather(lr, pid)
    zinv = torch.addcmul(zp[:, 0], zp[:, 1], dx.to(zp.dtype))
    key = ((1.0 / zinv).float().view(torch.int32).long() << 32) | lp[:, 1]
    key = torch.where((zinv > 0) & (zinv <= zinv_max), key, _KEY_EMPTY)
    buf.scatter_reduce_(0, lp[:, 0] + dx, key, reduce="amin", include_self=True)


@torch.no_grad()
def _resolve(buf: torch.Tensor, face_object: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """The depth test's winners: covered (P,) bool, their flat indices pix (M,) and faces pix_face (M,), and the
    dense face and object ids (P,) (-1 on background)."""
    covered = buf != _KEY_EMPTY
    pix = torch.nonzero(covered).flatten()
    pix_face = buf[pix] & 0xFFFFFFFF
    face = torch.full(buf.shape, -1, dtype=torch.long, device=buf.device)
    face.index_copy_(0, pix, pix_face)
    obj = torch.full(buf.shape, -1, dtype=torch.long, device=buf.device)
    obj.index_copy_(0, pix, face_object.index_select(0, pix_face))
    return covered, pix, pix_face, face, obj


def _barycentrics(verts_cam: torch.Tensor, faces: torch.Tensor, face_image: torch.Tensor, Kinv: torch.Tensor,
                  pix: torch.Tensor, pix_face: torch.Tensor, nb: int, size: tuple[int, int],
                  rows: _FaceRows | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Differentiable perspective-correct barycentrics (M, 3) and camera z (M,) of the covered pixels ``pix``.

    One autograd node (:class:`_BaryFn`, an analytic backward) joins them to ``verts_cam``; its forward reuses the
    plane rows the scan set up (``rows``, the same values). When ``Kinv`` needs a gradient: autograd through the
    ops, with the planes set up for the visible faces only (a mark / cumsum compaction: no sort). An empty render
    keeps the graph connected (backward works on it).
    """
    h, w = size
    dtype = verts_cam.dtype
    if not pix.numel():
        zero = verts_cam.sum() * 0
        return verts_cam.new_zeros((0, 3)) + zero, verts_cam.new_zeros((0,)) + zero
    rem = pix.int() if nb * h * w < 2**31 else pix  # (int32 division is several times faster)
    rem = rem % (h * w) if nb > 1 else rem
    u, v = (rem % w).to(dtype), (rem // w).to(dtype)
    if Kinv.requires_grad or rows is None or rows.G is None:
        vis, slot = _compact(pix_face, faces.shape[0])
        return _bary_forward(verts_cam, gather(faces, vis), gather(face_image, vis), Kinv, slot, u, v)
    # the scanned faces' rows, of the faces that won a pixel only (many scanned faces win none: at patch resolution
    # about half; the backward's per-face work is then on those alone): slot = each pixel's face among them
    gid = rows.gid
    inv = torch.empty(faces.shape[0], dtype=torch.long, device=pix.device)
    inv[gid] = torch.arange(gid.shape[0], device=pix.device)
    vis, slot = _compact(inv[pix_face], gid.shape[0])
    fid = gid.index_select(0, vis)
    return _BaryFn.apply(verts_cam, rows.G.index_select(0, vis), rows.nv0.index_select(0, vis), slot, u, v,
                         gather(faces, fid), gather(face_image, fid), Kinv)


def _compact(index: torch.Tensor, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The distinct values of ``index`` (entries of [0, n)) in increasing order, and each entry's position among
    them (a mark / cumsum compaction: no sort)."""
    seen = torch.zeros(n, dtype=torch.bool, device=index.device)
    seen[index] = True
    return torch.nonzero(seen).flatten(), (torch.cumsum(seen, 0) - 1)[index]


def _plane_t(G: torch.Tensor, slot: torch.Tensor, u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """t (M, 3) = G (u, v, 1) of the pixel centres (u, v) on faces ``slot`` of plane rows ``G`` (F', 3, 3): C d for the
    pixel's ray d = Kinv (u, v, 1), which is (b1, b2, 1) n . d."""
    Gs = gather(G, slot)
    t = Gs[:, :, 0] * u[:, None]  # (mul, add in this order: the rounding of a bmm)
    t += Gs[:, :, 1] * v[:, None]
    t += Gs[:, :, 2]
    return t


def _bary_forward(verts_cam, fv, fimg, Kinv, slot, u, v):
    """Barycentrics (M, 3), depth (M,) of the pixels (u, v) of faces ``slot`` (rows of the visible faces ``fv``,
    images ``fimg``), differentiable through its ops (to the vertices and ``Kinv``)."""
    C, nv0 = _plane_rows(gather(verts_cam, fv))
    G = apply_matrix(C, Kinv.transpose(1, 2), fimg, batched=True)  # C @ Kinv per face
    t = _plane_t(G, slot, u, v)
    tn = t[:, 2:]
    b12 = t[:, :2] / tn
    return torch.cat([1 - b12.sum(1, keepdim=True), b12], 1), gather(nv0, slot) / tn[:, 0]


class _BaryFn(torch.autograd.Function):
    """:func:`_bary_forward`'s values from the faces' plane rows ``G`` = C Kinv (F', 3, 3) and n . v0 (F',) (the scan's,
    no autograd), with an analytic backward to the vertices (one node instead of ~40); ``fv`` (F', 3), ``fimg``
    (F',): the faces' vertices and images."""

    @staticmethod
    def forward(ctx, verts_cam, G, nv0, slot, u, v, fv, fimg, Kinv):
        t = _plane_t(G, slot, u, v)
        tn = t[:, 2]
        b1, b2 = t[:, 0] / tn, t[:, 1] / tn  # (on columns: the same values as t[:, :2] / tn and their sum)
        bary, depth = torch.stack([1 - (b1 + b2), b1, b2], 1), gather(nv0, slot) / tn
        ctx.save_for_backward(verts_cam, fv, fimg, Kinv, slot, u, v, t, bary, depth)
        return bary, depth

    @staticmethod
    def backward(ctx, g_bary, g_depth):
        # per-pixel work on (M,) columns: CPU kernels are slow on narrow (M, 3) broadcasts and reductions
        verts_cam, fv, fimg, Kinv, slot, u, v, t, bary, depth = ctx.saved_tensors
        tri = gather(verts_cam, fv)
        nf, m = tri.shape[0], t.shape[0]
        inv = t[:, 2].reciprocal()
        # b_k = t_k / t_n (k = 1, 2), b_0 = 1 - b_1 - b_2, z = n.v0 / t_n
        if g_bary is not None:
            g1, g2 = g_bary[:, 1] - g_bary[:, 0], g_bary[:, 2] - g_bary[:, 0]
            gt = [g1 * inv, g2 * inv, torch.addcmul(g1 * bary[:, 1], g2, bary[:, 2]).mul_(inv).neg_()]
        else:
            gt = [t.new_zeros(m), t.new_zeros(m), t.new_zeros(m)]
        g_nv0 = None
        if g_depth is not None:
            gzi = g_depth * inv
            gt[2] = torch.addcmul(gt[2], gzi, depth, value=-1)
            g_nv0 = t.new_zeros(nf).index_add_(0, slot, gzi)
        # t = G (u, v, 1): dG = sum over the face's pixels of g_t (u, v, 1)^T; G = C Kinv: dC = dG Kinv^T
        dG = t.new_zeros(3, 3, nf)
        for i in range(3):
            dG[i, 0].index_add_(0, slot, gt[i] * u)
            dG[i, 1].index_add_(0, slot, gt[i] * v)
            dG[i, 2].index_add_(0, slot, gt[i])
        dC = apply_matrix(dG.permute(2, 0, 1), Kinv, fimg, batched=True)
        # C rows (e2 x v0, v0 x e1, e1 x e2) of y = (v0, e1, e2); n.v0 = C_2 . v0
        v0 = tri[:, 0]
        e1, e2 = tri[:, 1] - v0, tri[:, 2] - v0
        dC0, dC1, dC2 = dC[:, 0], dC[:, 1], dC[:, 2]
        if g_nv0 is not None:
            dC2 = dC2 + g_nv0[:, None] * v0
        # row k = y[k - 1] x y[k]; for a x b: d a = b x g, d b = g x a, so gy[k] = y[k + 1] x dC[k + 1] + dC[k] x y[k - 1]
        # (per row on (F', 3): no roll / cat copies of (F', 3, 3))
        cross = torch.linalg.cross
        gy0 = cross(e1, dC1, dim=-1) + cross(dC0, e2, dim=-1)
        gy1 = cross(e2, dC2, dim=-1) + cross(dC1, v0, dim=-1)
        gy2 = cross(v0, dC0, dim=-1) + cross(dC2, e1, dim=-1)
        if g_nv0 is not None:
            gy0 = gy0 + g_nv0[:, None] * cross(e1, e2, dim=-1)
        g_tri = torch.stack([gy0 - (gy1 + gy2), gy1, gy2], 1)
        g_v = torch.zeros_like(verts_cam).index_add_(0, fv.reshape(-1), g_tri.reshape(-1, 3))
        return g_v, None, None, None, None, None, None, None, None


def interpolate(attr: torch.Tensor, rast: Raster, faces: torch.Tensor, *, packed: bool = False) -> torch.Tensor:
    """Interpolate vertex attributes ``attr`` (V, C) over the covered pixels -> (B, H, W, C), 0 on background.

    ``packed``: only the covered pixels, (M, C) in the order of ``rast.pix`` (what shading on the covered pixels
    and :func:`antialias` take; about 4 x less work than dense images when a quarter of the pixels is covered).
    Differentiable w.r.t. ``attr`` and (through the barycentrics) the vertices.
    """
    if attr.dim() == 1:
        attr = attr[:, None]
    nb, (h, w) = rast.num_images, rast.size
    faces = faces.to(device=attr.device, dtype=torch.long)
    vals = _InterpFn.apply(attr, rast.pix_bary.to(attr.dtype), gather(faces, rast.pix_face))
    if packed:
        return vals
    out = vals.new_zeros((nb * h * w, attr.shape[-1])).index_put_((rast.pix,), vals)
    return out.view(nb, h, w, attr.shape[-1])


def _interp_forward(attr: torch.Tensor, bary: torch.Tensor, vi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """sum_k bary[:, k] attr[vi[:, k]] (M, C), and the gathered attributes (M, 3, C)."""
    a = gather(attr, vi)
    vals = a[:, 0] * bary[:, :1]  # (mul, add in this order: the rounding of a (1, 3) x (3, C) bmm)
    vals += a[:, 1] * bary[:, 1:2]
    vals += a[:, 2] * bary[:, 2:]
    return vals, a


class _InterpFn(torch.autograd.Function):
    """:func:`_interp_forward` as one autograd node: attr's gradient is one index_add of b_k g, the barycentrics'
    the dot products of g with the three vertices' attributes."""

    @staticmethod
    def forward(ctx, attr, bary, vi):
        vals, a = _interp_forward(attr, bary, vi)
        ctx.save_for_backward(bary, vi, a if ctx.needs_input_grad[1] else None)
        ctx.num_verts = attr.shape[0]
        return vals

    @staticmethod
    def backward(ctx, g):
        bary, vi, a = ctx.saved_tensors
        g_attr = g_bary = None
        if ctx.needs_input_grad[0]:
            g_attr = g.new_zeros(ctx.num_verts, g.shape[1]).index_add_(
                0, vi.reshape(-1), (bary[:, :, None] * g[:, None, :]).reshape(-1, g.shape[1]))
        if ctx.needs_input_grad[1]:
            g_bary = torch.bmm(g[:, None, :], a.transpose(1, 2))[:, 0]
        return g_attr, g_bary, None
