"""diffrender: cameras, rasterization vs a brute-force reference, interpolation, texture, batching, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import diffrender as dr
from diffrender.primitives import box, car_like, uv_sphere, yaw_matrix


def _rot(rng: np.random.Generator) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def _scene(objects, size=(48, 64), f=60.0):
    """Pack [(verts_cam, faces, image)] into one call; object id = position in the list."""
    vs, fs, fi, fo, off = [], [], [], [], 0
    for k, (v, fc, img) in enumerate(objects):
        vs.append(v)
        fs.append(fc + off)
        fi.append(torch.full((len(fc),), img))
        fo.append(torch.full((len(fc),), k))
        off += len(v)
    nb = max(o[2] for o in objects) + 1
    h, w = size
    K = dr.intrinsics(f, f * 1.1, (w - 1) / 2 + 0.3, (h - 1) / 2 - 0.2).expand(nb, 3, 3).clone()
    return torch.cat(vs), torch.cat(fs), torch.cat(fi), torch.cat(fo), K


def brute_force(verts, faces, face_image, face_object, K, size, near=0.05):
    """Independent reference: per pixel ray, Moeller-Trumbore against every face (float64 numpy), nearest hit."""
    h, w = size
    V = verts.detach().double().numpy()
    F_ = faces.numpy()
    nb = K.shape[0]
    obj = -np.ones((nb, h, w), np.int64)
    depth = np.zeros((nb, h, w))
    ys, xs = np.mgrid[0:h, 0:w]
    pix = np.stack([xs.ravel(), ys.ravel(), np.ones(h * w)], -1).astype(np.float64)
    for b in range(nb):
        sel = np.nonzero(face_image.numpy() == b)[0]
        if sel.size == 0:
            continue
        d = pix @ np.linalg.inv(K[b].double().numpy()).T  # (P, 3), z = 1
        tri = V[F_[sel]]
        v0, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
        best = np.full(h * w, np.inf)
        best_f = -np.ones(h * w, np.int64)
        for s in range(0, len(d), 512):
            dd = d[s:s + 512, None, :]
            pv = np.cross(dd, e2[None])
            det = (e1[None] * pv).sum(-1)
            ok = np.abs(det) > 1e-12
            inv = np.where(ok, 1 / np.where(ok, det, 1), 0)
            tv = -v0[None]
            u = (tv * pv).sum(-1) * inv
            qv = np.cross(tv, e1[None])
            vv = (dd * qv).sum(-1) * inv
            t = (e2[None] * qv).sum(-1) * inv
            hit = ok & (u >= 0) & (vv >= 0) & (u + vv <= 1) & (t >= near)
            t = np.where(hit, t, np.inf)
            j = t.argmin(1)
            tb = t[np.arange(len(j)), j]
            best[s:s + 512] = tb
            best_f[s:s + 512] = np.where(np.isfinite(tb), sel[j], -1)
        cov = best_f >= 0
        o = -np.ones(h * w, np.int64)
        o[cov] = face_object.numpy()[best_f[cov]]
        obj[b] = o.reshape(h, w)
        depth[b] = np.where(cov, best, 0).reshape(h, w)
    return obj, depth


def _iou(a, b):
    return (a & b).sum() / max((a | b).sum(), 1)


def _place(v, yaw, t, scale=1.0):
    return (v * scale) @ yaw_matrix(torch.tensor(float(yaw))).T + torch.tensor(t, dtype=torch.float32)


# ----------------------------------------------------------------------------------------------- cameras
def test_project_matches_numpy_KRt():
    rng = np.random.default_rng(0)
    R, t = _rot(rng), rng.normal(size=3)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    K = np.array([[1266.4, 0.0, 816.3], [0.0, 1266.4, 491.5], [0, 0, 1]])
    pw = rng.normal(size=(200, 3)) * 3
    pc = pw @ R.T + t
    pw = pw[pc[:, 2] > 0.5]
    P = K @ np.hstack([R, t[:, None]])
    hom = np.hstack([pw, np.ones((len(pw), 1))]) @ P.T
    ref = hom[:, :2] / hom[:, 2:]
    pcam = dr.world_to_camera(torch.tensor(pw, dtype=torch.float32), torch.tensor(T, dtype=torch.float32))
    pix, z = dr.project(pcam, torch.tensor(K, dtype=torch.float32))
    assert np.abs(pix.numpy() - ref).max() < 0.01
    assert np.allclose(z.numpy(), (pw @ R.T + t)[:, 2], atol=1e-4)


def test_project_batched_and_behind_camera_finite():
    K = dr.intrinsics(100, 100, 50, 40).expand(2, 3, 3)
    pts = torch.tensor([[[0.0, 0.0, 0.0], [1.0, 1.0, -2.0]], [[0.5, 0.2, 2.0], [0.0, 0.0, 1.0]]])
    pix, z = dr.project(pts, K)
    assert pix.shape == (2, 2, 2) and torch.isfinite(pix).all()
    assert torch.allclose(pix[1, 0], torch.tensor([75.0, 50.0]))


def test_crop_intrinsics_maps_pixels_and_full_frame_is_identity():
    K = dr.intrinsics(800.0, 790.0, 640.3, 360.7)
    assert torch.allclose(dr.crop_intrinsics(K, dr.full_frame_box(1280, 720), (720, 1280)), K, atol=1e-4)
    box_ = torch.tensor([100.0, 50.0, 420.0, 290.0])  # window edges, 320 x 240 source px
    K2 = dr.crop_intrinsics(K, box_, (120, 160))  # half resolution
    pts = torch.tensor([[0.3, -0.2, 5.0], [-1.0, 0.4, 9.0]])
    u, _ = dr.project(pts, K)
    u2, _ = dr.project(pts, K2)
    expect = torch.stack([(u[:, 0] - 100.0) / 2.0 - 0.5, (u[:, 1] - 50.0) / 2.0 - 0.5], -1)
    assert torch.allclose(u2, expect, atol=1e-3)
    Kb = dr.crop_intrinsics(K.expand(3, 3, 3), box_.expand(3, 4), (120, 160))
    assert Kb.shape == (3, 3, 3)
    with pytest.raises(ValueError, match="x1 > x0"):
        dr.crop_intrinsics(K, torch.tensor([10.0, 0.0, 5.0, 10.0]), (8, 8))


def test_crop_render_equals_window_of_full_render():
    v, f = car_like()
    vc = _place(v, 0.6, (0.1, 0.05, 2.2), 1.0)
    K = dr.intrinsics(70.0, 70.0, 47.5, 31.5)
    full = dr.rasterize(vc, f, torch.zeros(len(f), dtype=torch.long), torch.zeros(len(f), dtype=torch.long), K, (64, 96))
    box_ = torch.tensor([20 - 0.5, 10 - 0.5, 60 - 0.5, 40 - 0.5])  # pixels 20..59 x 10..39
    K2 = dr.crop_intrinsics(K, box_, (30, 40))
    crop = dr.rasterize(vc, f, torch.zeros(len(f), dtype=torch.long), torch.zeros(len(f), dtype=torch.long), K2, (30, 40))
    assert torch.equal(crop.face[0], full.face[0, 10:40, 20:60])
    assert torch.allclose(crop.depth[0], full.depth[0, 10:40, 20:60], atol=1e-5)
    # crop_image uses the same window convention
    img = torch.arange(96.0)[None, None, :, None].expand(1, 64, 96, 1)
    patch = dr.crop_image(img, box_[None], (30, 40))
    assert torch.allclose(patch[0, 5, :, 0], torch.arange(20.0, 60.0), atol=1e-4)


# ----------------------------------------------------------------------------------------------- rasterize
def test_masks_and_depth_match_brute_force_with_occlusion():
    rng = np.random.default_rng(1)
    sv, sf = uv_sphere(8, 14)
    bv, bf = box((0.8, 0.5, 0.6))
    cv, cf = car_like(9, 16)
    objs = [(_place(sv, 0, (0.25, 0.1, 3.0), 0.6), sf, 0), (_place(bv, 0.7, (-0.3, 0.0, 2.6)), bf, 0),
            (_place(cv, 2.0, (0.0, 0.2, 2.2), 1.6), cf, 0), (_place(sv, 0, (0.0, 0.0, 4.0), 1.0), sf, 1),
            (_place(cv, -0.4, (-0.2, 0.1, 2.0), 1.2), cf, 1)]
    objs += [(_place(bv @ torch.tensor(_rot(rng), dtype=torch.float32).T, 0, (0.4, -0.2, 3.5)), bf, 1)]
    V, F_, FI, FO, K = _scene(objs)
    rast = dr.rasterize(V, F_, FI, FO, K, (48, 64))
    ref_obj, ref_depth = brute_force(V, F_, FI, FO, K, (48, 64))
    got = rast.object.numpy()
    assert (rast.mask.numpy() == (got >= 0)).all()
    for k in range(len(objs)):
        a, b = got == k, ref_obj == k
        assert b.sum() > 20
        assert _iou(a, b) >= 0.99, (k, _iou(a, b))
    both = (got >= 0) & (got == ref_obj)
    assert np.allclose(rast.depth.detach().numpy()[both], ref_depth[both], rtol=1e-4)


def test_near_plane_clipping_matches_reference_and_stays_finite():
    v, f = uv_sphere(10, 20)
    vc = (_place(v, 0.0, (0.2, 0.1, 0.6), 1.0)).requires_grad_(True)  # sphere around the camera's near region
    fi = torch.zeros(len(f), dtype=torch.long)
    K = dr.intrinsics(40.0, 40.0, 23.5, 17.5)
    for near in (0.05, 0.3):
        rast = dr.rasterize(vc, f, fi, fi, K, (36, 48), near=near)
        ref, ref_depth = brute_force(vc, f, fi, fi, K[None], (36, 48), near=near)
        assert _iou(rast.mask.numpy(), ref >= 0) >= 0.99
        assert (rast.depth.detach()[rast.mask] >= near * 0.999).all()
        col = dr.interpolate(torch.rand(len(v), 3), rast, f)
        img = dr.antialias(col, rast, vc, f, K, torch.zeros(3))
        img.sum().backward()
        assert torch.isfinite(img).all() and torch.isfinite(vc.grad).all()
        vc.grad = None


def test_perspective_correct_barycentrics():
    v, f = car_like(9, 16)
    vc = _place(v, 0.9, (0.0, 0.0, 1.5), 1.5)
    fi = torch.zeros(len(f), dtype=torch.long)
    K = dr.intrinsics(50.0, 55.0, 31.5, 23.5)
    rast = dr.rasterize(vc, f, fi, fi, K, (48, 64))
    P = dr.interpolate(vc, rast, f)[rast.mask]  # interpolated camera-space position lies on the pixel ray
    pix, z = dr.project(P, K)
    ys, xs = torch.nonzero(rast.mask[0], as_tuple=True)
    assert torch.allclose(pix, torch.stack([xs, ys], -1).float(), atol=2e-3)
    assert torch.allclose(z, rast.depth[rast.mask], rtol=1e-5)
    assert (rast.bary[rast.mask] >= -1e-4).all() and torch.allclose(rast.bary[rast.mask].sum(-1), torch.ones(len(z)))


def test_barycentric_gradients_gradcheck():
    vc = torch.tensor([[-0.5, -0.4, 2.0], [0.6, -0.3, 2.4], [0.0, 0.5, 1.8]], dtype=torch.float64, requires_grad=True)
    f = torch.tensor([[0, 1, 2]])
    fi = torch.zeros(1, dtype=torch.long)
    K = dr.intrinsics(20.0, 20.0, 9.5, 9.5, dtype=torch.float64)

    def fn(x):
        r = dr.rasterize(x, f, fi, fi, K, (20, 20))
        return r.bary[0, 8:12, 8:12], r.depth[0, 8:12, 8:12]

    assert dr.rasterize(vc, f, fi, fi, K, (20, 20)).mask[0, 8:12, 8:12].all()
    assert torch.autograd.gradcheck(fn, (vc,), eps=1e-6, atol=1e-5)


def test_batch_equals_separate_renders():
    v, f = car_like(9, 16)
    poses = [(0.3, (0.0, 0.0, 2.0)), (1.9, (0.2, -0.1, 2.5)), (-1.0, (-0.1, 0.1, 1.8))]
    K = torch.stack([dr.intrinsics(40.0 + 5 * i, 40.0 + 5 * i, 23.5, 15.5) for i in range(3)])
    cols = torch.rand(3, len(v), 3)

    def run(idx):
        vs = [_place(v, *poses[i], 1.0) for i in idx]
        V = torch.cat(vs).requires_grad_(True)
        Fc = torch.cat([f + k * len(v) for k in range(len(idx))])
        FI = torch.arange(len(idx)).repeat_interleave(len(f))
        rast = dr.rasterize(V, Fc, FI, FI, K[idx], (32, 48))
        col = dr.interpolate(torch.cat([cols[i] for i in idx]), rast, Fc)
        img = dr.antialias(col, rast, V, Fc, None, torch.tensor([0.2, 0.3, 0.4]))
        (img * torch.linspace(0, 1, 48)[:, None]).sum().backward()
        return rast, img.detach(), V.grad

    r_all, img_all, g_all = run([0, 1, 2])
    for i in range(3):
        r1, img1, g1 = run([i])
        assert torch.equal(r_all.mask[i], r1.mask[0])
        assert torch.equal(r_all.face[i][r1.mask[0]] - i * len(f), r1.face[0][r1.mask[0]])
        assert torch.allclose(r_all.bary[i], r1.bary[0], atol=1e-6)
        assert torch.allclose(img_all[i], img1[0], atol=1e-6)
        assert torch.allclose(g_all[i * len(v):(i + 1) * len(v)], g1, atol=1e-5, rtol=1e-4)


def test_one_mesh_drawn_into_several_images_shares_its_vertices():
    """Faces of different images that share vertex indices (one posed mesh seen through several crop
    windows, as the fitter's patches are) are not adjacent: the same image and gradients as copies."""
    v, f = car_like(9, 16)
    V0 = _place(v, 0.7, (0.0, 0.0, 2.2), 1.0)
    K = torch.stack([dr.intrinsics(40.0, 40.0, 23.5, 15.5), dr.intrinsics(70.0, 70.0, 10.0, 20.0)])
    col_v = torch.rand(len(v), 3)
    bg = torch.tensor([0.2, 0.3, 0.4])
    FI = torch.arange(2).repeat_interleave(len(f))

    def run(shared):
        V = V0.clone().requires_grad_(True)
        Vp = V if shared else torch.cat([V, V])
        Fc = torch.cat([f, f]) if shared else torch.cat([f, f + len(v)])
        rast = dr.rasterize(Vp, Fc, FI, FI, K, (32, 48))
        col = dr.interpolate(col_v if shared else torch.cat([col_v, col_v]), rast, Fc)
        img = dr.antialias(col, rast, Vp, Fc, None, bg)
        (img * torch.linspace(0, 1, 48)[:, None]).sum().backward()
        return img.detach(), V.grad

    img_s, g_s = run(True)
    img_c, g_c = run(False)
    assert torch.allclose(img_s, img_c, atol=1e-6)
    assert torch.allclose(g_s, g_c, atol=1e-5, rtol=1e-4)
    assert (img_s[1] != bg).any(-1).float().mean() > 0.1  # the second image does see the car


def test_one_depth_test_per_image_gives_instance_masks():
    bv, bf = box((1.0, 1.0, 0.2))
    near_box = _place(bv, 0, (0.3, 0.0, 2.0), 0.5)
    far_box = _place(bv, 0, (0.0, 0.0, 3.0), 1.5)
    V, F_, FI, FO, K = _scene([(far_box, bf, 0), (near_box, bf, 0)], size=(32, 32), f=30.0)
    r = dr.rasterize(V, F_, FI, FO, K, (32, 32))
    ys, xs = torch.nonzero(r.object[0] == 1, as_tuple=True)
    assert len(ys) > 10
    assert (r.depth[0][r.object[0] == 1] < 2.2).all() and (r.depth[0][r.object[0] == 0] > 2.8).all()
    # swapping the order of the meshes in the packed list does not change the composition
    V2, F2, FI2, FO2, _ = _scene([(near_box, bf, 0), (far_box, bf, 0)], size=(32, 32), f=30.0)
    r2 = dr.rasterize(V2, F2, FI2, FO2, K, (32, 32))
    assert torch.equal(r2.object[0] == 0, r.object[0] == 1)


# ----------------------------------------------------------------------------------------------- shading
def test_texture_bilinear_and_gradients():
    tex = torch.rand(2, 5, 7, 3, dtype=torch.float64, requires_grad=True)
    uv = torch.rand(2, 4, 6, 2, dtype=torch.float64, requires_grad=True)
    out = dr.texture(tex, uv, torch.tensor([1, 0]))
    # manual bilinear at one pixel (v up: row = (1 - v) * H - 0.5)
    u, vv = uv[0, 1, 2].detach()
    x, y = float(u) * 7 - 0.5, (1 - float(vv)) * 5 - 0.5
    x0, y0 = math.floor(x), math.floor(y)
    fx, fy = x - x0, y - y0

    def T(yy, xx):
        return tex[1, min(max(yy, 0), 4), min(max(xx, 0), 6)].detach()

    ref = (T(y0, x0) * (1 - fx) + T(y0, x0 + 1) * fx) * (1 - fy) + (T(y0 + 1, x0) * (1 - fx) + T(y0 + 1, x0 + 1) * fx) * fy
    assert torch.allclose(out[0, 1, 2], ref)
    corner = dr.texture(tex, torch.tensor([[[[0.5 / 7, 1 - 0.5 / 5]]]], dtype=torch.float64), 0)
    assert torch.allclose(corner[0, 0, 0], tex[0, 0, 0])
    uv_in = (uv.detach() * 0.6 + 0.2).requires_grad_(True)  # away from the clamped border
    assert torch.autograd.gradcheck(lambda t, q: dr.texture(t, q, torch.tensor([1, 0])), (tex, uv_in), eps=1e-6, atol=1e-5)
    assert dr.texture(tex, uv, None, wrap="repeat").shape == (2, 4, 6, 3)
    with pytest.raises(ValueError, match="image_index"):
        dr.texture(tex, uv, torch.tensor([2, 0]))


def test_shade_composite_normals():
    v, f = uv_sphere(12, 24)
    n = dr.vertex_normals(v, f)
    assert torch.allclose(n, v / v.norm(dim=-1, keepdim=True), atol=0.05)
    alb = torch.ones(4, 3)
    nrm = torch.tensor([[0.0, 0, 1], [0, 0, -1], [1, 0, 0], [0, 0, 0]])
    s = dr.shade_lambert(alb, nrm, [0.0, 0.0, 2.0], ambient=0.2, two_sided=False)
    assert torch.allclose(s[:, 0], torch.tensor([1.0, 0.2, 0.2, 0.2]))
    mask = torch.tensor([[[True, False]]])
    out = dr.composite(torch.ones(1, 1, 2, 3), mask, torch.tensor([0.5, 0.5, 0.5]))
    assert torch.allclose(out[0, 0, 1], torch.full((3,), 0.5)) and torch.allclose(out[0, 0, 0], torch.ones(3))


# ----------------------------------------------------------------------------------------------- bad input
def _tri(z=2.0):
    v = torch.tensor([[-0.5, -0.5, z], [0.5, -0.5, z], [0.0, 0.5, z]], requires_grad=True)
    return v, torch.tensor([[0, 1, 2]]), torch.zeros(1, dtype=torch.long)


def test_bad_input_raises_clear_errors():
    K = dr.intrinsics(10, 10, 7.5, 7.5)
    v, f, z = _tri()
    with pytest.raises(ValueError, match="non-finite"):
        dr.rasterize(torch.tensor([[0.0, 0, 1], [float("nan"), 0, 1], [0, 1, 1]]), f, z, z, K, (16, 16))
    with pytest.raises(ValueError, match="faces index out of range"):
        dr.rasterize(v, torch.tensor([[0, 1, 3]]), z, z, K, (16, 16))
    with pytest.raises(ValueError, match="faces index out of range"):
        dr.rasterize(v, torch.tensor([[0, -1, 2]]), z, z, K, (16, 16))
    with pytest.raises(ValueError, match="face_image out of range"):
        dr.rasterize(v, f, torch.ones(1, dtype=torch.long), z, K[None], (16, 16))
    with pytest.raises(ValueError, match="face_object"):
        dr.rasterize(v, f, z, torch.zeros(2, dtype=torch.long), K, (16, 16))
    with pytest.raises(ValueError, match="K must be"):
        dr.rasterize(v, f, z, z, torch.eye(4), (16, 16))
    with pytest.raises(ValueError, match="size"):
        dr.rasterize(v, f, z, z, K, (0, 16))
    with pytest.raises(ValueError, match="near"):
        dr.rasterize(v, f, z, z, K, (16, 16), near=0.0)


def test_empty_degenerate_and_behind_camera_meshes_are_defined():
    K = dr.intrinsics(10, 10, 7.5, 7.5)
    cases = {
        "empty": (torch.zeros(0, 3, requires_grad=True), torch.zeros(0, 3, dtype=torch.long)),
        "zero_area": (torch.tensor([[0.0, 0, 2], [0.5, 0, 2], [1.0, 0, 2], [0, 0, 2]], requires_grad=True),
                      torch.tensor([[0, 1, 2], [0, 0, 3], [3, 3, 3]])),
        "behind": (torch.tensor([[-1.0, -1, -2], [1, -1, -2], [0, 1, -2]], requires_grad=True), torch.tensor([[0, 1, 2]])),
        "edge_on": (torch.tensor([[0.0, -1, 1], [0, 1, 1], [0, 0, 3]], requires_grad=True), torch.tensor([[0, 1, 2]])),
    }
    for name, (v, f) in cases.items():
        z = torch.zeros(len(f), dtype=torch.long)
        r = dr.rasterize(v, f, z, z, K, (16, 16), num_images=1)
        assert r.face.shape == (1, 16, 16), name
        assert not r.mask.any(), name
        col = dr.interpolate(torch.ones(len(v), 3), r, f)
        img = dr.antialias(col, r, v, f, K, torch.tensor([0.1, 0.2, 0.3]))
        assert torch.allclose(img, torch.tensor([0.1, 0.2, 0.3]).expand(1, 16, 16, 3)), name
        (img.sum() + r.bary.sum() + r.depth.sum()).backward()
        assert v.grad is None or torch.isfinite(v.grad).all(), name


def test_huge_faces_are_chunked_and_match():
    # two faces covering a big frame, rendered with a tiny chunk size: same result, no blow-up
    v = torch.tensor([[-50.0, -50, 5], [50, -50, 5], [50, 50, 5], [-50, 50, 5]])
    f = torch.tensor([[0, 1, 2], [0, 2, 3]])
    z = torch.zeros(2, dtype=torch.long)
    K = dr.intrinsics(100, 100, 99.5, 74.5)
    a = dr.rasterize(v, f, z, z, K, (150, 200))
    b = dr.rasterize(v, f, z, z, K, (150, 200), chunk=1000)
    c = dr.rasterize(v, f, z, z, K, (150, 200), chunk=64)  # rows are chunked too
    assert a.mask.all() and torch.equal(a.face, b.face) and torch.equal(a.face, c.face)


def test_sliver_faces_do_not_break_rasterization():
    """Near-degenerate faces (NaN/inf scanline bounds) rasterize to nothing or a few pixels; others unaffected."""
    g = torch.Generator().manual_seed(4)
    a = torch.rand(200, 3, generator=g) * torch.tensor([2.0, 2.0, 1.0]) + torch.tensor([-1.0, -1.0, 2.0])
    b = a + torch.randn(200, 3, generator=g) * 0.3
    t = torch.rand(200, 1, generator=g)
    c = a + t * (b - a) + torch.randn(200, 3, generator=g) * torch.tensor([1e-7, 1e-4, 1e-9])[torch.randint(0, 3, (1,))]
    slivers = torch.stack([a, b, c], 1).reshape(-1, 3)
    sv, sf = uv_sphere(8, 14)
    verts = torch.cat([_place(sv, 0, (0.0, 0.0, 3.0), 0.8), slivers]).requires_grad_(True)
    faces = torch.cat([sf, torch.arange(600).view(200, 3) + len(sv)])
    fo = torch.cat([torch.zeros(len(sf), dtype=torch.long), torch.ones(200, dtype=torch.long)])
    z = torch.zeros(len(faces), dtype=torch.long)
    K = dr.intrinsics(30.0, 30.0, 23.5, 23.5)
    r = dr.rasterize(verts, faces, z, fo, K, (48, 48))
    img = dr.antialias(dr.interpolate(torch.rand(len(verts), 3), r, faces), r, verts, faces, K, torch.zeros(3))
    img.sum().backward()
    assert torch.isfinite(img).all() and torch.isfinite(verts.grad).all() and torch.isfinite(r.bary).all()
    ref, _ = brute_force(verts, faces, z, fo, K[None], (48, 48))
    assert _iou(r.object.numpy() == 0, ref == 0) >= 0.99


def test_cull_backfaces_gives_the_same_render_for_closed_meshes():
    """``cull_backfaces=True`` skips about half the faces of closed outward-wound meshes and changes nothing else."""
    v, f = car_like()
    R = torch.tensor([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]]) @ yaw_matrix(torch.tensor(0.7))
    verts = torch.cat([(v * 4.5) @ R.T + torch.tensor([0.3, 0.2, 9.0]), (v * 4.5) @ R.T + torch.tensor([-1.5, 0.4, 14.0])])
    faces = torch.cat([f, f + len(v)])
    fobj = torch.arange(2).repeat_interleave(len(f))
    fimg = torch.zeros_like(fobj)
    K = dr.intrinsics(150.0, 150.0, 63.5, 47.5)
    verts = verts.requires_grad_(True)
    out = []
    for cull in (False, True):
        rast = dr.rasterize(verts, faces, fimg, fobj, K, (96, 128), cull_backfaces=cull)
        img = dr.antialias(dr.interpolate(torch.rand(len(verts), 3, generator=torch.Generator().manual_seed(0)), rast, faces),
                           rast, verts, faces, K, torch.tensor([0.2, 0.3, 0.4]))
        (grad,) = torch.autograd.grad(img.square().sum(), verts)
        out.append((rast, img, grad))
    (r0, i0, g0), (r1, i1, g1) = out
    assert r0.mask.sum() > 1000 and torch.equal(r0.face, r1.face) and torch.equal(r0.facing, r1.facing)
    assert torch.allclose(i0, i1) and torch.allclose(g0, g1, atol=1e-5)


