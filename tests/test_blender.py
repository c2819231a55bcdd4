"""Blender layer: camera conversion, mesh import, scene graph, Cycles passes (tiny renders)."""

from __future__ import annotations

import numpy as np
import pytest

pytestmark = pytest.mark.blender
bpy = pytest.importorskip("bpy")

from blinr.blender.camera import blender_project, camera_settings, opencv_to_blender_camera  # noqa: E402
from blinr.blender.exr import read_exr  # noqa: E402
from blinr.blender.mesh import box_mesh, mesh_object_from_numpy  # noqa: E402
from blinr.blender.render import render_passes  # noqa: E402
from blinr.blender.scene import add_lighting, build_scene  # noqa: E402
from blinr.blender.testing import look_at  # noqa: E402
from blinr.blender.util import BlenderInputError, reset_blender, script_args  # noqa: E402
from blinr.frames import project_points, transform_points  # noqa: E402
from blinr.mesh import TexturedMesh  # noqa: E402
from blinr.scene import Camera, Scene, SceneObject  # noqa: E402


@pytest.fixture(autouse=True)
def fresh_blender():
    reset_blender()
    yield
    reset_blender()


@pytest.mark.parametrize("fy_ratio,size", [(1.0, (64, 48)), (1.1, (64, 48)), (0.9, (48, 64))])
def test_camera_projection_matches_opencv(fy_ratio, size):
    rng = np.random.default_rng(0)
    W, H = size
    K = np.array([[55.0, 0, 29.3], [0, 55.0 * fy_ratio, 26.1], [0, 0, 1]])
    T = look_at((3.0, -7.0, 2.0), (0.5, 1.0, 0.4))
    cam = opencv_to_blender_camera(K, T, W, H, name="c")
    pts_cam = np.stack([rng.uniform(-2, 2, 50), rng.uniform(-1.5, 1.5, 50), rng.uniform(3, 20, 50)], -1)
    pts = transform_points(np.linalg.inv(T), pts_cam)
    bpy.context.view_layer.update()
    ours, depth = blender_project(bpy.context.scene, cam, pts)
    ref, zref = project_points(K, T, pts)
    assert np.abs(ours - ref).max() < 0.05
    assert np.abs(depth - zref).max() < 1e-4


def test_camera_rejects_zero_focal_length():
    K = np.array([[0.0, 0, 32], [0, 0.0, 24], [0, 0, 1]])
    with pytest.raises(BlenderInputError, match="focal length"):
        opencv_to_blender_camera(K, np.eye(4), 64, 48)
    with pytest.raises(BlenderInputError, match="size"):
        camera_settings(np.diag([50.0, 50.0, 1.0]), 0, 48)
    assert bpy.context.scene is not None  # Blender keeps going


def test_mesh_from_numpy_uvs_and_packed_texture():
    m = box_mesh("b", (1, 1, 1))
    uv = np.random.default_rng(1).random((8, 2)).astype(np.float32)
    tex = np.zeros((4, 8, 3), np.uint8)
    tex[0] = (255, 0, 0)  # top row red
    ob = mesh_object_from_numpy(TexturedMesh(m.vertices, m.faces, uvs=uv, texture=tex, name="b"), pass_index=7)
    me = ob.data
    assert len(me.vertices) == 8 and len(me.polygons) == 12 and ob.pass_index == 7
    got = np.zeros(len(me.loops) * 2, np.float32)
    me.uv_layers[0].data.foreach_get("uv", got)
    assert np.allclose(got.reshape(-1, 2), uv[m.faces.reshape(-1)])
    img = next(n for n in me.materials[0].node_tree.nodes if n.type == "TEX_IMAGE").image
    assert img.packed_file is not None and tuple(img.size) == (8, 4)
    px = np.zeros(8 * 4 * 4, np.float32)
    img.pixels.foreach_get(px)
    assert np.allclose(px.reshape(4, 8, 4)[-1, :, :3], (1, 0, 0))  # Blender's last row = our top row


