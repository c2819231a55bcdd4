"""Dataset readers/writers: nuScenes, detection-results files, KITTI, blinr sequences."""

import json
import math

import numpy as np
import pytest

from blinr.datasets.types import Annotation, Detection, Frame, Sequence
from blinr.detections.io import DetectionFileError, read_detection_results, write_detection_results
from blinr.frames import project_points
from blinr.scene import Camera


@pytest.fixture(scope="module")
def scene(nuscenes_scene_dir):
    from blinr.datasets.nuscenes import read_scene

    return read_scene(nuscenes_scene_dir, "scene-0916")


def test_nuscenes_scene(scene, nuscenes_scene_dir):
    assert scene.name == "scene-0916" and len(scene.frames) == 41
    ts = [f.timestamp for f in scene.frames]
    assert all(b > a for a, b in zip(ts, ts[1:], strict=False))
    f = scene.frames[0]
    assert [c.name for c in f.cameras][0] == "CAM_FRONT" and len(f.cameras) == 6
    assert all(c.image_path.is_file() and (c.width, c.height) == (1600, 900) for c in f.cameras)
    cars = [a for a in f.annotations if a.label == "car"]
    assert cars and all(a.category == "vehicle.car" and a.num_pts >= 0 for a in cars)
    # the ego (camera) sits inside the view of CAM_FRONT: a point 10 m ahead of it projects near the centre
    cam = f.cameras[0]
    ahead = cam.T_cam_to_world @ np.array([0, 0, 10.0, 1])
    pix, z = project_points(cam.K, cam.T_world_to_cam, ahead[None, :3])
    assert z[0] == pytest.approx(10.0) and abs(pix[0, 0] - cam.K[0, 2]) < 1e-6
    # camera height above the ego frame origin ~1.5 m
    assert (cam.T_cam_to_world[2, 3] - f.T_ego_to_world[2, 3]) == pytest.approx(1.51, abs=0.05)


def test_nuscenes_camera_subset(nuscenes_scene_dir):
    from blinr.datasets.nuscenes import parse_cameras, read_scene

    seq = read_scene(nuscenes_scene_dir, "scene-0916", cameras="CAM_FRONT,CAM_BACK")
    assert [c.name for c in seq.frames[3].cameras] == ["CAM_FRONT", "CAM_BACK"]
    with pytest.raises(ValueError, match="unknown camera"):
        parse_cameras("CAM_TOP")
    with pytest.raises(KeyError, match="scene-9999"):
        read_scene(nuscenes_scene_dir, "scene-9999")


def _write(tmp_path, obj, name="d.json"):
    p = tmp_path / name
    p.write_text(json.dumps(obj))
    return p


def test_detection_results_read_and_validate(scene, nuscenes_scene_dir, tmp_path):
    dets, meta = read_detection_results(nuscenes_scene_dir / "detections" / "centerpoint_val.json", scene)
    assert meta["use_lidar"] is True and sum(map(len, dets)) == 7158
    tok = scene.frames[0].token
    good = {
        "sample_token": tok,
        "translation": [1.0, 2.0, 3.0],
        "size": [1.8, 4.5, 1.6],
        "rotation": [1, 0, 0, 0],
        "velocity": [0, 0],
        "detection_name": "car",
        "detection_score": 0.5,
        "attribute_name": "",
    }
    # empty frames and samples without an entry are fine
    d, _ = read_detection_results(_write(tmp_path, {"results": {tok: [good], scene.frames[1].token: []}}), scene)
    assert len(d[0]) == 1 and d[1] == [] and d[5] == []
    assert d[0][0].box[3] == 4.5 and d[0][0].box[4] == 1.8  # l, w from nuScenes [w, l, h]
    bad_nan = dict(good, translation=[1.0, float("nan"), 3.0])
    with pytest.raises(DetectionFileError, match=r"d\.json.*translation.*not finite"):
        read_detection_results(_write(tmp_path, {"results": {tok: [bad_nan]}}), scene)
    with pytest.raises(DetectionFileError, match="size"):
        read_detection_results(_write(tmp_path, {"results": {tok: [dict(good, size=[0, 4, 1])]}}), scene)
    with pytest.raises(DetectionFileError, match="detection_score"):
        read_detection_results(
            _write(tmp_path, {"results": {tok: [{k: v for k, v in good.items() if k != "detection_score"}]}}), scene
        )
    with pytest.raises(DetectionFileError, match="unknown sample token"):
        read_detection_results(_write(tmp_path, {"results": {tok: [good], "f" * 32: []}}), scene)
    with pytest.raises(DetectionFileError, match="another scene"):
        read_detection_results(_write(tmp_path, {"results": {"a" * 32: [], "b" * 32: []}}), scene)
    with pytest.raises(DetectionFileError, match="'results'"):
        read_detection_results(_write(tmp_path, {"meta": {}}), scene)
    with pytest.raises(DetectionFileError, match="sample_token"):
        read_detection_results(_write(tmp_path, {"results": {tok: [dict(good, sample_token=scene.frames[2].token)]}}), scene)
    # tokens of other scenes known to the database are skipped when a lookup is given
    d, _ = read_detection_results(_write(tmp_path, {"results": {tok: [good], "c" * 32: []}}), scene, known_token=lambda t: True)
    assert len(d[0]) == 1


