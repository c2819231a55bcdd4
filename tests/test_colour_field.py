"""The fit's colours as a field (issue 26, round 3): the prior's part field evaluated at the drawn vertices only gives
the same colours, renders, gradients and fitted boxes bit for bit as evaluating it everywhere; the photo's colour-space
conversion held once per fit gives the same colour loss."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from blinr.datasets.types import Detection, Frame
from blinr.fit import FitConfig, fit_frame
from blinr.fit.appearance import robust_colour_loss, to_colour_space
from blinr.fit.render import View, ViewSet, render_views, yaw_matrix
from blinr.frames import rigid_transform
from blinr.prior.generator import Generator
from blinr.scene import Camera

BOXES = np.array([[11.0, -2.2, 0.75, 4.5, 1.9, 1.5, 0.4], [16.0, 3.0, 0.75, 4.3, 1.8, 1.45, -1.1]])


@pytest.fixture(scope="module")
def prior():
    from blinr.prior import load_prior

    try:
        return load_prior().at_resolution(FitConfig().mesh_cells)
    except (FileNotFoundError, RuntimeError) as e:
        pytest.skip(f"no shipped prior weights: {e}")


def _camera(width=480, height=270) -> Camera:
    f = 0.8 * width
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
    R = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])  # looking along world +x, 1.5 m up
    return Camera("CAM", K, rigid_transform(R, -R @ np.array([0, 0, 1.5])), width, height)


def _latents(G, n, seed=3):
    return G.sample_w(n, psi=1.0, generator=torch.Generator().manual_seed(seed))


def test_colour_rows_are_colors_at_bit_for_bit(prior):
    """``colour_rows`` gives ``colors_at(...)[rows]``, and the gradients of w_S, w_T and the points from an upstream
    gradient on those rows (and on the points through another use, as the render's) equal the full evaluation's
    with zeros elsewhere, bit for bit."""
    ws0, wt0 = _latents(prior, 3)
    geo = prior.geometry(ws0)
    gen = torch.Generator().manual_seed(0)
    rows = torch.nonzero(torch.rand(len(geo.verts), generator=gen) < 0.4).flatten()
    up, other = torch.randn(len(rows), 3, generator=gen), torch.randn(len(geo.verts), 3, generator=gen)

    def grads(subset: bool):
        ws, wt = ws0.clone().requires_grad_(), wt0.clone().requires_grad_()
        pts = geo.verts.clone().requires_grad_()
        if subset:
            pts_out, field = prior.colour_rows(pts, geo.vert_object, ws, wt)
            used = (torch.sin(pts_out) * other).sum()  # the render's use of the points
            c = field(rows)
            ((c * up).sum() + used).backward()
        else:
            c = prior.colors_at(pts, geo.vert_object, ws, wt)
            used = (torch.sin(pts) * other).sum()
            ((c * torch.zeros_like(c).index_copy(0, rows, up)).sum() + used).backward()
            c = c[rows]
        return c.detach(), ws.grad, wt.grad, pts.grad

    sub, full = grads(True), grads(False)
    assert 0 < len(rows) < 0.5 * len(geo.verts)
    for a, b in zip(sub, full, strict=True):
        assert torch.equal(a, b)
    assert full[1].abs().max() > 0 and full[2].abs().max() > 0  # the gradients compared are not all zero


def _views(cam: Camera) -> ViewSet:
    import diffrender as dr

    windows = np.array([[60.0, 100.0, 160.0, 200.0], [280.0, 80.0, 440.0, 180.0]])
    K = dr.crop_intrinsics(torch.tensor(cam.K, dtype=torch.float32)[None].expand(2, 3, 3),
                           torch.tensor(windows, dtype=torch.float32), (48, 48))
    return ViewSet(
        views=[View(obj=0, cam=0, box=windows[0], draw=[0, 1]), View(obj=1, cam=0, box=windows[1], draw=[1, 0])],
        size=(48, 48), K=K, T_wc=torch.tensor(cam.T_world_to_cam, dtype=torch.float32)[None],
        photo=torch.zeros(2, 3, 48, 48), valid=torch.ones(2, 1, 48, 48), cam_of_view=torch.zeros(2, dtype=torch.long),
        pairs=[(0, 0), (1, 0)], view_pairs=[[0, 1], [1, 0]],
    )


@pytest.mark.parametrize("cull_backfaces", [False, True])
def test_render_views_with_a_colour_field_is_the_same_render(prior, cull_backfaces):
    """A mesh whose ``colors`` is a callable (vertex indices -> colours) renders the same image, alpha and gradients
    (of the vertex colours and the pose) as the same colours given as a tensor, and the field is asked for the
    vertices of the faces that cover a pixel only."""
    ws, wt = _latents(prior, 2)
    mesh = prior.generate(ws, wt)
    vs = _views(_camera())
    R = yaw_matrix(torch.tensor(BOXES[:, 6], dtype=torch.float32))
    s = torch.tensor(BOXES[:, 3:6].max(1) / 0.9, dtype=torch.float32)
    asked = []

    def draw(as_field: bool):
        colours = mesh.colors.detach().clone().requires_grad_()
        t = torch.tensor(BOXES[:, :3], dtype=torch.float32, requires_grad=True)
        m = prior.geometry(ws)
        m.colors = colours
        if as_field:
            m.colors = lambda idx: asked.append(len(idx)) or colours.index_select(0, idx)
        r = render_views(m, R, t, s, vs, background=torch.full((2, 3, 48, 48), 0.5), cull_backfaces=cull_backfaces)
        loss = (r.rgb * torch.linspace(0, 1, 48)).sum() + r.alpha.sum()
        return (r.rgb, r.alpha, *torch.autograd.grad(loss, [colours, t]))

    field, tensor = draw(True), draw(False)
    assert 0.05 < float(tensor[1].detach().mean()) < 0.95  # the windows hold parts of the cars
    for a, b in zip(field, tensor, strict=True):
        assert torch.equal(a, b)
    assert asked and asked[0] < 0.6 * len(mesh.verts)
    assert int((tensor[2].abs().sum(1) > 0).sum()) <= asked[0]  # no vertex left out has a colour gradient


def test_fit_is_the_same_with_and_without_the_colour_field(prior, monkeypatch):
    """fit_frame with every group moving gives the same boxes, latents and loss history bit for bit whether the
    prior's colours come as a field (``pointwise_colours``) or as a tensor of all vertices."""
    from blinr.fit.render import render_camera

    cam = _camera()
    ws, wt = _latents(prior, 2, seed=7)
    m = prior.generate(ws, wt)
    R = yaw_matrix(torch.tensor(BOXES[:, 6], dtype=torch.float32))
    rgb, inst = render_camera(m, R, torch.tensor(BOXES[:, :3], dtype=torch.float32),
                              torch.tensor(BOXES[:, 3:6].max(1) / 0.9, dtype=torch.float32), cam, [0, 1])
    photo = np.where(inst[..., None] >= 0, rgb, 0.45).astype(np.float32)
    frame = Frame(index=0, timestamp=0.0, token="two-cars", cameras=[cam])
    start = BOXES + np.array([0.3, -0.2, 0.0, 0.2, 0.0, 0.0, 0.08])
    dets = [Detection(box=b, score=0.9, label="car") for b in start]
    cfg = FitConfig(preset="none", steps=3, patch_size=48, mesh_cells=None, prefit_iters=0, flip_test=False)
    runs, threads = [], torch.get_num_threads()
    torch.set_num_threads(1)  # 0.2 s a fit; two threads on a loaded 2-core machine: ~10 s
    try:
        for pointwise in (True, False):
            monkeypatch.setattr(Generator, "pointwise_colours", pointwise)
            runs.append(fit_frame(frame, dets, {"CAM": photo}, cfg, prior=prior))
    finally:
        torch.set_num_threads(threads)
    a, b = runs
    assert all(r.fitted for r in a)
    for ra, rb in zip(a, b, strict=True):
        assert np.array_equal(ra.box, rb.box) and ra.losses == rb.losses
        assert np.array_equal(ra.w_shape, rb.w_shape) and np.array_equal(ra.w_texture, rb.w_texture)
    assert not np.array_equal(a[0].box, start[0])  # the fit moved


def test_colour_loss_with_the_photo_held_in_the_colour_space():
    gen = torch.Generator().manual_seed(1)
    render, photo = torch.rand(2, 3, 16, 16, generator=gen), torch.rand(2, 3, 16, 16, generator=gen)
    mask, valid = torch.rand(2, 1, 16, 16, generator=gen), (torch.rand(2, 1, 16, 16, generator=gen) > 0.2).float()
    for space in ("lab", "rgb"):
        held = robust_colour_loss(render, photo, mask, valid, space=space, photo_in_space=to_colour_space(photo, space, 1))
        assert torch.equal(held, robust_colour_loss(render, photo, mask, valid, space=space))