def test_mesh_parts_get_their_own_materials():
    """A mesh whose faces carry the prior's parts gets one material per part present (PART_SHADING: glossy glass,
    rough tyres, glowing lamps in their own colour), each face in its part's."""
    m = box_mesh("car", (1, 1, 1))
    names = ("paint", "glass", "tyre", "rim", "headlight", "taillight", "trim")
    parts = np.array([0] * 6 + [1] * 3 + [2, 2, 4], np.int32)  # no rim, taillight or trim faces
    ob = mesh_object_from_numpy(TexturedMesh(m.vertices, m.faces, vertex_colors=m.vertex_colors, name="car",
                                             face_parts=parts, part_names=names, smooth=True))
    smooth = np.zeros(len(ob.data.polygons), bool)
    ob.data.polygons.foreach_get("use_smooth", smooth)
    assert smooth.all()  # a generated car's faces sample a smooth surface (a box stays flat: the default)
    mats = [mt.name for mt in ob.data.materials]
    assert mats == ["car_material_paint", "car_material_glass", "car_material_tyre", "car_material_headlight"]
    idx = np.zeros(len(ob.data.polygons), np.int32)
    ob.data.polygons.foreach_get("material_index", idx)
    assert idx.tolist() == [0] * 6 + [1] * 3 + [2, 2, 3]

    def bsdf(i):
        return next(n for n in ob.data.materials[i].node_tree.nodes if n.type == "BSDF_PRINCIPLED")

    assert bsdf(1).inputs["Roughness"].default_value < 0.1 < 0.8 < bsdf(2).inputs["Roughness"].default_value
    assert bsdf(0).inputs["Coat Weight"].default_value == 1.0
    lamp = bsdf(3)
    assert lamp.inputs["Emission Strength"].default_value > 0 and lamp.inputs["Emission Color"].is_linked  # vertex colour
    with pytest.raises(ValueError, match="face_parts"):
        TexturedMesh(m.vertices, m.faces, face_parts=parts[:-1], part_names=names)
    with pytest.raises(ValueError, match="go together"):
        TexturedMesh(m.vertices, m.faces, face_parts=parts)


def test_a_smooth_mesh_split_at_a_seam_has_one_normal_per_position():
    """UV seams split vertices (xatlas): shaded smooth, both copies of a position still get the same normal."""
    m = box_mesh("seam", (1, 1, 1))
    verts = np.concatenate([m.vertices, m.vertices[:1]])  # vertex 0 copied: the faces after the 6th use the copy
    faces = m.faces.copy()
    later = faces[6:]
    later[later == 0] = len(m.vertices)
    ob = mesh_object_from_numpy(TexturedMesh(verts, faces, vertex_colors=np.full((9, 3), 0.5, np.float32), name="seam",
                                             smooth=True))
    me = ob.data
    normals = np.zeros(len(me.loops) * 3, np.float32)
    me.corner_normals.foreach_get("vector", normals)
    corners = np.zeros(len(me.loops), np.int32)
    me.loops.foreach_get("vertex_index", corners)
    at_corner = normals.reshape(-1, 3)[np.isin(corners, [0, len(m.vertices)])]
    assert (corners == len(m.vertices)).any() and (corners == 0).any()
    np.testing.assert_allclose(at_corner, at_corner[:1].repeat(len(at_corner), 0), atol=2e-4)  # stored compressed
    np.testing.assert_allclose(np.abs(at_corner[0]), np.full(3, 3 ** -0.5), atol=2e-3)  # a cube corner: its diagonal


def test_mesh_with_texture_but_no_uvs_is_a_clear_error():
    m = box_mesh("nouv")
    bad = TexturedMesh(m.vertices, m.faces, texture=np.zeros((2, 2, 3), np.uint8), name="nouv")
    with pytest.raises(BlenderInputError, match="no UVs"):
        mesh_object_from_numpy(bad)