def test_detection_results_round_trip(scene, tmp_path):
    dets = [
        [Detection(np.array([i, 2.0, 0.5, 4.0, 1.8, 1.5, 0.3]), 0.7, "car", camera="CAM_FRONT")] for i in range(len(scene.frames))
    ]
    p = write_detection_results(tmp_path / "x.json", scene, dets)
    back, meta = read_detection_results(p, scene)
    assert meta["use_camera"] is True
    np.testing.assert_allclose(back[7][0].box, dets[7][0].box, atol=1e-9)
    assert back[7][0].camera == "CAM_FRONT"


def test_sequence_timestamps_validated():
    def fr(i, t):
        return Frame(i, t, str(i))

    with pytest.raises(ValueError, match="not strictly increasing"):
        Sequence("s", [fr(0, 0.0), fr(1, 0.2), fr(2, 0.1)])
    with pytest.raises(ValueError, match="not strictly increasing"):
        Sequence("s", [fr(0, 0.0), fr(1, 0.0)])


def test_nuscenes_tracking_results_format(scene):
    from blinr.datasets.nuscenes import tracking_box_json, tracking_results_json

    per = [[tracking_box_json(f.token, np.array([1, 2, 3, 4, 2, 1.5, 0.2]), 7, np.float32(0.5))] for f in scene.frames]
    out = tracking_results_json(scene, per)
    assert set(out["results"]) == {f.token for f in scene.frames}
    b = out["results"][scene.frames[0].token][0]
    assert b["tracking_id"] == "7" and type(b["tracking_score"]) is float and b["size"] == [2.0, 4.0, 1.5]
    assert b["rotation"][0] == pytest.approx(math.cos(0.1))


# ---------------------------------------------------------------------------------------- KITTI


def test_kitti_read_write_round_trip(kitti_mini_dir, tmp_path):
    from blinr.datasets.kitti import _bbox, read_kitti_detections, read_kitti_sequence, read_label_file, write_kitti_labels

    seq = read_kitti_sequence(kitti_mini_dir, "0001")
    assert len(seq.frames) == 447 and seq.frames[10].cameras[0].image_path.is_file()
    assert seq.frames[0].timestamp == 0.0 and seq.frames[1].timestamp == pytest.approx(0.1)
    f = seq.frames[10]
    cam = f.cameras[0]
    cars = [a for a in f.annotations if a.label == "car"]
    assert cars
    # the camera model reproduces the labelled 2D boxes of unclipped cars
    for a in cars:
        if a.extra["truncated"] == 0:
            np.testing.assert_allclose(_bbox(a.box, cam), a.extra["bbox"], atol=4.0)
    out = write_kitti_labels(tmp_path / "0001.txt", seq)
    src = {
        (fr, a.instance_id): a
        for fr, anns in read_label_file(kitti_mini_dir / "training/label_02/0001.txt").items()
        for a in anns
    }
    back = {(fr, a.instance_id): a for fr, anns in read_label_file(out).items() for a in anns}
    assert src.keys() == back.keys() and len(src) > 1000
    for k, a in src.items():
        b = back[k]
        np.testing.assert_allclose(b.box, a.box, atol=2e-6)
        assert (b.label, b.visibility, b.category) == (a.label, a.visibility, a.category)
        np.testing.assert_allclose(b.extra["bbox"], a.extra["bbox"], atol=1e-6)
    dets = read_kitti_detections(kitti_mini_dir / "detections/pointrcnn_Car_val/0001.txt", seq)
    assert sum(map(len, dets)) > 1000 and dets[0][0].label == "car"


def test_kitti_bad_files(kitti_mini_dir, tmp_path):
    from blinr.datasets.kitti import KittiFormatError, read_kitti_detections, read_kitti_sequence, read_label_file

    seq = read_kitti_sequence(kitti_mini_dir, "0016")
    p = tmp_path / "d.txt"
    p.write_text("0,2,1,1,5,5,0.9,1.5,1.6,nan,1,1,10,0,0\n")
    with pytest.raises(KittiFormatError, match=r"d\.txt:1: non-finite"):
        read_kitti_detections(p, seq)
    p.write_text("9999,2,1,1,5,5,0.9,1.5,1.6,4,1,1,10,0,0\n")
    with pytest.raises(KittiFormatError, match="frame 9999"):
        read_kitti_detections(p, seq)
    p.write_text("0 1 Car 0 0 0 1 2 3\n")
    with pytest.raises(KittiFormatError, match="fields"):
        read_label_file(p)


