"""Photo textures (blinr.photo_texture): exact truth on a textured sphere seen by known cameras, occluders, the
mirror fill, and a run's tracks baked for the Blender layer."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import diffrender as dr
from blinr.blender.testing import look_at, uv_ball
from blinr.mesh import TexturedMesh
from blinr.photo_texture import BakeConfig, PhotoView, bake_photo_texture, render_view
from blinr.prior.export import texel_points
from diffrender.primitives import box

W, H = 160, 120
K = np.array([[150.0, 0, (W - 1) / 2], [0, 150.0, (H - 1) / 2], [0, 0, 1]])
GREY = 128


def truth(p: np.ndarray) -> np.ndarray:
    """The object's true colour at canonical points (N, 3): smooth, different in every channel, in [0.1, 0.9]."""
    return np.clip(0.5 + 0.4 * np.stack([np.sin(2.5 * p[:, 0]), np.cos(2.0 * p[:, 1] + 0.3), np.sin(1.5 * p[:, 2] + 1)], 1),
                   0.1, 0.9)


def sphere_mesh() -> TexturedMesh:
    return uv_ball(1.0, rings=12, segments=24, texture_size=64, grey=GREY)


def photo_of(mesh: TexturedMesh, M: np.ndarray, occluder: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """The view's photo: the object in its true colours over black, an occluder (camera frame) in pure red."""
    vc = mesh.vertices @ M[:3, :3].T + M[:3, 3]
    verts, faces, obj = [vc], [mesh.faces.astype(np.int64)], [np.zeros(len(mesh.faces), np.int64)]
    if occluder is not None:
        verts.append(occluder[0])
        faces.append(occluder[1] + len(vc))
        obj.append(np.ones(len(occluder[1]), np.int64))
    f = torch.as_tensor(np.concatenate(faces))
    rast = dr.rasterize(torch.as_tensor(np.concatenate(verts), dtype=torch.float32), f, torch.zeros(len(f), dtype=torch.long),
                        torch.as_tensor(np.concatenate(obj)), torch.as_tensor(K, dtype=torch.float32), (H, W))
    canon = np.concatenate([mesh.vertices, np.zeros((len(verts[-1]) if occluder is not None else 0, 3), np.float32)])
    pts = dr.interpolate(torch.as_tensor(canon), rast, f)[0].numpy().reshape(-1, 3)
    img = truth(pts).reshape(H, W, 3) * rast.mask[0].numpy()[..., None]
    img[rast.object[0].numpy() == 1] = (1.0, 0.0, 0.0)
    return (img * 255).round().astype(np.uint8)


def camera(eye) -> np.ndarray:
    """canonical -> camera of a camera at ``eye`` looking at the object (canonical = world here)."""
    return look_at(eye, (0.0, 0.0, 0.0))


def baked_errors(baked: TexturedMesh, mesh: TexturedMesh) -> tuple[np.ndarray, np.ndarray]:
    """(per-texel max abs colour error against the truth, changed-from-grey mask) of a bake."""
    tx = texel_points(mesh.vertices, mesh.faces, mesh.uvs, mesh.texture.shape[0])
    got = baked.texture[tx.rows, tx.cols].astype(float) / 255
    changed = np.abs(baked.texture[tx.rows, tx.cols].astype(int) - GREY).max(1) > 0
    return np.abs(got - truth(tx.points)).max(1), changed


def test_a_bake_recovers_the_true_colours_and_predicts_an_unseen_view():
    mesh = sphere_mesh()
    Ms = [camera(e) for e in ((5.0, 0.0, 1.0), (0.0, 5.0, 1.0), (3.5, 3.5, 0.5))]
    views = [PhotoView(photo_of(mesh, M), K, M) for M in Ms]
    baked, stats = bake_photo_texture(mesh, views[:2], BakeConfig(mirror=False))
    err, changed = baked_errors(baked, mesh)
    assert stats.views == 2 and 0.25 < stats.seen < 0.8 and stats.mirrored == 0.0
    assert np.median(err[changed]) < 0.02 and np.quantile(err[changed], 0.95) < 0.08
    held, m, ph = render_view(baked, views[2], BakeConfig(mirror=False))
    prior, _, _ = render_view(mesh, views[2])
    assert m.sum() > 1000

    def psnr(a):
        return 10 * np.log10(1 / ((a - ph) ** 2)[m].mean())

    assert psnr(held) > 24.0 and psnr(held) > psnr(prior) + 10.0  # the held-out view, from the two others (64^2 atlas)


def test_an_occluder_hides_the_surface_behind_it():
    mesh = sphere_mesh()
    M = camera((5.0, 0.0, 0.0))
    bv, bf = box((0.2, 0.5, 0.5))  # a red slab between the camera and the sphere: hides its middle
    occ = ((bv.numpy() + np.array([3.0, 0.0, 0.0])) @ M[:3, :3].T + M[:3, 3], bf.numpy().astype(np.int64))
    photo = photo_of(mesh, M, occ)
    red = photo.reshape(-1, 3)
    assert ((red[:, 0] == 255) & (red[:, 1] == 0)).sum() > 500  # the slab hides part of the sphere
    told, _ = bake_photo_texture(mesh, [PhotoView(photo, K, M, (occ,))], BakeConfig(mirror=False))
    blind, _ = bake_photo_texture(mesh, [PhotoView(photo, K, M)], BakeConfig(mirror=False))

    def reds(m: TexturedMesh) -> int:
        t = m.texture.reshape(-1, 3).astype(int)
        return int(((t[:, 0] > 200) & (t[:, 1] < 60)).sum())

    assert reds(blind) > 30 and reds(told) == 0
    err, changed = baked_errors(told, mesh)
    assert changed.sum() > 100 and np.median(err[changed]) < 0.03


def test_texels_no_view_saw_take_their_mirror_points_colour():
    mesh = sphere_mesh()
    M = camera((0.0, 5.0, 0.5))  # sees the +y side only
    symmetric = PhotoView(photo_of(mesh, M), K, M)
    with_mirror, st = bake_photo_texture(mesh, [symmetric])
    without, st0 = bake_photo_texture(mesh, [symmetric], BakeConfig(mirror=False))
    assert st.mirrored > 0.2 and st0.mirrored == 0.0 and st.seen == pytest.approx(st0.seen)
    tx = texel_points(mesh.vertices, mesh.faces, mesh.uvs, mesh.texture.shape[0])
    far = tx.points[:, 1] < -0.5  # the side the camera cannot see
    assert (without.texture[tx.rows[far], tx.cols[far]] == GREY).all()
    got = with_mirror.texture[tx.rows[far], tx.cols[far]].astype(float) / 255
    want = truth(tx.points[far] * np.array([1.0, -1.0, 1.0]))  # the mirror point's true colour
    assert np.median(np.abs(got - want).max(1)) < 0.03


def test_a_run_s_tracks_get_their_photos_textures(tmp_path):
    """bake_track_textures on a run folder: a track drawn with one mesh in every frame gets one baked mesh; a track
    with a mesh per frame keeps its own."""
    from blinr.blender.runs import bake_track_textures, load_run
    from blinr.blender.testing import write_demo_run

    run = load_run(write_demo_run(tmp_path / "run", frames=3, width=320, height=240, image_dir=tmp_path / "img"))
    per_frame = [o.mesh for s in run.scenes for o in s.objects if o.mesh is not None]
    assert len(per_frame) == 3 and len({id(m) for m in per_frame}) == 3
    assert bake_track_textures(run.scenes, run.problems) == {}  # one frame per mesh: nothing to bake, and it says so
    assert len(run.problems) == 1 and "no track was textured" in run.problems.pop()
    shared = uv_ball()  # the car's size
    for s in run.scenes:
        for o in s.objects:
            if o.mesh is not None:
                o.mesh = shared
    stats = bake_track_textures(run.scenes, run.problems)
    assert list(stats) == [next(o.track_id for s in run.scenes for o in s.objects if o.mesh is not None)]
    baked = {id(o.mesh) for s in run.scenes for o in s.objects if o.mesh is not None}
    assert len(baked) == 1 and baked != {id(shared)} and stats[next(iter(stats))].views >= 2
    assert not run.problems


def test_views_whose_heading_flipped_are_left_out_and_boxes_occlude():
    """A half-turned heading (a detector's flip) does not paint the rear onto the front; an object drawn as a box
    hides what is behind it like a mesh does."""
    from blinr.photo_texture import _occluder, heading_agrees
    from blinr.scene import Camera, Scene, SceneObject

    def member(yaw):
        return (None, SceneObject(0, np.array([0, 0, 0, 4.5, 1.8, 1.5, yaw])), None)

    yaws = [0.1, -0.05, 0.1 + np.pi, 0.0, 2 * np.pi + 0.02]
    assert heading_agrees([member(y) for y in yaws]) == [True, True, False, True, True]
    assert heading_agrees([member(np.pi + y) for y in yaws]) == [True, True, False, True, True]  # the majority decides
    cam = Camera("c", K, look_at((10.0, 0.0, 1.0), (0.0, 0.0, 0.5)), W, H)
    boxed = SceneObject(1, np.array([5.0, 0.0, 0.75, 4.0, 1.8, 1.5, 0.3]))  # no mesh
    v, f = _occluder(boxed, cam)
    assert v.shape == (8, 3) and f.shape == (12, 3)
    corners = v @ np.linalg.inv(cam.T_world_to_cam)[:3, :3].T + np.linalg.inv(cam.T_world_to_cam)[:3, 3]
    assert np.allclose(corners.mean(0), boxed.box[:3]) and np.allclose(np.ptp(corners[:, 2]), 1.5)
    scene = Scene(0, 0.0, [cam], [SceneObject(0, np.array([0, 0, 0.5, 2, 2, 1, 0.0])), boxed])
    from blinr.photo_texture import object_view

    assert len(object_view(scene, scene.objects[0], cam, np.zeros((H, W, 3), np.uint8)).occluders) == 1
    from blinr.photo_texture import in_photo

    behind = SceneObject(2, np.array([14.0, 0.0, 0.75, 4.0, 1.8, 1.5, 0.0]))  # 4 m behind the camera
    aside = SceneObject(3, np.array([5.0, 30.0, 0.75, 4.0, 1.8, 1.5, 0.0]))  # far outside its field of view
    assert in_photo(boxed, cam) and not in_photo(behind, cam) and not in_photo(aside, cam)
    scene.objects += [behind, aside]  # neither can hide anything in this photo: no occluders built for them
    assert len(object_view(scene, scene.objects[0], cam, np.zeros((H, W, 3), np.uint8)).occluders) == 1


def test_bad_views_and_settings_are_refused():
    with pytest.raises(ValueError, match="RGB image"):
        PhotoView(np.zeros((H, W), np.uint8), K, np.eye(4))
    with pytest.raises(ValueError, match="3x3"):
        PhotoView(np.zeros((H, W, 3), np.uint8), np.eye(4), np.eye(4))
    with pytest.raises(ValueError, match="edge_px > 0"):
        BakeConfig(edge_px=0.0)
    with pytest.raises(ValueError, match="min_cos"):
        BakeConfig(min_cos=1.5)
    with pytest.raises(ValueError, match="UVs"):
        bake_photo_texture(TexturedMesh(np.zeros((3, 3)), np.array([[0, 1, 2]])), [])
