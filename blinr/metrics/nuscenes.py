"""nuScenes tracking metrics through the devkit's own ``TrackingEvaluation`` (REFERENCE 5).

``TrackingEval`` wants the full database and a predefined split, so this module does what its
loader does and then calls ``nuscenes.eval.tracking.algo.TrackingEvaluation`` directly:

1. ``config_factory('tracking_nips_2019')`` first (it sets the devkit's tracking class names);
2. ground truth of every scene the results touch: boxes of tracking classes, dropping boxes with
   zero lidar+radar points and boxes beyond the class range (bird's-eye distance to the ego);
3. predictions: validated (known sample tokens, finite numbers, tracking names), filtered by class
   range, each box given its track's mean score;
4. both interpolated over missing frames (the devkit's ``interpolate_tracks``);
5. AMOTA / AMOTP as means over the recall thresholds (NaN -> worst value), the CLEAR metrics at
   the threshold of best MOTA (as ``TrackingEval`` does).
"""

from __future__ import annotations

import contextlib
import io
import logging
import math
import os
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

SUMMARY_KEYS = ("amota", "amotp", "mota", "motp", "recall", "ids", "fp", "fn", "tp", "gt", "frag", "mt", "ml")


class ResultsFileError(ValueError):
    pass


def load_results(path: str | os.PathLike) -> dict[str, Any]:
    path = Path(path)
    from blinr.datasets.jsonfile import read_json

    data = read_json(path, "results file", ResultsFileError)
    if not isinstance(data, dict) or not isinstance(data.get("results"), dict):
        raise ResultsFileError(f"{path}: field 'results' missing or not an object of sample_token -> list of boxes")
    return data


def _ego_poses(nusc, sample_token: str) -> np.ndarray:
    sample = nusc.get("sample", sample_token)
    sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
    return np.asarray(nusc.get("ego_pose", sd["ego_pose_token"])["translation"], dtype=float)


def _scene_samples(nusc, scene_token: str) -> list[dict]:
    scene = nusc.get("scene", scene_token)
    out, tok = [], scene["first_sample_token"]
    while tok:
        s = nusc.get("sample", tok)
        out.append(s)
        tok = s["next"]
    return out


def _scene_tokens(nusc, preds: Any, source: str) -> list[str]:
    """The scenes a submission's ``results`` cover; every sample token must be known."""
    if not isinstance(preds, dict):
        raise ResultsFileError(f"{source}: field 'results' missing or not an object")
    sample_tokens = set(nusc._token2ind["sample"].keys())
    unknown = [t for t in preds if t not in sample_tokens]
    if unknown:
        raise ResultsFileError(f"{source}: field 'results': {len(unknown)} unknown sample token(s), e.g. {unknown[0]!r}")
    scene_tokens = sorted({nusc.get("sample", t)["scene_token"] for t in preds})
    if not scene_tokens:
        raise ResultsFileError(f"{source}: field 'results' is empty")
    return scene_tokens


def _gt_boxes(nusc, sample: dict, ego: np.ndarray, tracking_names, in_range) -> list:
    """The devkit's GT TrackingBoxes of one sample: tracking classes with LiDAR or radar points, within class range."""
    from nuscenes.eval.detection.utils import category_to_detection_name
    from nuscenes.eval.tracking.data_classes import TrackingBox

    out = []
    for atok in sample["anns"]:
        a = nusc.get("sample_annotation", atok)
        name = category_to_detection_name(a["category_name"])
        if name not in tracking_names:
            continue
        npts = int(a["num_lidar_pts"] + a["num_radar_pts"])
        if npts == 0 or not in_range(a["translation"], ego):
            continue
        out.append(
            TrackingBox(
                sample_token=sample["token"],
                translation=tuple(a["translation"]),
                size=tuple(a["size"]),
                rotation=tuple(a["rotation"]),
                velocity=tuple(nusc.box_velocity(a["token"])[:2]),
                ego_translation=tuple(np.asarray(a["translation"]) - ego),
                num_pts=npts,
                tracking_id=a["instance_token"],
                tracking_name=name,
                tracking_score=-1.0,
            )
        )
    return out


