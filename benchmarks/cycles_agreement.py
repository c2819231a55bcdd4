"""Cycles vs diffrender on the same scene: procedural cars (unseen seeds >= 1_000_000) in a parking
row and on a road (half in metres, half as normalised canonical meshes with a scale, as fits are),
seen by two cameras with an off-centre principal point; object masks from Cycles' object-index pass
and from diffrender's ``rast.object``; depth compared on pixels both cover.

Usage: python benchmarks/cycles_agreement.py [--width 320 --height 240 --samples 16 --cars 5 --seed 0]
Last stdout line: JSON with mask_iou_mean, mask_iou_min, centroid_err_px (mean), centroid_err_px_max,
depth_abs_err_median_m, cycles_s (mean render time per view), views, objects, targets.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from blinr.blender.agreement import diffrender_object_map, mask_agreement  # noqa: E402
from blinr.blender.testing import look_at  # noqa: E402
from blinr.blender.util import script_args  # noqa: E402


def make_scene(n_cars: int, width: int, height: int, seed: int, resolution: float = 0.05):
    from blinr.prior.procedural import generate_car
    from blinr.scene import Camera, Scene, SceneObject

    rng = np.random.default_rng(seed)
    objs = []
    for i in range(n_cars):
        car = generate_car(1_000_000 + seed * 100 + i, resolution=resolution)
        l, w, h = car.size_lwh
        if i % 2 == 0:  # parking row, nose in
            x, y, yaw = -6.0 + 3.0 * i + rng.uniform(-0.3, 0.3), 4.0, np.pi / 2 + rng.uniform(-0.15, 0.15)
        else:  # road lane
            x, y, yaw = -6.0 + 3.0 * i + rng.uniform(-1, 1), -1.5, rng.uniform(-0.2, 0.2)
        if i % 2:  # as the fitter leaves them: the prior's normalised canonical mesh and a scale
            objs.append(SceneObject(i, [x, y, h / 2, l, w, h, yaw], scale=1.0 / car.scale, mesh=car.normalised_mesh()))
        else:  # metres
            objs.append(SceneObject(i, [x, y, h / 2, l, w, h, yaw], scale=1.0, mesh=car.mesh))
    f = 0.9 * width
    K = np.array([[f, 0, (width - 1) / 2 + 3.2], [0, f * 1.0, (height - 1) / 2 - 2.1], [0, 0, 1]])
    cams = [Camera("front", K, look_at((0.5, -14.0, 3.0), (0.0, 1.0, 0.5)), width, height),
            Camera("side", K, look_at((-13.0, -6.0, 4.0), (0.0, 1.5, 0.5)), width, height)]
    return Scene(0, 0.0, cams, objs)


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--samples", type=int, default=16)
    ap.add_argument("--cars", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--filter-width", type=float, default=0.01,
                    help="Cycles pixel filter width in px (~0: the mask sample is the pixel centre; Blender's default is 1.5)")
    ap.add_argument("--save", type=Path, default=None, help="folder for the Cycles PNGs and masks")
    args = ap.parse_args(argv)

    from blinr.blender.render import render_passes
    from blinr.blender.scene import add_ground_plane, add_lighting, build_scene
    from blinr.blender.util import reset_blender

    t0 = time.perf_counter()
    sc = make_scene(args.cars, args.width, args.height, args.seed)
    gen_s = time.perf_counter() - t0
    ground_v = np.array([[-100, -100, 0], [100, -100, 0], [100, 100, 0], [-100, 100, 0]], float)
    ground = (ground_v, np.array([[0, 1, 2], [0, 2, 3]]), 0)
    ids = [1 + o.object_id for o in sc.objects]
    per_view, times = [], []
    for cam in sc.cameras:
        reset_blender()
        build_scene(sc, camera=cam.name)
        add_ground_plane(size=200.0)
        add_lighting()
        r = render_passes(samples=args.samples, seed=args.seed, threads=args.threads, filter_width=args.filter_width)
        times.append(r.seconds)
        obj, depth = diffrender_object_map(sc, cam, extra=[ground])
        per = mask_agreement(r.object_index, obj, ids)
        both = (r.object_index > 0) & (obj > 0) & (r.object_index == obj)
        derr = float(np.median(np.abs(r.depth[both] - depth[both]))) if both.any() else float("nan")
        per_view.append({"camera": cam.name, "objects": per, "depth_abs_err_median_m": derr,
                         "pixel_disagreement": int((r.object_index != obj).sum())})
        print(f"{cam.name}: cycles {r.seconds:.2f}s, " + ", ".join(f"#{k} iou {v['iou']:.4f} dc {v['centroid_err_px']:.3f}px"
                                                                for k, v in per.items()), file=sys.stderr)
        if args.save:
            import cv2

            args.save.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(args.save / f"cycles_{cam.name}.png"), r.srgb8()[:, :, ::-1])
            diff = np.zeros((*obj.shape, 3), np.uint8)
            diff[(r.object_index > 0) & (obj > 0)] = (255, 255, 255)
            diff[(r.object_index > 0) != (obj > 0)] = (0, 0, 255)
            cv2.imwrite(str(args.save / f"mask_diff_{cam.name}.png"), diff)
    ious = [v["iou"] for pv in per_view for v in pv["objects"].values()]
    cerrs = [v["centroid_err_px"] for pv in per_view for v in pv["objects"].values()]
    out = {
        "benchmark": "cycles_agreement",
        "width": args.width, "height": args.height, "samples": args.samples, "filter_width": args.filter_width,
        "views": len(per_view), "objects": len(ious),
        "mask_iou_mean": float(np.mean(ious)), "mask_iou_min": float(np.min(ious)),
        "centroid_err_px": float(np.mean(cerrs)), "centroid_err_px_max": float(np.max(cerrs)),
        "depth_abs_err_median_m": float(np.nanmedian([pv["depth_abs_err_median_m"] for pv in per_view])),
        "cycles_s": float(np.mean(times)), "car_generation_s": gen_s,
        "targets": {"mask_iou_mean": ">= 0.97", "centroid_err_px": "<= 0.5"},
        "targets_met": bool(np.mean(ious) >= 0.97 and np.mean(cerrs) <= 0.5),
    }
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main(script_args()))