def test_edge_topology_matches_a_brute_force_reference():
    """Edges in (image, lo, hi) order, their first two faces in face order (-1: none), the third vertex of each
    (the edge's first vertex where the face has none) and whether it exists, with degenerate faces, boundary and
    non-manifold edges, faces split over two images."""
    g = torch.Generator().manual_seed(3)
    faces = torch.cat([torch.randint(0, 12, (80, 3), generator=g), torch.tensor([[0, 0, 1], [2, 2, 2], [3, 4, 3]])])
    fimg = torch.randint(0, 2, (len(faces),), generator=g)
    topo = dr.edge_topology(faces, fimg)
    entries: dict[tuple[int, int, int], list[int]] = {}
    for fi, f in enumerate(faces.tolist()):
        for k in range(3):
            a, b = f[k], f[(k + 1) % 3]
            entries.setdefault((int(fimg[fi]), min(a, b), max(a, b)), []).append(fi)
    keys = sorted(entries)

    def third(fi: int, lo: int, hi: int) -> tuple[int, int]:
        rest = [v for v in faces[fi].tolist() if v not in (lo, hi)] if fi >= 0 else []
        return (rest[0], 1) if len(rest) == 1 else (lo, 0)

    assert any(len(v) > 2 for v in entries.values()) and any(len(v) == 1 for v in entries.values())
    assert topo.verts.tolist() == [[lo, hi] for _, lo, hi in keys] and topo.num_faces == len(faces)
    for (_, lo, hi), row, fb in zip(keys, topo.corners.tolist(), topo.face_b.tolist(), strict=True):
        fa, adjacent = row[6], entries[(_, lo, hi)]
        # the sort does not promise an order among a key's entries: any two of them (both of a manifold edge)
        assert (fb == -1) == (len(adjacent) == 1) and fa in adjacent
        if fb >= 0:
            rest = list(adjacent)
            rest.remove(fa)
            assert fb in rest
        assert row[:6] == [lo, hi, *(t for t in (third(fa, lo, hi)[0], third(fb, lo, hi)[0])),
                           third(fa, lo, hi)[1], third(fb, lo, hi)[1]]
    assert topo.face_a.tolist() == topo.corners[:, 6].tolist()


