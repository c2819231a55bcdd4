"""diffrender gradients vs central finite differences (averaged over sub-pixel shifts), and the CUDA path."""

from __future__ import annotations

import math
import sys

import pytest
import torch

import diffrender as dr
from diffrender.primitives import box, car_like, yaw_matrix

H, W = 128, 160  # a car patch at the benchmark's scale (the car spans ~60 x 30 px)
K = dr.intrinsics(140.0, 140.0, (W - 1) / 2, (H - 1) / 2)
LIGHT = (0.4, -1.0, -0.7)
BG = torch.tensor([0.15, 0.35, 0.6])


def _weights(seed=0):
    """A smooth random weight image so that the loss has a well-conditioned gradient in every direction."""
    g = torch.Generator().manual_seed(seed)
    low = torch.rand(1, 3, 5, 6, generator=g)
    return torch.nn.functional.interpolate(low, size=(H, W), mode="bicubic", align_corners=True).permute(0, 2, 3, 1) + 0.5


CAR_V, CAR_F = car_like(15, 28)
CAM = torch.tensor([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])  # object x fwd -> camera z


def _car_verts(params, base_t, base_yaw):
    """params = (tx, ty, tz, dyaw, log_scale, vx, vy): pose of the car plus a 2D offset of vertex VTX (camera x/y)."""
    R = torch.tensor([[1.0, 0, 0], [0, math.cos(0.35), -math.sin(0.35)], [0, math.sin(0.35), math.cos(0.35)]]) @ CAM
    R = R @ yaw_matrix(base_yaw + params[3])
    v = (CAR_V * 1.6 * torch.exp(params[4])) @ R.T + base_t + params[:3]
    off = torch.zeros_like(v)
    off[VTX, :2] = params[5:7]
    return v + off


VTX = 0
SS = 3  # supersampling of the reference renders (the slow test uses 4)


def _render_scene(params, occluder_scene: bool, reference: bool = False):
    """Background scene: one car over the background. Occlusion scene: the car in front of a big box that fills
    the image, so every silhouette edge of the car is an occlusion edge between two objects.

    ``reference``: the ideal (pixel-area averaged) image instead, approximated by a hard render at SS x SS
    supersampling, box-downsampled: what the finite differences are taken of."""
    car = _car_verts(params, torch.tensor([0.0, 0.0, 3.0]), torch.tensor(0.6))
    col_car = torch.tensor([0.9, 0.4, 0.2]).expand(len(car), 3)
    if occluder_scene:
        bv, bf = box((8.0, 8.0, 0.5))
        back = bv + torch.tensor([0.0, 0.0, 5.0])
        verts = torch.cat([car, back])
        faces = torch.cat([CAR_F, bf + len(car)])
        fobj = torch.cat([torch.zeros(len(CAR_F), dtype=torch.long), torch.ones(len(bf), dtype=torch.long)])
        colors = torch.cat([col_car, torch.tensor([0.2, 0.7, 0.3]).expand(len(bv), 3)])
    else:
        verts, faces, fobj, colors = car, CAR_F, torch.zeros(len(CAR_F), dtype=torch.long), col_car
    fimg = torch.zeros(len(faces), dtype=torch.long)
    cam, size = (dr.crop_intrinsics(K, dr.full_frame_box(W, H), (H * SS, W * SS)), (H * SS, W * SS)) if reference else (K, (H, W))
    rast = dr.rasterize(verts, faces, fimg, fobj, cam, size)
    nrm = dr.interpolate(dr.vertex_normals(verts, faces), rast, faces)
    col = dr.shade_lambert(dr.interpolate(colors, rast, faces), nrm, LIGHT, 0.4)
    if reference:
        img = dr.composite(col, rast.mask, BG)
        return torch.nn.functional.avg_pool2d(img.permute(0, 3, 1, 2), SS).permute(0, 2, 3, 1), rast
    img = dr.antialias(col, rast, verts, faces, cam, BG)
    return img, rast


