"""Photo textures (#23, "renders that look like the car"): does a track's texture baked from its other frames
predict how the car looks in a frame it did not use?

Each set is tracked once with the defaults a user gets (``blinr track ... --method inr``: per-frame fits, then the
joint fit of parked tracks, whose latents give the track one mesh; the run folder is kept under ``--work`` and
resumed). For every track drawn with one mesh over several frames, and every frame and camera that shows it
(:func:`blinr.photo_texture.render_view`, at least ``MIN_PIXELS`` of its own pixels), the texture is baked from
the track's *other* frames (every camera, the frame's other cars as occluders: each view sampled once,
:func:`blinr.photo_texture.sample_view`, and the other frames' samples blended, as
:func:`blinr.photo_texture.bake_photo_texture` does) and drawn in the held-out view, beside the prior's own texture
of the same mesh (what the Blender replay drew before). Reported, medians over the held-out views, on the car's own
pixels away from its outline:

- ``psnr_prior`` / ``psnr_photo``: masked PSNR (dB) of the prior's texture and of the photo texture against the
  photo;
- ``psnr_prior_gain`` / ``psnr_photo_gain``: the same after the best gain per colour channel for that view (fitted
  on the view itself: it removes the camera's exposure, which neither texture knows);
- ``psnr_photo_all``: the photo texture baked from every frame, including the one drawn (the replay's case);
- ``seen``: the share of the atlas a held-out bake took from a photo directly (the rest: mirrored or the prior's).

Sets: ``centerpoint`` (scene-0916 keyframes 0-11, every camera, CenterPoint boxes, ``--preset lidar``) and
``synth:S`` (a built-in synthetic street of seed S, simulated persistent detections).

    python benchmarks/photo_texture.py [--sets centerpoint,synth:1,synth:2,synth:3,synth:4,synth:5] [--work runs/photo_texture]

Prints a table and, as its last line, one JSON object.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(1, str(Path(__file__).resolve().parent))

DEFAULT_SETS = "centerpoint,synth:1,synth:2,synth:3,synth:4,synth:5"
NUSCENES_FRAMES = 12  # scene-0916 keyframes 0-11
MIN_PIXELS = 200  # a held-out view counts when the car covers at least this many of its own pixels
STRIPS = 2  # pictures per set for --figure


def make_run(name: str, work: Path) -> Path:
    """The set's run folder, tracked with the defaults (joint fit included) and resumed when it is there."""
    import refine

    from blinr.datasets.types import Sequence
    from blinr.run import RunFolder
    from blinr.track.pipeline import run_tracking

    if name == "centerpoint":
        from blinr.datasets.nuscenes import read_scene
        from blinr.detections.io import read_detection_results

        if not refine.DATA.is_dir():
            raise SystemExit(f"{refine.DATA}: scene-0916 not found (set BLINR_SHARED_DATA); run with --sets synth:...")
        full = read_scene(refine.DATA, "scene-0916")
        seq = Sequence(full.name, full.frames[:NUSCENES_FRAMES])
        dets = read_detection_results(refine.DATA / "detections" / "centerpoint_val.json", full)[0][:NUSCENES_FRAMES]
        preset, config = "lidar", {"detections": "centerpoint_val.json", "frames": NUSCENES_FRAMES}
    else:
        from blinr.detections.simulate import simulate_detections, simulator_config
        from blinr.synthetic import make_scenario, make_sequence

        seed = int(name.split(":")[1])
        seq = make_sequence(make_scenario(seed, frames=refine.SYNTH_FRAMES), work / f"synth{seed}" / "images")
        dets = simulate_detections(seq, seed=seed, config=simulator_config("persistent"))
        preset, config = None, {"detections": "simulated", "errors": "persistent", "seed": seed}
    path = work / f"run_{name.replace(':', '')}"
    run = RunFolder.create(path, command="benchmarks/photo_texture.py", config=config, dataset=seq.name,
                           sequence=seq.name, method="inr", preset=preset,
                           cameras=sorted({c.name for f in seq.frames for c in f.cameras}))
    if not {f.index for f in seq.frames} <= set(run.completed_frames()):
        run_tracking(seq, dets, method="inr", preset=preset, run=run, progress=True)
    return path


def _psnr(a: np.ndarray, b: np.ndarray, m: np.ndarray, gain: bool = False) -> float:
    if gain:  # the best gain per channel, least squares on the mask
        a = a * (a[m] * b[m]).sum(0) / np.maximum((a[m] ** 2).sum(0), 1e-9)
    return float(10 * np.log10(1.0 / max(float(((a - b) ** 2)[m].mean()), 1e-10)))