def test_boundary_only_topology_gives_the_same_antialiasing_on_front_faces():
    """``edge_topology(boundary_only=True)`` holds the full topology's one-face edges, in order; on a face list with
    the back faces removed (all faces turned towards the camera) antialias gives bit-identical images and gradients
    with it, and on two-sided faces it would miss the front / back contours (it is not a general topology)."""
    v, f = car_like()
    R = torch.tensor([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]]) @ yaw_matrix(torch.tensor(0.7))
    verts = ((v * 4.5) @ R.T + torch.tensor([-0.3, 0.2, 9.0])).requires_grad_(True)
    tri = verts.detach()[f]
    front = f[(torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]) * tri[:, 0]).sum(-1) < 0]
    K = dr.intrinsics(120.0, 120.0, 47.5, 39.5)
    bg = torch.tensor([0.2, 0.3, 0.4])
    col_v = torch.rand(len(v), 3, generator=torch.Generator().manual_seed(2))

    def draw(faces, topo):
        fimg = torch.zeros(len(faces), dtype=torch.long)
        rast = dr.rasterize(verts, faces, fimg, fimg, K, (80, 96))
        img = dr.antialias(dr.interpolate(col_v, rast, faces), rast, verts, faces, K, bg, topology=topo)
        (grad,) = torch.autograd.grad((img * torch.linspace(0, 1, 96)[:, None]).sum(), verts)
        return img.detach(), grad

    full, edges = dr.edge_topology(front), dr.edge_topology(front, boundary_only=True)
    one_face = torch.nonzero(full.face_b < 0).flatten()
    assert 0 < len(one_face) < len(full.face_b) and torch.equal(edges.corners, full.corners[one_face])
    assert torch.equal(edges.sides, full.sides[:, one_face]) and (edges.face_b == -1).all()
    (img, grad), (img_b, grad_b) = draw(front, full), draw(front, edges)
    assert torch.equal(img, img_b) and torch.equal(grad, grad_b)
    two_sided = draw(f, dr.edge_topology(f))[0]
    assert not torch.equal(two_sided, draw(f, dr.edge_topology(f, boundary_only=True))[0])


