"""Tracking replays: a run folder -> an animated Blender scene (track-coloured meshes and box
wireframes, track ids as text labels), rendered with Cycles to a PNG sequence and an MP4, optionally
over the camera photos, and saved as a .blend.

Headless::

    python -m blinr.blender.replay RUN --out DIR [--camera NAME|all --samples 8 --scale 50 --photos]
    blender -b --python blinr/blender/replay.py -- RUN --out DIR ...
"""

from __future__ import annotations

if __name__ == "__main__" and not __package__:  # blender -b --python blinr/blender/replay.py -- ...
    import pathlib
    import sys

    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2]))

import argparse  # noqa: E402
import sys  # noqa: E402
from collections.abc import Sequence  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from blinr.blender.util import BlenderInputError, run_job  # noqa: E402


def _add_labels(built, run, scene, camera_obj):
    """A text label (track id) per track, above its box, facing the camera, keyframed with the track: for the
    .blend's viewport. Renders get flat labels drawn on the image instead (:func:`draw_labels`): in the box's
    colour (Cycles' view transform turns bright emissive text pale) and kept inside the image."""
    import bpy

    from blinr.blender.mesh import flat_material
    from blinr.blender.scene import track_color

    labels = {}
    for key, empty in built.empties.items():
        if isinstance(key, tuple):
            continue
        curve = bpy.data.curves.new(f"label_{key:04d}", type="FONT")
        curve.body = str(key)
        curve.align_x = "CENTER"
        curve.size = 1.2
        curve.extrude = 0.02
        ob = bpy.data.objects.new(f"track_{key:04d}_label", curve)
        empty.users_collection[0].objects.link(ob)
        curve.materials.append(flat_material(f"label_{key:04d}_mat", track_color(key), emission=4.0))
        if camera_obj is not None:
            con = ob.constraints.new("TRACK_TO")
            con.target = camera_obj
            con.track_axis = "TRACK_Z"
            con.up_axis = "UP_Y"
        labels[key] = ob
    for s in run.scenes:
        present = {o.track_id: o for o in s.objects}
        for key, ob in labels.items():
            o = present.get(key)
            if o is not None:
                ob.location = (float(o.box[0]), float(o.box[1]), float(o.box[2] + o.box[5] / 2 + 0.4))
                ob.keyframe_insert("location", frame=s.frame_index)
            ob.hide_viewport = o is None
            ob.hide_render = True
            ob.keyframe_insert("hide_viewport", frame=s.frame_index)
    return labels


def draw_labels(rgb: np.ndarray, frame, camera, lost: set[int] = frozenset()) -> np.ndarray:
    """Each track's id over its box in the rendered image ``rgb`` (in place) of ``frame`` (a :class:`blinr.scene.Scene`)
    seen by ``camera`` (a :class:`blinr.scene.Camera`; the image may be a scaled render of it): in the track's
    colour (:func:`blinr.blender.scene.track_color`, the box's), inside the image; small for a lost track."""
    from blinr.blender.scene import track_color
    from blinr.frames import box7_corners, project_points
    from blinr.overlay import put_label

    k = rgb.shape[1] / camera.width
    for o in frame.objects:
        if o.track_id is None:
            continue
        uv, z = project_points(camera.K, camera.T_world_to_cam, box7_corners(o.box[None])[0])
        uv = uv[z > 0.5] * k
        if not len(uv) or uv[:, 0].max() < 0 or uv[:, 0].min() > rgb.shape[1] or uv[:, 1].max() < 0 \
                or uv[:, 1].min() > rgb.shape[0]:
            continue  # behind the camera or outside the image
        colour = tuple(int(round(255 * c)) for c in track_color(o.track_id)[:3])
        scale = max(0.4, rgb.shape[0] / 600) * (0.6 if o.track_id in lost else 1.0)
        put_label(rgb, str(o.track_id), (uv[:, 0].mean(), uv[:, 1].min() - 4), colour, scale)
    return rgb


