"""``blinr track``: track a sequence into a run folder (docs/run_format.md).

- ``blinr track nuscenes --dataroot DIR --version v1.0-mini --scene SCENE --detections FILE
  --method inr|ab3dmot [--cameras CAM_FRONT,...|all] --out OUTDIR [--preset P] [--seed N] [--eval]``
- ``blinr track kitti --root DIR --seq 0001 [--detections FILE] --method ab3dmot --out OUTDIR``
- ``blinr track sequence --path SEQDIR [--detections FILE] --method ab3dmot --out OUTDIR``

Re-running the same command on the same ``--out`` resumes an interrupted run.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path

log = logging.getLogger(__name__)


def _prior_spec(value: str) -> str:
    import argparse

    from blinr.prior import check_prior_spec

    try:
        return check_prior_spec(value)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "track", help="track a sequence (INR tracker or AB3DMOT) into a run folder", description=__doc__.splitlines()[0]
    )
    sub = p.add_subparsers(dest="track_command", metavar="DATASET")
    _register_nuscenes(sub)
    _register_kitti(sub)
    _register_sequence(sub)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def _add_run_options(q, methods=("inr", "ab3dmot")) -> None:
    """The options every `blinr track` dataset takes: method, preset, run folder, seed, fit, prior, overrides."""
    q.add_argument("--method", choices=methods, required=True,
                   help="inr: fit a generative car to every detection, then track; ab3dmot: track the boxes")
    q.add_argument(
        "--preset",
        default=None,
        help="inr: paper (default) | reference | lidar (LiDAR boxes); ab3dmot: nuscenes | kitti (default per dataset)",
    )
    q.add_argument("--out", type=Path, required=True, help="run folder (created; resumed if it holds the same run)")
    q.add_argument("--seed", type=int, default=0, help="seed passed to the fitter (the trackers are deterministic)")
    q.add_argument(
        "--fit",
        choices=("full", "none"),
        default="full",
        help="inr only: 'none' tracks the raw detection boxes without fitting (no latents; an ablation/check)",
    )
    q.add_argument(
        "--prior",
        type=_prior_spec,
        default="shipped",
        metavar="{shipped,materials,standin,get3d:PATH}",
        help="inr: the generative prior (materials: the shipped geometry with material slots, colour and specular "
        "weight per slot, blinr/prior/MODEL_CARD.md; standin: a template car, no weights; get3d:PATH[?options]: a GET3D "
        "checkpoint, docs/get3d.md)",
    )
    q.add_argument(
        "--tracker-set",
        nargs="+",
        default=None,
        metavar="KEY=VALUE",
        help="override tracker settings of the preset, VALUE as JSON (e.g. min_score=0 accept=0.8 "
        "'weights={\"latent\": 0}'); see docs/tracking.md",
    )
    q.add_argument(
        "--fit-set",
        nargs="+",
        default=None,
        metavar="KEY=VALUE",
        help="inr: override fitter settings (fields of blinr.fit.FitConfig), VALUE as JSON (e.g. "
        "perceptual=lpips vgg_weights=vgg16.pth, preset=paper, mesh_cells=[32,16,16]); see docs/tracking.md",
    )
    q.add_argument(
        "--joint",
        choices=("on", "off"),
        default="on",
        help="inr: fit each parked track jointly over a window of keyframes (its one shape and texture over all its "
        "views; docs/tracking.md, 'The joint fit')",
    )
    q.add_argument(
        "--joint-set",
        nargs="+",
        default=None,
        metavar="KEY=VALUE",
        help="inr: override the joint fit's settings (fields of blinr.fit.joint.JointConfig: window, stride, every, "
        "min_frames, fit), VALUE as JSON",
    )
    q.add_argument("--progress", action="store_true", help="show a progress bar")


def _add_many_options(q, option: str) -> None:
    """The options of a many-scene run (``option``: ``--scenes`` or ``--paths``; docs/scale.md)."""
    g = q.add_argument_group(f"many scenes (with {option})")
    g.add_argument("--workers", type=positive_int, default=None, help="scenes at a time (default: the cores); each worker gets "
                   "cores / workers torch threads")
    g.add_argument("--ray", default=None, metavar="ADDRESS", help="run the scenes on a Ray cluster (auto, HOST:PORT, "
                   "ray://HOST:10001; pip install -e '.[cluster]'); paths must be shared by the nodes")
    g.add_argument("--retries", type=int, default=2, help="tries after a scene's first failure")
    g.add_argument("--report", action="store_true", help="also write each scene's HTML report to OUT/reports/<scene>")
    g.add_argument("--replay", action="store_true", help="also render each scene's six-camera Blender replay")


def _register_nuscenes(sub) -> None:
    """``blinr track nuscenes``: one scene or many, with detection-results JSON."""
    n = sub.add_parser("nuscenes", help="nuScenes scene(s) with detection-results JSON")
    n.add_argument("--dataroot", type=Path, required=True, help="nuScenes root (holds the version folder and samples/)")
    n.add_argument("--version", default="v1.0-mini", help="nuScenes version folder under DATAROOT")
    which = n.add_mutually_exclusive_group(required=True)
    which.add_argument("--scene", help="one scene: --out is its run folder")
    which.add_argument("--scenes", help="many scenes: all (those the dataroot holds) | split:NAME (a devkit split) | "
                       "scene-a,scene-b; --out gets one run folder per scene and the merged submission (docs/scale.md)")
    n.add_argument("--detections", type=Path, required=True,
                   help="nuScenes detection-results JSON (e.g. DATAROOT/detections/centerpoint_val.json)")
    n.add_argument("--cameras", default="all", help="CAM_FRONT,CAM_BACK,... or all")
    n.add_argument("--eval", action="store_true", help="also evaluate (car) and write metrics.json")
    n.add_argument(
        "--frames",
        type=frame_slice,
        default=None,
        help="START:STOP keyframe slice (a quick partial run; --eval, blinr eval and blinr report score those frames only)",
    )
    _add_run_options(n)
    _add_many_options(n, "--scenes")
    n.set_defaults(func=_nuscenes)


def _register_kitti(sub) -> None:
    """``blinr track kitti``: one KITTI tracking sequence."""
    k = sub.add_parser("kitti", help="a KITTI tracking sequence (label_02 / calib layout)")
    k.add_argument("--root", type=Path, required=True, help="folder with training/label_02, training/calib")
    k.add_argument("--seq", required=True, help="sequence number, e.g. 0001")
    k.add_argument(
        "--detections",
        type=Path,
        default=None,
        help="AB3DMOT-style detections (default: ROOT/detections/pointrcnn_Car_val/SEQ.txt)",
    )
    _add_run_options(k)
    k.set_defaults(func=_kitti)


def _register_sequence(sub) -> None:
    """``blinr track sequence``: one blinr sequence folder or many."""
    s = sub.add_parser("sequence", help="blinr sequence folder(s) (docs/sequence_format.md)")
    which = s.add_mutually_exclusive_group(required=True)
    which.add_argument("--path", type=Path, help="one sequence: --out is its run folder")
    which.add_argument("--paths", type=Path, nargs="+", help="many sequences: --out gets one run folder per sequence "
                       "(named after its folder) and the merged submission (docs/scale.md)")
    s.add_argument(
        "--detections", type=Path, default=None, help="detection-results JSON (default: the sequence's own detections)"
    )
    s.add_argument("--cameras", default=None, help="comma-separated camera names (default all of the sequence)")
    _add_run_options(s)
    _add_many_options(s, "--paths")
    s.set_defaults(func=_sequence)


def frame_slice(spec: str) -> str:
    """An argparse type: ``START:STOP`` (either may be empty), checked before anything is loaded."""
    import argparse

    parts = spec.split(":")
    try:
        if len(parts) != 2:
            raise ValueError
        bounds = [int(x) for x in parts if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be START:STOP keyframes (e.g. 0:8), got {spec!r}") from None
    if any(b < 0 for b in bounds):
        raise argparse.ArgumentTypeError(f"START and STOP count keyframes from 0, got {spec!r}")
    return spec


def positive_int(value: str) -> int:
    """An argparse type: an integer >= 1."""
    import argparse

    try:
        n = int(value)
    except ValueError:
        n = 0
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be a whole number >= 1, got {value!r}")
    return n


def _slice(seq, spec: str):
    from blinr.datasets.types import Sequence

    a, b = (int(x) if x.strip() else None for x in frame_slice(spec).split(":"))
    frames = seq.frames[a:b]
    if not frames:
        raise ValueError(f"--frames {spec}: no frames of {seq.name} ({len(seq.frames)} keyframes)")
    return Sequence(seq.name, frames)


def _fit_fn(args, run=None):
    from blinr.track.pipeline import load_fitter

    if args.method != "inr":
        return None
    if args.fit == "none":

        def identity(frame, dets, cameras):
            return [{"detection_index": i, "box": d.box, "camera": d.camera} for i, d in enumerate(dets)]

        return identity
    options = {"seed": args.seed, **_fit_settings(args)}
    return load_fitter(options, patch_dir=None if run is None else run.patches_dir, prior=args.prior)


def _fit_settings(args) -> dict:
    """The ``--fit-set`` overrides, checked against :class:`blinr.fit.FitConfig` (unknown keys and bad
    values fail here, before anything is written)."""
    settings = parse_settings(getattr(args, "fit_set", None), "--fit-set")
    if not settings:
        return {}
    if args.method != "inr" or args.fit != "full":
        raise ValueError("--fit-set: only with --method inr and --fit full (nothing is fitted otherwise)")
    import dataclasses

    from blinr.fit import FitConfig

    fields = {f.name for f in dataclasses.fields(FitConfig)} - {"seed", "patch_dir", "device"}
    unknown = sorted(set(settings) - fields)
    if unknown:
        have = ", ".join(sorted(fields))
        raise ValueError(
            f"--fit-set: unknown fitter setting(s) {', '.join(unknown)}; have {have} (--seed sets the seed; "
            "the command line fits on the CPU)"
        )
    try:
        FitConfig(**settings)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"--fit-set: {exc}") from exc
    return settings


def _joint_config(args):
    """The joint fit of an ``--method inr --fit full`` run (:class:`blinr.fit.joint.JointConfig` with the
    ``--joint-set`` overrides), or None (``--joint off``, or nothing is fitted); bad settings fail here."""
    settings = parse_settings(getattr(args, "joint_set", None), "--joint-set")
    fitted = args.method == "inr" and getattr(args, "fit", "full") == "full"
    if getattr(args, "joint", "on") == "off" or not fitted:
        if settings:
            raise ValueError("--joint-set: only with --method inr, --fit full and --joint on")
        return None
    try:
        from blinr.fit.joint import JointConfig
    except ImportError as exc:
        from blinr.track.pipeline import FitterUnavailable

        raise FitterUnavailable(f"fitter not available: --method inr needs blinr.fit ({exc}); use --method ab3dmot "
                                "meanwhile") from exc
    try:
        return JointConfig(**settings)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"--joint-set: {exc}") from exc


def parse_settings(items: list[str] | None, option: str = "--tracker-set") -> dict:
    """``KEY=VALUE`` items -> dict; VALUE parsed as JSON, else kept as a string."""
    out: dict = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"{option}: expected KEY=VALUE, got {item!r}")
        try:
            out[key.strip()] = json.loads(value)
        except json.JSONDecodeError:
            out[key.strip()] = value
    return out


def _fit_config_record(args) -> dict | None:
    """Every fitter setting of an ``--method inr --fit full`` run (defaults included), so
    that a resume by a blinr whose fitter defaults differ is refused instead of mixing two fitters."""
    if args.method != "inr" or args.fit != "full":
        return None
    import dataclasses

    from blinr.fit import FitConfig

    cfg = dataclasses.asdict(FitConfig(seed=args.seed, **_fit_settings(args)))
    cfg.pop("patch_dir")
    return cfg


def _check_settings(args, preset: str) -> dict:
    """The ``--tracker-set`` overrides; fails on an unknown preset or setting (tracker or ``--fit-set``)
    before anything is read or written."""
    from blinr.track.pipeline import make_tracker

    overrides = parse_settings(args.tracker_set)
    make_tracker(args.method, preset, overrides)
    _fit_settings(args)
    _joint_config(args)
    return overrides


def _config(args, tracker_overrides: dict | None = None, **extra) -> dict:
    """The run folder's config; ``tracker_overrides``: the tracker settings in effect (default: ``--tracker-set``)."""
    cfg = {
        "method": args.method,
        "preset": args.preset,
        "tracker_set": parse_settings(args.tracker_set) or None,
        "fit_set": parse_settings(args.fit_set, "--fit-set") or None,
        "fit_config": _fit_config_record(args),
        "seed": args.seed,
        "fit": args.fit if args.method == "inr" else None,
        "prior": args.prior if args.method == "inr" and args.fit == "full" else None,
        "joint": None if (jc := _joint_config(args)) is None else dataclasses.asdict(jc),
    }
    cfg.update(extra)
    from blinr.track.pipeline import tracker_config_record

    overrides = parse_settings(args.tracker_set) if tracker_overrides is None else tracker_overrides
    cfg["tracker_config"] = tracker_config_record(args.method, cfg["preset"], overrides)
    return cfg


