"""Tracking a sequence end to end: detections -> (fit) -> observations -> tracker -> run folder.

``run_tracking`` is what ``blinr track`` calls. For ``method="inr"`` every frame goes through
one function boundary, :func:`fit_frame_observations`, which calls the fitter
(``blinr.fit.fit_frame``) and turns its per-object results into tracker observations (refined box
and ``[w_S, w_T]`` embedding). ``method="ab3dmot"`` tracks the raw detections.

Resume: frames that already have a record in the run folder are not fitted again; the tracker is
replayed over the observations stored in their records (deterministic) before continuing.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from blinr.datasets.types import Detection, Frame, detection_record
from blinr.datasets.types import Sequence as Seq
from blinr.memory import release_freed_memory
from blinr.run import CorruptFrameRecord, RunFolder
from blinr.scene import Camera, camera_record
from blinr.track.ab3dmot import AB3DMOT_PRESETS, Ab3dmot
from blinr.track.affinity import AffinityWeights, best_camera
from blinr.track.tracker import DEFAULT_PRESET, OUTSIDE_VIEW, PRESETS, InrTracker, TrackOutput
from blinr.track.tracker import preset as inr_preset
from blinr.track.types import Observation

log = logging.getLogger(__name__)

METHODS = ("inr", "ab3dmot")


class FitterUnavailable(RuntimeError):
    """``--method inr`` without a usable fitter (``blinr.fit.fit_frame``)."""


def make_tracker(method: str, preset: str | None, overrides: dict[str, Any] | None = None):
    """The tracker of ``method`` with its ``preset`` and config ``overrides`` (field -> value of
    :class:`~blinr.track.tracker.TrackerConfig` or :class:`~blinr.track.ab3dmot.Ab3dmotConfig`;
    ``weights`` takes a dict of :class:`~blinr.track.affinity.AffinityWeights` fields)."""
    if method == "inr":
        cfg = inr_preset(preset or DEFAULT_PRESET)
    elif method == "ab3dmot":
        if preset is not None and preset not in AB3DMOT_PRESETS:
            raise ValueError(f"AB3DMOT preset {preset!r} unknown; choose from {', '.join(AB3DMOT_PRESETS)}")
        cfg = AB3DMOT_PRESETS[preset or "nuscenes"]
    else:
        raise ValueError(f"unknown tracking method {method!r}; choose from {', '.join(METHODS)}")
    if overrides:
        fields = {f.name for f in dataclasses.fields(cfg)} - {"name"}
        bad = sorted(set(overrides) - fields)
        if bad:
            raise ValueError(f"{method} tracker has no setting {', '.join(bad)}; settings: {', '.join(sorted(fields))}")
        if isinstance(overrides.get("weights"), dict):
            wbad = sorted(set(overrides["weights"]) - {f.name for f in dataclasses.fields(AffinityWeights)})
            if wbad:
                known = ", ".join(f.name for f in dataclasses.fields(AffinityWeights))
                raise ValueError(f"tracker setting weights has no field {', '.join(wbad)}; fields: {known}")
        if isinstance(overrides.get("labels"), list):
            overrides = {**overrides, "labels": tuple(overrides["labels"])}
        cfg = cfg.with_(**overrides)
    return InrTracker(cfg) if method == "inr" else Ab3dmot(cfg)


def tracker_config_record(method: str, preset: str | None, overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """Every setting of the tracker ``make_tracker`` builds (defaults included), for a run folder's
    config: a resume by a blinr whose presets differ is refused instead of mixing two trackers."""
    return dataclasses.asdict(make_tracker(method, preset, overrides).config)


def default_preset(method: str, dataset: str) -> str:
    if method == "inr":
        return DEFAULT_PRESET
    return "kitti" if dataset == "kitti" else "nuscenes"


def observations_from_detections(dets: Sequence[Detection]) -> list[Observation]:
    return [Observation(box=d.box, score=d.score, label=d.label, camera=d.camera, detection_index=i, velocity=d.velocity)
            for i, d in enumerate(dets)]


# ----------------------------------------------------------------------------- the fitter boundary


def _get(res: Any, key: str, default: Any = None) -> Any:
    if isinstance(res, dict):
        return res.get(key, default)
    return getattr(res, key, default)


def _losses_record(res: Any) -> list[dict[str, Any]]:
    losses = list(_get(res, "losses", []) or [])
    terms = dict(_get(res, "loss_terms", {}) or {})
    out = []
    for k, v in enumerate(losses):
        if isinstance(v, dict):
            out.append({"step": k, **v})
            continue
        rec = {"step": k, "total": float(v)}
        for name, vals in terms.items():
            if k < len(vals) and vals[k] is not None:  # None: the term was off at that step
                rec[name] = float(vals[k])
        out.append(rec)
    return out


def _rel(path: Any, root: Path | None) -> str | None:
    if path is None:
        return None
    p = Path(path)
    if root is not None:
        try:
            return str(p.resolve().relative_to(root.resolve()))
        except ValueError:
            pass
    return str(p)


def fit_records_from_results(
    results: Sequence[Any], index_map: Sequence[int], dets: Sequence[Detection], run_root: Path | None = None
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Normalise the fitter's per-object results (``blinr.fit.FitResult`` or dicts with the same
    fields) into run-folder ``fits`` records, plus ``skipped`` entries for results with
    ``fitted`` False. ``index_map[k]`` is the frame's detection index of the k-th detection passed
    to the fitter."""
    fits, skipped = [], []
    for k, res in enumerate(results):
        local = _get(res, "detection_index", k)
        if local is None or not 0 <= int(local) < len(index_map):
            raise ValueError(f"fitter result {k}: detection_index {local!r} is not an index of the detections passed in")
        di = int(index_map[int(local)])
        if not _get(res, "fitted", True):
            skipped.append({"detection_index": di, "reason": f"not fitted: {_get(res, 'skip_reason', '') or 'unknown'}"})
            continue
        box = np.asarray(_get(res, "box"), dtype=float).reshape(-1)
        if box.shape != (7,) or not np.isfinite(box).all():
            raise ValueError(f"fitter result {k} (detection {di}): box must be 7 finite numbers, got {box.tolist()}")
        w_s = _get(res, "w_shape")
        w_t = _get(res, "w_texture")
        box_init = _get(res, "box_init")
        paths = dict(_get(res, "patch_paths", {}) or {})
        rec = {
            "object_id": int(_get(res, "object_id", len(fits))),
            "detection_index": di,
            "camera": _get(res, "camera"),
            "cameras": list(_get(res, "cameras", []) or []),
            "box_init": [float(v) for v in (dets[di].box if box_init is None else box_init)],
            "box": box.tolist(),
            "scale": None if _get(res, "scale") is None else float(_get(res, "scale")),
            "w_shape": None if w_s is None else np.asarray(w_s, dtype=float).reshape(-1).tolist(),
            "w_texture": None if w_t is None else np.asarray(w_t, dtype=float).reshape(-1).tolist(),
            "losses": _losses_record(res),
            "best_step": _get(res, "best_step"),
            "start_loss": _get(res, "start_loss"),
            "patch_box": None if _get(res, "patch_box") is None else np.asarray(_get(res, "patch_box"), dtype=float).tolist(),
            "patch_render": _rel(paths.get("render"), run_root),
            "patch_photo": _rel(paths.get("photo"), run_root),
            "mask": _rel(paths.get("mask"), run_root),
            "patch_stages": _rel(paths.get("stages"), run_root),
            "stage_labels": [str(x) for x in (_get(res, "stage_labels", []) or [])],
            "mesh": _rel(_get(res, "mesh_path"), run_root),
        }
        fits.append(rec)
    return fits, skipped