def _box_scene(W=64, H=48):
    K = np.array([[60.0, 0, (W - 1) / 2 + 1.3], [0, 60.0, (H - 1) / 2 - 0.7], [0, 0, 1]])
    cam = Camera("front", K, look_at((0.0, -9.0, 1.6), (0.0, 0.0, 0.7)), W, H)
    objs = [
        SceneObject(0, [-1.2, 0.0, 0.75, 4.0, 1.8, 1.5, 0.4], scale=1.0, mesh=box_mesh("a", (4.0, 1.8, 1.5))),
        SceneObject(1, [2.5, 3.0, 0.75, 4.0, 1.8, 1.5, -0.3], scale=2.0, mesh=box_mesh("b", (2.0, 0.9, 0.75))),
    ]
    return Scene(0, 0.0, [cam], objs)


def test_cycles_passes_mask_and_depth():
    sc = _box_scene()
    built = build_scene(sc)
    add_lighting()
    assert set(built.empties) == {("object", 0, 0), ("object", 0, 1)}
    r = render_passes(samples=4, seed=0)
    assert r.rgb.shape == (48, 64, 3) and r.object_index.shape == (48, 64)
    assert set(np.unique(r.object_index)) == {0, 1, 2}
    # depth: finite exactly on objects, and the front face of object 0 at a plausible distance
    assert np.isinf(r.depth[r.object_index == 0]).all()
    assert np.isfinite(r.depth[r.object_index > 0]).all()
    cam = sc.cameras[0]
    centre_depth = transform_points(cam.T_world_to_cam, sc.objects[0].box[None, :3])[0, 2]
    d0 = r.depth[r.object_index == 1]
    assert centre_depth - 3 < np.median(d0) < centre_depth
    # masks: projected centroid of each box lies inside its mask's bounding box
    for obj in sc.objects:
        pix, _ = project_points(cam.K, cam.T_world_to_cam, obj.box[None, :3])
        u, v = pix[0]
        ys, xs = np.nonzero(r.mask(obj.object_id + 1))
        assert xs.min() - 1 <= u <= xs.max() + 1 and ys.min() - 1 <= v <= ys.max() + 1
    # seeded: bit-identical rerun
    r2 = render_passes(samples=4, seed=0)
    assert np.array_equal(r.rgb, r2.rgb)


def test_exr_reader_roundtrip_codecs(tmp_path):
    build_scene(_box_scene(32, 24))
    sc = bpy.context.scene
    sc.render.engine = "CYCLES"
    sc.cycles.samples = 1
    sc.view_layers[0].use_pass_z = True
    for codec in ("NONE", "ZIP", "ZIPS"):
        ims = sc.render.image_settings
        ims.media_type = "MULTI_LAYER_IMAGE"
        ims.file_format = "OPEN_EXR_MULTILAYER"
        ims.exr_codec = codec
        ims.color_depth = "16" if codec == "ZIPS" else "32"
        sc.render.filepath = str(tmp_path / f"{codec}.exr")
        bpy.ops.render.render(write_still=True)
    chans = [read_exr(tmp_path / f"{c}.exr") for c in ("NONE", "ZIP", "ZIPS")]
    assert np.array_equal(chans[0]["ViewLayer.Depth.Z"], chans[1]["ViewLayer.Depth.Z"])
    assert np.allclose(chans[0]["ViewLayer.Combined.R"], chans[2]["ViewLayer.Combined.R"], atol=2e-3)


