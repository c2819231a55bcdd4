"""The track timeline of a run: which track is alive at which frame, and the events a reader looks for.

Events come from the frame records alone (birth, end with its ``removed_reason``) and, when ground
truth is given, from matching the reported tracks to it frame by frame (nuScenes' rule: centre distance
<= 2 m, Hungarian on distance): an identity switch (a GT object matched by another track than at its
last match), a fragmentation (a GT object matched again after frames without a match while it was
still annotated) and a false track (a track whose reported boxes never match any GT object).
Boxes are BOX7 in the world frame (``blinr.frames``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

MATCH_DIST_M = 2.0  # nuScenes tracking: a track matches a GT box within 2 m (centre distance, BEV)


@dataclass(frozen=True)
class Event:
    """One mark on the timeline: ``kind`` is birth | end | id_switch | fragmentation | false_track."""

    kind: str
    frame: int
    track_id: int
    detail: str = ""


@dataclass
class Timeline:
    """``alive[track_id]`` frames where the track is in the records, ``reported[track_id]`` those where it
    is in the results; ``gt_of[(frame, track_id)]`` the GT instance it matched; ``events`` in frame order."""

    frames: list[int]
    alive: dict[int, list[int]]
    reported: dict[int, list[int]]
    gt_of: dict[tuple[int, int], str]
    events: list[Event]


def match_frame(tracks: Sequence[Mapping], gt_boxes: Sequence[tuple[str, np.ndarray]],
                max_dist: float = MATCH_DIST_M) -> dict[int, str]:
    """Reported tracks of one frame -> the GT instance each matches (BEV centre distance <= ``max_dist``)."""
    if not tracks or not gt_boxes:
        return {}
    t = np.array([np.asarray(tr["box"], float)[:2] for tr in tracks])
    g = np.array([np.asarray(b, float)[:2] for _, b in gt_boxes])
    d = np.linalg.norm(t[:, None] - g[None], axis=2)
    rows, cols = linear_sum_assignment(np.where(d <= max_dist, d, 1e6))
    return {int(tracks[r]["track_id"]): gt_boxes[c][0] for r, c in zip(rows, cols, strict=True) if d[r, c] <= max_dist}


def build_timeline(records: Mapping[int, Mapping], gt: Mapping[int, Sequence[tuple[str, np.ndarray]]] | None = None,
                   label: str = "car") -> Timeline:
    """The timeline of ``records`` (frame index -> frame record); ``gt``: frame index -> [(instance id, BOX7)]
    of class ``label`` (None: no GT events)."""
    frames = sorted(records)
    alive: dict[int, list[int]] = {}
    reported: dict[int, list[int]] = {}
    events: list[Event] = []
    gt_of: dict[tuple[int, int], str] = {}
    last_track_of: dict[str, int] = {}  # GT instance -> track at its last match
    unmatched_since: dict[str, int] = {}  # GT instance -> first frame of its current unmatched run
    matched_ever: set[int] = set()
    for f in frames:
        rec = records[f]
        rep = []
        for t in rec.get("tracks", []):
            tid = int(t["track_id"])
            if tid not in alive:
                events.append(Event("birth", f, tid))
            alive.setdefault(tid, []).append(f)
            if t.get("reported"):
                reported.setdefault(tid, []).append(f)
                if str(t.get("label", label)).lower() == label.lower():
                    rep.append(t)
            if t.get("state") == "removed":
                events.append(Event("end", f, tid, str(t.get("removed_reason", ""))))
        if gt is None:
            continue
        frame_gt = list(gt.get(f, []))
        matches = match_frame(rep, frame_gt)
        for tid, inst in matches.items():
            gt_of[(f, tid)] = inst
            matched_ever.add(tid)
            prev = last_track_of.get(inst)
            if prev is not None and prev != tid:
                events.append(Event("id_switch", f, tid, f"GT {inst[:8]}: track {prev} -> {tid}"))
            elif prev is not None and inst in unmatched_since:
                events.append(Event("fragmentation", f, tid, f"GT {inst[:8]} unmatched since frame {unmatched_since[inst]}"))
            last_track_of[inst] = tid
            unmatched_since.pop(inst, None)
        seen = set(matches.values())
        for inst, _ in frame_gt:
            if inst not in seen and inst in last_track_of:
                unmatched_since.setdefault(inst, f)
    if gt is not None:
        for tid, fs in reported.items():
            if tid not in matched_ever:
                events.append(Event("false_track", fs[0], tid, f"reported in {len(fs)} frame(s), never within "
                                                               f"{MATCH_DIST_M:g} m of a GT {label}"))
    order = {"birth": 0, "id_switch": 1, "fragmentation": 2, "false_track": 3, "end": 4}
    events.sort(key=lambda e: (e.frame, order[e.kind], e.track_id))
    return Timeline(frames=frames, alive=alive, reported=reported, gt_of=gt_of, events=events)