def observations_from_fits(
    fits: Sequence[dict[str, Any]], dets: Sequence[Detection], unfitted: Sequence[int] = ()
) -> list[Observation]:
    """Tracker observations of one frame: each fit's refined box and ``[w_S, w_T]`` embedding, plus
    the detections in ``unfitted`` (frame indices the fitter skipped, e.g. fully occluded in every
    image) with their detection box and no embedding: a detection is evidence even when the image
    cannot refine it (dropping them cost 0.09 AMOTA on scene-0916, docs/tracking.md)."""
    obs = []
    for f in fits:
        d = dets[f["detection_index"]]
        parts = [np.asarray(f[k], dtype=float) for k in ("w_shape", "w_texture") if f.get(k) is not None]
        emb = np.concatenate(parts) if parts else None
        box = np.asarray(f["box"], dtype=float)
        if (box[3:6] <= 0).any():
            box = np.asarray(f["box_init"], dtype=float)  # a degenerate fit: keep the detection's box
        obs.append(
            Observation(
                box=box, score=d.score, label=d.label, embedding=emb, camera=f.get("camera"),
                detection_index=f["detection_index"], detection_box=d.box, velocity=d.velocity,
            )
        )
    fitted = {f["detection_index"] for f in fits}
    for i in sorted(set(unfitted) - fitted):
        d = dets[i]
        obs.append(Observation(box=d.box, score=d.score, label=d.label, camera=d.camera, detection_index=i,
                               velocity=d.velocity))
    return obs