def _predicted_boxes(boxes: Any, token: str, ego: np.ndarray, cfg, class_name: str, in_range, source: str) -> list:
    """One sample's submitted boxes of ``class_name`` within range, as TrackingBoxes; malformed entries are an error
    naming the entry and field."""
    from nuscenes.eval.tracking.data_classes import TrackingBox

    if not isinstance(boxes, list):
        raise ResultsFileError(f"{source}: results[{token!r}] must be a list")
    if len(boxes) > cfg.max_boxes_per_sample:
        raise ResultsFileError(f"{source}: results[{token!r}] has {len(boxes)} boxes (> {cfg.max_boxes_per_sample})")
    out = []
    for j, b in enumerate(boxes):
        where = f"{source}: results[{token!r}][{j}]"
        try:
            trans = [float(v) for v in b["translation"]]
            size = [float(v) for v in b["size"]]
            rot = [float(v) for v in b["rotation"]]
            vel = [float(v) for v in b.get("velocity", [0.0, 0.0])][:2]
            score = float(b["tracking_score"])
            tid = str(b["tracking_id"])
            name = b["tracking_name"]
        except (KeyError, TypeError, ValueError) as exc:
            raise ResultsFileError(f"{where}: malformed or missing field ({exc})") from None
        vals = trans + size + rot + vel + [score]
        if len(trans) != 3 or len(size) != 3 or len(rot) != 4 or not all(math.isfinite(v) for v in vals):
            raise ResultsFileError(f"{where}: translation/size/rotation/velocity/tracking_score must be finite numbers")
        if name not in cfg.tracking_names:
            raise ResultsFileError(f"{where}: field 'tracking_name' {name!r} is not a tracking class")
        if name != class_name or not in_range(trans, ego):
            continue
        out.append(
            TrackingBox(
                sample_token=token,
                translation=tuple(trans),
                size=tuple(size),
                rotation=tuple(rot),
                velocity=tuple(vel),
                ego_translation=tuple(np.asarray(trans) - ego),
                tracking_id=tid,
                tracking_name=name,
                tracking_score=score,
            )
        )
    return out


def evaluate_tracking(
    nusc,
    results: dict[str, Any],
    class_name: str = "car",
    source: str = "results",
    verbose: bool = False,
    all_samples: bool = False,
) -> dict[str, Any]:
    """Evaluate a tracking submission dict for ``class_name``; returns a dict of metrics
    (``amota``, ``amotp``, ``mota``, ``motp``, ``recall``, ``ids``, ``fp``, ``fn``, ...).

    A scene is scored on the samples the submission holds (a partial run, ``--frames``, is scored on its frames,
    as ``blinr report`` scores it; said in a log line); ``all_samples``: the benchmark's rule, every sample of the
    evaluated scenes, those without an entry counted as empty. ``samples_scored`` / ``samples_in_scenes`` say which."""
    from nuscenes.eval.common.config import config_factory

    cfg = config_factory("tracking_nips_2019")  # first: sets tracking_names in the devkit
    if class_name not in cfg.tracking_names:
        raise ValueError(f"class {class_name!r} is not a nuScenes tracking class ({', '.join(cfg.tracking_names)})")
    class_range = float(cfg.class_range[class_name])
    preds = results.get("results")
    scene_tokens = _scene_tokens(nusc, preds, source)

    def in_range(trans, ego) -> bool:
        return math.hypot(trans[0] - ego[0], trans[1] - ego[1]) <= class_range

    tracks_gt: dict[str, dict[int, list]] = {}
    tracks_pred: dict[str, dict[int, list]] = {}
    n_total = n_scored = 0
    for sc in scene_tokens:
        gt_sc: dict[int, list] = defaultdict(list)
        pr_sc: dict[int, list] = defaultdict(list)
        samples = _scene_samples(nusc, sc)
        n_total += len(samples)
        for s in samples if all_samples else [s for s in samples if s["token"] in preds]:
            n_scored += 1
            ts = s["timestamp"]
            ego = _ego_poses(nusc, s["token"])
            gt_sc[ts] = _gt_boxes(nusc, s, ego, cfg.tracking_names, in_range)
            pr_sc[ts] = []
            if s["token"] in preds:
                pr_sc[ts] = _predicted_boxes(preds[s["token"]], s["token"], ego, cfg, class_name, in_range, source)
        tracks_gt[sc] = gt_sc
        tracks_pred[sc] = pr_sc
    n_held = sum(1 for sc in scene_tokens for s in _scene_samples(nusc, sc) if s["token"] in preds)
    if n_held < n_total:
        log.warning("%s: %s", source, partial_note(n_held, n_total, all_samples))
    out = evaluate_track_boxes(tracks_gt, tracks_pred, class_name, verbose=verbose)
    out["scenes"] = [nusc.get("scene", s)["name"] for s in scene_tokens]
    out["samples_scored"], out["samples_in_scenes"] = n_scored, n_total
    return out