def _noise_from_meta(args, overrides: dict, meta: dict, preset: str) -> dict:
    """The INR tracker's detector noise model from what the detections file says it holds: LiDAR boxes
    (``meta.use_lidar``) or ground truth (``meta.blinr_gt``) are precise, so a preset made for camera detections
    weighs them with the ``lidar`` model (docs/tracking.md, "Fusion"). ``--tracker-set fusion=...`` decides instead."""
    from blinr.track.noise import NOISE_MODELS
    from blinr.track.pipeline import make_tracker

    if args.method != "inr" or "fusion" in overrides or not (meta.get("use_lidar") is True or meta.get("blinr_gt")):
        return overrides
    fusion = make_tracker("inr", preset, overrides).config.fusion
    if fusion is None or fusion.detector == NOISE_MODELS["lidar"]:
        return overrides
    log.info("%s holds %s: its boxes are weighed with the lidar noise model (--tracker-set fusion=... to choose)",
             args.detections, "ground truth" if meta.get("blinr_gt") else "LiDAR detections")
    return {**overrides, "fusion": {"detector": "lidar"}}


def _done(seq, run, path) -> None:
    print(f"{len(seq.frames)} frames ({run.frames_resumed} resumed) tracked in {run.seconds:.2f} s -> {path}")


def _nuscenes(args) -> int:
    if args.scenes:
        from blinr.commands.track_many import nuscenes_many

        return nuscenes_many(args)
    _nuscenes_run(args)
    return 0


