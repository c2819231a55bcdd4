"""AB3DMOT baseline: matching, output/deletion rule, presets."""

import numpy as np
import pytest

from blinr.track.ab3dmot import AB3DMOT_PRESETS, Ab3dmot, greedy_match, hungarian_match
from blinr.track.types import Observation


def car(x, y, yaw=0.0):
    return np.array([x, y, 0.8, 4.5, 1.8, 1.6, yaw])


def test_presets_match_reference():
    n, k = AB3DMOT_PRESETS["nuscenes"], AB3DMOT_PRESETS["kitti"]
    assert (n.algm, n.metric, n.threshold, n.min_hits, n.max_age) == ("greedy", "giou_3d", -0.4, 1, 2)
    assert (k.algm, k.metric, k.threshold, k.min_hits, k.max_age) == ("hungar", "giou_3d", -0.2, 3, 2)


def test_greedy_vs_hungarian():
    aff = np.array([[0.9, 0.8], [0.85, 0.1]])
    assert greedy_match(aff, 0.0) == [(0, 0), (1, 1)]
    assert sorted(hungarian_match(aff, 0.0)) == [(0, 1), (1, 0)]
    assert greedy_match(aff, 0.5) == [(0, 0)]


def test_lifecycle_nuscenes():
    tr = Ab3dmot("nuscenes")
    out = []
    seq = [[car(0, 0)], [car(1, 0)], [], [], [car(50, 0)]]
    for obs in seq:
        out.append(tr.step([Observation(b, 0.8, "car", detection_index=i) for i, b in enumerate(obs)]))
    assert [t.track_id for t in out[0].reported] == [1]
    assert [(t.track_id, t.state) for t in out[1].reported] == [(1, "tracked")]
    # unmatched once: still output (its prediction) since time_since_update 1 < max_age 2
    assert [(t.track_id, t.state) for t in out[2].reported] == [(1, "lost")]
    assert out[2].reported[0].box[0] == pytest.approx(2.0, abs=0.3)
    # unmatched twice: deleted
    assert out[3].reported == [] and out[3].tracks[0].state == "removed"
    assert [t.track_id for t in out[4].reported] == [2]


def test_min_hits_kitti():
    tr = Ab3dmot("kitti")
    reported = []
    for t in range(6):
        res = tr.step([Observation(car(t, 0), 0.8, "car", detection_index=0)])
        reported.append([x.track_id for x in res.reported])
    # frame_count <= min_hits: output at once; afterwards only with hits >= min_hits
    assert reported == [[1], [1], [1], [1], [1], [1]]
    tr = Ab3dmot("kitti")
    for _ in range(4):
        tr.step([])
    res = tr.step([Observation(car(0, 0), 0.8, "car", detection_index=0)])
    assert res.reported == []  # a new track after the start waits for 3 hits
    tr.step([Observation(car(0, 0), 0.8, "car", detection_index=0)])
    res = tr.step([Observation(car(0, 0), 0.8, "car", detection_index=0)])
    assert [x.track_id for x in res.reported] == [1]


def test_flipped_heading_keeps_track():
    tr = Ab3dmot("nuscenes")
    ids = []
    for t in range(6):
        yaw = 0.2 + (np.pi if t == 3 else 0.0)
        res = tr.step([Observation(car(t * 0.8, 0, yaw), 0.8, "car", detection_index=0)])
        ids += [x.track_id for x in res.reported if x.state != "lost"]
    assert set(ids) == {1}


def test_unknown_preset():
    with pytest.raises(ValueError, match="preset"):
        Ab3dmot("waymo")