FitFn = Callable[[Frame, list[Detection], list[Camera]], list[Any]]


def load_fitter(options: dict[str, Any] | None = None, patch_dir: str | Path | None = None, prior: Any = "shipped") -> FitFn:
    """The fitter as a function ``(frame, detections, cameras) -> results``.

    Calls ``blinr.fit.fit_frame(frame_with_those_cameras, detections, config=FitConfig(**options),
    prior=G)`` with the prior loaded once: ``prior="shipped"`` (``blinr.prior.load_prior()``),
    ``"standin"`` (``blinr.prior.standin.TemplatePrior``, no trained weights), ``"get3d:PATH[?options]"``
    (a GET3D checkpoint, ``blinr.prior.load_prior_spec``) or a prior object.
    Raises :class:`FitterUnavailable` if ``blinr.fit`` cannot be imported or the shipped prior
    weights are missing."""
    try:
        from blinr.fit import FitConfig, fit_frame  # type: ignore[attr-defined]
    except ImportError as exc:
        raise FitterUnavailable(
            f"fitter not available: --method inr needs blinr.fit.fit_frame ({exc}); use --method ab3dmot meanwhile"
        ) from exc

    known = {f.name for f in dataclasses.fields(FitConfig)}
    unknown = sorted(set(options or {}) - known)
    if unknown:  # a setting dropped silently would make a run that is not what its config says
        raise ValueError(f"fitter options: unknown FitConfig field(s) {', '.join(unknown)}; fields: {', '.join(sorted(known))}")
    opts = dict(options or {})
    if patch_dir is not None and "patch_dir" in known:
        opts["patch_dir"] = str(patch_dir)
    cfg = FitConfig(**opts)
    state: dict[str, Any] = {}
    if isinstance(prior, str):
        from blinr.prior import load_prior_spec

        try:
            state["prior"] = load_prior_spec(prior, device=getattr(cfg, "device", "cpu"))  # docs/get3d.md for get3d:
        except FileNotFoundError as exc:
            if prior != "shipped":
                raise
            raise FitterUnavailable(f"fitter not available: {exc} (or pass --prior standin)") from exc
    elif prior is not None:
        state["prior"] = prior
    else:
        raise ValueError("prior must be 'shipped', 'materials', 'standin', 'get3d:PATH' or a prior object")

    def fn(frame: Frame, dets: list[Detection], cameras: list[Camera]) -> list[Any]:
        sub = dataclasses.replace(frame, cameras=list(cameras))
        return fit_frame(sub, dets, config=cfg, prior=state["prior"])

    def window(frames: list[Frame], boxes: list[np.ndarray], latents: list[np.ndarray | None],
               overrides: dict[str, Any]) -> list[Any]:
        from blinr.fit.joint import fit_window

        return fit_window(frames, boxes, dataclasses.replace(cfg, **{**overrides, "patch_dir": None}), state["prior"], latents)

    fn.window = window  # type: ignore[attr-defined]  # the joint fit over a window of frames (blinr.fit.joint)
    return fn


