"""Synthetic benchmark sequences: procedural cars (``blinr.prior.procedural.generate_car``, seeds
>= 1_000_000, never used in training) on a ground plane with a road or parking layout, varied
lighting, ego motion and occlusions (cars behind cars, pillars and hedges), rendered with Cycles.
Ground truth: 3D boxes (BOX7, world), track (instance) ids, instance masks, visibility; written as
the folder described in :mod:`blinr.blender.synth_format`. Deterministic per seed.

Headless::

    python -m blinr.blender.synth --seed N --frames F --out DIR [--width 320 --height 240 --samples 16]
    blender -b --python blinr/blender/synth.py -- --seed N --frames F --out DIR
    blinr synth --seed N --frames F --out DIR
"""

from __future__ import annotations

if __name__ == "__main__" and not __package__:  # blender -b --python blinr/blender/synth.py -- ...
    import pathlib
    import sys

    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2]))

import argparse  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from blinr.blender.synth_format import FORMAT, FORMAT_VERSION  # noqa: E402
from blinr.blender.util import BlenderInputError, run_job  # noqa: E402
from blinr.datasets.types import visibility_level  # noqa: E402
from blinr.frames import obj_to_world, wrap_angle  # noqa: E402

CAR_SEED_BASE = 1_000_000  # the prior trains on seeds below this
LAYOUTS = ("road", "parking")


@dataclass
class CarPlan:
    instance: int  # mask id (1-based)
    seed: int
    x0: float
    y0: float
    yaw: float
    speed: float  # m/s along the heading
    car: object = None
    coarse: object = None  # a coarse mesh of the same car, for the visibility estimate

    def box(self, t: float) -> np.ndarray:
        l, w, h = self.car.size_lwh
        x = self.x0 + self.speed * t * math.cos(self.yaw)
        y = self.y0 + self.speed * t * math.sin(self.yaw)
        return np.array([x, y, h / 2, l, w, h, wrap_angle(self.yaw)])


def plan_sequence(
    seed: int, frames: int, dt: float = 0.25, layout: str | None = None, mesh_resolution: float = 0.05, max_cars: int = 14
) -> dict:
    """Everything random about a sequence, from ``seed`` alone."""
    rng = np.random.default_rng([seed, 0x5EED])
    layout = layout or LAYOUTS[int(rng.integers(len(LAYOUTS)))]
    ego_speed = float(rng.uniform(3.0, 8.0) if layout == "road" else rng.uniform(1.5, 3.5))
    span = ego_speed * dt * frames
    cars = _road_cars(rng, span, ego_speed) if layout == "road" else _parking_cars(rng, span)
    cars = sorted(cars, key=lambda c: abs(c[0] - 15.0))[: int(max_cars)]  # keep those nearest the view first
    plans = _car_plans(cars, seed, mesh_resolution)
    occluders = _occluders(rng, layout, span)
    lighting = _lighting(rng)
    ego = _ego(rng, -1.75 if layout == "road" else 0.0, ego_speed)
    return {
        "seed": int(seed),
        "layout": layout,
        "dt": dt,
        "cars": plans,
        "occluders": occluders,
        "lighting": lighting,
        "ego": ego,
        "ground_color": [float(v) for v in rng.uniform(0.25, 0.4, 3)],
    }


def _road_cars(rng: np.random.Generator, span: float, ego_speed: float) -> list[tuple]:
    """(x, y, yaw, speed) of the cars of a road: parked along both kerbs, traffic ahead in the ego lane, oncoming."""
    cars: list[tuple] = []
    for side in (-1, 1):
        x = float(rng.uniform(4, 9))
        while x < span + 45:
            if rng.random() < 0.7:
                cars.append((x, side * 5.2 + rng.normal(0, 0.1), (0.0 if side < 0 else math.pi) + rng.normal(0, 0.04), 0.0))
            x += float(rng.uniform(5.5, 9.0))
    for _ in range(int(rng.integers(1, 3))):  # ahead in the ego lane
        cars.append(
            (float(rng.uniform(10, 30)), -1.75 + rng.normal(0, 0.15), rng.normal(0, 0.02), ego_speed * rng.uniform(0.6, 1.1))
        )
    for _ in range(int(rng.integers(1, 3))):  # oncoming
        cars.append(
            (
                span + float(rng.uniform(15, 45)),
                1.75 + rng.normal(0, 0.15),
                math.pi + rng.normal(0, 0.02),
                float(rng.uniform(3, 8)),
            )
        )
    return cars