def _check_gradients(occluder_scene: bool, shifts: int = 4, seed: int = 0, params=range(5)):
    """Analytic gradients of an image loss vs central differences of the ideal (supersampled) image, both averaged
    over random sub-pixel shifts of the car. Returns the averages and the relative errors of the translation
    (3-vector), yaw and scale gradients."""
    wimg = _weights(seed)
    steps = torch.tensor([0.01, 0.01, 0.03, 0.01, 0.006, 0.01, 0.01])  # ~0.5-1 px
    g = torch.Generator().manual_seed(seed + 1)
    ga, gf = torch.zeros(7), torch.zeros(7)
    px = 3.0 / 140.0
    for _ in range(shifts):
        p0 = torch.zeros(7)
        p0[:2] = (torch.rand(2, generator=g) - 0.5) * px  # sub-pixel shift of the whole car
        p = p0.clone().requires_grad_(True)
        img, rast = _render_scene(p, occluder_scene)
        (img * wimg).sum().backward()
        ga += p.grad
        with torch.no_grad():
            for i in params:
                e = torch.zeros(7)
                e[i] = steps[i]
                lp = (_render_scene(p0 + e, occluder_scene, True)[0] * wimg).sum()
                lm = (_render_scene(p0 - e, occluder_scene, True)[0] * wimg).sum()
                gf[i] += (lp - lm) / (2 * steps[i])
    if occluder_scene:
        assert (rast.object == 1).any() and not (~rast.mask).any()  # the box fills the frame: no background edges
    ga, gf = ga / shifts, gf / shifts
    rel = {name: float((ga[sl] - gf[sl]).norm() / gf[sl].norm())
           for name, sl in (("translation", slice(0, 3)), ("yaw", slice(3, 4)), ("scale", slice(4, 5)))}
    return ga, gf, rel


@pytest.mark.parametrize("occluder_scene", [False, True], ids=["background_edges", "occlusion_edges"])
def test_gradients_match_finite_differences(occluder_scene):
    ga, gf, rel = _check_gradients(occluder_scene, shifts=3)
    report = {"analytic": [round(float(a), 2) for a in ga], "finite_diff": [round(float(b), 2) for b in gf], "rel": rel}
    assert max(rel.values()) <= 0.15, report


@pytest.mark.slow
@pytest.mark.parametrize("occluder_scene", [False, True], ids=["background_edges", "occlusion_edges"])
def test_gradients_match_finite_differences_thorough(occluder_scene, monkeypatch):
    monkeypatch.setattr(sys.modules[__name__], "SS", 4)
    ga, gf, rel = _check_gradients(occluder_scene, shifts=8, seed=3)
    report = {"analytic": [round(float(a), 2) for a in ga], "finite_diff": [round(float(b), 2) for b in gf], "rel": rel}
    assert max(rel.values()) <= 0.15, report


# silhouette vertices of the test car (ranks 0, 2, 5, 10, 15, 30, 40 by |analytic gradient| of the background scene;
# rank 20 sits on a long edge that leaves the reference window below)
SILHOUETTE_VERTICES = (266, 288, 104, 267, 129, 131, 142)


def _flat_scene(params, occluder_scene: bool, cam, size, reference: bool, shaded: bool = False):
    """The car (constant colour: the coverage geometry alone, see below) over the background or in front of the box.

    ``shaded``: Lambert-shaded with interpolated vertex normals instead (as :func:`_render_scene`)."""
    car = _car_verts(params, torch.tensor([0.0, 0.0, 3.0]), torch.tensor(0.6))
    verts, faces, fobj = car, CAR_F, torch.zeros(len(CAR_F), dtype=torch.long)
    colors = torch.tensor([0.9, 0.4, 0.2]).expand(len(car), 3)
    if occluder_scene:
        bv, bf = box((8.0, 8.0, 0.5))
        verts = torch.cat([car, bv + torch.tensor([0.0, 0.0, 5.0])])
        faces = torch.cat([CAR_F, bf + len(car)])
        fobj = torch.cat([fobj, torch.ones(len(bf), dtype=torch.long)])
        colors = torch.cat([colors, torch.tensor([0.2, 0.7, 0.3]).expand(len(bv), 3)])
    rast = dr.rasterize(verts, faces, torch.zeros(len(faces), dtype=torch.long), fobj, cam, size)
    col = dr.interpolate(colors, rast, faces)
    if shaded:
        col = dr.shade_lambert(col, dr.interpolate(dr.vertex_normals(verts, faces), rast, faces), LIGHT, 0.4)
    if reference:
        return dr.composite(col, rast.mask, BG)
    return dr.antialias(col, rast, verts, faces, cam, BG)