class FrameObservations(NamedTuple):
    """What the fitter boundary gives for one frame (:func:`fit_frame_observations`)."""

    fits: list[dict[str, Any]]  # the run folder's fit records
    observations: list[Observation]  # the tracker's observations built from them
    skipped: list[dict[str, Any]]  # detections not fitted, with why
    light: dict[str, Any] | None  # the frame's fitted light (FitConfig.light), None without one


def fit_frame_observations(
    fit_fn: FitFn,
    frame: Frame,
    dets: Sequence[Detection],
    cameras: list[Camera],
    wanted: Sequence[int],
    run_root: Path | None = None,
    skipped: Sequence[dict[str, Any]] = (),
) -> FrameObservations:
    """THE fitter boundary: fit the detections ``wanted`` (frame indices) of one frame; returns the
    ``fits`` records, the tracker observations built from them, the skipped detections
    (``skipped`` given: detections not passed to the fitter, ``reason`` "not fitted: ...", which are
    observed with their own box like those the fitter skips) and the frame's fitted light (``FitConfig.light``;
    None without one), as a :class:`FrameObservations`."""
    sub = [dets[i] for i in wanted]
    results = fit_fn(frame, sub, cameras) if sub else []
    fits, fit_skipped = fit_records_from_results(results, list(wanted), dets, run_root)
    skipped = [*skipped, *fit_skipped]
    if run_root is not None:
        _rename_patches(fits, frame.index, Path(run_root))
    return FrameObservations(fits, observations_from_fits(fits, dets, _unfitted(skipped)), skipped,
                             getattr(results, "light", None))


def observations_from_record(rec: dict[str, Any], dets: Sequence[Detection]) -> list[Observation]:
    """The observations a stored frame record gave the tracker (its fits, and the detections it skipped as not
    fitted): what a resume replays, and what a replay of the tracker over stored fits feeds it."""
    return observations_from_fits(rec["fits"], dets, _unfitted(rec.get("skipped", [])))


def _unfitted(skipped: Sequence[dict[str, Any]]) -> list[int]:
    return [int(s["detection_index"]) for s in skipped if str(s.get("reason", "")).startswith("not fitted")]


def _rename_patches(fits: list[dict[str, Any]], frame_index: int, root: Path) -> None:
    """Name patch files after the frame's detection index (the fitter names them after its own
    input position): ``patches/NNNNNN_detectionDDD_{render,photo,mask}.png``."""
    for f in fits:
        for key, tag in (("patch_render", "render"), ("patch_photo", "photo"), ("mask", "mask")):
            rel = f.get(key)
            if not rel or Path(rel).is_absolute():
                continue
            src = root / rel
            dst = src.with_name(f"{frame_index:06d}_detection{f['detection_index']:03d}_{tag}{src.suffix}")
            if src.is_file() and src != dst:
                src.replace(dst)
                f[key] = str(dst.relative_to(root))


# ----------------------------------------------------------------------------- the run


@dataclass
class TrackingRun:
    reported: list[list[TrackOutput]]  # per frame, the tracks in the results
    seconds: float
    frames_resumed: int


def _wanted(tracker, dets: Sequence[Detection], cameras: Sequence[Camera] = ()) -> tuple[list[int], list[int], list[int]]:
    """Detections the tracker will observe: the tracker's class, score >= its threshold, inside some
    camera's widened field of view (it drops the others anyway). Returns those worth fitting (score
    >= ``fit_min_score``), the rest (observed with their own box), and those of the tracker's class and
    score that no camera sees."""
    cfg = tracker.config
    fit, own, unseen = [], [], []
    for i, d in enumerate(dets):
        if (cfg.labels is not None and d.label not in cfg.labels) or d.score < cfg.min_score:
            continue
        if cameras and best_camera(d.box[:3], cameras, cfg.fov_tolerance_deg)[1] < 0:
            unseen.append(i)
            continue
        (fit if d.score >= cfg.fit_min_score else own).append(i)
    return fit, own, unseen


