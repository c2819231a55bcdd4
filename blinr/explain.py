"""Explanations of tracking decisions, read from a run folder's frame records (``docs/run_format.md``).

For a track at a frame: its state and score, the detection it was matched to, each affinity term of
that match (3D IoU, latent term and the centred latent cosine it comes from, centroid, total), the fit's
final losses, the latent distance to the track's previous fit, and the patch images the match compared
(the track's previous fit render, the new detection's photo patch and its fit render; paths in the run
folder). The add-on panel shows these lines; ``blinr explain`` prints them.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path

import numpy as np


def load_records(run_path: str | Path) -> dict[int, dict]:
    """Frame records of a run folder by frame index."""
    from blinr.run import RunFolder

    run = RunFolder.open(run_path)
    return {i: run.read_frame(i) for i in run.completed_frames()}


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else f"{v:.4g}"
    return str(v)


def latent_distance(a: dict | None, b: dict | None) -> float | None:
    """Euclidean distance between two fits' ``[w_shape, w_texture]`` latents (None if either lacks them)."""
    if not a or not b or a.get("w_shape") is None or b.get("w_shape") is None:
        return None
    va = np.concatenate([np.asarray(a["w_shape"], float), np.asarray(a.get("w_texture") or [], float)])
    vb = np.concatenate([np.asarray(b["w_shape"], float), np.asarray(b.get("w_texture") or [], float)])
    if va.shape != vb.shape:
        return None
    return float(np.linalg.norm(va - vb))


def _kept(best: int, steps: int, start: float | None) -> str:
    """Which iterate the fit returned, in words."""
    where = "the last" if best == steps else "the start" if best == 0 else f"before step {best}"
    return f"{where} (loss at the start {_fmt(start)})"


def explain_track(records: Mapping[int, dict], frame_index: int, track_id: int) -> list[tuple[str, str]]:
    """(label, value) lines explaining track ``track_id`` at ``frame_index``: state, score, the matched
    detection, each affinity term, the fit's final losses and the latent distance to the track's
    previous fit."""
    rec = records.get(int(frame_index))
    if rec is None:
        return [("frame", f"{frame_index}: no record")]
    track = next((t for t in rec["tracks"] if int(t["track_id"]) == int(track_id)), None)
    if track is None:
        return [("track", f"{track_id} not alive at frame {frame_index}")]
    lines = [("frame", str(frame_index)), ("track", str(track_id)), ("state", track.get("state", "-")),
             ("score", _fmt(track.get("score"))), ("age / hits / lost", f"{track.get('age', '-')} / {track.get('hits', '-')} / "
                                                                         f"{track.get('lost_count', '-')}")]
    det = track.get("detection_index")
    lines.append(("matched detection", _fmt(det)))
    if det is not None and 0 <= int(det) < len(rec.get("detections", [])):
        d = rec["detections"][int(det)]
        lines.append(("detection score", _fmt(d.get("score"))))
    aff = track.get("affinity") or {}
    for term in ("iou", "latent", "latent_cosine", "centroid", "total"):
        if term in aff or term != "latent_cosine":
            lines.append((f"affinity {term}", _fmt(aff.get(term))))
    fit = next((f for f in rec.get("fits", []) if det is not None and f.get("detection_index") == det), None)
    if fit:
        losses = fit.get("losses") or []
        if losses:  # one record before each step, then the returned parameters' (terms that were off are absent)
            last = losses[-1]
            for k, v in last.items():
                if k != "step":
                    lines.append((f"loss {k}", _fmt(v)))
            lines.append(("fit steps", str(len(losses) - 1)))
            if fit.get("best_step") is not None:
                lines.append(("kept iterate", _kept(fit["best_step"], len(losses) - 1, fit.get("start_loss"))))
        prev = None
        for fi in sorted(i for i in records if i < int(frame_index)):
            r = records[fi]
            t = next((t for t in r["tracks"] if int(t["track_id"]) == int(track_id)), None)
            if t and t.get("detection_index") is not None:
                prev = next((f for f in r.get("fits", []) if f.get("detection_index") == t["detection_index"]), prev)
        lines.append(("latent distance to previous fit", _fmt(latent_distance(fit, prev))))
        # what the match compared: the track's rendered appearance (its previous fit) beside the new patch
        if prev and prev.get("patch_render"):
            lines.append(("track appearance (previous fit render)", prev["patch_render"]))
        if fit.get("patch_photo"):
            lines.append(("detection patch (photo)", fit["patch_photo"]))
        if fit.get("patch_render"):
            lines.append(("detection fit (render)", fit["patch_render"]))
    lines += fusion_lines(track)
    lines += joint_lines(records, int(frame_index), int(track_id))
    lines += light_lines(rec)
    if track.get("removed_reason"):
        lines.append(("removed because", track["removed_reason"]))
    return lines


