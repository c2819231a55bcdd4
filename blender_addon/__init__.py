"""blinr add-on (Blender >= 4.2 extension): a sidebar panel in the 3D view (tab "blinr") to open a
run folder, build its scene, scrub frames, read the explanation of the selected object (losses,
matched track, each affinity term, latent distance), fit the current frame (modal, with progress
and cancel) and render a replay.

The add-on needs the ``blinr`` package: installed in Blender's Python, or a checkout whose path is
set in the add-on's preferences. Heavy imports (blinr, torch) happen inside operators only.
"""

from __future__ import annotations

import sys

import bpy
from bpy.props import BoolProperty, IntProperty, PointerProperty, StringProperty

_RUNS: dict = {}  # run path -> blinr.blender.runs.LoadedRun (records only), for the panel
_PREVIEWS: dict = {}  # "patches": a bpy.utils.previews collection of the explanation's patch images


def _prefs(context):
    addon = context.preferences.addons.get(__package__)
    return addon.preferences if addon else None


MISSING_BLINR = ("blinr is not importable in Blender's Python ({exc}): install it there "
                 "(<blender's python> -m pip install -e <checkout>) or set 'blinr checkout' in the add-on's preferences")


def _import_blinr(context):
    """Import blinr.blender, adding the checkout path from the preferences when needed; an ImportError
    saying what to do when blinr (or one of its dependencies) is not importable."""
    prefs = _prefs(context)
    if prefs is not None and prefs.blinr_path and bpy.path.abspath(prefs.blinr_path) not in sys.path:
        sys.path.insert(0, bpy.path.abspath(prefs.blinr_path))
    try:
        import blinr.blender.runs  # noqa: F401
    except ImportError as exc:
        raise ImportError(MISSING_BLINR.format(exc=exc)) from exc
    return sys.modules["blinr.blender.runs"]


def blinr_problem(context) -> str | None:
    """What keeps the panel from working (blinr not importable), or None; shown at the panel's top."""
    try:
        _import_blinr(context)
    except ImportError as exc:
        return str(exc)
    return None


def _loaded_run(context, reload: bool = False):
    runs = _import_blinr(context)
    path = bpy.path.abspath(context.scene.blinr.run_path)
    if reload or path not in _RUNS:
        _RUNS[path] = runs.load_run(path, meshes=False)
    return _RUNS[path]


def _error(op, exc) -> set:
    op.report({"ERROR"}, str(exc))
    print(f"blinr: error: {exc}", file=sys.stderr)
    return {"CANCELLED"}


def _bad_input_types():
    try:
        from blinr.blender.util import BlenderInputError
    except ImportError:
        return (OSError, ValueError, KeyError)
    return (BlenderInputError, OSError, ValueError, KeyError)


def _selected_track(context):
    ob = context.active_object
    while ob is not None:
        if "blinr_track_id" in ob:
            return int(ob["blinr_track_id"])
        ob = ob.parent
    return None


class BlinrPreferences(bpy.types.AddonPreferences):
    bl_idname = __package__

    blinr_path: StringProperty(name="blinr checkout", subtype="DIR_PATH",
                               description="Folder holding the blinr package, if it is not installed in Blender's Python")

    def draw(self, context):
        self.layout.prop(self, "blinr_path")


class BlinrSceneSettings(bpy.types.PropertyGroup):
    run_path: StringProperty(name="Run folder", subtype="DIR_PATH", description="A blinr run folder (run.json, frames/)")
    meshes: BoolProperty(name="Meshes", default=True, description="Import the fitted meshes")
    boxes: BoolProperty(name="Boxes", default=True, description="Add track-coloured box wireframes")
    generate: BoolProperty(name="From latents", default=False,
                           description="Meshes from the fitted latents (the prior) where the run stored none (loads torch)")
    photo_textures: BoolProperty(name="Photo textures", default=False,
                                 description="Texture each track drawn with one mesh (its joint fit's, From latents) from its "
                                 "photos (with Meshes; loads torch)")
    replay_dir: StringProperty(name="Replay output", subtype="DIR_PATH", default="//replay")
    replay_samples: IntProperty(name="Samples", default=8, min=1, max=4096)
    replay_scale: IntProperty(name="Resolution %", default=50, min=1, max=100)
    fit_progress: bpy.props.FloatProperty(name="Fit progress", default=0.0, min=0.0, max=1.0, subtype="FACTOR")
    fit_message: StringProperty(name="Fit status", default="")
    cancel_requested: BoolProperty(name="Cancel fit", default=False)


