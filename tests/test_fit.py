"""The inverse-rendering fitter: schedules, losses, perceptual metrics, scene rendering, fit_frame
on a synthetic frame with known masks, multi-camera objects and bad input."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import torch

from blinr.datasets.types import Detection, Frame
from blinr.fit import FitConfig, FitInputError, fit_frame, make_schedule
from blinr.fit.losses import embedding_regulariser, masked_rgb_l2
from blinr.fit.perceptual import LPIPSVGG, PERCEPTUAL, VGG16Features, find_vgg16_weights, make_perceptual
from blinr.fit.render import background_plate, render_camera, so3_exp, yaw_matrix
from blinr.frames import rigid_transform
from blinr.prior.standin import TemplatePrior
from blinr.scene import Camera

W, H = 480, 270


def _camera(name="CAM", yaw_deg=0.0, width=W, height=H, image_path=None) -> Camera:
    """A camera 1.5 m above the world origin looking along world +x rotated by ``yaw_deg`` about z."""
    f = 0.8 * width
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    fwd, left = np.array([c, s, 0.0]), np.array([-s, c, 0.0])
    R = np.stack([-left, [0, 0, -1.0], fwd])  # rows: camera x (right), y (down), z (forward) in world
    return Camera(name, K, rigid_transform(R, -R @ np.array([0, 0, 1.5])), width, height, image_path=image_path)


GT = np.array([
    [11.0, -2.2, 0.75, 4.5, 1.9, 1.5, 0.4],
    [16.0, 3.0, 0.75, 4.3, 1.8, 1.45, -1.1],
    [22.0, -8.0, 0.75, 4.6, 1.9, 1.5, 2.2],
])
PAINT = torch.tensor([[2.0, -2.0, -2.0], [-2.0, -1.0, 2.0], [1.5, 1.5, 1.5]])


@pytest.fixture(scope="module")
def prior():
    return TemplatePrior()


def _latents(G, n):
    ws = torch.zeros(n, G.config["ws_dim"])
    wt = torch.zeros(n, G.config["wt_dim"])
    wt[:, :3] = PAINT[:n]
    return ws, wt


def _render(G, cam, boxes, ws, wt, scales=None):
    boxes = np.asarray(boxes, float)
    m = G.generate(ws, wt)
    R = yaw_matrix(torch.tensor(boxes[:, 6], dtype=torch.float32))
    t = torch.tensor(boxes[:, :3], dtype=torch.float32)
    s = torch.tensor(boxes[:, 3:6].max(1) / 0.9 if scales is None else scales, dtype=torch.float32)
    return render_camera(m, R, t, s, cam, list(range(len(boxes))))


@pytest.fixture(scope="module")
def synthetic(prior):
    """A frame with three cars rendered over a textured background: photo + instance masks."""
    cam = _camera()
    ws, wt = _latents(prior, len(GT))
    rgb, inst = _render(prior, cam, GT, ws, wt)
    rng = np.random.default_rng(0)
    bg = np.kron(0.35 + 0.3 * rng.random((H // 6 + 1, W // 6 + 1, 3)), np.ones((6, 6, 1)))[:H, :W]
    photo = np.where(inst[..., None] >= 0, rgb, bg).astype(np.float32)
    frame = Frame(index=0, timestamp=0.0, token="synthetic", cameras=[cam])
    return frame, photo, inst


def _perturbed(seed=1):
    rng = np.random.default_rng(seed)
    p = GT.copy()
    ray = p[:, :2] / np.linalg.norm(p[:, :2], axis=1, keepdims=True)
    p[:, :2] += ray * rng.normal(0, 0.6, (len(p), 1)) + rng.normal(0, 0.12, (len(p), 2))
    p[:, 6] += np.radians(rng.normal(0, 5.0, len(p)))
    return p


# ------------------------------------------------------------------------------------------ schedules


def test_schedule_presets_freeze_the_right_groups():
    paper = make_schedule("paper")
    assert [s.groups for s in paper.steps[:2]] == [frozenset({"texture"})] * 2
    assert all(s.layers == (0, 1) for s in paper.steps[:2])
    assert len(paper.steps) == 5
    assert all("shape" in s.groups and "scale" in s.groups and "texture" not in s.groups for s in paper.steps[2:])
    pose = [i for i, s in enumerate(paper.steps) if {"rotation", "translation"} <= s.groups]
    assert pose == [3, 4]

    ref = make_schedule("reference")
    assert len(ref.steps) == 6
    assert all(s.groups == frozenset({"texture"}) and s.rgb for s in ref.steps[:3])
    assert all("shape" in s.groups and "rotation" in s.groups for s in ref.steps[3:5])
    assert "shape" not in ref.steps[5].groups and "translation" in ref.steps[5].groups
    assert all(s.layers == (2, 3, 4) and not s.rgb for s in ref.steps[3:])
    assert ref.lr["texture"] == 0.3 and ref.lr["shape"] == 0.06 and ref.lr["rotation"] == 0.03 and ref.lr["scale"] == 1e-6

    none = make_schedule("none", steps=4)
    assert len(none.steps) == 4 and all(s.groups == none.steps[0].groups for s in none.steps)
    assert {"texture", "shape", "scale", "rotation", "translation"} <= none.steps[0].groups

    rep = make_schedule("paper", repeat=3)
    assert len(rep.steps) == 15 and rep.steps[:6] == [paper.steps[0]] * 6
    assert make_schedule("blinr", lr={"texture": 1.0}).lr["texture"] == 1.0
    with pytest.raises(ValueError, match="unknown schedule preset"):
        make_schedule("fastest")


def test_fit_schedule_moves_only_active_groups(synthetic, prior):
    frame, photo, _ = synthetic
    dets = [Detection(box=_perturbed()[0], score=0.9, label="car")]
    cfg = FitConfig(preset="paper", repeat=1)
    r = fit_frame(frame, dets, {"CAM": photo}, cfg, prior=prior)[0]
    assert r.fitted
    assert not np.allclose(r.box[:3], r.box_init[:3])  # pose moved in the last two steps
    # a texture-only schedule: w_T moves, nothing else does
    from blinr.fit import initial_latents

    ws0, wt0 = initial_latents(prior, 1)
    tex_only = FitConfig(preset="paper", repeat=1)
    tex_only.preset, tex_only.steps = "none", 2
    tex_only.lr = {"shape": 0.0, "scale": 0.0, "rotation": 0.0, "translation": 0.0, "depth": 0.0}
    r2 = fit_frame(frame, dets, {"CAM": photo}, tex_only, prior=prior)[0]
    np.testing.assert_allclose(r2.box, r2.box_init, atol=1e-5)
    np.testing.assert_allclose(r2.w_shape, ws0[0].numpy(), atol=1e-6)
    assert not np.allclose(r2.w_texture, wt0[0].numpy())


# ------------------------------------------------------------------------------------------ losses


def test_losses():
    render = torch.zeros(2, 3, 8, 8)
    photo = torch.ones(2, 3, 8, 8)
    mask = torch.zeros(2, 1, 8, 8)
    mask[0, :, :4] = 1.0
    out = masked_rgb_l2(render, photo, mask)
    assert out[0] == pytest.approx(1.0) and out[1] == 0.0  # normalised by the mask area; nothing rendered: 0
    w = torch.tensor([[1.0, -1.0], [0.0, 0.0]])
    reg = embedding_regulariser(w, torch.zeros(2), alpha=0.7)
    assert reg[0] == pytest.approx(0.3) and reg[1] == 0.0


@pytest.mark.parametrize("name", [n for n in PERCEPTUAL if n != "lpips"])
def test_perceptual_metrics(name):
    torch.manual_seed(0)
    m = make_perceptual(name)
    x = torch.rand(2, 3, 48, 48, requires_grad=True)
    y = torch.rand(2, 3, 48, 48)
    d = m(x, y)
    assert d.shape == (2,) and (d > 0).all()
    assert torch.allclose(m(y, y), torch.zeros(2), atol=1e-6)
    d.sum().backward()
    assert x.grad is not None and torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0
    valid = torch.zeros(2, 1, 48, 48)
    valid[:, :, :, :24] = 1.0
    y2 = y.clone()
    y2[..., 30:] = 0.0  # differences only where the photo is not valid
    assert float(m(y, y2, valid=valid).max()) < float(m(y, y2).max())
    if hasattr(m, "target"):
        assert torch.allclose(m(x, m.target(y), layers=(0, 1)), m(x, y, layers=(0, 1)))


def test_lpips_vgg_path_with_random_backbone_and_weight_loading(tmp_path, monkeypatch):
    lp = LPIPSVGG(pretrained=False, seed=0)
    x = torch.rand(1, 3, 32, 32, requires_grad=True)
    y = torch.rand(1, 3, 32, 32)
    d = lp(x, y, layers=(2, 3, 4))
    d.sum().backward()
    assert d.item() > 0 and x.grad.abs().sum() > 0
    assert lp(y, y).item() == pytest.approx(0.0, abs=1e-6)
    # torchvision-layout state dict: found via the env var and loaded by key
    sd = {f"features.{k}": v for k, v in VGG16Features().features.state_dict().items()}
    sd["classifier.0.weight"] = torch.zeros(1)
    path = tmp_path / "vgg16-397923af.pth"
    torch.save(sd, path)
    monkeypatch.setenv("BLINR_VGG16_WEIGHTS", str(path))
    assert find_vgg16_weights() == path
    lp2 = LPIPSVGG()
    assert lp2.pretrained
    torch.testing.assert_close(lp2.net.features[0].weight, sd["features.0.weight"])
    assert make_perceptual("auto").name == "lpips"
    monkeypatch.setenv("BLINR_VGG16_WEIGHTS", str(tmp_path / "missing.pth"))
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "nothing"))
    assert make_perceptual("auto").name == "gradpyr"
    with pytest.raises(FileNotFoundError, match="VGG16"):
        LPIPSVGG(weights=tmp_path / "missing.pth")


@pytest.mark.parametrize("cull_backfaces", [False, True])
def test_faces_outside_a_window_are_culled_without_changing_the_render(prior, cull_backfaces):
    import diffrender as dr
    from blinr.fit.render import View, ViewSet, render_views

    cam = _camera()
    ws, wt = _latents(prior, 2)
    mesh = prior.generate(ws, wt)
    boxes = GT[:2]
    R = yaw_matrix(torch.tensor(boxes[:, 6], dtype=torch.float32))
    t = torch.tensor(boxes[:, :3], dtype=torch.float32, requires_grad=True)
    s = torch.tensor(boxes[:, 3:6].max(1) / 0.9, dtype=torch.float32)
    windows = np.array([[60.0, 100.0, 140.0, 180.0], [300.0, 90.0, 420.0, 170.0]])  # each cuts through its car
    K0 = torch.tensor(cam.K, dtype=torch.float32)[None].expand(2, 3, 3)
    K = dr.crop_intrinsics(K0, torch.tensor(windows, dtype=torch.float32), (40, 40))
    vs = ViewSet(
        views=[View(obj=0, cam=0, box=windows[0], draw=[0, 1]), View(obj=1, cam=0, box=windows[1], draw=[1, 0])],
        size=(40, 40), K=K, T_wc=torch.tensor(cam.T_world_to_cam, dtype=torch.float32)[None],
        photo=torch.zeros(2, 3, 40, 40), valid=torch.ones(2, 1, 40, 40), cam_of_view=torch.zeros(2, dtype=torch.long),
        pairs=[(0, 0), (1, 0)], view_pairs=[[0, 1], [1, 0]],
    )
    out, grads, faces = [], [], []
    for cull in (False, True):
        bg = torch.full((2, 3, 40, 40), 0.5)
        r = render_views(mesh, R, t, s, vs, background=bg, cull_backfaces=cull_backfaces, cull_outside=cull)
        faces.append(r.n_faces)
        (g,) = torch.autograd.grad((r.rgb * torch.linspace(0, 1, 40)).sum() + r.alpha.sum(), t)
        out.append(r)
        grads.append(g)
    assert faces[1] < 0.8 * faces[0]  # the windows hold well under 80 % of the drawn faces
    assert 0.05 < out[0].alpha.mean() < 0.95  # the windows really cut through the cars
    torch.testing.assert_close(out[1].rgb, out[0].rgb, atol=1e-5, rtol=0)
    torch.testing.assert_close(out[1].alpha, out[0].alpha, atol=1e-5, rtol=0)
    assert torch.equal(out[1].instance, out[0].instance)
    torch.testing.assert_close(grads[1], grads[0], atol=1e-4, rtol=1e-4)


def test_pair_index_is_reused_only_for_the_same_faces_and_views(prior):
    """render_views reuses the topology-only pair index while a mesh's faces tensor and the views stay the same (a
    pose-only step renders a copy of the mesh); other faces or other views rebuild it; cached and fresh renders and
    gradients are identical."""
    import copy
    import dataclasses

    import diffrender as dr
    from blinr.fit import render as rd

    cam = _camera()
    mesh = prior.generate(*_latents(prior, 2))
    R = yaw_matrix(torch.tensor(GT[:2, 6], dtype=torch.float32))
    t = torch.tensor(GT[:2, :3], dtype=torch.float32, requires_grad=True)
    s = torch.tensor(GT[:2, 3:6].max(1) / 0.9, dtype=torch.float32)
    windows = np.array([[60.0, 100.0, 140.0, 180.0], [300.0, 90.0, 420.0, 170.0]])
    K = dr.crop_intrinsics(torch.tensor(cam.K, dtype=torch.float32)[None].expand(2, 3, 3),
                           torch.tensor(windows, dtype=torch.float32), (40, 40))
    vs = rd.ViewSet(
        views=[rd.View(obj=0, cam=0, box=windows[0], draw=[0, 1]), rd.View(obj=1, cam=0, box=windows[1], draw=[1, 0])],
        size=(40, 40), K=K, T_wc=torch.tensor(cam.T_world_to_cam, dtype=torch.float32)[None],
        photo=torch.zeros(2, 3, 40, 40), valid=torch.ones(2, 1, 40, 40), cam_of_view=torch.zeros(2, dtype=torch.long),
        pairs=[(0, 0), (1, 0)], view_pairs=[[0, 1], [1, 0]],
    )

    def draw(m, views):
        r = rd.render_views(m, R, t, s, views, background=torch.full((2, 3, 40, 40), 0.5), cull_backfaces=True)
        (g,) = torch.autograd.grad((r.rgb * torch.linspace(0, 1, 40)).sum() + r.alpha.sum(), t)
        return r.rgb, r.alpha, g, r.n_faces

    def fresh(m, views):
        rd._PAIR_INDEX.clear()
        return draw(m, views)

    def same(a, b):
        return all(torch.equal(x, y) for x, y in zip(a[:3], b[:3], strict=True)) and a[3] == b[3]

    first = fresh(mesh, vs)
    ix = rd._PAIR_INDEX[mesh.faces][1]
    assert same(draw(copy.copy(mesh), vs), first) and rd._PAIR_INDEX[mesh.faces][1] is ix  # reused
    flipped = copy.copy(mesh)
    flipped.faces = mesh.faces.flip(1)  # other faces (the far sides turn to the camera)
    out = draw(flipped, vs)
    assert not same(out, first) and same(out, fresh(flipped, vs))
    own_only = dataclasses.replace(vs, view_pairs=[[0], [1]])  # other views: each draws its own car only
    draw(mesh, vs)
    ix = rd._PAIR_INDEX[mesh.faces][1]
    out = draw(mesh, own_only)
    assert rd._PAIR_INDEX[mesh.faces][1] is not ix
    assert out[3] < first[3] and same(out, fresh(mesh, own_only))
    draw(mesh, vs)
    ix = rd._PAIR_INDEX[mesh.faces][1]
    moved = copy.copy(mesh)
    moved.vert_object = mesh.vert_object.clone()  # the same faces, another object-of-vertex tensor: rebuilt
    assert same(draw(moved, vs), first) and rd._PAIR_INDEX[mesh.faces][1] is not ix


def test_rotations_and_plate():
    yaw = torch.tensor([0.3, -2.0])
    torch.testing.assert_close(so3_exp(torch.stack([torch.zeros(2), torch.zeros(2), yaw], 1)), yaw_matrix(yaw))
    photo = torch.rand(1, 3, 16, 16)
    known = torch.ones(1, 1, 16, 16)
    known[..., 4:12, 4:12] = 0
    plate = background_plate(photo, known)
    torch.testing.assert_close(plate[known.expand_as(plate) > 0], photo[known.expand_as(photo) > 0])
    assert torch.isfinite(plate).all()


# ------------------------------------------------------------------------------------------ fitting


def _iou(a, b):
    u = np.logical_or(a, b).sum()
    return np.logical_and(a, b).sum() / u if u else 1.0


def test_synthetic_fit_recovers_masks(synthetic, prior):
    frame, photo, inst = synthetic
    init = _perturbed()
    dets = [Detection(box=b, score=0.9, label="car") for b in init]
    cfg = FitConfig(repeat=2)
    res = fit_frame(frame, dets, {"CAM": photo}, cfg, prior=prior)
    assert all(r.fitted for r in res)
    cam = frame.cameras[0]
    ws = torch.tensor(np.stack([r.w_shape for r in res]))
    wt = torch.tensor(np.stack([r.w_texture for r in res]))
    _, inst_fit = _render(prior, cam, np.stack([r.box for r in res]), ws, wt, scales=[r.scale for r in res])
    ws0, wt0 = _latents(prior, len(GT))
    _, inst_init = _render(prior, cam, init, ws0, wt0)
    iou_fit = [_iou(inst_fit == k, inst == k) for k in range(len(GT)) if (inst == k).sum() > 50]
    iou_init = [_iou(inst_init == k, inst == k) for k in range(len(GT)) if (inst == k).sum() > 50]
    assert np.median(iou_fit) >= 0.85, (iou_init, iou_fit)
    assert np.median(iou_fit) > np.median(iou_init)
    for r in res:
        assert r.losses[-1] < r.losses[0]
        assert len(r.losses) == len(make_schedule("blinr", repeat=2).steps) + 1
        assert r.embedding.shape == (prior.config["ws_dim"] + prior.config["wt_dim"],)
        assert r.patch_render.shape == (cfg.patch_size, cfg.patch_size, 3) and r.patch_mask.dtype == bool
        assert r.patch_photo.shape == r.patch_render.shape and r.patch_mask.any()
        assert r.camera == "CAM" and r.cameras == ["CAM"]
        assert np.isfinite(r.box).all() and (r.box[3:6] > 0).all()


def test_fit_is_deterministic_and_writes_patches(synthetic, prior, tmp_path):
    frame, photo, _ = synthetic
    dets = [Detection(box=b, score=0.9, label="car") for b in _perturbed(2)[:2]]
    cfg = FitConfig(preset="none", steps=2, patch_dir=str(tmp_path))
    a = fit_frame(frame, dets, {"CAM": photo}, cfg, prior=prior)
    b = fit_frame(frame, dets, {"CAM": photo}, cfg, prior=prior)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.box, y.box)
        assert x.losses == y.losses
    assert set(a[0].patch_paths) == {"render", "photo", "mask", "stages"}
    assert all((tmp_path / p).exists() for p in a[0].patch_paths.values())
    # the optimisation strip: init, after the colour pre-fit, the final render (preset none: one run of steps)
    assert a[0].stage_labels == ["init", "colour pre-fit", "texture+shape+scale+pose"]
    from PIL import Image

    strip = np.asarray(Image.open(a[0].patch_paths["stages"]))
    assert strip.shape[1] == 3 * strip.shape[0] and len(a[0].stage_renders) == 3
    # every stage over the same photo (init and the final render were on black): the window's top and bottom
    # rows, which no car reaches, are the photo's
    for r in a:
        for img in r.stage_renders:
            assert np.abs(img[0] - r.patch_photo[0]).mean() < 0.02 and np.abs(img[-1] - r.patch_photo[-1]).mean() < 0.02


def test_object_seen_by_two_cameras(prior):
    cams = [_camera("LEFT", 30.0), _camera("RIGHT", -30.0)]
    box = np.array([12.0, 0.0, 0.75, 4.5, 1.9, 1.5, 1.57])  # straight ahead: in both cameras' views
    ws, wt = _latents(prior, 1)
    images = {}
    for c in cams:
        rgb, inst = _render(prior, c, box[None], ws, wt)
        images[c.name] = np.where(inst[..., None] >= 0, rgb, 0.5).astype(np.float32)
    frame = Frame(index=3, timestamp=0.0, token="two", cameras=cams)
    init = box.copy()
    init[0] += 0.5
    r = fit_frame(frame, [Detection(box=init, score=0.9, label="car")], images, FitConfig(preset="none", steps=3), prior=prior)[0]
    assert r.fitted and r.cameras == ["LEFT", "RIGHT"]
    assert np.linalg.norm(r.box[:2] - box[:2]) < np.linalg.norm(init[:2] - box[:2])


# ------------------------------------------------------------------------------------------ bad input


def test_bad_detections_are_skipped_with_reasons(synthetic, prior, caplog):
    frame, photo, _ = synthetic
    good = GT[0].copy()
    behind = GT[0].copy()
    behind[0] = -12.0
    nan = GT[1].copy()
    nan[3] = np.nan
    zero = GT[1].copy()
    zero[4] = 0.0
    neg = GT[1].copy()
    neg[5] = -1.0
    dets = [Detection(box=b, score=0.5, label="car") for b in (good, behind, nan, zero, neg)]
    dets.append(Detection(box=GT[2], score=0.5, label="pedestrian"))
    with caplog.at_level(logging.INFO, logger="blinr.fit"):
        res = fit_frame(frame, dets, {"CAM": photo}, FitConfig(preset="none", steps=1), prior=prior)
    assert [r.detection_index for r in res] == list(range(6))
    assert res[0].fitted
    assert not res[1].fitted and "outside every camera" in res[1].skip_reason and "behind" in res[1].skip_reason
    assert not res[2].fitted and "NaN" in res[2].skip_reason
    assert not res[3].fitted and "size" in res[3].skip_reason
    assert not res[4].fitted and "size" in res[4].skip_reason
    assert not res[5].fitted and "label" in res[5].skip_reason
    for r in res[1:]:
        np.testing.assert_array_equal(r.box[np.isfinite(r.box)], r.box_init[np.isfinite(r.box_init)])
        assert r.embedding is None
    assert "outside every camera" in caplog.text


def test_bad_images(tmp_path, prior):
    missing = tmp_path / "nope.jpg"
    frame = Frame(index=0, timestamp=0.0, token="t", cameras=[_camera(image_path=missing)])
    dets = [Detection(box=GT[0], score=0.9, label="car")]
    with pytest.raises(FitInputError, match="nope.jpg"):
        fit_frame(frame, dets, config=FitConfig(preset="none", steps=1), prior=prior)
    corrupt = tmp_path / "corrupt.jpg"
    corrupt.write_bytes(b"\xff\xd8 not a jpeg")
    frame = Frame(index=0, timestamp=0.0, token="t", cameras=[_camera(image_path=corrupt)])
    with pytest.raises(FitInputError, match="corrupt.jpg"):
        fit_frame(frame, dets, config=FitConfig(preset="none", steps=1), prior=prior)
    frame = Frame(index=0, timestamp=0.0, token="t", cameras=[_camera()])
    with pytest.raises(FitInputError, match=r"images\['CAM'\].*270"):
        fit_frame(frame, dets, {"CAM": np.zeros((10, 10, 3), np.float32)}, FitConfig(preset="none", steps=1), prior=prior)
    with pytest.raises(FitInputError, match="NaN"):
        fit_frame(frame, dets, {"CAM": np.full((H, W, 3), np.nan, np.float32)}, FitConfig(preset="none", steps=1), prior=prior)
    with pytest.raises(FitInputError, match="no image_path"):
        fit_frame(frame, dets, config=FitConfig(preset="none", steps=1), prior=prior)
    # only the cameras that see a detection need their image
    other = _camera("BACK", 180.0, image_path=missing)
    frame = Frame(index=0, timestamp=0.0, token="t", cameras=[_camera(), other])
    photo = np.full((H, W, 3), 0.5, np.float32)
    assert fit_frame(frame, dets, {"CAM": photo}, FitConfig(preset="none", steps=1), prior=prior)[0].fitted


def test_malformed_intrinsics_and_config():
    with pytest.raises(ValueError, match="intrinsics"):
        Camera("BAD", np.array([[np.nan, 0, 1], [0, 1, 1], [0, 0, 1]]), np.eye(4), 10, 10)
    with pytest.raises(ValueError, match="intrinsics"):
        Camera("BAD", np.eye(2), np.eye(4), 10, 10)
    with pytest.raises(ValueError, match="rotation"):
        FitConfig(rotation="quaternion")
    with pytest.raises(ValueError, match="lr"):
        FitConfig(lr={"colour": 1.0})
    with pytest.raises(ValueError, match="mesh_cells"):
        FitConfig(mesh_cells=(24, 12))
    assert FitConfig(mesh_cells=[20, 10, 10]).mesh_cells == (20, 10, 10)
    for bad, field in (
        (dict(preset="fast"), "preset"), (dict(perceptual="lpipz"), "perceptual"),
        (dict(min_rotation_px="big"), "min_rotation_px"), (dict(rotation_max_view_deg=-1.0), "rotation_max_view_deg"),
        (dict(flip_test=1), "flip_test"),
    ):
        with pytest.raises(ValueError, match=f"FitConfig.{field}"):
            FitConfig(**bad)
    assert FitConfig(labels="car").labels == ("car",) and FitConfig(min_rotation_px=300).min_rotation_px == 300


def test_heading_is_refined_only_where_the_outline_depends_on_it():
    from blinr.fit.fitter import heading_observable
    from blinr.fit.render import View, end_on_angle

    cam = _camera()  # at the origin, looking along +x
    box = np.array([12.0, 0.0, 0.75, 4.5, 1.9, 1.5, 0.0])
    cases = ((0.0, 0.0), (np.pi, 0.0), (np.pi / 2, np.pi / 2), (-np.pi / 2, np.pi / 2), (np.radians(150), np.radians(30)))
    for yaw, want in cases:
        assert end_on_angle(cam, np.r_[box[:6], yaw]) == pytest.approx(want, abs=1e-9)
    off = np.array([12.0, 12.0, 0.75, 4.5, 1.9, 1.5, np.pi / 4])  # on the 45 deg ray, heading along it
    assert end_on_angle(cam, off) == pytest.approx(0.0, abs=1e-9)
    boxes = np.stack([box, np.r_[box[:6], np.radians(20)], np.r_[box[:6], np.radians(60)], box, box])
    views = [View(obj=j, cam=0, box=np.zeros(4), draw=[j], inside_frac=f) for j, f in enumerate((1.0, 1.0, 1.0, 0.8, 1.0))]
    extent = torch.tensor([500.0, 500.0, 500.0, 500.0, 300.0])
    ok = heading_observable(extent, views, [cam], boxes, FitConfig())
    assert ok.tolist() == [True, True, False, False, False]  # end-on, 20 deg, 60 deg, truncated, too small
    relaxed = FitConfig(rotation_max_view_deg=None, rotation_untruncated=False, min_rotation_px=0.0)
    assert heading_observable(extent, views, [cam], boxes, relaxed).all()


def test_so3_rotation_mode(synthetic, prior):
    frame, photo, _ = synthetic
    dets = [Detection(box=_perturbed()[0], score=0.9, label="car")]
    cfg = FitConfig(preset="none", steps=2, rotation="so3", translation="world")
    r = fit_frame(frame, dets, {"CAM": photo}, cfg, prior=prior)[0]
    assert r.fitted and np.isfinite(r.box).all() and -np.pi <= r.box[6] < np.pi


def test_fit_with_the_shipped_prior(synthetic):
    """Whatever ``blinr.prior.load_prior`` returns works with the fitter (no quality asserted)."""
    from blinr.prior import load_prior

    try:
        G = load_prior()
    except (FileNotFoundError, RuntimeError) as e:
        pytest.skip(f"no shipped prior weights: {e}")
    frame, photo, _ = synthetic
    dets = [Detection(box=_perturbed()[0], score=0.9, label="car")]
    r = fit_frame(frame, dets, {"CAM": photo}, FitConfig(preset="paper"), prior=G)[0]
    assert r.fitted and np.isfinite(r.box).all() and len(r.losses) == 6
    assert r.embedding.shape == (G.config["ws_dim"] + G.config["wt_dim"],)


def test_flip_test_turns_a_pi_flipped_heading(synthetic, prior):
    frame, photo, _ = synthetic
    box = GT[0].copy()
    box[6] = np.arctan2(np.sin(box[6] + np.pi), np.cos(box[6] + np.pi))
    dets = [Detection(box=box, score=0.9, label="car")]
    cfg = FitConfig(preset="none", steps=1, flip_test=True, lr={"rotation": 0.0})
    r = fit_frame(frame, dets, {"CAM": photo}, cfg, prior=prior)[0]
    assert abs(np.arctan2(np.sin(r.box[6] - GT[0, 6]), np.cos(r.box[6] - GT[0, 6]))) < 0.2


def test_fit_phases_and_timings_in_the_result(synthetic, prior):
    """fit_frame = prepare_fit -> optimise -> collect; its timings come back with the results (no module state)."""
    from blinr.fit.fitter import FitProblem, FrameFits, collect, optimise, prepare_fit

    frame, photo, _ = synthetic
    dets = [Detection(box=b, score=0.9, label="car") for b in _perturbed(2)[:2]]
    cfg = FitConfig(preset="none", steps=3)
    whole = fit_frame(frame, dets, {"CAM": photo}, cfg, prior=prior)
    assert isinstance(whole, FrameFits) and len(whole.timings.steps) == 3
    assert whole.timings.objects == 2 and whole.timings.setup > 0 and whole.timings.final > 0
    assert whole.timings.render > 0 and whole.timings.generate > 0
    problem = prepare_fit(frame, dets, {"CAM": photo}, cfg, prior=prior)
    assert isinstance(problem, FitProblem) and problem.n == 2
    optimise(problem)
    collect(problem)
    for a, b in zip(whole, problem.results, strict=True):
        np.testing.assert_array_equal(a.box, b.box)
    nothing = prepare_fit(frame, [Detection(box=dets[0].box, score=0.9, label="bus")], {"CAM": photo}, cfg, prior=prior)
    assert isinstance(nothing, FrameFits) and not nothing[0].fitted and nothing.timings.steps == []


# ------------------------------------------------------------------------------------------ image formation


def _sunlit(prior, elevation_deg, azimuth_deg):
    """The synthetic frame's cars lit by a known sun and sky (FitConfig.light's model), over the textured background."""
    from blinr.fit.light import SunSky, sun_direction

    truth = SunSky(1)
    truth.params.update(sun_dir=sun_direction(elevation_deg, azimuth_deg), log_sun=torch.tensor([1.0, 0.95, 0.85]).log(),
                        log_sky=torch.tensor([0.25, 0.3, 0.4]).log(), log_ground=torch.full((3,), 0.1).log())
    ws, wt = _latents(prior, len(GT))
    m, b = prior.generate(ws, wt), torch.tensor(GT, dtype=torch.float32)
    with torch.no_grad():
        rgb, inst = render_camera(m, yaw_matrix(b[:, 6]), b[:, :3], b[:, 3:6].amax(1) / 0.9, _camera(), [0, 1, 2], light=truth)
    rng = np.random.default_rng(0)
    bg = np.kron(0.35 + 0.3 * rng.random((H // 6 + 1, W // 6 + 1, 3)), np.ones((6, 6, 1)))[:H, :W]
    return np.where(inst[..., None] >= 0, rgb, bg).astype(np.float32)


def test_the_light_fit_recovers_a_known_sun_and_explains_the_photo_better(prior):
    """Cars rendered under a sun at 35 deg elevation, 120 deg azimuth: the sun_sky fit (which starts at 60 deg, 0 deg)
    finds it (measured 0.7 deg off; at (50, -60), (25, 200), (70, 30): 1.7, 2.3, 1.8 deg; 4.4, 3.5, 2.0, 0.9 deg
    without the direction search) and its final loss is below the unlit fit's (measured 0.48 x)."""
    from blinr.fit.light import sun_direction

    photo = _sunlit(prior, 35.0, 120.0)
    frame = Frame(index=0, timestamp=0.0, token="sunlit", cameras=[_camera()])
    dets = [Detection(box=b, score=0.9, label="car") for b in GT]
    flat = fit_frame(frame, dets, {"CAM": photo}, FitConfig(), prior=prior)
    lit = fit_frame(frame, dets, {"CAM": photo}, FitConfig(light="sun_sky"), prior=prior)
    assert flat.light is None and set(lit.light["gain"]) == {"CAM"} and lit.light["gain"]["CAM"] == 1.0
    found = sun_direction(lit.light["sun_elevation_deg"], lit.light["sun_azimuth_deg"])
    error = float(torch.rad2deg(torch.arccos((found * sun_direction(35.0, 120.0)).sum().clamp(-1, 1))))
    assert error < 5.0, lit.light
    assert sum(r.losses[-1] for r in lit) < 0.7 * sum(r.losses[-1] for r in flat)