def _nuscenes_run(args) -> None:
    from blinr.datasets.nuscenes import load_nuscenes, parse_cameras, read_scene
    from blinr.detections.io import read_detection_results
    from blinr.run import RunFolder
    from blinr.track.pipeline import default_preset, nuscenes_results, run_tracking

    cams = parse_cameras(args.cameras)
    preset = args.preset or default_preset(args.method, "nuscenes")
    overrides = _check_settings(args, preset)
    seq = read_scene(args.dataroot, args.scene, args.version, cameras=cams)
    scene_tokens = {f.token for f in seq.frames}
    if args.frames:
        seq = _slice(seq, args.frames)
    nusc = load_nuscenes(args.dataroot, args.version)
    sample_index = nusc._token2ind["sample"]
    dets, meta = read_detection_results(
        args.detections, seq, known_token=lambda t: t in sample_index, scene_tokens=scene_tokens
    )
    if args.method == "inr" and args.preset is None and meta.get("use_lidar") is True:
        log.warning(
            "%s: meta.use_lidar is true, but the default tracker preset %r is made for camera detections; "
            "--preset lidar follows AB3DMOT's rules for LiDAR boxes (docs/tracking.md)",
            args.detections,
            preset,
        )
    overrides = _noise_from_meta(args, overrides, meta, preset)
    fit_fn = _fit_fn(args)  # fails early if the fitter is missing
    rf = RunFolder.create(
        args.out,
        command="track nuscenes",
        config=_config(
            args,
            tracker_overrides=overrides,
            preset=preset,
            dataroot=str(args.dataroot.resolve()),
            version=args.version,
            scene=seq.name,
            detections=str(args.detections.resolve()),
            cameras=cams,
            frames=args.frames,
        ),
        dataset="nuscenes",
        sequence=seq.name,
        method=args.method,
        preset=preset,
        cameras=cams,
    )
    if args.method == "inr" and args.fit == "full":
        fit_fn = _fit_fn(args, rf)
    all_cams = len(cams) == 6
    run = run_tracking(
        seq,
        dets,
        method=args.method,
        preset=preset,
        cameras=cams,
        use_cameras_for_removal=(args.method == "inr") or not all_cams,
        run=rf,
        fit_fn=fit_fn,
        progress=args.progress,
        tracker_overrides=overrides,
        joint=_joint_config(args),
        source=str(args.detections),
    )
    det_meta = {k: bool(meta.get(k, False)) for k in ("use_camera", "use_lidar", "use_radar", "use_map", "use_external")}
    if args.method == "inr":
        det_meta["use_camera"] = True
    results = nuscenes_results(seq, run.reported, det_meta)
    path = rf.write_json("tracking_results.json", results)
    _done(seq, run, path)
    if args.eval:
        from blinr.metrics.nuscenes import evaluate_tracking

        m = evaluate_tracking(nusc, results, source=str(path))
        rf.write_json("metrics.json", m, indent=2)
        print(json.dumps({k: m.get(k) for k in ("amota", "amotp", "mota", "recall", "ids", "fp", "fn")}))


