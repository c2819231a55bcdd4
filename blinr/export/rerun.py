"""``blinr export rerun``: one rerun recording (``.rrd``) of a run folder, with a default layout.

Needs the ``viewer`` extra (``rerun-sdk``, tested with :data:`TESTED`; rerun reads files only of
adjacent minor versions, so open the recording with that viewer). Entities (world = blinr's world,
z up; timelines ``frame`` = the frame index and ``time`` = seconds since the first frame):

- ``world``: ``ViewCoordinates.RIGHT_HAND_Z_UP`` (static);
- ``world/ego``: the ego pose per frame (``Transform3D``), where the run's input is found;
- ``world/cameras/NAME``: each camera per frame, ``Transform3D`` camera -> world (OpenCV axes) +
  ``Pinhole`` + its photo as ``EncodedImage`` read from the JPEG/PNG file (not decoded). Rerun puts
  pixel centres at +0.5 (blinr's at 0), so the exported principal point is blinr's + 0.5 px;
- ``world/detections`` (grey), ``world/tracks``, ``world/gt`` (white): wireframe ``Boxes3D`` per frame
  (tracks: ``class_ids`` = track id, labels ``car 12`` (``(lost)`` when unmatched), the report's track
  colours; detections and GT unlabelled, to keep the camera views readable);
- ``world/meshes/track_ID``: the fitted mesh of the track's matched fit (the run's GLB, else generated
  from the fit's latents with the run's prior, vertex colours), placed by ``Transform3D`` = box pose x
  scale; cleared when the track ends;
- per track ``ID``, ``Scalars`` per frame, one plot per quantity and one line per track in its colour:
  ``series/affinity/{iou,latent,latent_cosine,centroid,total}/track_ID`` (the terms of its match),
  ``series/fit/{total,rgb,...}/track_ID`` (its fit's last optimisation step) and
  ``series/latent_distance/track_ID`` (L2 between this and the track's previous fit's ``w_shape ++ w_texture``).

The default blueprint: the 3D view beside tabs of plots (affinity total, each affinity term, latent
distance, fit loss) over a grid of the camera views, each showing its photo with the tracks',
detections' and GT boxes projected into it.
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from blinr.overlay import track_colour

log = logging.getLogger(__name__)

TESTED = ">=0.46.1,<0.47"  # the rerun-sdk versions this exporter is tested with (pyproject extra `viewer`)
DETECTION_COLOUR = (160, 160, 160)
GT_COLOUR = (255, 255, 255)


class ExportError(ValueError):
    """A run folder that cannot be exported (the message names the file and field)."""


@dataclass
class RerunExport:
    path: Path
    frames: int
    bytes: int
    seconds: float
    meshes: int
    problems: list[str] = field(default_factory=list)


def _import_rerun():
    try:
        import rerun as rr
    except ModuleNotFoundError:
        raise ExportError("blinr export rerun needs rerun-sdk: pip install -e '.[viewer]'") from None
    major_minor = tuple(int(x) for x in rr.__version__.split(".")[:2])
    if major_minor != (0, 46):
        log.warning("rerun-sdk %s is not the tested version (%s); the recording may not open", rr.__version__, TESTED)
    return rr


def box_fields(boxes) -> dict[str, Any]:
    """BOX7 boxes (N, 7) as ``Boxes3D`` fields: centres, half sizes (l, w, h) / 2, yaw about z."""
    import rerun as rr

    b = np.asarray(boxes, float).reshape(-1, 7)
    return {
        "fill_mode": "majorwireframe",  # the mesh inside and the photo behind stay visible
        "centers": b[:, :3],
        "half_sizes": b[:, 3:6] / 2.0,
        "rotation_axis_angles": [rr.RotationAxisAngle(axis=[0.0, 0.0, 1.0], radians=float(y)) for y in b[:, 6]],
    }


def rerun_intrinsics(K) -> np.ndarray:
    """blinr's K (pixel (0, 0) = centre of the top-left pixel) in rerun's convention (its corner)."""
    k = np.array(K, float)
    k[0, 2] += 0.5
    k[1, 2] += 0.5
    return k


PLOTS = {  # tab name -> series entity (one line per track below it)
    "affinity total": "/series/affinity/total",
    "IoU": "/series/affinity/iou",
    "latent": "/series/affinity/latent",
    "centroid": "/series/affinity/centroid",
    "latent distance": "/series/latent_distance",
    "fit loss": "/series/fit/total",
}


def blueprint(cameras: list[str]):
    """3D view + per-track plots above a grid of the camera views with the boxes projected."""
    import rerun.blueprint as rrb

    boxes = ["/world/tracks", "/world/detections", "/world/gt"]
    views = [rrb.Spatial2DView(name=c, origin=f"/world/cameras/{c}", contents=["$origin/**", *boxes]) for c in cameras]
    view3d = rrb.Spatial3DView(name="3D", origin="/world")
    plots = rrb.Tabs(*(rrb.TimeSeriesView(name=name, origin=origin) for name, origin in PLOTS.items()))
    top = rrb.Horizontal(view3d, plots, column_shares=[3, 2])
    return rrb.Blueprint(rrb.Vertical(top, rrb.Grid(*views), row_shares=[3, 2]) if views else top, collapse_panels=True)


def export_rerun(
    run_path: str | os.PathLike,
    out: str | os.PathLike,
    *,
    dataroot: str | os.PathLike | None = None,
    meshes: bool = True,
    overwrite: bool = False,
    photo_textures: bool = False,
) -> RerunExport:
    """Write the recording of the run folder ``run_path`` to ``out`` (atomically; an existing ``out`` is
    refused unless ``overwrite``). ``meshes``: also the fitted meshes (GLBs of the run, else generated
    from the latents with the run's prior); ``photo_textures``: textured meshes, and each track drawn with one mesh
    (its joint fit's) in the texture of its photos (:func:`blinr.blender.runs.bake_track_textures`)."""
    from blinr.io import OutputExistsError

    rr = _import_rerun()
    t0 = time.perf_counter()
    out = Path(out)
    if out.exists() and not overwrite:
        raise OutputExistsError(f"{out}: exists (pass --overwrite to replace it)")
    loaded = _load(run_path, meshes, photo_textures)
    gt, ego = _ground_truth(loaded, dataroot)
    cams = sorted({c.name for s in loaded.scenes for c in s.cameras})
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    out.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream("blinr", recording_id=f"{loaded.meta.get('command', 'run')}:{Path(run_path).resolve()}")
    try:
        rec.save(str(tmp), default_blueprint=blueprint(cams))
        n_meshes = _log_run(rec, loaded, gt, ego)
        rec.flush()
        rec.disconnect()
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            tmp.unlink()
    return RerunExport(out, len(loaded.scenes), out.stat().st_size, time.perf_counter() - t0, n_meshes, loaded.problems)


def _load(run_path, meshes: bool, photo_textures: bool = False):
    """The run's scenes (tracks as objects, with the GLB meshes) and records; ExportError for a bad folder."""
    from blinr.blender.runs import bake_track_textures, generate_meshes, load_run, track_mesh_latents
    from blinr.blender.util import BlenderInputError

    try:
        loaded = load_run(run_path, meshes=meshes, objects="tracks")
    except BlenderInputError as exc:
        raise ExportError(str(exc)) from None
    if meshes:  # the GLBs the run wrote, else the prior's mesh of the fit's latents (vertex colours: fast; with
        # photo textures, UV-mapped for the joint-fitted tracks, the ones a bake textures)
        joint = set(track_mesh_latents(loaded.records.values())) if photo_textures else False
        generate_meshes(loaded.scenes, loaded.problems, prior=loaded.prior_spec, textured=joint)
    if meshes and photo_textures:
        bake_track_textures(loaded.scenes, loaded.problems)
    return loaded


def _ground_truth(loaded, dataroot):
    """GT boxes and ego poses per frame index, from the run's input when it is found (else empty, said once)."""
    from blinr.report.inputs import load_ground_truth
    from blinr.run import RunFolder

    gt, why, frames, _ = load_ground_truth(
        RunFolder(loaded.path, loaded.meta), loaded.records, Path(dataroot) if dataroot else None
    )
    if not frames:
        loaded.problems.append(f"no ground truth or ego poses: {why}")
    return gt or {}, {i: np.asarray(f.T_ego_to_world, float) for i, f in frames.items()}


def _log_run(rec, loaded, gt, ego) -> int:
    """Every frame of the run into ``rec``; returns how many meshes were logged."""
    import rerun as rr

    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    rec.log("world/ego", rr.TransformAxes3D(2.0), static=True)
    t_first = loaded.scenes[0].timestamp if loaded.scenes else 0.0
    state = _TrackState()
    for scene in loaded.scenes:
        fi = scene.frame_index
        rec.set_time("frame", sequence=fi)
        rec.set_time("time", duration=float(scene.timestamp - t_first))
        record = loaded.records[fi]
        if fi in ego:
            rec.log("world/ego", rr.Transform3D(translation=ego[fi][:3, 3], mat3x3=ego[fi][:3, :3]))
        _log_cameras(rec, scene.cameras, loaded.problems, f"frame {fi}")
        dets = record.get("detections") or []
        rec.log(
            "world/detections",
            rr.Boxes3D(**box_fields([d["box"] for d in dets]), colors=[DETECTION_COLOUR] * len(dets)),
        )
        g = gt.get(fi, [])
        rec.log("world/gt", rr.Boxes3D(**box_fields([b for _, b in g]), colors=[GT_COLOUR] * len(g)))
        _log_tracks(rec, scene, record)
        state.log(rec, scene, record)
    return state.meshes


def _log_cameras(rec, cameras, problems: list[str], where: str) -> None:
    import rerun as rr

    for cam in cameras:
        path = f"world/cameras/{cam.name}"
        cam_to_world = np.linalg.inv(cam.T_world_to_cam)
        rec.log(path, rr.Transform3D(translation=cam_to_world[:3, 3], mat3x3=cam_to_world[:3, :3]))
        rec.log(path, rr.Pinhole(image_from_camera=rerun_intrinsics(cam.K), width=cam.width, height=cam.height,
                                 camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=2.0))
        if cam.image_path is not None and Path(cam.image_path).is_file():
            rec.log(path, rr.EncodedImage(path=cam.image_path))
        elif cam.image_path is not None:
            problems.append(f"{where}: camera {cam.name}: photo {cam.image_path} missing")


def _mesh3d(rr, m, tid: int):
    """A TexturedMesh as rerun's Mesh3D: its texture atlas where it has one (rerun's texture coordinates start at
    the image's top left, v down: ours have v up), else its vertex colours, else the track's colour."""
    if m.texture is not None and m.uvs is not None:
        uv = np.stack([m.uvs[:, 0], 1.0 - m.uvs[:, 1]], 1)
        return rr.Mesh3D(vertex_positions=m.vertices, triangle_indices=m.faces, vertex_texcoords=uv,
                         albedo_texture=np.ascontiguousarray(m.texture))
    colours = None if m.vertex_colors is None else (np.asarray(m.vertex_colors) * 255).astype(np.uint8)
    return rr.Mesh3D(vertex_positions=m.vertices, triangle_indices=m.faces, vertex_colors=colours,
                     albedo_factor=None if colours is not None else track_colour(tid))


def _log_tracks(rec, scene, record) -> None:
    import rerun as rr

    states = {int(t["track_id"]): t.get("state", "tracked") for t in record.get("tracks", [])}
    objs = scene.objects
    ids = [int(o.track_id) for o in objs]
    labels = [f"{o.label} {tid}" + (f" ({states.get(tid)})" if states.get(tid) in ("lost", "removed") else "")
              for o, tid in zip(objs, ids, strict=True)]
    rec.log("world/tracks", rr.Boxes3D(**box_fields([o.box for o in objs]), class_ids=ids, labels=labels,
                                       colors=[track_colour(t) for t in ids]))


@dataclass
class _TrackState:
    """Per-track state across frames: the last fit latent (for the latent distance), the live mesh entities."""

    latents: dict[int, np.ndarray] = field(default_factory=dict)
    series: set[str] = field(default_factory=set)
    live: set[int] = field(default_factory=set)
    mesh_ids: dict[int, int] = field(default_factory=dict)
    meshes: int = 0

    def log(self, rec, scene, record) -> None:
        import rerun as rr

        fits = {f.get("detection_index"): f for f in record.get("fits", [])}
        seen = set()
        for t in record.get("tracks", []):
            tid = int(t["track_id"])
            for k, v in (t.get("affinity") or {}).items():
                if isinstance(v, (int, float)) and np.isfinite(v):
                    self._scalar(rec, f"series/affinity/{k}", tid, float(v))
            fit = fits.get(t.get("detection_index")) if t.get("detection_index") is not None else None
            if fit:
                self._fit_series(rec, tid, fit)
        for o in scene.objects:
            if o.mesh is None:
                continue
            tid = int(o.track_id)
            seen.add(tid)
            path = f"world/meshes/track_{tid}"
            T = o.T_obj_to_world @ np.diag([o.scale, o.scale, o.scale, 1.0])
            rec.log(path, rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
            if self.mesh_ids.get(tid) != id(o.mesh):
                rec.log(path, _mesh3d(rr, o.mesh, tid))
                self.mesh_ids[tid] = id(o.mesh)
                self.meshes += 1
        for tid in self.live - seen:
            rec.log(f"world/meshes/track_{tid}", rr.Clear(recursive=False))
            self.mesh_ids.pop(tid, None)
        self.live = seen

    def _scalar(self, rec, quantity: str, tid: int, value: float) -> None:
        """One value of a track's line in the plot of ``quantity`` (the line named and coloured once, static)."""
        import rerun as rr

        path = f"{quantity}/track_{tid}"
        if path not in self.series:
            rec.log(path, rr.SeriesLines(colors=[track_colour(tid)], names=[f"track {tid}"]), static=True)
            self.series.add(path)
        rec.log(path, rr.Scalars(value))

    def _fit_series(self, rec, tid: int, fit: dict) -> None:
        losses = fit.get("losses") or []
        for k, v in (losses[-1] if losses else {}).items():
            if k != "step" and isinstance(v, (int, float)) and np.isfinite(v):
                self._scalar(rec, f"series/fit/{k}", tid, float(v))
        if fit.get("w_shape") is not None and fit.get("w_texture") is not None:
            w = np.concatenate([np.asarray(fit["w_shape"], float), np.asarray(fit["w_texture"], float)])
            if tid in self.latents and self.latents[tid].shape == w.shape:
                self._scalar(rec, "series/latent_distance", tid, float(np.linalg.norm(w - self.latents[tid])))
            self.latents[tid] = w