def _cap_fits(frame: Frame, dets: Sequence[Detection], fit: list[int], own: list[int], most: int) -> tuple[list[int], list[int]]:
    """At most ``most`` of ``fit`` (the best scores, ties by index) stay fitted; the others join ``own``."""
    if len(fit) <= most:
        return fit, own
    best = set(sorted(fit, key=lambda i: (-dets[i].score, i))[:most])
    log.warning("frame %d: %d detections, %d to fit; only the %d best-scoring are fitted (fit_max_per_frame), "
                "the others are tracked with their own boxes", frame.index, len(dets), len(fit), most)
    return [i for i in fit if i in best], sorted(own + [i for i in fit if i not in best])


def _warn_if_no_class(labels: tuple[str, ...] | None, detections: list[list[Detection]], source: str) -> None:
    """One warning when no detection has a class the tracker tracks: every track will be empty."""
    if labels is None or any(d.label in labels for dets in detections for d in dets):
        return
    found = sorted({d.label for dets in detections for d in dets})
    log.warning("%s: no detection of class %s in any of %d frames (classes found: %s); the tracks will be empty",
                source, " or ".join(repr(c) for c in labels), len(detections), ", ".join(found) or "none")


RECORD_FIELDS = ("token", "fits", "tracks")  # what a resume reads back from a frame record


def _stored_record(run: RunFolder, frame: Frame) -> dict[str, Any] | None:
    """The frame's record to resume from; None (the frame is recomputed) when it is damaged, which is set
    aside as ``NNNNNN.json.corrupt`` with a warning. A record of other input is an error."""
    try:
        rec = run.read_frame(frame.index)
        missing = [k for k in RECORD_FIELDS if k not in rec]
        if missing:
            raise CorruptFrameRecord(f"{run.frame_path(frame.index)}: unreadable frame record (fields {missing} missing)")
    except CorruptFrameRecord as exc:
        kept = run.set_aside(frame.index)
        log.warning("%s; the frame is recomputed (the damaged record is kept as %s)", exc, kept)
        return None
    if rec["token"] != frame.token:
        raise ValueError(
            f"{run.frame_path(frame.index)}: token {rec['token']!r} is not frame {frame.index}'s {frame.token!r}; "
            "the run folder belongs to other input"
        )
    return rec


def _frame_observations(
    method: str, tracker, frame: Frame, dets: Sequence[Detection], cams: list[Camera], rec: dict[str, Any] | None,
    fit_fn: FitFn | None, run: RunFolder | None, use_cameras_for_removal: bool,
) -> FrameObservations:
    """The :class:`FrameObservations` of one frame: INR fits the wanted detections (or reads them back from the
    stored record ``rec``); AB3DMOT observes the raw detections the cameras see."""
    if method != "inr":
        obs = observations_from_detections(dets)
        if use_cameras_for_removal and cams:  # AB3DMOT has no cameras: keep what the cameras see
            tolerance = getattr(tracker.config, "fov_tolerance_deg", 15.0)
            obs = [o for o in obs if best_camera(o.box[:3], cams, tolerance)[1] >= 0]
        return FrameObservations([], obs, [], None)
    if rec is not None:
        return FrameObservations(rec["fits"], observations_from_record(rec, dets), [], rec.get("light"))
    wanted, own_box, unseen = _wanted(tracker, dets, cams)
    wanted, own_box = _cap_fits(frame, dets, wanted, own_box, tracker.config.fit_max_per_frame)
    why = "not fitted: score {:.3f} < fit_min_score"
    low = [{"detection_index": i, "reason": why.format(dets[i].score)} for i in own_box]
    low += [{"detection_index": i, "reason": OUTSIDE_VIEW} for i in unseen]
    out = fit_frame_observations(fit_fn, frame, dets, cams, wanted, None if run is None else run.path, skipped=low)
    release_freed_memory()  # the fit's working set: else the process keeps the largest frame's pages
    return out