def _style_states(built, run, labels) -> None:
    """Make each frame's track state visible: a lost track (a prediction, no detection matched) is
    drawn with a thin box and a small label, a tracked/new one with a thick box."""
    import bpy

    prefs = bpy.context.preferences.edit
    old = prefs.keyframe_new_interpolation_type
    prefs.keyframe_new_interpolation_type = "CONSTANT"
    try:
        for fi, rec in run.records.items():
            for t in rec["tracks"]:
                tid = int(t["track_id"])
                lost = t.get("state") in ("lost", "removed")
                box = built.boxes.get(tid)
                if box is not None and box.modifiers.get("wire") is not None:
                    mod = box.modifiers["wire"]
                    if "blinr_thickness" not in box:
                        box["blinr_thickness"] = mod.thickness
                    mod.thickness = box["blinr_thickness"] * (0.35 if lost else 1.0)
                    box.keyframe_insert('modifiers["wire"].thickness', frame=fi)
                lab = labels.get(tid)
                if lab is not None:  # the .blend's label; renders draw theirs (draw_labels)
                    lab.scale = (0.6,) * 3 if lost else (1.0,) * 3
                    lab.keyframe_insert("scale", frame=fi)
    finally:
        prefs.keyframe_new_interpolation_type = old


def _photo(cam, width, height):
    import cv2

    if cam is None or cam.image_path is None:
        return None
    img = cv2.imread(str(cam.image_path), cv2.IMREAD_COLOR)
    if img is None:
        return None
    img = img[:, :, ::-1]
    if img.shape[:2] != (height, width):
        img = cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)
    return img