def _kitti(args) -> int:
    _kitti_run(args)
    return 0


def _kitti_run(args) -> None:
    from blinr.datasets.kitti import read_kitti_detections, read_kitti_sequence, write_kitti_tracking
    from blinr.run import RunFolder
    from blinr.track.pipeline import default_preset, run_tracking

    preset = args.preset or default_preset(args.method, "kitti")
    overrides = _check_settings(args, preset)
    seq = read_kitti_sequence(args.root, args.seq)
    det_path = args.detections or Path(args.root) / "detections" / "pointrcnn_Car_val" / f"{args.seq}.txt"
    dets = read_kitti_detections(det_path, seq)
    rf = RunFolder.create(
        args.out,
        command="track kitti",
        config=_config(
            args, preset=preset, root=str(Path(args.root).resolve()), seq=args.seq, detections=str(Path(det_path).resolve())
        ),
        dataset="kitti",
        sequence=args.seq,
        method=args.method,
        preset=preset,
        cameras=["image_02"],
    )
    run = run_tracking(
        seq,
        dets,
        method=args.method,
        preset=preset,
        run=rf,
        fit_fn=_fit_fn(args, rf),
        use_cameras_for_removal=False,
        progress=args.progress,
        tracker_overrides=overrides,
        joint=_joint_config(args),
        source=str(det_path),
    )
    path = write_kitti_tracking(rf.path / "tracking_results.txt", seq, run.reported)
    _done(seq, run, path)


