"""The object-centric scene graph of one frame or a whole run, in Blender.

Layout (all under a ``blinr`` collection):

- ``cameras``: one Blender camera per camera name (:func:`blinr.blender.camera.opencv_to_blender_camera`),
  keyframed over frames when it moves;
- ``track_0003`` ...: a collection per track holding one empty (``track_0003``) that carries the
  object's pose and scale (location = box centre, rotation = yaw about z, uniform scale = the prior's
  canonical -> metres scale) keyframed over the frames the track lives in, and as its children the
  fitted textured meshes (one per frame that has one, each shown while it is the newest) and
  optionally a box wireframe;
- ``objects``: objects with no track id (a single fitted frame), one empty + mesh each.

Visibility is keyframed on the children (``hide_render``/``hide_viewport``); keys are constant
(no interpolation between frames). ``pass_index`` of each mesh = 1 + track id (or object id):
the object-index pass of :mod:`blinr.blender.render` reads it back.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from blinr.blender.camera import camera_settings, opencv_to_blender_camera
from blinr.blender.mesh import flat_material, mesh_object_from_numpy, wireframe_box_object
from blinr.blender.timeline import object_key, replay_timeline
from blinr.scene import Scene

TRACK_COLORS = np.array(
    [[0.90, 0.10, 0.10], [0.10, 0.55, 0.95], [0.10, 0.80, 0.25], [0.95, 0.70, 0.05], [0.70, 0.20, 0.90],
     [0.05, 0.80, 0.80], [0.95, 0.45, 0.10], [0.55, 0.85, 0.10], [0.95, 0.25, 0.60], [0.40, 0.40, 0.95]]
)


def track_color(track_id: int) -> tuple[float, float, float, float]:
    c = TRACK_COLORS[int(track_id) % len(TRACK_COLORS)]
    return (float(c[0]), float(c[1]), float(c[2]), 1.0)


@dataclass
class BuiltScene:
    """What :func:`build_scene` made: the Blender scene, camera objects by name, the empty of each
    track (key ``track id``) or untracked object (key ``("object", frame, object id)``), and mesh
    and box children per empty."""

    scene: object
    cameras: dict = field(default_factory=dict)
    empties: dict = field(default_factory=dict)
    meshes: dict = field(default_factory=dict)
    boxes: dict = field(default_factory=dict)
    frames: list[int] = field(default_factory=list)


def _child_collection(parent, name: str):
    import bpy

    col = bpy.data.collections.get(name)
    if col is None:
        col = bpy.data.collections.new(name)
    if col.name not in parent.children:
        parent.children.link(col)
    return col


def _set_visible(ob, visible: bool, frame: int | None) -> None:
    ob.hide_render = not visible
    ob.hide_viewport = not visible
    if frame is not None:
        ob.keyframe_insert("hide_render", frame=frame)
        ob.keyframe_insert("hide_viewport", frame=frame)


def build_scene(frames: list[Scene] | Scene, *, meshes: bool = True, boxes: bool = False, track_colors: bool = False,
                camera: str | None = None, index_by: str = "auto", scene=None, root_name: str = "blinr") -> BuiltScene:
    """Build the scene graph of ``frames`` (one :class:`blinr.scene.Scene` or a list in time order)
    into ``scene`` (default: the context scene). Blender frame number = ``frame_index``.

    ``meshes``: import each object's ``mesh`` (TexturedMesh in the canonical frame) as a child of its
    empty; ``boxes``: add a box wireframe child per object (the replay look); ``track_colors``: give
    meshes a flat track-coloured material instead of their texture. ``camera`` picks the active
    camera (default: the first). ``index_by`` = "track", "object" or "auto" (track id if set)."""
    import bpy

    frames = [frames] if isinstance(frames, Scene) else list(frames)
    if not frames:
        raise ValueError("build_scene: no frames")
    scene = scene or bpy.context.scene
    prefs = bpy.context.preferences.edit
    old_interp = prefs.keyframe_new_interpolation_type
    prefs.keyframe_new_interpolation_type = "CONSTANT"
    try:
        return _build(frames, scene, meshes, boxes, track_colors, camera, index_by, root_name)
    finally:
        prefs.keyframe_new_interpolation_type = old_interp


def set_active_camera(built: BuiltScene, frames, name: str):
    """Render from camera ``name`` of ``built``: it becomes the scene's camera and the render resolution and
    pixel aspect follow its intrinsics (``frames``: the scenes the cameras came from). Returns the camera."""
    if name not in built.cameras:
        raise KeyError(f"no camera named {name!r} (have {sorted(built.cameras)})")
    scene = built.scene
    scene.camera = built.cameras[name]
    c0 = next(c for f in frames for c in f.cameras if c.name == name)
    st = camera_settings(c0.K, c0.width, c0.height, c0.name)
    r = scene.render
    r.resolution_x, r.resolution_y = st["resolution_x"], st["resolution_y"]
    r.pixel_aspect_x, r.pixel_aspect_y = st["pixel_aspect_x"], st["pixel_aspect_y"]
    return scene.camera


def _build(frames, scene, meshes, boxes, track_colors, camera, index_by, root_name) -> BuiltScene:

    tl = replay_timeline(frames, index_by)  # every decision over time, made bpy-free (blinr.blender.timeline)
    animated = tl.animated
    clear_built(root_name)
    root = _child_collection(scene.collection, root_name)
    sub = (lambda n: n) if root_name == "blinr" else (lambda n: f"{root_name}.{n}")  # names are global in bpy.data
    cam_col = _child_collection(root, sub("cameras"))
    out = BuiltScene(scene=scene, frames=tl.frames)
    scene.frame_start = frames[0].frame_index
    scene.frame_end = frames[-1].frame_index
    if animated:
        scene.render.fps = tl.fps
    # cameras
    for f in frames:
        for cam in f.cameras:
            obj = out.cameras.get(cam.name)
            if obj is None:
                obj = opencv_to_blender_camera(cam.K, cam.T_world_to_cam, cam.width, cam.height, scene=scene, name=cam.name,
                                               frame=f.frame_index if animated else None)
                scene.collection.objects.unlink(obj)
                cam_col.objects.link(obj)
                out.cameras[cam.name] = obj
            else:
                opencv_to_blender_camera(cam.K, cam.T_world_to_cam, cam.width, cam.height, scene=scene, cam_obj=obj,
                                         frame=f.frame_index if animated else None)
    if out.cameras:
        set_active_camera(out, frames, camera or next(iter(out.cameras)))
    objects_at = {(f.frame_index, object_key(f, o)): o for f in frames for o in f.objects}
    for k in tl.keys:
        _build_key(k, tl, root, sub, out, objects_at, meshes, boxes, track_colors)
    scene.frame_set(scene.frame_start)
    return out


def _build_key(k, tl, root, sub, out: BuiltScene, objects_at: dict, meshes: bool, boxes: bool, track_colors: bool) -> None:
    """One object key's empty (keyed poses), its meshes (each visible while the timeline shows it) and box."""
    import bpy

    animated = tl.animated
    col = _child_collection(root, sub(k.name) if k.tracked else sub("objects"))
    empty = bpy.data.objects.new(k.name, None)
    empty.empty_display_type = "CUBE"
    empty.empty_display_size = 0.5
    col.objects.link(empty)
    empty["blinr_track_id"] = int(k.key) if k.tracked else -1
    empty["blinr_object_id"] = int(k.first.object_id)
    empty["blinr_label"] = k.first.label
    out.empties[k.key] = empty
    for fi, centre, yaw, scale in k.poses:
        empty.location = [float(v) for v in centre]
        empty.rotation_euler = (0.0, 0.0, yaw)
        empty.scale = (scale,) * 3
        if animated:
            empty.keyframe_insert("location", frame=fi)
            empty.keyframe_insert("rotation_euler", frame=fi)
            empty.keyframe_insert("scale", frame=fi)
    mat = flat_material(f"{k.name}_color", track_color(k.color_id), roughness=0.5) if (track_colors or boxes) else None
    if meshes:
        made = {}
        for fi in k.mesh_frames:
            ob = mesh_object_from_numpy(objects_at[(fi, k.key)].mesh, f"{k.name}_mesh_f{fi:06d}", collection=col, parent=empty,
                                        pass_index=k.pass_index)
            if track_colors:
                ob.data.materials.clear()
                ob.data.materials.append(mat)
            made[fi] = ob
            out.meshes.setdefault(k.key, []).append(ob)
        if animated:
            for mesh_frame, ob in made.items():
                for fi in tl.frames:
                    _set_visible(ob, k.shown.get(fi) == mesh_frame, fi)
    if boxes:
        s = float(k.first.scale)
        box = wireframe_box_object(f"{k.name}_box", collection=col, parent=empty, thickness=0.06 / s, material=mat)
        box.scale = tuple(float(v) / s for v in k.first.box[3:6])
        box.pass_index = k.pass_index
        out.boxes[k.key] = box
        if animated:
            for fi in tl.frames:
                _set_visible(box, fi in k.present, fi)