def _hud(img: np.ndarray, text: str) -> np.ndarray:
    import cv2

    out = np.ascontiguousarray(img.copy())
    scale = max(0.35, img.shape[0] / 500)
    cv2.putText(out, text, (6, int(18 * scale / 0.5)), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(out, text, (6, int(18 * scale / 0.5)), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def render_replay(run_path, out_dir, *, camera: str | None = None, samples: int = 8, resolution_percentage: int = 100,
                  meshes: bool = True, boxes: bool = True, labels: bool = True, photos: bool = False, ground: bool | None = None,
                  seed: int = 0, threads: int | None = None, max_frames: int | None = None, reset: bool = True,
                  save_blend: bool = True, track_colors: bool = False, generate: bool = False,
                  photo_textures: bool = False) -> dict:
    """Render the replay of ``run_path`` into ``out_dir``: ``frames/NNNNNN.png``, ``replay.mp4``,
    ``replay.blend``. ``photos``: composite over each frame's camera photo (and show it as the
    camera background in the .blend); ``ground``: add a ground plane (default: when not over photos);
    ``track_colors``: paint the fitted meshes in their track colour instead of their texture;
    ``generate``: make meshes from the fitted latents (through the prior) where no GLB was stored;
    ``photo_textures``: a track drawn with one mesh (its joint fit's) gets the texture of its photos
    (:func:`blinr.blender.runs.bake_track_textures`).
    Returns ``{"frames": [png], "mp4": path, "blend": path or None, "problems": [...]}``."""
    from blinr.overlay import write_mp4

    out_dir = Path(out_dir)
    rp = _prepare(run_path, camera=camera, meshes=meshes, boxes=boxes, labels=labels, photos=photos, ground=ground,
                  max_frames=max_frames, reset=reset, track_colors=track_colors, generate=generate,
                  photo_textures=photo_textures)
    rp.scene.render.resolution_percentage = int(resolution_percentage)
    pngs = _render_frames(rp, rp.scene.camera.name, out_dir / "frames", samples, seed, threads, photos)
    mp4 = write_mp4(_read_back(pngs), out_dir / "replay.mp4", fps=float(rp.scene.render.fps))
    blend = _save_blend(rp, out_dir / "replay.blend", photos) if save_blend else None
    return {"frames": pngs, "mp4": mp4, "blend": blend, "problems": rp.run.problems}


def render_replay_cameras(run_path, out_dir, cameras: Sequence[str] | None = None, *, samples: int = 8,
                          resolution_percentage: int = 100, photos: bool = False, seed: int = 0, threads: int | None = None,
                          save_blend: bool = True, **prepare) -> dict:
    """The replay from every camera of the run (or ``cameras``), on one scene built once: each camera's frames
    in ``out_dir/cameras/<name>/frames/``, one mosaic per frame in nuScenes' layout in ``out_dir/frames/``,
    ``out_dir/replay.mp4`` of the mosaics and ``out_dir/replay.blend`` (the first camera active).
    ``prepare``: the scene options of :func:`render_replay`. Returns its dict, with ``cameras``."""
    import cv2

    from blinr.blender.scene import set_active_camera
    from blinr.io import atomic_write_bytes
    from blinr.overlay import tile_cameras, write_mp4

    out_dir = Path(out_dir)
    rp = _prepare(run_path, camera=None, photos=photos, **prepare)
    rp.scene.render.resolution_percentage = int(resolution_percentage)
    names = list(cameras) if cameras else list(rp.built.cameras)
    per_cam = {}
    for name in names:
        cam_obj = set_active_camera(rp.built, rp.run.scenes, name)
        for lab in rp.labels.values():  # the labels face the camera that renders
            for con in lab.constraints:
                con.target = cam_obj
        per_cam[name] = {p.name: p for p in _render_frames(rp, name, out_dir / "cameras" / name / "frames", samples, seed,
                                                             threads, photos)}
    pngs = []
    for frame_png in per_cam[names[0]]:
        views = [(n, cv2.imread(str(per_cam[n][frame_png]), cv2.IMREAD_COLOR)[:, :, ::-1])
                 for n in names if frame_png in per_cam[n]]
        _, buf = cv2.imencode(".png", np.ascontiguousarray(tile_cameras(views)[:, :, ::-1]))
        pngs.append(atomic_write_bytes(out_dir / "frames" / frame_png, buf.tobytes()))
    mp4 = write_mp4(_read_back(pngs), out_dir / "replay.mp4", fps=float(rp.scene.render.fps))
    blend = None
    if save_blend:
        cam_obj = set_active_camera(rp.built, rp.run.scenes, names[0])
        for lab in rp.labels.values():
            for con in lab.constraints:
                con.target = cam_obj
        blend = _save_blend(rp, out_dir / "replay.blend", photos)
    return {"frames": pngs, "mp4": mp4, "blend": blend, "problems": rp.run.problems, "cameras": names}


@dataclass
class _Prepared:
    scene: object
    built: object
    run: object
    labels: dict


def _prepare(run_path, *, camera, meshes: bool = True, boxes: bool = True, labels: bool = True, photos: bool = False,
             ground: bool | None = None, max_frames: int | None = None, reset: bool = True, track_colors: bool = False,
             generate: bool = False, photo_textures: bool = False) -> _Prepared:
    """Load the run and build its animated scene once: meshes, boxes, labels, state styles, lights, ground."""
    import bpy

    from blinr.blender.runs import load_run
    from blinr.blender.scene import add_ground_plane, add_lighting, build_scene
    from blinr.blender.util import reset_blender

    frames = None
    run = load_run(run_path, meshes=False)
    if max_frames is not None:
        frames = run.frame_indices[: int(max_frames)]
    run = load_run(run_path, meshes=meshes, frames=frames)
    if meshes and generate:
        from blinr.blender.runs import generate_meshes

        generate_meshes(run.scenes, run.problems, prior=run.prior_spec)
    elif meshes:
        bare = sum(o.mesh is None and o.w_shape is not None for s in run.scenes for o in s.objects)
        if bare:
            run.problems.append(f"{bare} fitted object(s) have latents but no stored mesh (blinr track stores none): drawn "
                                "as boxes only; --generate draws the fitted cars from their latents (about 3 s a car)")
    if meshes and photo_textures:
        from blinr.blender.runs import bake_track_textures

        bake_track_textures(run.scenes, run.problems)
    if reset:
        reset_blender()
        scene = bpy.context.scene
    else:  # inside a user's session: a scene of its own, so the user's scene is left as it was
        old = bpy.data.scenes.get("blinr_replay")
        if old is not None:
            bpy.data.scenes.remove(old)
        scene = bpy.data.scenes.new("blinr_replay")
    built = build_scene(run.scenes, meshes=meshes, boxes=boxes, track_colors=track_colors, camera=camera, scene=scene,
                        root_name="blinr" if reset else "blinr_replay")
    if scene.camera is None:
        raise BlenderInputError(f"{run_path}: the frame records have no cameras to render from")
    add_lighting(scene)
    if ground if ground is not None else not photos:
        add_ground_plane(scene, z=_ground_z(run))
    label_objs = _add_labels(built, run, scene, scene.camera) if labels else {}
    _style_states(built, run, label_objs)
    scene.render.film_transparent = bool(photos)
    return _Prepared(scene=scene, built=built, run=run, labels=label_objs)


def _render_frames(rp: _Prepared, cam_name: str, fdir: Path, samples: int, seed: int, threads: int | None,
                   photos: bool) -> list[Path]:
    """Render every frame from the active camera ``cam_name`` into ``fdir`` (over its photos with ``photos``),
    with a line of text: frame index, tracks, lost."""
    import cv2

    from blinr.blender.render import render_png

    pngs = []
    for s in rp.run.scenes:
        p = fdir / f"{s.frame_index:06d}.png"
        render_png(p, rp.scene, samples=samples, seed=seed, frame=s.frame_index, threads=threads, transparent=bool(photos))
        img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        rgb = img[:, :, 2::-1] if img.shape[2] >= 3 else img
        if photos:
            bg = _photo(next((c for c in s.cameras if c.name == cam_name), None), img.shape[1], img.shape[0])
            if bg is None:
                bg = np.full_like(rgb, 40)
                rp.run.problems.append(f"frame {s.frame_index}: no photo for camera {cam_name!r}")
            a = img[:, :, 3:4].astype(np.float32) / 255.0 if img.shape[2] == 4 else 1.0
            rgb = (rgb.astype(np.float32) * a + bg.astype(np.float32) * (1 - a) + 0.5).astype(np.uint8)
        tracks = rp.run.records[s.frame_index]["tracks"]
        states = [t.get("state", "") for t in tracks]
        n_ok = sum(st in ("tracked", "new") for st in states)
        cam = next((c for c in s.cameras if c.name == cam_name), None)
        if rp.labels and cam is not None:
            rgb = draw_labels(np.ascontiguousarray(rgb), s, cam, {int(t["track_id"]) for t in tracks
                                                                   if t.get("state") in ("lost", "removed")})
        rgb = _hud(rgb, f"frame {s.frame_index}  tracks {n_ok}  lost {len(states) - n_ok}")
        cv2.imwrite(str(p), rgb[:, :, ::-1])
        pngs.append(p)
    return pngs


def _read_back(pngs: Sequence[Path]):
    """The frames as RGB, read back from the (lossless) PNGs one at a time: holding every frame for the MP4
    grew the process by one image per frame."""
    import cv2

    return (np.ascontiguousarray(cv2.imread(str(p), cv2.IMREAD_COLOR)[:, :, ::-1]) for p in pngs)


def _save_blend(rp: _Prepared, path: Path, photos: bool) -> Path:
    """The animated scene as a .blend (the active camera shows each frame's photo behind it with ``photos``)."""
    import bpy

    if photos:
        _camera_backgrounds(rp.scene.camera, rp.run, rp.scene.camera.name)
    rp.scene.frame_set(rp.scene.frame_start)
    path.parent.mkdir(parents=True, exist_ok=True)
    bpy.ops.wm.save_as_mainfile(filepath=str(path), check_existing=False, compress=True)
    return path


def _ground_z(run) -> float:
    zs = [float(o.box[2] - o.box[5] / 2) for s in run.scenes for o in s.objects]
    return float(np.median(zs)) if zs else 0.0


def _camera_backgrounds(cam_obj, run, cam_name):
    """The photos behind the camera in the viewport: one background image per frame, shown only on
    its frame (alpha keyed, constant), packed into the .blend."""
    import bpy

    cam_obj.data.show_background_images = True
    prefs = bpy.context.preferences.edit
    old = prefs.keyframe_new_interpolation_type
    prefs.keyframe_new_interpolation_type = "CONSTANT"
    try:
        frames = [s.frame_index for s in run.scenes]
        for s in run.scenes:
            cam = next((c for c in s.cameras if c.name == cam_name), None)
            if cam is None or cam.image_path is None or not Path(cam.image_path).is_file():
                continue
            img = bpy.data.images.load(str(cam.image_path), check_existing=True)
            img.pack()
            bg = cam_obj.data.background_images.new()
            bg.image = img
            bg.display_depth = "BACK"
            for fi in frames:
                bg.alpha = 1.0 if fi == s.frame_index else 0.0
                bg.keyframe_insert("alpha", frame=fi)
    finally:
        prefs.keyframe_new_interpolation_type = old


def add_arguments(ap: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The job's options (shared by ``python -m blinr.blender.replay`` and ``blinr blender replay``)."""
    ap.add_argument("run", type=Path, help="run folder (run.json, frames/)")
    ap.add_argument("--out", type=Path, required=True, help="output folder (frames/*.png, replay.mp4, replay.blend)")
    ap.add_argument("--camera", default=None, help="camera to render from (default: the first; 'all': every camera, as a mosaic)")
    ap.add_argument("--samples", type=int, default=8, help="Cycles samples per pixel")
    ap.add_argument("--scale", type=int, default=50, help="resolution percentage of the camera's image (100: full size, "
                    "about 4x the time)")
    ap.add_argument("--photos", action="store_true", help="composite over the camera photos")
    ap.add_argument("--no-meshes", action="store_true", help="boxes and labels only")
    ap.add_argument("--track-colors", action="store_true", help="paint fitted meshes in their track colour, not their texture")
    ap.add_argument("--generate", action="store_true", help="draw the fitted cars: meshes from the fitted latents (the prior) "
                    "where no GLB was stored, as in runs of blinr track (about 3 s a car); without it those are boxes only")
    ap.add_argument("--photo-textures", action="store_true", help="texture each track drawn with one mesh (its joint "
                    "fit's, with --generate) from its photos: every camera of every frame, the other cars (meshes or "
                    "boxes) as occluders")
    ap.add_argument("--max-frames", type=int, default=None, help="render only the first N frames (default all)")
    ap.add_argument("--threads", type=int, default=None, help="render threads (default: Blender's, all cores)")
    return ap


def run_args(args: argparse.Namespace) -> int:
    kwargs = dict(samples=args.samples, resolution_percentage=args.scale, photos=args.photos, meshes=not args.no_meshes,
                  max_frames=args.max_frames, threads=args.threads, track_colors=args.track_colors, generate=args.generate,
                  photo_textures=args.photo_textures)
    if args.camera == "all":
        out = render_replay_cameras(args.run, args.out, **kwargs)
    else:
        out = render_replay(args.run, args.out, camera=args.camera, **kwargs)
    for p in out["problems"]:
        print(f"blinr: warning: {p}", file=sys.stderr)
    print(f"replay: {len(out['frames'])} frames -> {out['mp4']} ({out['blend']})")
    return 0


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="blinr.blender.replay", description="Render a tracking replay of a blinr run folder.")
    return run_args(add_arguments(ap).parse_args(argv))


if __name__ == "__main__":
    sys.exit(run_job(main))
