"""Cycles reference views of a fitted frame: the fitted objects of one frame of a run folder,
rendered with Cycles from a camera of that frame, next to its photo, with instance masks and depth,
and the mask agreement with diffrender's view of the same meshes (the fit's renderer).

Headless::

    python -m blinr.blender.reference RUN --frame N --out DIR [--camera NAME --samples 16 --generate]
    blender -b --python blinr/blender/reference.py -- RUN --frame N --out DIR

Writes ``cycles.png``, ``mask.png`` (16-bit, 1 + object id), ``depth.npy`` (float32 metres, inf =
background), ``side_by_side.png`` (photo | Cycles | photo with mask outlines) and ``reference.json``.
"""

from __future__ import annotations

if __name__ == "__main__" and not __package__:
    import pathlib
    import sys

    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2]))

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from blinr.blender.util import BlenderInputError, run_job  # noqa: E402


def render_reference(run_path, frame_index: int, out_dir, *, camera: str | None = None, samples: int = 16, seed: int = 0,
                     generate: bool = False, threads: int | None = None, reset: bool = True) -> dict:
    """Render the reference view of frame ``frame_index`` into ``out_dir``; returns the report.
    ``reset``: empty the bpy session first (jobs); else render in a scene of its own (the add-on)."""
    import bpy
    import cv2

    from blinr.blender.render import render_passes
    from blinr.blender.runs import generate_meshes, load_run
    from blinr.blender.scene import add_lighting, build_scene, track_color
    from blinr.blender.util import reset_blender

    run = load_run(run_path, frames=[int(frame_index)], objects="fits")
    if not run.scenes:
        raise BlenderInputError(f"{run_path}: no frame record {frame_index}")
    sc = run.scenes[0]
    if not sc.objects:
        raise BlenderInputError(f"{run_path}: frame {frame_index} has no fits (an AB3DMOT run has none)")
    if generate:
        generate_meshes([sc], run.problems, prior=run.prior_spec)
    cam = sc.camera(camera) if camera else (sc.cameras[0] if sc.cameras else None)
    if cam is None:
        raise BlenderInputError(f"{run_path}: frame {frame_index} has no cameras")
    with_mesh = [o for o in sc.objects if o.mesh is not None]
    if not with_mesh:
        raise BlenderInputError(f"{run_path}: frame {frame_index}: no fitted meshes (fits without a GLB; try --generate)")
    if reset:
        reset_blender()
        bl_scene = bpy.context.scene
    else:
        old = bpy.data.scenes.get("blinr_reference")
        if old is not None:
            bpy.data.scenes.remove(old)
        bl_scene = bpy.data.scenes.new("blinr_reference")
    build_scene(sc, camera=cam.name, index_by="object", scene=bl_scene, root_name="blinr" if reset else "blinr_reference")
    add_lighting(bl_scene)
    r = render_passes(bl_scene, samples=samples, seed=seed, threads=threads)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rgb = r.srgb8()
    cv2.imwrite(str(out / "cycles.png"), rgb[:, :, ::-1])
    cv2.imwrite(str(out / "mask.png"), r.object_index.astype(np.uint16))
    np.save(out / "depth.npy", r.depth.astype(np.float32))
    photo = None
    if cam.image_path is not None:
        img = cv2.imread(str(cam.image_path), cv2.IMREAD_COLOR)
        if img is not None and img.shape[:2] == rgb.shape[:2]:
            photo = img[:, :, ::-1]
        else:
            run.problems.append(f"photo {cam.image_path} missing or of another size")
    base = photo if photo is not None else np.zeros_like(rgb)
    outline = np.ascontiguousarray(base.copy())
    for o in with_mesh:
        m = (r.object_index == 1 + o.object_id).astype(np.uint8)
        contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        col = tuple(int(255 * c) for c in track_color(o.track_id if o.track_id is not None else o.object_id)[:3])
        cv2.drawContours(outline, contours, -1, col, 1)
    cv2.imwrite(str(out / "side_by_side.png"), np.concatenate([base, rgb, outline], 1)[:, :, ::-1])
    report = {"run": str(run_path), "frame_index": int(frame_index), "camera": cam.name, "samples": samples,
              "cycles_s": r.seconds, "objects": {}, "problems": run.problems}
    try:
        from blinr.blender.agreement import diffrender_object_map, mask_agreement

        obj, _ = diffrender_object_map(sc, cam)
        agree = mask_agreement(r.object_index, obj, [1 + o.object_id for o in with_mesh])
    except ImportError as exc:
        agree = {}
        run.problems.append(f"diffrender not available ({exc})")
    for o in with_mesh:
        k = 1 + o.object_id
        report["objects"][str(o.object_id)] = {"track_id": o.track_id, "detection_index": o.detection_index,
                                               "pixels": int((r.object_index == k).sum()), **agree.get(k, {})}
    (out / "reference.json").write_text(json.dumps(report, indent=1))
    return report


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="blinr.blender.reference", description="Cycles reference view of a fitted frame.")
    ap.add_argument("run", type=Path)
    ap.add_argument("--frame", type=int, required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--camera", default=None)
    ap.add_argument("--samples", type=int, default=16)
    ap.add_argument("--generate", action="store_true", help="generate meshes from the fitted latents where no GLB was stored")
    ap.add_argument("--threads", type=int, default=None)
    args = ap.parse_args(argv)
    rep = render_reference(args.run, args.frame, args.out, camera=args.camera, samples=args.samples, generate=args.generate,
                           threads=args.threads)
    for p in rep["problems"]:
        print(f"blinr: warning: {p}", file=sys.stderr)
    print(json.dumps({k: v for k, v in rep.items() if k != "problems"}))
    return 0


if __name__ == "__main__":
    sys.exit(run_job(main))