def _parking_cars(rng: np.random.Generator, span: float) -> list[tuple]:
    """(x, y, yaw, speed) of the cars of a parking lot: two rows of parked cars and one driving along the aisle."""
    cars: list[tuple] = []
    for row_y, yaw in ((6.0, math.pi / 2), (-6.0, -math.pi / 2)):
        x = float(rng.uniform(3, 6))
        while x < span + 30:
            if rng.random() < 0.75:
                cars.append((x, row_y + rng.normal(0, 0.2), yaw + rng.choice([0, math.pi]) + rng.normal(0, 0.06), 0.0))
            x += float(rng.uniform(2.6, 3.2))
    cars.append((span + float(rng.uniform(12, 25)), 1.2 + rng.normal(0, 0.2), math.pi, float(rng.uniform(1.5, 3.0))))
    return cars


def _car_plans(cars: list[tuple], seed: int, mesh_resolution: float) -> list[CarPlan]:
    """One :class:`CarPlan` per (x, y, yaw, speed), with its procedural car (seed ``CAR_SEED_BASE + 1000 seed + i``)
    and a coarse 12 cm mesh of it."""
    from blinr.prior.procedural import generate_car

    plans = []
    for i, (x, y, yaw, v) in enumerate(cars):
        s = CAR_SEED_BASE + int(seed) * 1000 + i
        plans.append(
            CarPlan(
                i + 1,
                s,
                float(x),
                float(y),
                float(yaw),
                float(v),
                generate_car(s, resolution=mesh_resolution),
                generate_car(s, resolution=0.12).mesh,
            )
        )
    return plans


def _occluders(rng: np.random.Generator, layout: str, span: float) -> list[dict]:
    """1-3 pillars or hedges beside the road or the parking rows."""
    occluders = []
    for _ in range(int(rng.integers(1, 4))):
        kind = "pillar" if rng.random() < 0.5 else "hedge"
        x = float(rng.uniform(6, span + 25))
        y = float((rng.choice([-1, 1])) * (rng.uniform(3.4, 4.0) if layout == "road" else rng.uniform(3.5, 4.2)))
        size = (0.5, 0.5, 3.0) if kind == "pillar" else (float(rng.uniform(2, 5)), 0.8, float(rng.uniform(0.9, 1.4)))
        occluders.append({"kind": kind, "center": [x, y, size[2] / 2], "size": list(size)})
    return occluders


def _lighting(rng: np.random.Generator) -> dict:
    """Sun (direction from elevation and azimuth, strength, a warm tint) and sky."""
    elev = float(rng.uniform(15, 70))
    azim = float(rng.uniform(-math.pi, math.pi))
    sun_dir = [
        -math.cos(math.radians(elev)) * math.cos(azim),
        -math.cos(math.radians(elev)) * math.sin(azim),
        -math.sin(math.radians(elev)),
    ]
    warm = float(rng.uniform(0, 1))
    return {
        "sun_direction": sun_dir,
        "sun_strength": float(rng.uniform(1.5, 5.0)),
        "sun_color": [1.0, 0.95 - 0.15 * warm, 0.9 - 0.3 * warm],
        "sky_color": [float(v) for v in rng.uniform([0.4, 0.5, 0.6], [0.6, 0.7, 0.95])],
        "sky_strength": float(rng.uniform(0.3, 1.0)),
        "sun_elevation_deg": elev,
    }


