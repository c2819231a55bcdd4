"""Reading a run folder (``docs/run_format.md``) for the Blender layer, bpy-free: frame records ->
:class:`blinr.scene.Scene` per frame (objects = tracks, with the matched fit's mesh and scale),
the explanation lines the add-on shows come from :mod:`blinr.explain`.

Missing or broken files raise :class:`BlenderInputError` naming the file; a missing optional asset
(a mesh GLB, a photo) is collected in ``LoadedRun.problems`` and the rest still loads.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from blinr.blender.util import BlenderInputError
from blinr.mesh import TexturedMesh
from blinr.scene import Camera, Scene, SceneObject

if TYPE_CHECKING:
    from blinr.photo_texture import BakeConfig, BakeStats

DEFAULT_CANONICAL_EXTENT = 0.9  # the prior's canonical car spans about [-0.45, 0.45] along its length


@dataclass
class LoadedRun:
    path: Path
    meta: dict
    records: dict[int, dict]
    scenes: list[Scene]
    problems: list[str] = field(default_factory=list)

    @property
    def frame_indices(self) -> list[int]:
        return sorted(self.records)

    @property
    def prior_spec(self) -> str:
        """The prior the run was fitted with (``run.json`` ``config.prior``; ``blinr.prior.load_prior_spec``)."""
        return str((self.meta.get("config") or {}).get("prior") or "shipped")


def _read_json(path: Path, what: str):
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise BlenderInputError(f"{path}: missing ({what})") from None
    except json.JSONDecodeError as exc:
        raise BlenderInputError(f"{path}: not valid JSON ({exc})") from None


def load_glb_mesh(path: Path, name: str) -> TexturedMesh:
    """A GLB written by the prior's exporter (trimesh, canonical frame kept as stored) as a TexturedMesh."""
    import trimesh

    try:
        tm = trimesh.load(str(path), force="mesh", process=False)
    except Exception as exc:  # noqa: BLE001 - any loader failure is bad input
        raise BlenderInputError(f"{path}: cannot read mesh ({exc})") from None
    uvs = texture = colors = None
    vis = tm.visual
    if getattr(vis, "uv", None) is not None and len(vis.uv) == len(tm.vertices):
        uvs = np.asarray(vis.uv, np.float32)
        mat = getattr(vis, "material", None)
        img = getattr(mat, "baseColorTexture", None) or getattr(mat, "image", None)
        if img is not None:
            texture = np.asarray(img.convert("RGB"), dtype=np.uint8)
    elif getattr(vis, "vertex_colors", None) is not None and len(vis.vertex_colors) == len(tm.vertices):
        colors = np.asarray(vis.vertex_colors[:, :3], np.float32) / 255.0
    return TexturedMesh(np.asarray(tm.vertices), np.asarray(tm.faces), uvs=uvs, texture=texture, vertex_colors=colors, name=name)


def camera_from_record(c: dict, where: str) -> Camera:
    try:
        K = np.asarray(c["K"], float)
        cam = Camera(str(c["name"]), K, np.asarray(c["T_world_to_cam"], float), int(c["width"]), int(c["height"]),
                     Path(c["image_path"]) if c.get("image_path") else None)
    except KeyError as exc:
        raise BlenderInputError(f"{where}: camera field {exc} missing") from None
    except (ValueError, TypeError) as exc:
        raise BlenderInputError(f"{where}: {exc}") from None
    return cam


@dataclass
class _Assets:
    """Loads a fit's mesh GLB once; a missing or unreadable file is a problem, not an error."""

    root: Path
    record: str
    enabled: bool
    cache: dict
    problems: list

    def mesh(self, fit: dict | None, what: str, name: str) -> TexturedMesh | None:
        if not (self.enabled and fit and fit.get("mesh")):
            return None
        mp = self.root / fit["mesh"]
        if str(mp) not in self.cache:
            self.cache[str(mp)] = None
            if not mp.is_file():
                self.problems.append(f"{self.record}: {what}: mesh file {mp} missing")
            else:
                try:
                    self.cache[str(mp)] = load_glb_mesh(mp, name)
                except BlenderInputError as exc:
                    self.problems.append(str(exc))
        return self.cache[str(mp)]