def test_antialias_topology_argument_per_call_topology_and_background_none_agree():
    """An explicit ``topology`` built once, the one each call builds without it (also from a copy of the faces) and
    repeated calls give bit-identical images and gradients; ``background=None`` on a composited colour gives the
    same image as passing the background. A topology of other faces is refused, and diffrender keeps no
    module-level cache (the explicit topology, held by the caller, is the only one)."""
    import diffrender.camera
    import diffrender.raster
    import diffrender.shading
    import diffrender.silhouette

    v, f = car_like()
    R = torch.tensor([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]]) @ yaw_matrix(torch.tensor(-0.4))
    verts = ((v * 4.5) @ R.T + torch.tensor([0.2, 0.3, 10.0])).requires_grad_(True)
    fimg = torch.zeros(len(f), dtype=torch.long)
    K = dr.intrinsics(120.0, 120.0, 47.5, 39.5)
    bg = torch.tensor([0.2, 0.3, 0.4])
    col_v = torch.rand(len(v), 3, generator=torch.Generator().manual_seed(1))
    topo = dr.edge_topology(f)
    out = []
    for kind in ("explicit", "per_call", "per_call_copy", "explicit", "composited"):
        faces = f.clone() if kind == "per_call_copy" else f
        rast = dr.rasterize(verts, faces, fimg, fimg, K, (80, 96), cull_backfaces=True)
        col = dr.interpolate(col_v, rast, faces)
        if kind == "composited":
            img = dr.antialias(dr.composite(col, rast.mask, bg), rast, verts, faces, K, None)
        else:
            img = dr.antialias(col, rast, verts, faces, K, bg, topology=topo if kind == "explicit" else None)
        (grad,) = torch.autograd.grad((img * torch.linspace(0, 1, 96)[:, None]).sum(), verts)
        out.append((img.detach(), grad))
    assert (out[0][0] != dr.composite(col, rast.mask, bg)).any(-1).sum() > 50  # the antialiasing did something
    for img, grad in out[1:4]:
        assert torch.equal(img, out[0][0]) and torch.equal(grad, out[0][1])
    img, grad = out[4]
    assert torch.allclose(img, out[0][0], atol=1e-6) and torch.allclose(grad, out[0][1], atol=1e-5)
    with pytest.raises(ValueError, match="topology was built from 1935 faces"):
        dr.antialias(col, rast, verts, f, K, bg, topology=dr.edge_topology(f[:-1]))
    for module in (diffrender.camera, diffrender.raster, diffrender.shading, diffrender.silhouette):
        assert not [n for n, x in vars(module).items() if isinstance(x, list | dict | set) and not n.startswith("__")]