def _ego(rng: np.random.Generator, y: float, speed: float) -> dict:
    """The ego vehicle's lane offset, speed, yaw wobble and camera mount (height, pitch)."""
    return {
        "y": y,
        "speed": speed,
        "yaw_amp": float(rng.uniform(0, 0.04)),
        "height": 1.5 + float(rng.uniform(-0.1, 0.3)),
        "pitch_deg": float(rng.uniform(3, 8)),
    }


def ego_pose(plan: dict, t: float) -> np.ndarray:
    e = plan["ego"]
    yaw = e["yaw_amp"] * math.sin(0.7 * t)
    T = np.eye(4)
    c, s = math.cos(yaw), math.sin(yaw)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = [e["speed"] * t, e["y"], 0.0]
    return T


def camera_T(plan: dict, T_ego_to_world: np.ndarray) -> np.ndarray:
    """OpenCV T_world_to_cam of the forward camera (ego x forward, z up; camera pitched down)."""
    e = plan["ego"]
    p = math.radians(e["pitch_deg"])
    fwd = np.array([math.cos(p), 0.0, -math.sin(p)])
    right = np.array([0.0, -1.0, 0.0])
    down = np.cross(fwd, right)
    R_cam_in_ego = np.stack([right, down, fwd], 1)  # columns: camera axes in the ego frame
    T_cam_to_ego = np.eye(4)
    T_cam_to_ego[:3, :3] = R_cam_in_ego
    T_cam_to_ego[:3, 3] = [1.5, 0.0, e["height"]]
    return np.linalg.inv(T_ego_to_world @ T_cam_to_ego)


def _static_scene(plan: dict, scene):
    import bpy

    from blinr.blender.mesh import box_mesh, flat_material, mesh_object_from_numpy
    from blinr.blender.scene import add_ground_plane, add_lighting

    g = plan["ground_color"]
    add_ground_plane(scene, size=400.0, z=-0.002, color=(*g, 1.0))
    asphalt = flat_material("asphalt", (0.08, 0.08, 0.09, 1.0), roughness=0.8)
    paint = flat_material("marking", (0.85, 0.85, 0.8, 1.0), roughness=0.5)

    def quad(name, x0, x1, y0, y1, z, mat):
        me = bpy.data.meshes.new(name)
        me.from_pydata([(x0, y0, z), (x1, y0, z), (x1, y1, z), (x0, y1, z)], [], [(0, 1, 2, 3)])
        me.materials.append(mat)
        ob = bpy.data.objects.new(name, me)
        scene.collection.objects.link(ob)

    if plan["layout"] == "road":
        quad("road", -50, 400, -3.5, 3.5, -0.001, asphalt)
        for x in np.arange(-50, 400, 6.0):
            quad(f"dash_{x:.0f}", x, x + 3.0, -0.06, 0.06, 0.0, paint)
    else:
        quad("lot", -50, 400, -10, 10, -0.001, asphalt)
        for x in np.arange(-50, 400, 2.9):
            for y0, y1 in ((3.6, 8.6), (-8.6, -3.6)):
                quad(f"bay_{x:.1f}_{y0:.0f}", x - 0.05, x + 0.05, y0, y1, 0.0, paint)
    occ_mats = {
        "pillar": flat_material("concrete", (0.55, 0.55, 0.52, 1.0), roughness=0.9),
        "hedge": flat_material("hedge", (0.08, 0.25, 0.06, 1.0), roughness=0.9),
    }
    for i, o in enumerate(plan["occluders"]):
        ob = mesh_object_from_numpy(box_mesh(f"{o['kind']}_{i}", o["size"]), f"{o['kind']}_{i}", collection=scene.collection)
        ob.data.materials.clear()
        ob.data.materials.append(occ_mats[o["kind"]])
        ob.location = o["center"]
    lt = plan["lighting"]
    add_lighting(
        scene,
        sun_direction=lt["sun_direction"],
        sun_strength=lt["sun_strength"],
        sun_color=lt["sun_color"],
        sky_color=lt["sky_color"],
        sky_strength=lt["sky_strength"],
    )