def test_run_scene_keyframes_tracks():
    sc0, sc1 = _box_scene(), _box_scene()
    sc1.frame_index, sc1.timestamp = 1, 0.5
    for i, s in enumerate((sc0, sc1)):
        for o in s.objects:
            o.track_id = 10 + o.object_id
            o.box = o.box + np.array([i * 1.0, 0, 0, 0, 0, 0, 0])
    sc1.objects[1].mesh = None  # keeps showing the frame-0 mesh
    built = build_scene([sc0, sc1], boxes=True)
    assert set(built.empties) == {10, 11}
    assert "track_0010" in bpy.data.collections
    e = built.empties[10]
    sc = bpy.context.scene
    sc.frame_set(1)
    assert abs(e.matrix_world.translation.x - (-0.2)) < 1e-5
    assert bpy.context.scene.render.fps == 2
    m0, m1 = built.meshes[10]
    assert m0.hide_render and not m1.hide_render
    assert not built.meshes[11][0].hide_render


def test_script_args():
    assert script_args(["blender", "-b", "--python", "x.py", "--", "--a", "1"]) == ["--a", "1"]
    assert script_args(["x.py", "--a", "1"]) == ["--a", "1"]


def test_cycles_agrees_with_diffrender_and_the_check_is_sensitive():
    pytest.importorskip("torch")
    pytest.importorskip("diffrender")
    from blinr.blender.agreement import diffrender_object_map, mask_agreement

    sc = _box_scene()
    build_scene(sc)
    r = render_passes(samples=1, seed=0)
    cam = sc.cameras[0]
    obj, depth = diffrender_object_map(sc, cam)
    per = mask_agreement(r.object_index, obj, [1, 2])
    assert min(v["iou"] for v in per.values()) >= 0.97
    assert max(v["centroid_err_px"] for v in per.values()) <= 0.5
    both = (r.object_index > 0) & (obj == r.object_index)
    assert np.abs(r.depth[both] - depth[both]).max() < 1e-3
    # a principal point off by one pixel is seen by the same check
    shifted = Camera(cam.name, cam.K + np.array([[0, 0, 1.0], [0, 0, 0], [0, 0, 0]]), cam.T_world_to_cam, cam.width, cam.height)
    obj2, _ = diffrender_object_map(sc, shifted)
    per2 = mask_agreement(r.object_index, obj2, [1, 2])
    assert all(abs(v["centroid_err_px"] - 1.0) < 0.3 for v in per2.values())


def test_active_camera_sets_the_render_settings():
    sc = _box_scene()
    K2 = np.array([[50.0, 0, 20.0], [0, 40.0, 30.0], [0, 0, 1]])
    sc.cameras.append(Camera("side", K2, look_at((-9.0, -3.0, 2.0), (0.0, 0.0, 0.7)), 40, 56))
    built = build_scene(sc, camera="side")
    s = bpy.context.scene
    assert s.camera is built.cameras["side"] and (s.render.resolution_x, s.render.resolution_y) == (40, 56)
    pts = np.array([[0.0, 0.0, 0.7], [1.0, 0.5, 1.2], [-1.0, -0.5, 0.2]])
    ours, _ = blender_project(s, s.camera, pts)
    ref, _ = project_points(K2, sc.cameras[1].T_world_to_cam, pts)
    assert np.abs(ours - ref).max() < 0.05


def test_glb_from_the_prior_exporter_loads_unchanged(tmp_path):
    export = pytest.importorskip("blinr.prior.export")
    from blinr.blender.runs import load_glb_mesh

    b = box_mesh("b", (0.9, 0.4, 0.3))
    rng = np.random.default_rng(0)
    tex = (rng.random((16, 16, 3)) * 255).astype(np.uint8)
    m = TexturedMesh(b.vertices, b.faces, uvs=rng.random((8, 2)).astype(np.float32), texture=tex, name="b")
    export.write_glb(m, tmp_path / "m.glb")
    r = load_glb_mesh(tmp_path / "m.glb", "m")
    assert np.array_equal(r.vertices, m.vertices) and np.array_equal(r.faces, m.faces)  # no y-up conversion either way
    assert np.abs(r.uvs - m.uvs).max() < 1e-6 and np.array_equal(r.texture, tex)