class BLINR_OT_open_run(bpy.types.Operator):
    """Open a blinr run folder"""

    bl_idname = "blinr.open_run"
    bl_label = "Open Run Folder"
    directory: StringProperty(subtype="DIR_PATH")

    def invoke(self, context, event):
        if bpy.app.background:
            return self.execute(context)
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        if self.directory:
            context.scene.blinr.run_path = self.directory
        try:
            run = _loaded_run(context, reload=True)
        except _bad_input_types() as exc:
            return _error(self, exc)
        idx = run.frame_indices
        self.report({"INFO"}, f"run {run.meta.get('sequence') or run.path.name}: {len(idx)} frames ({idx[0]}..{idx[-1]})")
        return {"FINISHED"}


class BLINR_OT_build_scene(bpy.types.Operator):
    """Build the run's object-centric scene: cameras, a collection per track, keyframed poses and meshes"""

    bl_idname = "blinr.build_scene"
    bl_label = "Build Scene"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        s = context.scene.blinr
        try:
            runs = _import_blinr(context)
            from blinr.blender.scene import build_scene

            run = runs.load_run(bpy.path.abspath(s.run_path), meshes=s.meshes)
            if s.meshes and s.generate:
                runs.generate_meshes(run.scenes, run.problems, prior=run.prior_spec)
            if s.meshes and s.photo_textures:
                runs.bake_track_textures(run.scenes, run.problems)
            _RUNS[bpy.path.abspath(s.run_path)] = run
            built = build_scene(run.scenes, meshes=s.meshes, boxes=s.boxes, scene=context.scene)
        except _bad_input_types() as exc:
            return _error(self, exc)
        for p in run.problems:
            self.report({"WARNING"}, p)
            print(f"blinr: warning: {p}", file=sys.stderr)
        self.report({"INFO"}, f"built {len(built.empties)} tracks over {len(run.scenes)} frames")
        return {"FINISHED"}


class BLINR_OT_step_frame(bpy.types.Operator):
    """Go to the previous / next frame of the run"""

    bl_idname = "blinr.step_frame"
    bl_label = "Step Frame"
    delta: IntProperty(default=1)

    def execute(self, context):
        sc = context.scene
        sc.frame_set(max(sc.frame_start, min(sc.frame_end, sc.frame_current + self.delta)))
        return {"FINISHED"}


class BLINR_OT_fit_frame(bpy.types.Operator):
    """Fit the current frame's detections with blinr.fit (Esc cancels)"""

    bl_idname = "blinr.fit_frame"
    bl_label = "Fit Current Frame"

    _timer = None
    _steps = None

    def _start(self, context):
        from blinr.blender import fitjob  # torch is imported by the job, not before

        s = context.scene.blinr
        s.cancel_requested = False
        s.fit_progress = 0.0
        s.fit_message = "starting"
        self._steps = fitjob.fit_frame_steps(bpy.path.abspath(s.run_path), context.scene.frame_current)

    def _advance(self, context) -> str:
        """One step: 'running', 'done' or 'cancelled'."""
        s = context.scene.blinr
        if s.cancel_requested:
            self._steps.close()
            s.fit_message = "cancelled"
            return "cancelled"
        try:
            frac, msg = next(self._steps)
        except StopIteration as stop:
            from blinr.blender import fitjob

            fitjob.apply_fits(context.scene, stop.value or [])
            s.fit_progress, s.fit_message = 1.0, f"done ({len(stop.value or [])} objects)"
            return "done"
        s.fit_progress, s.fit_message = float(frac), str(msg)
        return "running"

    def execute(self, context):  # background mode / scripts: run to the end in one call
        try:
            self._start(context)
            while (state := self._advance(context)) == "running":
                pass
        except _bad_input_types() as exc:
            return _error(self, exc)
        if state == "cancelled":
            self.report({"WARNING"}, "fit cancelled")
            return {"CANCELLED"}
        self.report({"INFO"}, f"fit: {context.scene.blinr.fit_message}")
        return {"FINISHED"}

    def invoke(self, context, event):
        if bpy.app.background or context.window is None:
            return self.execute(context)
        try:
            self._start(context)
        except _bad_input_types() as exc:
            return _error(self, exc)
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.05, window=context.window)
        wm.progress_begin(0.0, 1.0)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        wm = context.window_manager
        if event.type in {"ESC", "RIGHTMOUSE"}:
            context.scene.blinr.cancel_requested = True
        if event.type != "TIMER" and not context.scene.blinr.cancel_requested:
            return {"PASS_THROUGH"}
        try:
            state = self._advance(context)
        except _bad_input_types() as exc:
            state = "error"
            _error(self, exc)
        wm.progress_update(context.scene.blinr.fit_progress)
        for area in context.screen.areas if context.screen else []:
            if area.type == "VIEW_3D":
                area.tag_redraw()
        if state == "running":
            return {"RUNNING_MODAL"}
        wm.event_timer_remove(self._timer)
        wm.progress_end()
        if state == "done":
            self.report({"INFO"}, f"fit: {context.scene.blinr.fit_message}")
            return {"FINISHED"}
        return {"CANCELLED"}