def _sequence(args) -> int:
    if args.paths:
        from blinr.commands.track_many import sequences_many

        return sequences_many(args)
    _sequence_run(args)
    return 0


def _sequence_run(args) -> None:
    from blinr.datasets.sequence import read_sequence
    from blinr.detections.io import read_detection_results
    from blinr.run import RunFolder
    from blinr.track.pipeline import default_preset, nuscenes_results, run_tracking

    preset = args.preset or default_preset(args.method, "blinr")
    overrides = _check_settings(args, preset)
    seq, own = read_sequence(args.path)
    if args.detections is not None:
        dets, _ = read_detection_results(args.detections, seq)
    elif own is not None:
        dets = own
    else:
        raise ValueError(f"{args.path}: the sequence has no detections; pass --detections FILE")
    cams = None if args.cameras is None else [c.strip() for c in args.cameras.split(",") if c.strip()]
    rf = RunFolder.create(
        args.out,
        command="track sequence",
        config=_config(
            args,
            preset=preset,
            path=str(Path(args.path).resolve()),
            detections=None if args.detections is None else str(args.detections.resolve()),
            cameras=cams,
        ),
        dataset="blinr",
        sequence=seq.name,
        method=args.method,
        preset=preset,
        cameras=cams,
    )
    run = run_tracking(
        seq,
        dets,
        method=args.method,
        preset=preset,
        cameras=cams,
        run=rf,
        fit_fn=_fit_fn(args, rf),
        progress=args.progress,
        tracker_overrides=overrides,
        joint=_joint_config(args),
        source=str(args.detections if args.detections is not None else Path(args.path) / "sequence.json"),
    )
    path = rf.write_json("tracking_results.json", nuscenes_results(seq, run.reported))
    _done(seq, run, path)