def _single_vertex_errors(occluder_scene: bool, shifts: int = 12, ss: int = 16, step: float = 0.003, r: int = 10,
                          vertices=SILHOUETTE_VERTICES, shaded: bool = False):
    """Gradient of a weighted image loss w.r.t. the camera-plane (x, y) offset of single silhouette vertices:
    analytic (antialiased render) vs central differences of the ideal image, both averaged over sub-pixel shifts
    of the car. The ideal image is a hard render at ss x ss supersampling of a (2r + 1)^2-pixel window around the
    vertex (the loss weights are restricted to that window for both). The step is small (0.003 m ~ 0.14 px):
    at folds of the car the silhouette strips are sub-pixel, and a half-pixel step measures a secant over a change
    of which faces form the outline (the earlier test's 0.01 m step read up to 2.5x "overestimates" that were not).
    Returns the per-vertex and the stacked (all vertices) relative errors and the stacked vectors."""
    global VTX
    wimg = _weights(0)
    g = torch.Generator().manual_seed(11)
    px = 3.0 / 140.0
    ga, gf, per = [], [], {}
    try:
        for vid in vertices:
            VTX = vid
            with torch.no_grad():
                uvw = _car_verts(torch.zeros(7), torch.tensor([0.0, 0.0, 3.0]), torch.tensor(0.6))[vid] @ K.T
            cx, cy = int(round(float(uvw[0] / uvw[2]))), int(round(float(uvw[1] / uvw[2])))
            assert r <= cx < W - r and r <= cy < H - r
            win = (slice(None), slice(cy - r, cy + r + 1), slice(cx - r, cx + r + 1))
            wmask = torch.zeros_like(wimg)
            wmask[win] = wimg[win]
            box_ = torch.tensor([cx - r - 0.5, cy - r - 0.5, cx + r + 0.5, cy + r + 0.5])
            size = ((2 * r + 1) * ss,) * 2
            cam_ss = dr.crop_intrinsics(K, box_, size)

            def ideal(p, cam_ss=cam_ss, size=size):
                img = _flat_scene(p, occluder_scene, cam_ss, size, True, shaded)
                return torch.nn.functional.avg_pool2d(img.permute(0, 3, 1, 2), ss).permute(0, 2, 3, 1)

            a, fd = torch.zeros(2), torch.zeros(2)
            for _ in range(shifts):
                p0 = torch.zeros(7)
                p0[:2] = (torch.rand(2, generator=g) - 0.5) * px
                p = p0.clone().requires_grad_(True)
                (_flat_scene(p, occluder_scene, K, (H, W), False, shaded) * wmask).sum().backward()
                a += p.grad[5:]
                with torch.no_grad():
                    for k in range(2):
                        e = torch.zeros(7)
                        e[5 + k] = step
                        fd[k] += ((ideal(p0 + e) - ideal(p0 - e)) * wmask[win]).sum() / (2 * step)
            a, fd = a / shifts, fd / shifts
            assert fd.norm() > 1.0, (vid, fd)  # a vertex that really moves the silhouette in the window
            per[vid] = float((a - fd).norm() / fd.norm())
            ga.append(a)
            gf.append(fd)
    finally:
        VTX = 0
    ga, gf = torch.cat(ga), torch.cat(gf)
    return per, float((ga - gf).norm() / gf.norm()), ga, gf