def test_light_parts_gains_and_config():
    """Gains have geometric mean 1 over the used cameras; the shipped prior's parts give specular weights in the
    table's range (the stand-in has none); a Lambert blend beside a light is refused."""
    from blinr.fit.light import SunSky, part_specular
    from blinr.prior.procedural import PART_SPECULAR

    light = SunSky(3, used=torch.tensor([True, False, True]))
    light.params["log_gain"] = torch.tensor([0.2, 5.0, 0.6])
    g = light.gains()
    assert torch.allclose(g, torch.tensor([-0.2, 4.6, 0.2]).exp()) and abs(float(g[[0, 2]].log().sum())) < 1e-6
    assert set(light.summary(["A", "B", "C"])["gain"]) == {"A", "C"}
    assert part_specular(TemplatePrior(), None, None, {}) is None
    with pytest.raises(ValueError, match="shading must be 0"):
        FitConfig(light="sun_sky", shading=0.5)
    with pytest.raises(ValueError, match="light"):
        FitConfig(light="sun")
    from blinr.prior import load_prior

    try:
        G = load_prior()
    except (FileNotFoundError, RuntimeError) as e:
        pytest.skip(f"no shipped prior weights: {e}")
    ws = torch.as_tensor(G.w_avg_shape).float().reshape(1, -1)
    mesh, cache = G.geometry(ws), {}
    spec = part_specular(G, mesh, ws, cache)
    assert spec.shape == (len(mesh.verts), 1) and part_specular(G, mesh, ws, cache) is spec
    assert min(PART_SPECULAR) - 1e-6 <= float(spec.min()) < float(spec.max()) <= max(PART_SPECULAR) + 1e-6


