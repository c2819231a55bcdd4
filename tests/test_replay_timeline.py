"""The replay's decisions over time, tested without Blender (blinr.blender.timeline is bpy-free)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from blinr.blender.timeline import replay_timeline
from blinr.scene import Scene, SceneObject


def _obj(oid, x, yaw, track=None, mesh=None):
    return SceneObject(object_id=oid, box=np.array([x, 0.0, 0.5, 4.0, 2.0, 1.5, yaw]), scale=2.0, track_id=track, mesh=mesh)


MESH, OTHER = object(), object()  # stand-ins: the timeline only notes which fit brought which mesh


@pytest.fixture()
def frames():
    return [
        Scene(0, 0.0, objects=[_obj(0, 0.0, 3.1, track=7, mesh=MESH), _obj(1, 5.0, 0.0)]),
        Scene(1, 0.5, objects=[_obj(0, 1.0, -3.1, track=7)]),
        Scene(2, 1.0, objects=[_obj(0, 2.0, -3.0, track=7, mesh=OTHER)]),
        Scene(3, 1.5, objects=[]),
    ]


def test_poses_unwrap_the_yaw(frames):
    k = next(k for k in replay_timeline(frames).keys if k.key == 7)
    yaws = [yaw for _, _, yaw, _ in k.poses]
    assert yaws[0] == pytest.approx(3.1) and yaws[1] == pytest.approx(2 * math.pi - 3.1)  # no spin through 0
    assert all(abs(b - a) < 0.2 for a, b in zip(yaws, yaws[1:], strict=False))
    assert [fi for fi, *_ in k.poses] == [0, 1, 2] and k.present == {0, 1, 2}


def test_a_track_keeps_its_last_mesh_until_a_new_fit_brings_one(frames):
    k = next(k for k in replay_timeline(frames).keys if k.key == 7)
    assert k.mesh_frames == [0, 2] and k.shown == {0: 0, 1: 0, 2: 2}  # frame 3: absent, nothing shown


def test_a_track_drawn_with_one_mesh_gets_it_once():
    """A joint fit's car (the same mesh in every frame) is one Blender mesh shown throughout, not one per frame."""
    frames = [Scene(i, 0.5 * i, objects=[_obj(0, float(i), 0.0, track=3, mesh=MESH)]) for i in range(4)]
    frames[2].objects[0].mesh = OTHER
    k = replay_timeline(frames).keys[0]
    assert k.mesh_frames == [0, 2, 3] and k.shown == {0: 0, 1: 0, 2: 2, 3: 3}
    frames[2].objects[0].mesh = MESH
    k = replay_timeline(frames).keys[0]
    assert k.mesh_frames == [0] and k.shown == {0: 0, 1: 0, 2: 0, 3: 0}


def test_pass_index_colour_and_fps(frames):
    tl = replay_timeline(frames)
    track, loose = (next(k for k in tl.keys if k.key == 7), next(k for k in tl.keys if k.key == ("object", 0, 1)))
    assert track.pass_index == 8 and track.color_id == 7 and track.name == "track_0007"
    assert loose.pass_index == 2 and loose.color_id == 1 and loose.name == "object_f000000_001" and not loose.tracked
    assert next(k for k in replay_timeline(frames, "object").keys if k.key == 7).pass_index == 1
    assert tl.fps == 2 and tl.animated and tl.frames == [0, 1, 2, 3]
    assert replay_timeline(frames[:1]).fps == 10 and not replay_timeline(frames[:1]).animated
    with pytest.raises(ValueError, match="index_by"):
        replay_timeline(frames, "colour")