@pytest.mark.parametrize("occluder_scene", [False, True], ids=["background_edges", "occlusion_edges"])
def test_single_vertex_gradients_match_finite_differences(occluder_scene):
    """Single silhouette vertices: every vertex's 2D gradient within 15 % of the finite differences (measured: worst
    vertex 9 %, all 7 stacked 4.5 % / 4.7 % at background / occlusion edges), direction within ~18 deg.

    Constant-colour car, so that this measures the coverage geometry. With Lambert shading, at folds whose shading
    changes within a pixel of the outline (vertices 266, 267, 288 here) the colour read one pixel inside is not the
    colour at the edge, and single-vertex gradients there are off by up to several x (translation, yaw and scale
    above are not); see docs/benchmarks.md."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # ~20 s with one thread; the many small renders get much slower with two
    try:
        per, stacked, ga, gf = _single_vertex_errors(occluder_scene)
    finally:
        torch.set_num_threads(threads)
    report = {"per_vertex": {k: round(v, 3) for k, v in per.items()}, "stacked": round(stacked, 3)}
    assert max(per.values()) <= 0.15, report
    assert stacked <= 0.15, report
    cos = torch.nn.functional.cosine_similarity(ga.view(-1, 2), gf.view(-1, 2), dim=-1)
    assert bool((cos > 0.95).all()), (report, cos.tolist())


@pytest.mark.parametrize("occluder_scene", [False, True], ids=["background_edges", "occlusion_edges"])
def test_shaded_single_vertex_gradients_away_from_creases(occluder_scene):
    """Lambert-shaded car, same protocol: silhouette vertices whose shading is smooth on the pixel scale (104, 129;
    measured 2.9 % / 1.6 % background, 3.3 % / 1.6 % occlusion) are within 15 %.

    Not covered (measured, see docs/benchmarks.md): at folds where the visible faces around the vertex are sub-pixel
    grazing strips (0-3 pixel centres on all of the vertex's faces) the errors are 0.15-1.2 (131, 142, 266, 267, 288;
    background) and up to 6.7 (266; occlusion, where the finite difference is small). The gradient there is the
    coverage term with the colour one pixel inside plus the shading's interior derivative sampled at pixel centres;
    both miss the strips' content (what moves and re-shades with the vertex), which a colour image cannot supply."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        per, stacked, ga, gf = _single_vertex_errors(occluder_scene, vertices=(104, 129), shaded=True)
    finally:
        torch.set_num_threads(threads)
    report = {"per_vertex": {k: round(v, 3) for k, v in per.items()}, "stacked": round(stacked, 3)}
    assert max(per.values()) <= 0.15, report


def test_without_antialias_autograd_misses_the_silhouette_term():
    """Sanity check of the test itself: with a hard composite the translation gradient is mostly missing."""
    wimg = _weights(0)
    p = torch.zeros(7, requires_grad=True)
    car = _car_verts(p, torch.tensor([0.0, 0.0, 3.0]), torch.tensor(0.6))
    z = torch.zeros(len(CAR_F), dtype=torch.long)
    rast = dr.rasterize(car, CAR_F, z, z, K, (H, W))
    col = dr.interpolate(torch.tensor([0.9, 0.4, 0.2]).expand(len(car), 3), rast, CAR_F)
    loss_hard = (dr.composite(col, rast.mask, BG) * wimg).sum()
    loss_aa = (dr.antialias(col, rast, car, CAR_F, K, BG) * wimg).sum()
    hard = torch.autograd.grad(loss_hard, p, retain_graph=True)[0][:2]
    p.grad = torch.autograd.grad(loss_aa, p)[0]
    assert hard.abs().max() < 1e-6 < p.grad[:2].abs().max()


@pytest.mark.cuda
def test_cuda_matches_cpu():
    if not torch.cuda.is_available():
        pytest.skip("no CUDA device")
    p = torch.zeros(7, requires_grad=True)
    img, _ = _render_scene(p, True)
    (img * _weights(0)).sum().backward()
    cpu_img, cpu_grad = img.detach(), p.grad.clone()
    dev = torch.device("cuda")
    v = _car_verts(torch.zeros(7), torch.tensor([0.0, 0.0, 3.0]), torch.tensor(0.6)).to(dev).requires_grad_(True)
    z = torch.zeros(len(CAR_F), dtype=torch.long, device=dev)
    f = CAR_F.to(dev)
    Kd = K.to(dev)
    rast = dr.rasterize(v, f, z, z, Kd, (H, W))
    col = dr.interpolate(torch.tensor([0.9, 0.4, 0.2], device=dev).expand(len(v), 3), rast, f)
    out = dr.antialias(col, rast, v, f, Kd, BG.to(dev))
    tex = dr.texture(torch.rand(1, 8, 8, 3, device=dev), torch.rand(1, H, W, 2, device=dev))
    (out * _weights(0).to(dev)).sum().backward()
    assert out.device.type == "cuda" and tex.device.type == "cuda" and torch.isfinite(v.grad).all()
    ref = dr.rasterize(v.detach().cpu(), CAR_F, z.cpu(), z.cpu(), K, (H, W))
    assert (rast.face.cpu() != ref.face).float().mean() < 1e-3
    assert cpu_img.shape == (1, H, W, 3) and torch.isfinite(cpu_grad).all()