class BLINR_OT_cancel_fit(bpy.types.Operator):
    """Cancel the running fit"""

    bl_idname = "blinr.cancel_fit"
    bl_label = "Cancel Fit"

    def execute(self, context):
        context.scene.blinr.cancel_requested = True
        return {"FINISHED"}


class BLINR_OT_render_replay(bpy.types.Operator):
    """Render the run as a tracking replay: PNG sequence, MP4 and .blend"""

    bl_idname = "blinr.render_replay"
    bl_label = "Render Replay"

    def execute(self, context):
        s = context.scene.blinr
        try:
            _import_blinr(context)
            from blinr.blender.replay import render_replay

            out = render_replay(bpy.path.abspath(s.run_path), bpy.path.abspath(s.replay_dir), samples=s.replay_samples,
                                resolution_percentage=s.replay_scale, meshes=s.meshes, reset=False, generate=s.generate,
                                photo_textures=s.photo_textures)
        except _bad_input_types() as exc:
            return _error(self, exc)
        self.report({"INFO"}, f"replay: {len(out['frames'])} frames, {out['mp4']}")
        return {"FINISHED"}


class BLINR_OT_render_reference(bpy.types.Operator):
    """Render the current frame's fitted objects with Cycles next to the photo (reference view)"""

    bl_idname = "blinr.render_reference"
    bl_label = "Reference View"

    def execute(self, context):
        s = context.scene.blinr
        frame = context.scene.frame_current
        out = bpy.path.abspath(s.replay_dir).rstrip("/\\") + f"_reference_f{frame:06d}"
        try:
            _import_blinr(context)
            from blinr.blender.reference import render_reference

            rep = render_reference(bpy.path.abspath(s.run_path), frame, out, samples=s.replay_samples, reset=False,
                                   generate=s.generate)
        except _bad_input_types() as exc:
            return _error(self, exc)
        img = bpy.data.images.load(f"{out}/side_by_side.png", check_existing=False)
        img.name = f"blinr_reference_f{frame:06d}"
        for p in rep["problems"]:
            self.report({"WARNING"}, p)
        ious = [o["iou"] for o in rep["objects"].values() if "iou" in o]
        extra = f", mask IoU with diffrender {min(ious):.3f}" if ious else ""
        self.report({"INFO"}, f"reference view: {out} ({len(rep['objects'])} objects{extra}); image {img.name}")
        return {"FINISHED"}