def clear_built(root_name: str = "blinr") -> None:
    """Remove what an earlier :func:`build_scene` made under ``root_name`` (objects and collections)."""
    import bpy

    root = bpy.data.collections.get(root_name)
    if root is None:
        return
    for ob in list(root.all_objects):
        bpy.data.objects.remove(ob, do_unlink=True)
    for col in list(root.children_recursive):
        bpy.data.collections.remove(col)
    bpy.data.collections.remove(root)


def add_ground_plane(scene=None, size: float = 200.0, z: float = 0.0, color=(0.35, 0.35, 0.35, 1.0), name: str = "ground"):
    """A large horizontal plane at height ``z`` (pass index 0)."""
    import bpy

    from blinr.blender.mesh import flat_material

    scene = scene or bpy.context.scene
    s = size / 2
    me = bpy.data.meshes.new(name)
    me.from_pydata([(-s, -s, z), (s, -s, z), (s, s, z), (-s, s, z)], [], [(0, 1, 2, 3)])
    me.update()
    me.materials.append(flat_material(f"{name}_material", color, roughness=0.9))
    ob = bpy.data.objects.new(name, me)
    scene.collection.objects.link(ob)
    return ob


def add_lighting(scene=None, *, sun_direction=(0.3, -0.4, -1.0), sun_strength: float = 3.0, sun_color=(1.0, 0.97, 0.9),
                 sky_color=(0.55, 0.65, 0.8), sky_strength: float = 0.6):
    """A sun and a uniform sky (world background colour); returns the sun object."""
    import bpy
    from mathutils import Vector

    scene = scene or bpy.context.scene
    world = scene.world or bpy.data.worlds.new("world")
    scene.world = world
    if world.node_tree is None:  # Blender < 5.0
        world.use_nodes = True
    bg = next(n for n in world.node_tree.nodes if n.type == "BACKGROUND")
    bg.inputs["Color"].default_value = (*sky_color, 1.0)
    bg.inputs["Strength"].default_value = sky_strength
    light = bpy.data.lights.new("sun", "SUN")
    light.energy = sun_strength
    light.color = sun_color
    sun = bpy.data.objects.new("sun", light)
    scene.collection.objects.link(sun)
    sun.rotation_euler = Vector([-v for v in sun_direction]).to_track_quat("Z", "Y").to_euler()
    return sun