def light_lines(rec: Mapping) -> list[tuple[str, str]]:
    """The frame's fitted light (``FitConfig.light``; docs/run_format.md ``light``): the sun's direction, the linear
    sun, sky and ground colours, and each camera's exposure gain."""
    light = rec.get("light")
    if not light:
        return []
    colours = "; ".join(f"{k} {', '.join(_fmt(v) for v in light.get(f'{k}_rgb', []))}" for k in ("sun", "sky", "ground"))
    gains = ", ".join(f"{cam} {_fmt(g)}" for cam, g in (light.get("gain") or {}).items())
    return [("frame light: sun", f"elevation {_fmt(light.get('sun_elevation_deg'))} deg, azimuth "
                                 f"{_fmt(light.get('sun_azimuth_deg'))} deg (world, from +x to +y)"),
            ("frame light: colours (linear)", colours), ("frame light: camera gains", gains or "-")]


def latest_joint_fit(records: Mapping[int, dict], frame_index: int, track_id: int) -> tuple[int, dict] | None:
    """(frame, record) of the track's latest joint fit (docs/run_format.md ``joint_fits``) at or before
    ``frame_index``, or None."""
    for fi in sorted((i for i in records if i <= frame_index), reverse=True):
        jf = next((j for j in records[fi].get("joint_fits", []) if int(j["track_id"]) == track_id), None)
        if jf is not None:
            return fi, jf
    return None


def joint_lines(records: Mapping[int, dict], frame_index: int, track_id: int) -> list[tuple[str, str]]:
    """The track's latest joint fit (blinr.track.joint_window): when, over which frames and views, how well each
    view is explained (median own-mask RGB residual), and the strip of its views (photos above, the fit below)."""
    found = latest_joint_fit(records, frame_index, track_id)
    if found is None:
        return []
    fi, jf = found
    if not jf.get("fitted", True):
        return [("joint fit", f"frame {fi}: not fitted ({jf.get('skip_reason') or '-'})")]
    views = jf.get("views") or []
    res = [v["residual"] for v in views if v.get("residual") is not None]
    cams = sorted({v["camera"] for v in views})
    out = [("joint fit", f"frame {fi}: frames {', '.join(str(f) for f in jf.get('frames', []))}; {len(views)} views "
                         f"({', '.join(cams)})"),
           ("joint fit residual (median RGB MSE)", _fmt(float(np.median(res)) if res else None))]
    if jf.get("strip"):
        out.append(("joint fit views (photos / fit)", jf["strip"]))
    return out


def fusion_lines(track: Mapping) -> list[tuple[str, str]]:
    """How the track's box was estimated (blinr.track.fusion): motion mode and the window's speed, the views in a
    parked car's joint estimate and its range bias, the fused centre's standard deviations, this frame's observation
    noise and a mode switch in this frame. None for a run without fusion."""
    m = track.get("motion")
    if not m:
        return []
    out = [("motion", f"{m['mode']} (window speed {_fmt(m.get('speed'))} m/s)"),
           ("centre sigma (m)", " / ".join(_fmt(s) for s in m.get("centre_sigma", [])))]
    if m.get("mode") == "parked":
        out.append(("joint estimate", f"{m.get('views', 0)} views, range bias {_fmt(m.get('range_bias'))}"))
    obs = m.get("observation") or {}
    if obs.get("cov"):
        sig = np.sqrt(np.clip(np.linalg.eigvalsh(np.asarray(obs["cov"], dtype=float)), 0.0, None))[::-1]
        out.append(("observation sigma (m)", " / ".join(_fmt(float(s)) for s in sig)))
    if m.get("switched"):
        out.append(("motion switched", f"to {m['switched']} in this frame"))
    return out