class BLINR_PT_panel(bpy.types.Panel):
    bl_label = "blinr"
    bl_idname = "BLINR_PT_panel"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "blinr"

    def draw(self, context):
        layout = self.layout
        s = context.scene.blinr
        problem = blinr_problem(context)
        if problem:
            box = layout.box()
            box.label(text="blinr is not importable", icon="ERROR")
            for k in range(0, len(problem), 60):  # the panel does not wrap text
                box.label(text=problem[k : k + 60])
        col = layout.column(align=True)
        col.prop(s, "run_path", text="")
        col.operator("blinr.open_run", icon="FILE_FOLDER")
        row = layout.row(align=True)
        row.prop(s, "meshes")
        row.prop(s, "boxes")
        row.prop(s, "generate")
        layout.prop(s, "photo_textures")
        layout.operator("blinr.build_scene", icon="SCENE_DATA")
        row = layout.row(align=True)
        row.operator("blinr.step_frame", text="", icon="TRIA_LEFT").delta = -1
        row.prop(context.scene, "frame_current", text="Frame")
        row.operator("blinr.step_frame", text="", icon="TRIA_RIGHT").delta = 1
        box = layout.box()
        box.label(text="Explanation", icon="INFO")
        lines = panel_explanation(context)
        for label, value in lines:
            r = box.row()
            r.label(text=label)
            r.label(text=value)
        previews = [(label, _patch_preview(context, value)) for label, value in lines if label in PATCH_LINES]
        icons = [(label, p.icon_id if p is not None else 0) for label, p in previews]
        if any(icon for _, icon in icons):
            # the track's rendered appearance next to the new detection's patch (and its fit)
            row = box.row()
            for label, icon in icons:
                if icon:
                    cell = row.column()
                    cell.template_icon(icon_value=icon, scale=5.0)
                    cell.label(text=PATCH_LINES[label])
        col = layout.column(align=True)
        col.operator("blinr.fit_frame", icon="MOD_PHYSICS")
        if s.fit_message:
            col.prop(s, "fit_progress", text=s.fit_message)
            col.operator("blinr.cancel_fit", icon="CANCEL")
        col = layout.column(align=True)
        col.prop(s, "replay_dir", text="")
        row = col.row(align=True)
        row.prop(s, "replay_samples")
        row.prop(s, "replay_scale")
        col.operator("blinr.render_replay", icon="RENDER_ANIMATION")
        col.operator("blinr.render_reference", icon="RENDER_STILL")


PATCH_LINES = {"track appearance (previous fit render)": "track", "detection patch (photo)": "photo",
               "detection fit (render)": "fit"}


def _patch_preview(context, rel_path: str):
    """The preview (``bpy.types.ImagePreview``) of a patch image of the open run folder, or None when it
    cannot be shown. Its ``icon_id`` is 0 in background mode (no UI draws icons there)."""
    import os

    try:
        from bpy.utils import previews

        if "patches" not in _PREVIEWS:
            _PREVIEWS["patches"] = previews.new()
        pcoll = _PREVIEWS["patches"]
        path = os.path.join(bpy.path.abspath(context.scene.blinr.run_path), rel_path)
        if not os.path.isfile(path):
            return None
        return pcoll[path] if path in pcoll else pcoll.load(path, path, "IMAGE")
    except Exception:  # noqa: BLE001 - drawing must never raise
        return None


def panel_explanation(context) -> list[tuple[str, str]]:
    """The (label, value) lines the panel shows for the active object (also used by tests)."""
    tid = _selected_track(context)
    if tid is None:
        return [("select", "a track's object")]
    if tid < 0:
        return [("object", "not tracked")]
    if not context.scene.blinr.run_path:
        return [("run", "no run folder open")]
    try:
        run = _loaded_run(context)
        from blinr.explain import explain_track
    except Exception as exc:  # noqa: BLE001 - drawing must never raise
        return [("error", str(exc)[:120])]
    return explain_track(run.records, context.scene.frame_current, tid)


CLASSES = (BlinrPreferences, BlinrSceneSettings, BLINR_OT_open_run, BLINR_OT_build_scene, BLINR_OT_step_frame,
           BLINR_OT_fit_frame, BLINR_OT_cancel_fit, BLINR_OT_render_replay, BLINR_OT_render_reference, BLINR_PT_panel)


def register():
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.Scene.blinr = PointerProperty(type=BlinrSceneSettings)


def unregister():
    if "patches" in _PREVIEWS:
        from bpy.utils import previews

        previews.remove(_PREVIEWS.pop("patches"))
    del bpy.types.Scene.blinr
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
    _RUNS.clear()