def test_sun_search_finds_the_light_of_shaded_pixels():
    """Pixels shaded by a sun on the search grid: the search returns that direction and, by least squares, its colours;
    a grey light (one channel) shades as a three-channel light of equal channels."""
    from blinr.fit.light import SunSky, elevation_azimuth, sun_direction

    g = torch.Generator().manual_seed(0)
    normals = torch.nn.functional.normalize(torch.randn(400, 3, generator=g), dim=1)
    views = torch.nn.functional.normalize(normals + torch.randn(400, 3, generator=g), dim=1)
    albedo = 0.2 + 0.7 * torch.rand(400, 3, generator=g)
    cam = torch.zeros(400, dtype=torch.long)
    truth = SunSky(1)
    truth.params.update(sun_dir=sun_direction(38.0, 60.0), log_sun=torch.tensor([0.9, 0.8, 0.6]).log(),
                        log_sky=torch.tensor([0.2, 0.25, 0.35]).log(), log_ground=torch.tensor([0.1, 0.08, 0.05]).log())
    photo = truth.shade(albedo, normals, views, None, cam)
    assert float(photo.max()) < 1.0  # nothing clipped: the render is exactly linear in the colours
    found = SunSky(1)
    moved = found.search_sun(albedo, normals, views, None, cam, photo)
    el, az = elevation_azimuth(found.params["sun_dir"])
    assert abs(el - 38.0) < 1e-3 and abs(az - 60.0) < 1e-3 and abs(moved - 43.1) < 0.05  # from (60, 0)
    for k in ("log_sun", "log_sky", "log_ground"):
        assert torch.allclose(found.params[k].exp(), truth.params[k].exp(), atol=2e-3), k
    grey, rgb = SunSky(1, channels=1), SunSky(1)
    assert grey.params["log_sun"].shape == (1,)
    assert torch.allclose(grey.shade(albedo, normals, views, None, cam), rgb.shade(albedo, normals, views, None, cam))