def _unoccluded_pixels(car_plans, t, cam) -> dict[int, int]:
    """Pixels each car would cover alone (diffrender, same pixel-centre sampling as the Cycles mask; a
    coarse 12 cm mesh keeps it cheap, so visible fractions are estimates, clipped to 1)."""
    try:
        import torch

        import diffrender as dr
    except ImportError:
        return {}
    from blinr.frames import box7_corners, project_points

    out, verts, faces, fimg, ids, n = {}, [], [], [], [], 0
    for p in car_plans:
        box = p.box(t)
        uv, z = project_points(cam.K, cam.T_world_to_cam, box7_corners(box[None])[0])
        if (z <= 0.05).all() or (
            uv[:, 0].max() < -0.5
            or uv[:, 0].min() > cam.width - 0.5
            or uv[:, 1].max() < -0.5
            or uv[:, 1].min() > cam.height - 0.5
        ):
            out[p.instance] = 0
            continue
        T = cam.T_world_to_cam @ obj_to_world(box)
        m = p.coarse if p.coarse is not None else p.car.mesh
        verts.append(m.vertices.astype(np.float64) @ T[:3, :3].T + T[:3, 3])
        faces.append(m.faces.astype(np.int64) + n)
        fimg.append(np.full(len(m.faces), len(ids)))
        ids.append(p.instance)
        n += len(m.vertices)
    if not ids:
        return out
    try:  # each car alone in its own image of one batch
        rast = dr.rasterize(
            torch.as_tensor(np.concatenate(verts), dtype=torch.float32),
            torch.as_tensor(np.concatenate(faces)),
            torch.as_tensor(np.concatenate(fimg)),
            torch.as_tensor(np.concatenate(fimg)),
            torch.as_tensor(cam.K, dtype=torch.float32),
            size=(cam.height, cam.width),
            num_images=len(ids),
        )
    except Exception:  # noqa: BLE001 - visibility is optional ground truth
        return {}
    counts = rast.mask.flatten(1).sum(1).tolist()
    out.update({i: int(c) for i, c in zip(ids, counts, strict=True)})
    return out


def render_sequence(
    seed: int,
    frames: int,
    out: str | Path,
    *,
    width: int = 320,
    height: int = 240,
    samples: int = 16,
    dt: float = 0.25,
    layout: str | None = None,
    depth: bool = False,
    threads: int | None = None,
    overwrite: bool = False,
    max_cars: int = 14,
    visibility: bool = True,
    detections: bool = False,
) -> Path:
    """Render sequence ``seed`` with ``frames`` frames into ``out``; returns the sequence.json path."""
    import bpy

    from blinr.blender.scene import build_scene
    from blinr.blender.util import reset_blender
    from blinr.io import atomic_write_json, check_new_output

    if frames < 1:
        raise BlenderInputError(f"--frames must be >= 1, got {frames}")
    if width < 8 or height < 8:
        raise BlenderInputError(f"image size must be at least 8x8, got {width}x{height}")
    out = Path(out)
    check_new_output(out / "sequence.json", overwrite=overwrite)
    t_start = time.perf_counter()
    plan = plan_sequence(seed, frames, dt=dt, layout=layout, max_cars=max_cars)
    scenes = _frame_scenes(plan, frames, dt, width, height)
    reset_blender()
    scene = bpy.context.scene
    build_scene([s for s, _ in scenes], meshes=True, index_by="track", scene=scene)
    _static_scene(plan, scene)
    doc_frames = []
    render_s = 0.0
    for s, T_ego in scenes:
        cam_rec, object_index, seconds = _render_frame(scene, s, out, seed=seed, samples=samples, threads=threads, depth=depth)
        render_s += seconds
        alone = _unoccluded_pixels(plan["cars"], s.timestamp, s.cameras[0]) if visibility else {}
        doc_frames.append(
            {
                "index": s.frame_index,
                "timestamp": s.timestamp,
                "token": f"synth-{seed}-{s.frame_index:06d}",
                "T_ego_to_world": T_ego.tolist(),
                "cameras": [cam_rec],
                "annotations": _annotations(plan["cars"], s.timestamp, object_index, alone),
            }
        )
    doc = _sequence_doc(plan, doc_frames, samples=samples, width=width, height=height, render_s=render_s)
    doc["seconds"] = time.perf_counter() - t_start
    if detections:
        _add_detections(doc, out / "sequence.json", seed)
    return atomic_write_json(out / "sequence.json", doc, indent=1)  # written once, when complete