def partial_note(held: int, total: int, all_samples: bool = False) -> str:
    """What a score of a partial run covers, in words."""
    if all_samples:
        return f"{total - held} of the {total} samples of the evaluated scene(s) have no entry; counted as empty"
    return (f"scored on the {held} of {total} samples that the results hold (a partial run); the other {total - held} "
            "are not counted (blinr eval nuscenes --all-samples counts them as empty)")


def evaluate_track_boxes(
    tracks_gt: dict[str, dict[int, list]], tracks_pred: dict[str, dict[int, list]], class_name: str = "car", verbose: bool = False
) -> dict[str, Any]:
    """Run the devkit's ``TrackingEvaluation`` on already filtered ``TrackingBox`` tracks
    (``{scene: {timestamp_us: [TrackingBox]}}``, every timestamp of a scene present, possibly
    empty). Gives each predicted box its track's mean score, interpolates both sides over missing
    frames, then computes AMOTA/AMOTP and the CLEAR metrics at the best-MOTA threshold."""
    from nuscenes.eval.common.config import config_factory

    cfg = config_factory("tracking_nips_2019")
    from nuscenes.eval.tracking.algo import TrackingEvaluation
    from nuscenes.eval.tracking.data_classes import TrackingMetricData
    from nuscenes.eval.tracking.loaders import interpolate_tracks

    gt_all, pred_all = {}, {}
    for sc in tracks_gt:
        pr_sc = defaultdict(list, {ts: list(b) for ts, b in tracks_pred.get(sc, {}).items()})
        for ts in tracks_gt[sc]:
            pr_sc.setdefault(ts, [])
        # track mean score (before interpolation, as the devkit)
        scores = defaultdict(list)
        for bxs in pr_sc.values():
            for b in bxs:
                scores[b.tracking_id].append(b.tracking_score)
        mean = {k: float(np.mean(v)) for k, v in scores.items()}
        for bxs in pr_sc.values():
            for b in bxs:
                b.tracking_score = mean[b.tracking_id]
        gt_all[sc] = interpolate_tracks(defaultdict(list, sorted(tracks_gt[sc].items())))
        pred_all[sc] = defaultdict(list, sorted(interpolate_tracks(pr_sc).items(), key=lambda kv: kv[0]))
    tracks_gt, tracks_pred = gt_all, pred_all

    TrackingMetricData.set_nelem(cfg.num_thresholds)
    ev = TrackingEvaluation(
        tracks_gt,
        tracks_pred,
        class_name,
        cfg.dist_fcn_callable,
        cfg.dist_th_tp,
        cfg.min_recall,
        num_thresholds=TrackingMetricData.nelem,
        metric_worst=cfg.metric_worst,
        verbose=verbose,
    )
    sink = io.StringIO()
    with contextlib.redirect_stdout(sink):
        md = ev.accumulate()
    out: dict[str, Any] = {"class": class_name}
    n_gt = sum(1 for sc in tracks_gt.values() for bxs in sc.values() for b in bxs if b.tracking_name == class_name)
    out["gt_boxes"] = n_gt
    mota = np.asarray(md.mota, dtype=float)
    if n_gt == 0 or np.all(np.isnan(mota)):
        for k in SUMMARY_KEYS:
            out[k] = None
        out["amota"] = 0.0 if n_gt else None
        out["amotp"] = float(cfg.metric_worst["amotp"]) if n_gt else None
        if n_gt:
            out.update({"recall": 0.0, "mota": 0.0, "fn": n_gt, "ids": 0, "tp": 0})
        return out
    best = int(np.nanargmax(mota))
    for key in ("mota", "motp", "recall", "ids", "fp", "fn", "tp", "gt", "frag", "mt", "ml", "faf", "tid", "lgd"):
        v = float(np.asarray(md.get_metric(key), dtype=float)[best])
        out[key] = int(v) if key in ("ids", "fp", "fn", "tp", "gt", "frag", "mt", "ml") and math.isfinite(v) else v
    for name, per_thr in (("amota", "motar"), ("amotp", "motp")):
        vals = np.array(md.get_metric(per_thr), dtype=float)
        vals[np.isnan(vals)] = cfg.metric_worst[name]
        out[name] = float(np.mean(vals))
    out["best_threshold"] = float(np.asarray(md.confidence, dtype=float)[best])
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in out.items()}