def test_kitti_world_frame():
    from blinr.datasets.kitti import box7_from_kitti, kitti_from_box7

    # a car 10 m ahead on the ground (camera 1.65 m up), heading along the optical axis
    b = box7_from_kitti(1.5, 1.6, 4.0, 0.0, 1.65, 10.0, -math.pi / 2)
    np.testing.assert_allclose(b, [10.0, 0.0, -1.65 + 0.75, 4.0, 1.6, 1.5, 0.0], atol=1e-12)
    np.testing.assert_allclose(kitti_from_box7(b), (1.5, 1.6, 4.0, 0.0, 1.65, 10.0, -math.pi / 2), atol=1e-12)


# ---------------------------------------------------------------------------------------- blinr


def _synthetic(tmp_path):
    cam = Camera(
        "front",
        [[100.0, 0, 63.5], [0, 100.0, 47.5], [0, 0, 1]],
        np.eye(4),
        128,
        96,
        tmp_path / "seq" / "images" / "front" / "0.png",
    )
    frames = [
        Frame(i, 0.25 * i, f"t{i}", [cam], np.eye(4), [Annotation(np.array([i, 0, 10, 4, 2, 1.5, 0]), "car", "car_001", -1, 4)])
        for i in range(3)
    ]
    return Sequence("synthetic", frames)


def test_blinr_sequence_round_trip(tmp_path):
    from blinr.datasets.sequence import read_sequence, write_sequence

    seq = _synthetic(tmp_path)
    dets = [[Detection(np.array([i, 0, 10, 4, 2, 1.5, 0.1]), 0.8, "car", camera="front")] for i in range(3)]
    dets[1] = []
    write_sequence(tmp_path / "seq", seq, dets, extra={"seed": 3})
    doc = json.loads((tmp_path / "seq" / "sequence.json").read_text())
    assert doc["format"] == "blinr-sequence" and doc["seed"] == 3
    assert doc["frames"][0]["cameras"][0]["image_path"] == "images/front/0.png"
    back, bdets = read_sequence(tmp_path / "seq")
    assert back.name == "synthetic" and [f.token for f in back.frames] == ["t0", "t1", "t2"]
    np.testing.assert_allclose(back.frames[2].annotations[0].box, seq.frames[2].annotations[0].box)
    assert back.frames[0].cameras[0].image_path == tmp_path / "seq" / "images" / "front" / "0.png"
    assert bdets[1] == [] and bdets[2][0].camera == "front"


def test_blinr_sequence_bad_input(tmp_path):
    from blinr.datasets.sequence import SequenceFormatError, read_sequence, write_sequence

    write_sequence(tmp_path / "seq", _synthetic(tmp_path))
    p = tmp_path / "seq" / "sequence.json"
    doc = json.loads(p.read_text())
    doc["frames"][2]["timestamp"] = 0.1
    p.write_text(json.dumps(doc))
    with pytest.raises(SequenceFormatError, match="not strictly increasing"):
        read_sequence(tmp_path / "seq")
    doc["frames"][2]["timestamp"] = 1.0
    doc["frames"][2]["token"] = "t0"
    p.write_text(json.dumps(doc))
    with pytest.raises(SequenceFormatError, match="duplicate token"):
        read_sequence(tmp_path / "seq")
    doc["frames"][2]["token"] = "t2"
    doc["frames"][1]["annotations"][0]["box"][2] = None
    p.write_text(json.dumps(doc))
    with pytest.raises(SequenceFormatError, match=r"frames\[1\].annotations\[0\].*box"):
        read_sequence(tmp_path / "seq")


def test_detections_of_a_partial_run_say_which_samples_they_skip(scene, tmp_path, caplog):
    from blinr.datasets.types import Sequence

    part = Sequence(scene.name, scene.frames[:8])
    tokens = {f.token for f in scene.frames}
    entry = {"translation": [1.0, 2.0, 3.0], "size": [1.8, 4.5, 1.6], "rotation": [1, 0, 0, 0],
             "detection_name": "car", "detection_score": 0.5}
    whole = _write(tmp_path, {"results": {f.token: [entry] for f in scene.frames}})
    with caplog.at_level("INFO"):
        d, _ = read_detection_results(whole, part, known_token=lambda t: True, scene_tokens=tokens)
    assert len(d) == 8 and all(len(x) == 1 for x in d)
    assert f"{len(scene.frames) - 8} sample(s) of {scene.name} outside the 8 frames run skipped" in caplog.text
    assert "other scenes" not in caplog.text
    # a file with no sample of the frames run is an error naming the file, not an empty run
    later = _write(tmp_path, {"results": {f.token: [entry] for f in scene.frames[8:]}}, "later.json")
    with pytest.raises(DetectionFileError, match=r"later\.json.*all outside the 8 frames run"):
        read_detection_results(later, part, known_token=lambda t: True, scene_tokens=tokens)
    with pytest.raises(DetectionFileError, match=r"empty\.json: field 'results' is empty"):
        read_detection_results(_write(tmp_path, {"results": {}}, "empty.json"), scene)
