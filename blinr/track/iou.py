"""3D IoU and GIoU of rotated BOX7 boxes (yaw about +z), vectorised over all pairs.

IoU_3D = bird's-eye polygon overlap x height overlap / union volume. The bird's-eye overlap of
two rectangles is computed in numpy for all pairs at once: the overlap polygon's vertices are
the corners of each rectangle inside the other plus the edge/edge crossings; being convex, it is
ordered by angle about its centroid and measured with the shoelace formula.
GIoU_3D (AB3DMOT) = IoU - (C - U) / C with C = area of the bird's-eye convex hull of both boxes
x the enclosing height.
"""

from __future__ import annotations

import numpy as np

from blinr.frames import box7_corners


def bev_corners(boxes: np.ndarray) -> np.ndarray:
    """Bird's-eye corners (N, 4, 2), counter-clockwise: the bottom face of :func:`blinr.frames.box7_corners`."""
    return box7_corners(np.asarray(boxes, dtype=float).reshape(-1, 7))[:, :4, :2]


def _inside(pts: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """pts (P, K, 2) inside convex ccw poly (P, 4, 2) -> (P, K) bool (boundary counts as inside)."""
    a = poly
    b = np.roll(poly, -1, axis=1)
    e = b - a  # (P, 4, 2)
    d = pts[:, :, None, :] - a[:, None, :, :]  # (P, K, 4, 2)
    cross = e[:, None, :, 0] * d[..., 1] - e[:, None, :, 1] * d[..., 0]
    return (cross >= -1e-9).all(-1)


def bev_intersection_area(ca: np.ndarray, cb: np.ndarray) -> np.ndarray:
    """Overlap areas of paired convex quads ca, cb (P, 4, 2) -> (P,)."""
    p = ca.shape[0]
    if p == 0:
        return np.zeros(0)
    in_a = _inside(cb, ca)  # corners of b inside a
    in_b = _inside(ca, cb)
    # edge/edge crossings: edges of a (4) x edges of b (4)
    a0, a1 = ca, np.roll(ca, -1, axis=1)
    b0, b1 = cb, np.roll(cb, -1, axis=1)
    r = (a1 - a0)[:, :, None, :]  # (P,4,1,2)
    s = (b1 - b0)[:, None, :, :]  # (P,1,4,2)
    qp = b0[:, None, :, :] - a0[:, :, None, :]  # (P,4,4,2)
    denom = r[..., 0] * s[..., 1] - r[..., 1] * s[..., 0]  # (P,4,4)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (qp[..., 0] * s[..., 1] - qp[..., 1] * s[..., 0]) / denom
        u = (qp[..., 0] * r[..., 1] - qp[..., 1] * r[..., 0]) / denom
    ok = (np.abs(denom) > 1e-12) & (t >= 0) & (t <= 1) & (u >= 0) & (u <= 1)
    t = np.where(ok, t, 0.0)
    xpts = a0[:, :, None, :] + t[..., None] * r  # (P,4,4,2)
    pts = np.concatenate([ca, cb, xpts.reshape(p, 16, 2)], axis=1)  # (P,24,2)
    valid = np.concatenate([in_b, in_a, ok.reshape(p, 16)], axis=1)
    pts = np.where(valid[..., None], pts, 0.0)
    n = valid.sum(1)
    cen = pts.sum(1) / np.maximum(n, 1)[:, None]
    ang = np.arctan2(pts[..., 1] - cen[:, None, 1], pts[..., 0] - cen[:, None, 0])
    ang = np.where(valid, ang, np.inf)
    order = np.argsort(ang, axis=1)
    sp = np.take_along_axis(pts, order[..., None], axis=1)
    sv = np.take_along_axis(valid, order, axis=1)
    sp = np.where(sv[..., None], sp, sp[:, :1, :])  # pad with the first vertex: zero-area edges
    nx = np.roll(sp, -1, axis=1)
    area = 0.5 * np.abs((sp[..., 0] * nx[..., 1] - nx[..., 0] * sp[..., 1]).sum(1))
    return np.where(n >= 3, area, 0.0)


def _pairs(a: np.ndarray, b: np.ndarray):
    a = np.asarray(a, dtype=float).reshape(-1, 7)
    b = np.asarray(b, dtype=float).reshape(-1, 7)
    return a, b


def _overlaps(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None):
    n, m = len(a), len(b)
    ii, jj = np.nonzero(np.ones((n, m), bool) if mask is None else mask)
    ca, cb = bev_corners(a), bev_corners(b)
    inter_bev = np.zeros((n, m))
    inter_bev[ii, jj] = bev_intersection_area(ca[ii], cb[jj])
    za0, za1 = a[:, 2] - a[:, 5] / 2, a[:, 2] + a[:, 5] / 2
    zb0, zb1 = b[:, 2] - b[:, 5] / 2, b[:, 2] + b[:, 5] / 2
    h_ov = np.clip(np.minimum(za1[:, None], zb1[None]) - np.maximum(za0[:, None], zb0[None]), 0, None)
    inter = inter_bev * h_ov
    va, vb = a[:, 3] * a[:, 4] * a[:, 5], b[:, 3] * b[:, 4] * b[:, 5]
    union = va[:, None] + vb[None] - inter
    return inter, union, ca, cb, (za0, za1, zb0, zb1)


def _may_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ra = 0.5 * np.hypot(a[:, 3], a[:, 4])
    rb = 0.5 * np.hypot(b[:, 3], b[:, 4])
    d = np.hypot(a[:, None, 0] - b[None, :, 0], a[:, None, 1] - b[None, :, 1])
    return d <= ra[:, None] + rb[None] + 1e-9


def iou_3d(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """3D IoU matrix (N, M) of BOX7 boxes a (N, 7) and b (M, 7)."""
    a, b = _pairs(a, b)
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)))
    inter, union, *_ = _overlaps(a, b, _may_overlap(a, b))
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)


