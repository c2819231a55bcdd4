"""Fit one frame of a run from Blender, step by step (what the add-on's modal operator drives).

:func:`fit_frame_steps` is a generator: it yields ``(fraction, message)`` between steps so the
caller can show progress and stop early (``close()`` it), and returns the list of fits (dicts) as
its ``StopIteration.value``. It fits one detection per step with ``blinr.fit.fitter.fit_frame``
(each detection on its own: occlusion between objects fitted in the same step is not modelled, the
price of honest progress and cancel). torch, the fitter and the prior are imported on first use.
"""

from __future__ import annotations

from collections.abc import Generator
from pathlib import Path

import numpy as np

from blinr.blender.runs import _read_json, camera_from_record
from blinr.blender.util import BlenderInputError


def fit_frame_steps(run_path: str | Path, frame_index: int, *, config=None) -> Generator[tuple[float, str], None, list[dict]]:
    run_path = Path(run_path)
    rec = _read_json(run_path / "frames" / f"{int(frame_index):06d}.json", f"frame record of frame {frame_index}")
    dets_rec = rec.get("detections") or []
    if not dets_rec:
        raise BlenderInputError(f"{run_path}: frame {frame_index} has no detections to fit")
    yield 0.0, "loading the fitter and the prior"
    try:
        from blinr.datasets.types import Detection, Frame
        from blinr.fit.fitter import FitConfig, fit_frame
        from blinr.prior import load_prior_spec
    except ImportError as exc:
        raise BlenderInputError(f"cannot fit: blinr.fit is not available ({exc})") from None
    cams = [camera_from_record(c, f"frame {frame_index} camera {i}") for i, c in enumerate(rec["cameras"])]
    frame = Frame(index=int(frame_index), timestamp=float(rec.get("timestamp", 0.0)), token=str(rec.get("token", "")),
                  cameras=cams)
    dets = [Detection(np.asarray(d["box"], float), float(d.get("score", 1.0)), d.get("label", "car")) for d in dets_rec]
    try:  # the prior the run was fitted with (run.json config.prior)
        run_cfg = (_read_json(run_path / "run.json", "run.json: not a run folder").get("config") or {})
        prior = load_prior_spec(str(run_cfg.get("prior") or "shipped"))
    except BlenderInputError:
        raise
    except Exception as exc:  # noqa: BLE001 - missing weights etc. are bad input for the panel
        raise BlenderInputError(f"cannot fit: the prior did not load ({exc})") from None
    cfg = config or FitConfig()
    fits: list[dict] = []
    for i, det in enumerate(dets):
        yield i / len(dets), f"fitting detection {i + 1}/{len(dets)}"
        try:
            r = fit_frame(frame, [det], config=cfg, prior=prior)[0]
        except (OSError, ValueError) as exc:
            raise BlenderInputError(f"frame {frame_index}, detection {i}: {exc}") from None
        fits.append({"detection_index": i, "fitted": r.fitted, "skip_reason": r.skip_reason, "box": np.asarray(r.box, float),
                     "scale": r.scale, "losses": list(r.losses), "mesh": _mesh_of(prior, r)})
    yield 1.0, "done"
    return fits


def _mesh_of(prior, r):
    if not r.fitted or r.w_shape is None:
        return None
    try:
        from blinr.prior.export import to_textured_mesh
    except ImportError:
        return None
    import torch

    return to_textured_mesh(prior, torch.as_tensor(r.w_shape).float(), torch.as_tensor(r.w_texture).float())


def apply_fits(scene, fits: list[dict], frame_index: int | None = None) -> object | None:
    """Show fits in ``scene``: a ``blinr_fit_fNNNNNN`` collection with one empty (pose, scale) and its
    mesh or box per fitted detection (replacing an earlier fit of the same frame)."""
    import bpy

    from blinr.blender.scene import build_scene
    from blinr.scene import Scene, SceneObject

    fi = scene.frame_current if frame_index is None else int(frame_index)
    name = f"blinr_fit_f{fi:06d}"
    old = bpy.data.collections.get(name)
    if old is not None:
        for ob in list(old.all_objects):
            bpy.data.objects.remove(ob, do_unlink=True)
        for ch in list(old.children_recursive):
            bpy.data.collections.remove(ch)
        bpy.data.collections.remove(old)
    objs = [SceneObject(object_id=int(f["detection_index"]), box=f["box"], scale=float(f.get("scale") or 1.0), mesh=f.get("mesh"),
                        detection_index=int(f["detection_index"])) for f in fits if f.get("fitted", True)]
    if not objs:
        return None
    frame_start, frame_end, cam = scene.frame_start, scene.frame_end, scene.camera
    built = build_scene(Scene(fi, 0.0, [], objs), scene=scene, root_name=name, boxes=True, meshes=True)
    scene.frame_start, scene.frame_end, scene.camera = frame_start, frame_end, cam
    scene.frame_set(fi)
    return built