def _track_rows(tid: int, members: list, photo, strips: list | None) -> list[dict[str, Any]]:
    """The held-out figures of one track's views (module docstring); up to ``STRIPS`` pictures (photo, prior's
    texture, photo texture from the other frames, from every frame) appended to ``strips``."""
    from blinr.photo_texture import atlas_surface, blend, heading_agrees, object_view, render_view, sample_view

    # the views a bake uses (blinr.photo_texture.bake_tracks): a heading that agrees with the track's, a photo
    members = [m for m, ok in zip(members, heading_agrees(members), strict=True) if ok and photo(m[2]) is not None]
    if not members:
        return []
    mesh = members[0][1].mesh
    surface = atlas_surface(mesh)
    samples = [sample_view(mesh, surface, object_view(s, o, cam, photo(cam))) for s, o, cam in members]  # once each
    frames = [s.frame_index for s, _, _ in members]
    everything, _ = blend(mesh, surface, samples)
    rows = []
    for (s, o, cam), own_samples in zip(members, samples, strict=True):
        v = None if own_samples is None else object_view(s, o, cam, photo(cam))
        prior = None if v is None else render_view(mesh, v)
        if prior is None or prior[1].sum() < MIN_PIXELS:
            continue
        baked, st = blend(mesh, surface, [smp for g, smp in zip(frames, samples, strict=True) if g != s.frame_index])
        held = render_view(baked, v)[0]
        own, m, ph = render_view(everything, v)[0], prior[1], prior[2]
        rows.append({"track": tid, "frame": s.frame_index, "psnr_prior": _psnr(prior[0], ph, m),
                     "psnr_photo": _psnr(held, ph, m), "psnr_prior_gain": _psnr(prior[0], ph, m, True),
                     "psnr_photo_gain": _psnr(held, ph, m, True), "psnr_photo_all": _psnr(own, ph, m), "seen": st.seen})
        if strips is not None and len(strips) < STRIPS and m.sum() > 4 * MIN_PIXELS:
            strips.append(np.concatenate([ph, prior[0], held, own], 1))
    return rows


def evaluate_run(path: Path, strips: list | None = None) -> dict[str, Any]:
    """Held-out photo-texture figures of one run folder (module docstring); pictures into ``strips``."""
    import cv2

    from blinr.blender.runs import generate_meshes, load_run
    from blinr.photo_texture import track_mesh_views

    run = load_run(path, meshes=False)
    generate_meshes(run.scenes, run.problems, prior=run.prior_spec)
    cache: dict[str, np.ndarray | None] = {}

    def photo(cam) -> np.ndarray | None:
        if str(cam.image_path) not in cache:
            img = None if cam.image_path is None else cv2.imread(str(cam.image_path), cv2.IMREAD_COLOR)
            cache[str(cam.image_path)] = None if img is None else np.ascontiguousarray(img[:, :, ::-1])
        return cache[str(cam.image_path)]

    rows, t0 = [], time.perf_counter()
    for (tid, _), members in track_mesh_views(run.scenes).items():
        rows += _track_rows(tid, members, photo, strips)
    keys = ("psnr_prior", "psnr_photo", "psnr_prior_gain", "psnr_photo_gain", "psnr_photo_all", "seen")
    out = {k: round(float(np.median([r[k] for r in rows])), 3) if rows else None for k in keys}
    out.update(views=len(rows), tracks=len({r["track"] for r in rows}), seconds=round(time.perf_counter() - t0, 1))
    out["photo_better"] = round(float(np.mean([r["psnr_photo_gain"] > r["psnr_prior_gain"] for r in rows])), 3) if rows else None
    return out


def write_figure(strips: list, path: Path) -> None:
    """The pictures as one JPEG, each row scaled to 128 px high."""
    import cv2

    from blinr.io import atomic_write_bytes

    rows = [cv2.resize(s, (int(s.shape[1] * 128 / s.shape[0]), 128), interpolation=cv2.INTER_AREA) for s in strips]
    width = max(r.shape[1] for r in rows)
    img = np.concatenate([np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0))) for r in rows], 0)
    ok, buf = cv2.imencode(".jpg", (np.clip(img, 0, 1)[:, :, ::-1] * 255).astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 90])
    atomic_write_bytes(path, buf.tobytes())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sets", default=DEFAULT_SETS)
    ap.add_argument("--work", type=Path, default=Path("runs/photo_texture"))
    ap.add_argument("--figure", type=Path, default=None, help="also write pictures of held-out views of the synthetic "
                    "sets (photo, prior's texture, photo texture from the other frames, from every frame) to this JPEG "
                    "(nuScenes photos are not kept in docs/: CC BY-NC-SA)")
    args = ap.parse_args()
    result: dict[str, Any] = {}
    strips: list = []
    for name in args.sets.split(","):
        mine: list | None = [] if args.figure and name.startswith("synth") else None
        result[name] = evaluate_run(make_run(name, args.work), mine)
        strips += mine or []
        print(name, json.dumps(result[name]), flush=True)
    if args.figure and strips:
        write_figure(strips, args.figure)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