def _make_window(joint, method: str, fit_fn: FitFn | None):
    """The joint-fit window of an INR run (None: no joint fit), fitting with ``fit_fn.window`` where it has one."""
    if joint is None or method != "inr":
        return None
    import functools

    from blinr.track.joint_window import JointWindow

    if isinstance(joint, str):
        if joint != "default":
            raise ValueError(f"joint must be a JointConfig, 'default' or None, got {joint!r}")
        from blinr.fit.joint import JointConfig

        joint = JointConfig()

    window_fn = getattr(fit_fn, "window", None)
    return JointWindow(joint, None if window_fn is None else functools.partial(window_fn, overrides=joint.fit))


def _joint_step(window, tracker, frame: Frame, cams: list[Camera], result, rec: dict[str, Any] | None,
                run: RunFolder | None) -> list[dict[str, Any]]:
    """The joint fits after a tracker step (replayed from a stored record ``rec``); their records, each with the
    strip of its views (photos above, the fit over them below) written to the run's patches."""
    from blinr.track.joint_window import joint_record

    if rec is not None:
        window.replay(tracker, frame, cams, result, rec.get("joint_fits", []))
        return rec.get("joint_fits", [])
    frames, fits = window.after_step(tracker, frame, cams, result)
    out = []
    for tid, jf in fits:
        strip = None
        if run is not None and jf.view_renders:
            strip = _write_strip(run, f"joint_{frame.index:06d}_track{tid:04d}.jpg", jf.view_photos, jf.view_renders)
        out.append(joint_record(tid, jf, frames, strip))
    return out


def _write_strip(run: RunFolder, name: str, top: list[np.ndarray], bottom: list[np.ndarray]) -> str:
    """Two rows of patches side by side as a JPEG in the run's patches folder; its path relative to the run."""
    import io

    from PIL import Image

    from blinr.io import atomic_write_bytes

    img = np.concatenate([np.concatenate(top, axis=1), np.concatenate(bottom, axis=1)], axis=0)
    buf = io.BytesIO()
    Image.fromarray((np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)).save(buf, format="JPEG", quality=90)
    path = Path(run.patches_dir) / name
    atomic_write_bytes(path, buf.getvalue())
    return str(path.relative_to(run.path))


def _write_frame(run: RunFolder, frame: Frame, cams: list[Camera], dets: Sequence[Detection], fits: list[dict[str, Any]],
                 result, skipped: list[dict[str, Any]], seconds: dict[str, float],
                 joint_fits: list[dict[str, Any]] | None = None, light: dict[str, Any] | None = None) -> None:
    """The frame's timing, then its record (which marks the frame done)."""
    # seconds per stage beside the records (they differ run to run; the records do not). Written before the
    # record: a run killed between the two recomputes the frame (and rewrites its timing) instead of resuming a
    # frame that has no timing
    run.write_json(f"timing/{frame.index:06d}.json", seconds)
    run.write_frame(
        {
            "frame_index": frame.index,
            "timestamp": frame.timestamp,
            "token": frame.token,
            "cameras": [camera_record(c) for c in cams],
            "detections": [detection_record(d) for d in dets],
            "fits": fits,
            "tracks": [t.to_record() for t in result.tracks],
            "skipped": skipped,
            **({"joint_fits": joint_fits} if joint_fits else {}),
            **({"light": light} if light else {}),
        }
    )


