"""Appearance terms of the fit: colour space, robust colour loss, and the texture pre-fit with the
shipped prior (it must reach real car colours)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from blinr.datasets.types import Detection, Frame
from blinr.fit import FitConfig, fit_frame, initial_latents
from blinr.fit.appearance import charbonnier_delta_e, interior_pixels, prefit_texture, robust_colour_loss, srgb_to_lab
from blinr.fit.fitter import prefit_options
from blinr.fit.render import build_views, render_views, yaw_matrix
from blinr.frames import rigid_transform
from blinr.scene import Camera

# flat paint colours a car prior must reach (sRGB): black, white, silver, mid grey, red, dark blue, green
FLAT = {
    "black": (0.03, 0.03, 0.03), "white": (0.92, 0.92, 0.92), "silver": (0.70, 0.71, 0.73), "mid grey": (0.45, 0.45, 0.45),
    "red": (0.70, 0.06, 0.05), "dark blue": (0.05, 0.09, 0.35), "green": (0.10, 0.45, 0.15),
}


def _camera(width=320, height=180) -> Camera:
    f = 0.8 * width
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
    R = np.stack([[0, -1.0, 0], [0, 0, -1.0], [1.0, 0, 0]])  # looking along world +x from 1.5 m height
    return Camera("CAM", K, rigid_transform(R, -R @ np.array([0, 0, 1.5])), width, height)


@pytest.fixture(scope="module")
def shipped():
    from blinr.prior import load_prior

    return load_prior()


def test_lab_of_known_colours():
    lab = srgb_to_lab(torch.tensor([[1.0, 1.0, 1.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.5, 0.5, 0.5]]))
    np.testing.assert_allclose(lab[0].numpy(), [100.0, 0.0, 0.0], atol=0.05)
    np.testing.assert_allclose(lab[1].numpy(), [0.0, 0.0, 0.0], atol=0.05)
    np.testing.assert_allclose(lab[2].numpy(), [53.24, 80.09, 67.20], atol=0.1)  # sRGB red, D65
    np.testing.assert_allclose(lab[3].numpy(), [53.39, 0.0, 0.0], atol=0.05)
    # channel axis anywhere
    img = torch.rand(2, 3, 4, 5)
    np.testing.assert_allclose(srgb_to_lab(img, 1).permute(0, 2, 3, 1).numpy(), srgb_to_lab(img.permute(0, 2, 3, 1)).numpy(),
                               atol=1e-4)


def test_robust_colour_loss_is_zero_for_equal_colours_and_robust_to_outliers():
    photo = torch.full((1, 3, 8, 8), 0.4)
    mask = torch.ones(1, 1, 8, 8)
    assert robust_colour_loss(photo, photo, mask).item() == pytest.approx(0.0, abs=1e-7)
    # 10 % of the pixels off by a lot (glare): the penalty grows about linearly with the outlier, not squared
    glare = photo.clone()
    glare[..., :1, :6] = 1.0
    far = robust_colour_loss(photo, glare, mask).item()
    glare[..., :1, :6] = 0.7
    near = robust_colour_loss(photo, glare, mask).item()
    d_far = (srgb_to_lab(torch.tensor([1.0] * 3)) - srgb_to_lab(torch.tensor([0.4] * 3))).norm().item()
    d_near = (srgb_to_lab(torch.tensor([0.7] * 3)) - srgb_to_lab(torch.tensor([0.4] * 3))).norm().item()
    assert far / near == pytest.approx(d_far / d_near, rel=0.05)
    # masked-out pixels do not count
    assert robust_colour_loss(photo, glare, torch.zeros_like(mask)).item() == 0.0
    assert charbonnier_delta_e(torch.zeros(3), torch.tensor([100.0, 0, 0])).item() == pytest.approx(1.0, abs=0.03)


def _one_car(G, colour, size=64):
    """Views of one car seen obliquely, and a photo of flat ``colour`` everywhere."""
    cam = _camera()
    box = np.array([10.0, 0.5, 0.75, 4.5, 1.9, 1.5, 0.6])
    img = torch.tensor(colour, dtype=torch.float32).expand(cam.height, cam.width, 3).contiguous()
    vs, _ = build_views([cam], [box], {"CAM": img}, size)
    return vs, box


@pytest.mark.parametrize("name,shading", [(name, 0.0) for name in FLAT] + [("red", 0.5), ("dark blue", 0.5)])
def test_shipped_prior_reaches_flat_car_colours(shipped, name, shading):
    """The texture pre-fit with the defaults (iterations, rate, regulariser) makes the shipped prior's
    render match a flat paint colour within 0.05 mean absolute error inside the car's interior; with
    Lambert shading too (the pre-fit keeps the render's shading factor), for colours whose albedo under
    that shading stays below 1 (a flat light silver would need albedo > 1 on the dim sides)."""
    G = shipped.at_resolution(FitConfig().mesh_cells)
    cfg = FitConfig(shading=shading)
    vs, box = _one_car(G, FLAT[name])
    ws, wt = initial_latents(G, 1)
    geo = G.geometry(ws)
    mesh = geo
    mesh.colors = G.colors_at(geo.verts, geo.vert_object, ws, wt)
    R = yaw_matrix(torch.tensor([box[6]], dtype=torch.float32))
    t = torch.tensor(box[None, :3], dtype=torch.float32)
    s = torch.tensor([box[3:6].max() / 0.9], dtype=torch.float32)
    out = render_views(mesh, R, t, s, vs, shading=shading, keep_raster=True, cull_backfaces=True)
    new = prefit_texture(G, geo, ws, wt, G.w_avg_texture, out, vs.photo, vs.valid, torch.zeros(1, dtype=torch.long),
                         **prefit_options(cfg))
    mesh.colors = G.colors_at(geo.verts, geo.vert_object, ws, new)
    after = render_views(mesh, R, t, s, vs, shading=shading, keep_raster=True, cull_backfaces=True)
    inside = interior_pixels(after.raster)
    px = after.rgb.permute(0, 2, 3, 1).reshape(-1, 3)[after.raster.pix[inside]]
    err = (px.mean(0) - torch.tensor(FLAT[name])).abs().mean().item()
    before = (out.rgb.permute(0, 2, 3, 1).reshape(-1, 3)[out.raster.pix].mean(0) - torch.tensor(FLAT[name])).abs().mean().item()
    assert err <= 0.05, (name, err, before)


def test_fit_frame_takes_the_photos_colour(shipped):
    """Two cars of the shipped prior painted dark and light, fitted from the default initial latent:
    each fit's render follows its own car's colour (the render's mean colour is within 0.06 of the
    photo's, and the dark car renders darker than the light one)."""
    G = shipped.at_resolution(FitConfig().mesh_cells)
    cam = _camera(480, 270)
    boxes = np.array([[11.0, -2.0, 0.75, 4.5, 1.9, 1.5, 0.4], [15.0, 3.0, 0.75, 4.4, 1.8, 1.5, -1.0]])
    ws, _ = initial_latents(G, 2)
    gen = torch.Generator().manual_seed(5)
    _, wt = G.sample_w(2, psi=1.0, generator=gen)
    from blinr.fit.render import render_camera

    R = yaw_matrix(torch.tensor(boxes[:, 6], dtype=torch.float32))
    t = torch.tensor(boxes[:, :3], dtype=torch.float32)
    s = torch.tensor(boxes[:, 3:6].max(1) / 0.9, dtype=torch.float32)
    target = G.generate(ws, wt)
    target.colors = torch.where(target.vert_object[:, None] == 0, target.colors * 0.25, 0.35 + 0.65 * target.colors)
    rgb, inst = render_camera(target, R, t, s, cam, [0, 1])
    photo = np.where(inst[..., None] >= 0, rgb, 0.5).astype(np.float32)
    frame = Frame(index=0, timestamp=0.0, token="two-cars", cameras=[cam])
    dets = [Detection(box=b, score=0.9, label="car") for b in boxes]
    res = fit_frame(frame, dets, {"CAM": photo}, FitConfig(), prior=shipped)
    means = []
    for r in res:
        assert r.fitted
        m = r.patch_mask
        means.append((r.patch_render[m].mean(0), r.patch_photo[m].mean(0)))
        assert np.abs(means[-1][0] - means[-1][1]).mean() <= 0.06, means[-1]
    assert means[0][0].mean() < means[1][0].mean() - 0.2
    assert res[0].losses[-1] < res[0].start_loss
    # the colour term is the pre-fit's: no step of the default schedule moves w_T, so no step reports it
    assert "colour" not in res[0].loss_terms and "rgb" not in res[0].loss_terms and "perceptual" in res[0].loss_terms