def iou_bev(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Bird's-eye IoU matrix (N, M)."""
    a, b = _pairs(a, b)
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)))
    mask = _may_overlap(a, b)
    ii, jj = np.nonzero(mask)
    inter = np.zeros((len(a), len(b)))
    inter[ii, jj] = bev_intersection_area(bev_corners(a)[ii], bev_corners(b)[jj])
    union = (a[:, 3] * a[:, 4])[:, None] + (b[:, 3] * b[:, 4])[None] - inter
    return inter / np.maximum(union, 1e-12)


def giou_3d(a: np.ndarray, b: np.ndarray, far: float = 4.0) -> np.ndarray:
    """3D GIoU matrix (N, M) as in AB3DMOT, in [-1, 1].

    Pairs whose bird's-eye centre distance exceeds ``far`` x the sum of their half-diagonals get
    -1 without computing the hull (their GIoU is far below any matching threshold in use)."""
    import shapely

    a, b = _pairs(a, b)
    n, m = len(a), len(b)
    if n == 0 or m == 0:
        return np.zeros((n, m))
    inter, union, ca, cb, (za0, za1, zb0, zb1) = _overlaps(a, b, _may_overlap(a, b))
    iou = inter / np.maximum(union, 1e-12)
    ra = 0.5 * np.hypot(a[:, 3], a[:, 4])
    rb = 0.5 * np.hypot(b[:, 3], b[:, 4])
    d = np.hypot(a[:, None, 0] - b[None, :, 0], a[:, None, 1] - b[None, :, 1])
    near = d <= far * (ra[:, None] + rb[None])
    out = np.full((n, m), -1.0)
    ii, jj = np.nonzero(near)
    if len(ii):
        pts = np.concatenate([ca[ii], cb[jj]], axis=1)  # (P, 8, 2)
        hull_area = shapely.area(shapely.convex_hull(shapely.multipoints(pts)))
        h_enc = np.maximum(za1[ii], zb1[jj]) - np.minimum(za0[ii], zb0[jj])
        c = hull_area * h_enc
        u = union[ii, jj]
        out[ii, jj] = iou[ii, jj] - (c - u) / np.maximum(c, 1e-12)
    return out
