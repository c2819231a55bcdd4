import json

import numpy as np
import pytest

from blinr.io import OutputExistsError
from blinr.run import RunFolder, RunFolderMismatch


def test_create_write_resume(tmp_path):
    out = tmp_path / "run"
    rf = RunFolder.create(out, command="track nuscenes", config={"seed": 0, "scene": "s"}, method="ab3dmot")
    assert json.loads((out / "run.json").read_text())["command"] == "track nuscenes"
    rf.write_frame({"frame_index": 3, "timestamp": 1.5, "box": np.arange(7.0), "nan": float("nan")})
    rf.write_frame({"frame_index": 0, "timestamp": 1.0})
    (rf.frames_dir / ".000005.json.abc.tmp").write_text("{")  # an interrupted write
    assert rf.completed_frames() == [0, 3]
    rec = rf.read_frame(3)
    assert rec["box"] == list(range(7)) and rec["nan"] is None
    again = RunFolder.create(out, command="track nuscenes", config={"seed": 0, "scene": "s"})
    assert again.completed_frames() == [0, 3]


def test_refuse_other_run(tmp_path):
    out = tmp_path / "run"
    RunFolder.create(out, command="track nuscenes", config={"seed": 0})
    with pytest.raises(RunFolderMismatch, match="command"):
        RunFolder.create(out, command="synth", config={"seed": 0})
    with pytest.raises(RunFolderMismatch, match="config.seed"):
        RunFolder.create(out, command="track nuscenes", config={"seed": 1})
    with pytest.raises(OutputExistsError):
        RunFolder.create(out, command="track nuscenes", config={"seed": 0}, resume=False)
    other = tmp_path / "other"
    other.mkdir()
    (other / "x.txt").write_text("mine")
    with pytest.raises(OutputExistsError):
        RunFolder.create(other, command="track nuscenes", config={})


def test_bad_records(tmp_path):
    rf = RunFolder.create(tmp_path / "r", command="c", config={})
    with pytest.raises(ValueError, match="frame_index"):
        rf.write_frame({"timestamp": 0.0})
    with pytest.raises(ValueError, match="frame_index"):
        rf.write_frame({"frame_index": -1})
    with pytest.raises(FileNotFoundError, match="run.json"):
        RunFolder.open(tmp_path / "nothing")