def track_mesh_latents(records) -> dict[int, tuple[list[float], list[float]]]:
    """Track id -> (w_S, w_T) of its last joint fit in the run (docs/run_format.md ``joint_fits``): the track's one
    fitted car, drawn in every frame of the track."""
    out: dict[int, tuple[list[float], list[float]]] = {}
    for rec in sorted(records, key=lambda r: int(r.get("frame_index", 0))):
        for jf in rec.get("joint_fits", []):
            if jf.get("fitted", True) and jf.get("w_shape") is not None and jf.get("w_texture") is not None:
                out[int(jf["track_id"])] = (jf["w_shape"], jf["w_texture"])
    return out


def load_run(path: str | Path, *, meshes: bool = True, frames: list[int] | None = None, objects: str = "tracks") -> LoadedRun:
    """Read ``run.json`` and the frame records of a run folder into per-frame scenes. ``objects``:
    ``"tracks"``: the tracker's tracks of each frame (object id = track id; a removed track shows on
    its last frame), with the mesh and scale of the fit matched to it, or, for a track with a joint fit, the latents
    of its last one (:func:`track_mesh_latents`: one car for the whole track); ``"fits"``: the fitted
    objects of each frame (object id = the fit's ``object_id``; ``track_id`` = the track that
    matched its detection, if any)."""
    if objects not in ("tracks", "fits"):
        raise ValueError(f"objects must be 'tracks' or 'fits', got {objects!r}")
    path = Path(path)
    if not path.is_dir():
        raise BlenderInputError(f"{path}: run folder not found")
    meta = _read_json(path / "run.json", "run.json: not a run folder")
    fdir = path / "frames"
    if not fdir.is_dir():
        raise BlenderInputError(f"{fdir}: missing (the run folder has no frame records)")
    files = sorted(p for p in fdir.glob("*.json") if p.stem.isdigit())
    if frames is not None:
        want = {int(i) for i in frames}
        files = [p for p in files if int(p.stem) in want]
    if not files:
        raise BlenderInputError(f"{fdir}: no frame records (frames/NNNNNN.json)")
    records, scenes, problems = {}, [], []
    mesh_cache: dict[str, TexturedMesh | None] = {}
    last_scale: dict[int, float] = {}
    read = {p: _read_json(p, "frame record") for p in files}
    joint = track_mesh_latents(read.values())
    for p in files:
        rec = read[p]
        for key in ("frame_index", "timestamp", "cameras", "tracks"):
            if key not in rec:
                raise BlenderInputError(f"{p}: field {key!r} missing")
        fi = int(rec["frame_index"])
        records[fi] = rec
        cams = [camera_from_record(c, f"{p} camera {i}") for i, c in enumerate(rec["cameras"])]
        fits_by_det = {f.get("detection_index"): f for f in rec.get("fits", [])}
        objs = []
        assets = _Assets(path, p.name, meshes, mesh_cache, problems)
        if objects == "fits":
            track_of_det = {t.get("detection_index"): int(t["track_id"]) for t in rec["tracks"]
                            if t.get("detection_index") is not None}
            for k, fit in enumerate(rec.get("fits", [])):
                oid = int(fit.get("object_id", k))
                try:
                    objs.append(SceneObject(object_id=oid, box=np.asarray(fit["box"], float),
                                            scale=float(fit.get("scale") or 1.0), w_shape=fit.get("w_shape"),
                                            w_texture=fit.get("w_texture"), detection_index=fit.get("detection_index"),
                                            track_id=track_of_det.get(fit.get("detection_index")),
                                            mesh=assets.mesh(fit, f"fit {oid}", f"fit_{oid:03d}_f{fi:06d}")))
                except (KeyError, TypeError, ValueError) as exc:
                    raise BlenderInputError(f"{p}: fit {k}: {exc}") from None
            scenes.append(Scene(fi, float(rec["timestamp"]), cams, objs))
            continue
        for t in rec["tracks"]:
            try:
                tid = int(t["track_id"])
                box = np.asarray(t["box"], float)
            except (KeyError, TypeError, ValueError) as exc:
                raise BlenderInputError(f"{p}: bad track entry ({exc})") from None
            fit = fits_by_det.get(t.get("detection_index")) if t.get("detection_index") is not None else None
            default_scale = last_scale.get(tid, float(box[3]) / DEFAULT_CANONICAL_EXTENT)
            scale = float(fit["scale"]) if fit and fit.get("scale") else default_scale
            last_scale[tid] = scale
            mesh = None if tid in joint else assets.mesh(fit, f"track {tid}", f"track_{tid:04d}_f{fi:06d}")
            w_s, w_t = joint.get(tid) or ((fit.get("w_shape"), fit.get("w_texture")) if fit else (None, None))
            try:
                objs.append(SceneObject(object_id=tid, box=box, scale=scale, label=t.get("label", "car"),
                                        score=float(t.get("score", 1.0)), detection_index=t.get("detection_index"),
                                        track_id=tid, mesh=mesh, w_shape=w_s, w_texture=w_t))
            except ValueError as exc:
                raise BlenderInputError(f"{p}: track {tid}: {exc}") from None
        scenes.append(Scene(fi, float(rec["timestamp"]), cams, objs))
    scenes.sort(key=lambda s: s.frame_index)
    return LoadedRun(path, meta, records, scenes, problems)