def run_tracking(
    sequence: Seq,
    detections: list[list[Detection]],
    *,
    method: str,
    preset: str | None = None,
    cameras: list[str] | None = None,
    use_cameras_for_removal: bool | None = None,
    run: RunFolder | None = None,
    fit_fn: FitFn | None = None,
    progress: bool = False,
    tracker_overrides: dict[str, Any] | None = None,
    source: str | None = None,
    joint: Any = "default",
) -> TrackingRun:
    """Track ``sequence`` with per-frame ``detections``; writes one record per frame to ``run``.
    ``tracker_overrides``: settings replacing the preset's (see :func:`make_tracker`); ``source``: where the
    detections came from (a file), for messages; ``joint``: a :class:`blinr.fit.joint.JointConfig` (INR only: the
    joint fit of parked tracks over a window of keyframes, :mod:`blinr.track.joint_window`; ``"default"``: the
    default JointConfig), None for none."""
    t0 = time.perf_counter()
    if len(detections) != len(sequence.frames):
        raise ValueError(f"{len(detections)} frames of detections for {len(sequence.frames)} frames")
    tracker = make_tracker(method, preset, tracker_overrides)
    _warn_if_no_class(tracker.config.labels, detections, source or "detections")
    if method == "inr" and fit_fn is None:
        fit_fn = load_fitter(patch_dir=None if run is None else run.patches_dir)
    if use_cameras_for_removal is None:
        use_cameras_for_removal = method == "inr"
    window = _make_window(joint, method, fit_fn)
    done = set(run.completed_frames()) if run is not None else set()
    reported: list[list[TrackOutput]] = []
    resumed = 0
    it = sequence.frames
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc=f"track {method}", unit="frame")
    for frame, dets in zip(it, detections, strict=True):
        cams = [c for c in frame.cameras if cameras is None or c.name in cameras]
        rec = _stored_record(run, frame) if frame.index in done else None
        t_frame = time.perf_counter()
        fits, obs, fit_skipped, light = _frame_observations(
            method, tracker, frame, dets, cams, rec, fit_fn, run, use_cameras_for_removal
        )
        t_fit = time.perf_counter()
        result = tracker.step(obs, cams if use_cameras_for_removal else None, timestamp=frame.timestamp)
        t_track = time.perf_counter()
        joint_fits = [] if window is None else _joint_step(window, tracker, frame, cams, result, rec, run)
        t_joint = time.perf_counter()
        reported.append(result.reported)
        if rec is not None:
            resumed += 1
            continue
        n_unseen = sum(s.get("reason") == OUTSIDE_VIEW for s in fit_skipped + result.skipped)
        if n_unseen:
            log.info("frame %d: %d detection(s) %s are not tracked", frame.index, n_unseen, OUTSIDE_VIEW)
        if run is not None:
            seconds = {"fit_s": round(t_fit - t_frame, 4), "track_s": round(t_track - t_fit, 4),
                       "joint_s": round(t_joint - t_track, 4)}
            _write_frame(run, frame, cams, dets, fits, result, fit_skipped + result.skipped, seconds, joint_fits, light)
    return TrackingRun(reported=reported, seconds=time.perf_counter() - t0, frames_resumed=resumed)


def frame_dt(sequence: Seq) -> list[float]:
    """Seconds from the previous frame (the first frame: the next gap)."""
    ts = [f.timestamp for f in sequence.frames]
    if len(ts) < 2:
        return [1.0] * len(ts)
    gaps = np.diff(ts)
    return [float(gaps[0])] + [float(g) for g in gaps]


def nuscenes_results(sequence: Seq, reported: list[list[TrackOutput]], meta: dict | None = None) -> dict[str, Any]:
    """The official tracking submission of a run (velocity from the Kalman state, m/s)."""
    from blinr.datasets.nuscenes import tracking_box_json, tracking_results_json

    dts = frame_dt(sequence)
    per = []
    for frame, tracks, dt in zip(sequence.frames, reported, dts, strict=True):
        per.append(
            [
                tracking_box_json(
                    frame.token,
                    t.box,
                    t.track_id,
                    t.score,
                    t.label,
                    None if t.velocity is None else (np.asarray(t.velocity[:2]) / max(dt, 1e-6)),
                )
                for t in tracks
            ]
        )
    return tracking_results_json(sequence, per, meta)


__all__ = [
    "METHODS",
    "PRESETS",
    "FitterUnavailable",
    "TrackingRun",
    "FrameObservations",
    "fit_frame_observations",
    "load_fitter",
    "make_tracker",
    "nuscenes_results",
    "run_tracking",
]