def _frame_scenes(plan: dict, frames: int, dt: float, width: int, height: int) -> list[tuple]:
    """(:class:`blinr.scene.Scene`, T_ego_to_world) of every frame: the forward camera and every car (the meshes
    on the first frame only: the scene builder keeps them)."""
    from blinr.scene import Camera, Scene, SceneObject

    f = 0.75 * width
    K = np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])
    scenes = []
    for i in range(frames):
        t = i * dt
        T_ego = ego_pose(plan, t)
        cam = Camera("front", K, camera_T(plan, T_ego), width, height)
        objs = [
            SceneObject(
                p.instance - 1, p.box(t), scale=1.0, mesh=p.car.mesh if i == 0 else None, track_id=p.instance - 1, label="car"
            )
            for p in plan["cars"]
        ]
        scenes.append((Scene(i, t, [cam], objs), T_ego))
    return scenes


def _render_frame(scene, s, out: Path, *, seed: int, samples: int, threads: int | None,
                  depth: bool) -> tuple[dict, np.ndarray, float]:
    """Render frame ``s`` (a :class:`blinr.scene.Scene`) and write its image, mask (and depth) under ``out``.

    Returns the camera record, the object-index image (H, W) and the render seconds.
    """
    import cv2

    from blinr.blender.render import render_passes
    from blinr.scene import camera_record

    cam = s.cameras[0]
    r = render_passes(scene, samples=samples, seed=seed, frame=s.frame_index, threads=threads, filter_width=1.5)
    # the mask: object index of the pixel centre is jittered by the 1.5 px filter; take it from a
    # second, centre-sampled data pass so masks match the pinhole model exactly
    rm = render_passes(scene, samples=1, seed=seed, frame=s.frame_index, threads=threads, filter_width=0.01)
    img_rel = f"images/{cam.name}/{s.frame_index:06d}.png"
    mask_rel = f"masks/{cam.name}/{s.frame_index:06d}.png"
    (out / img_rel).parent.mkdir(parents=True, exist_ok=True)
    (out / mask_rel).parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out / img_rel), r.srgb8()[:, :, ::-1])
    cv2.imwrite(str(out / mask_rel), rm.object_index.astype(np.uint16))
    cam_rec = {**camera_record(cam, img_rel), "width": cam.width, "height": cam.height, "mask_path": mask_rel}
    if depth:
        dep_rel = f"depth/{cam.name}/{s.frame_index:06d}.npy"
        (out / dep_rel).parent.mkdir(parents=True, exist_ok=True)
        np.save(out / dep_rel, rm.depth.astype(np.float32))
        cam_rec["depth_path"] = dep_rel
    return cam_rec, rm.object_index, r.seconds + rm.seconds


def _annotations(car_plans: list[CarPlan], t: float, object_index: np.ndarray, alone: dict[int, int]) -> list[dict]:
    """Ground truth of the cars in view at time ``t``: box, ids, mask pixels, unoccluded pixels (``alone``) and
    the visible fraction with its visibility level."""
    anns = []
    for p in car_plans:
        px = int((object_index == p.instance).sum())
        full = alone.get(p.instance)
        vis_frac = min(1.0, px / full) if full else (0.0 if full == 0 else None)
        if px == 0 and not full:
            continue  # not in view
        anns.append(
            {
                "box": p.box(t).tolist(),
                "label": "car",
                "instance_id": f"car_{p.instance:03d}",
                "mask_id": p.instance,
                "num_pts": -1,
                "mask_pixels": px,
                "unoccluded_pixels": full,
                "visible_fraction": vis_frac,
                "visibility": visibility_level(vis_frac),
                "speed": p.speed,
            }
        )
    return anns