def generate_meshes(scenes: list[Scene], problems: list[str], *, prior: str = "shipped", texture_size: int = 256,
                    textured: bool | set[int] = True) -> int:
    """Give every object that has fitted latents but no mesh the mesh of those latents from ``prior`` (a prior
    spec, the run's :attr:`LoadedRun.prior_spec`; ``blinr.prior.export.to_textured_mesh``, or with ``textured``
    False ``to_coloured_mesh``: vertex colours only, no UV unwrap or texture bake; a set of track ids: textured for
    those tracks' objects only; torch and the prior load here). Returns how many were made; a prior that does not
    load is one entry in ``problems`` and no meshes."""
    todo = [o for s in scenes for o in s.objects if o.mesh is None and o.w_shape is not None and o.w_texture is not None]
    if not todo:
        return 0
    try:
        import torch

        from blinr.prior import load_prior_spec
        from blinr.prior.export import to_coloured_mesh, to_textured_mesh

        G = load_prior_spec(prior)
    except Exception as exc:  # noqa: BLE001 - no prior: boxes only, said so
        problems.append(f"cannot generate meshes from the fitted latents ({exc})")
        return 0
    cache: dict = {}
    for o in todo:
        tex = o.track_id in textured if isinstance(textured, set) else bool(textured)
        key = (tuple(o.w_shape), tuple(o.w_texture), tex)
        if key not in cache:
            w_s, w_t, name = torch.as_tensor(o.w_shape).float(), torch.as_tensor(o.w_texture).float(), f"gen_{len(cache):04d}"
            cache[key] = (to_textured_mesh(G, w_s, w_t, texture_size=texture_size, name=name) if tex
                          else to_coloured_mesh(G, w_s, w_t, name=name))
        o.mesh = cache[key]
    return len(cache)


def bake_track_textures(scenes: list[Scene], problems: list[str], config: BakeConfig | None = None
                        ) -> dict[int, BakeStats]:
    """Give every track that is drawn with one mesh over several frames (its joint fit's car) the texture of its
    photos (:func:`blinr.photo_texture.bake_tracks`), read from the cameras' ``image_path``. Returns track id ->
    :class:`blinr.photo_texture.BakeStats`. A camera without a photo, a photo missing or of another size, and a
    bake that textured no track are each one entry in ``problems``."""
    import cv2

    from blinr.photo_texture import bake_tracks

    photos: dict[str, np.ndarray | None] = {}

    def photo(cam: Camera) -> np.ndarray | None:
        key = f"camera {cam.name} without a photo" if cam.image_path is None else str(cam.image_path)
        if key not in photos:
            img = None if cam.image_path is None else cv2.imread(key, cv2.IMREAD_COLOR)
            if cam.image_path is None:
                problems.append(f"photo textures: {key} (no image_path): its views are not used")
            elif img is None or img.shape[:2] != (cam.height, cam.width):
                problems.append(f"photo {cam.image_path} missing or of another size: not used for the photo textures")
                img = None
            photos[key] = None if img is None else np.ascontiguousarray(img[:, :, ::-1])
        return photos[key]

    stats = bake_tracks(scenes, photo, config)
    if not stats:
        problems.append("photo textures: no track was textured (none is drawn with one mesh over several frames, a "
                        "joint fit's with --generate / From latents, or no photo showed one)")
    return stats