def _sequence_doc(plan: dict, doc_frames: list[dict], *, samples: int, width: int, height: int, render_s: float) -> dict:
    """The sequence.json document (:mod:`blinr.blender.synth_format`) of a rendered plan, without ``seconds``."""
    seed = plan["seed"]
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "name": f"synth-{seed:06d}",
        "seed": int(seed),
        "layout": plan["layout"],
        "dt": plan["dt"],
        "render": {
            "engine": "CYCLES",
            "device": "CPU",
            "samples": samples,
            "width": width,
            "height": height,
            "seconds_total": render_s,
        },
        "lighting": plan["lighting"],
        "ego": plan["ego"],
        "occluders": plan["occluders"],
        "instances": [
            {
                "instance_id": f"car_{p.instance:03d}",
                "mask_id": p.instance,
                "car_seed": p.seed,
                "body_type": p.car.body_type,
                "paint": p.car.paint_name,
                "size_lwh": list(p.car.size_lwh),
                "speed": p.speed,
            }
            for p in plan["cars"]
        ],
        "frames": doc_frames,
    }


def _add_detections(doc: dict, path: Path, seed: int) -> None:
    """Simulated monocular detections in every frame of ``doc``, seeded by the sequence seed, so that
    ``blinr track sequence`` runs on the folder as is."""
    from blinr.datasets.sequence import sequence_from_doc
    from blinr.datasets.types import detection_record
    from blinr.detections.simulate import simulate_detections

    dets = simulate_detections(sequence_from_doc(doc, path)[0], seed=seed)
    for f, ds in zip(doc["frames"], dets, strict=True):
        f["detections"] = [detection_record(d) for d in ds]
    doc["detections"] = "blinr.detections.simulate (default config), seed = sequence seed"


def add_arguments(ap: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The job's options (shared by ``python -m blinr.blender.synth`` and ``blinr synth``)."""
    ap.add_argument("--seed", type=int, required=True, help="sequence seed (car seeds are 1_000_000 + 1000 * seed + k)")
    ap.add_argument("--frames", type=int, required=True, help="frames to render")
    ap.add_argument("--out", type=Path, required=True, help="sequence folder to write (docs/sequence_format.md)")
    ap.add_argument("--width", type=int, default=320, help="image width in pixels")
    ap.add_argument("--height", type=int, default=240, help="image height in pixels")
    ap.add_argument("--samples", type=int, default=16, help="Cycles samples per pixel")
    ap.add_argument("--dt", type=float, default=0.25, help="seconds between frames")
    ap.add_argument("--layout", choices=LAYOUTS, default=None, help="default: drawn from the seed")
    ap.add_argument("--depth", action="store_true", help="also write depth maps (.npy)")
    ap.add_argument("--threads", type=int, default=None, help="render threads (default: Blender's, all cores)")
    ap.add_argument("--max-cars", type=int, default=14, help="most cars in the street")
    ap.add_argument("--no-visibility", action="store_true", help="skip the visible-fraction estimate (diffrender)")
    ap.add_argument("--detections", action="store_true", help="also store simulated detections (blinr.detections.simulate)")
    ap.add_argument("--overwrite", action="store_true", help="replace an existing --out folder")
    return ap


def run_args(args: argparse.Namespace) -> int:
    from blinr.io import OutputExistsError

    try:
        path = render_sequence(args.seed, args.frames, args.out, width=args.width, height=args.height, samples=args.samples,
                               dt=args.dt, layout=args.layout, depth=args.depth, threads=args.threads, overwrite=args.overwrite,
                               max_cars=args.max_cars, visibility=not args.no_visibility,
                               detections=args.detections)
    except OutputExistsError as exc:
        raise BlenderInputError(str(exc)) from None
    print(path)
    return 0


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="blinr synth", description="Render a synthetic benchmark sequence of procedural cars.")
    return run_args(add_arguments(ap).parse_args(argv))


if __name__ == "__main__":
    sys.exit(run_job(main))
