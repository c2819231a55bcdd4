"""nuScenes on nuscenes-devkit: scenes as :class:`~blinr.datasets.types.Sequence`, and the
official tracking-results (submission) format.

- Keyframes in time order, walked with ``sample['next']`` (sweeps may be missing).
- Cameras: ``K`` from the camera's calibrated_sensor, ``T_world_to_cam`` from its
  calibrated_sensor and the ego pose *of that camera's sample_data* (cameras fire at slightly
  different times).
- ``Frame.T_ego_to_world``: the ego pose of the LIDAR_TOP keyframe (the sample's reference).
- Annotations: BOX7 in the global frame, ``label`` = nuScenes detection name (``car``,
  ``pedestrian``, ...; the category itself where there is none), ``num_pts`` = lidar + radar points.
"""

from __future__ import annotations

import contextlib
import functools
import io
import logging
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from blinr.datasets.types import Annotation, Frame, Sequence
from blinr.frames import box7_from_nuscenes, nuscenes_from_box7, rigid_transform, rotation_matrix_from_quaternion
from blinr.scene import Camera

log = logging.getLogger(__name__)

CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_FRONT_LEFT")
TRACKING_NAMES = ("bicycle", "bus", "car", "motorcycle", "pedestrian", "trailer", "truck")


@functools.lru_cache(maxsize=4)
def _load(dataroot: str, version: str):
    from nuscenes import NuScenes

    if not Path(dataroot, version).is_dir():
        raise FileNotFoundError(f"nuScenes tables not found: {Path(dataroot, version)} (check --dataroot and --version)")
    with contextlib.redirect_stdout(io.StringIO()):
        return NuScenes(version=version, dataroot=dataroot, verbose=False)


def load_nuscenes(dataroot: str | os.PathLike, version: str = "v1.0-mini"):
    """A (cached) ``nuscenes.NuScenes`` database."""
    return _load(str(Path(dataroot).resolve()), version)


def parse_cameras(spec: str | Iterable[str] | None) -> list[str]:
    """``"CAM_FRONT,CAM_BACK"`` / ``"all"`` / a list -> camera names (validated)."""
    if spec is None or spec == "all":
        return list(CAMERAS)
    names = [s.strip() for s in spec.split(",")] if isinstance(spec, str) else list(spec)
    names = [n for n in names if n]
    bad = [n for n in names if n not in CAMERAS]
    if bad or not names:
        raise ValueError(f"unknown camera(s) {bad or names}; choose from {', '.join(CAMERAS)} or 'all'")
    return names


def detection_name(category: str) -> str | None:
    from nuscenes.eval.detection.utils import category_to_detection_name

    return category_to_detection_name(category)


def _pose(rec: dict) -> np.ndarray:
    return rigid_transform(rotation_matrix_from_quaternion(rec["rotation"]), rec["translation"])


def scene_sample_tokens(nusc, scene_name: str) -> list[str]:
    scene = find_scene(nusc, scene_name)
    tokens, tok = [], scene["first_sample_token"]
    seen = set()
    while tok:
        if tok in seen:
            raise ValueError(f"scene {scene_name!r}: sample chain loops at {tok}")
        seen.add(tok)
        tokens.append(tok)
        tok = nusc.get("sample", tok)["next"]
    return tokens


def find_scene(nusc, scene_name: str) -> dict:
    for sc in nusc.scene:
        if sc["name"] == scene_name or sc["token"] == scene_name:
            return sc
    raise KeyError(f"scene {scene_name!r} not in this nuScenes database (have {', '.join(s['name'] for s in nusc.scene)})")


def read_scene(
    dataroot: str | os.PathLike, scene_name: str, version: str = "v1.0-mini", cameras: str | Iterable[str] | None = "all"
) -> Sequence:
    """Read one scene's keyframes as a :class:`Sequence` (cameras as selected)."""
    nusc = load_nuscenes(dataroot, version)
    cams = parse_cameras(cameras)
    frames = []
    for i, tok in enumerate(scene_sample_tokens(nusc, scene_name)):
        sample = nusc.get("sample", tok)
        lidar_sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        t_ego = _pose(nusc.get("ego_pose", lidar_sd["ego_pose_token"]))
        cam_list = []
        for name in cams:
            if name not in sample["data"]:
                log.warning("sample %s (frame %d) has no %s; camera skipped", tok, i, name)
                continue
            sd = nusc.get("sample_data", sample["data"][name])
            cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
            t_cam_to_world = _pose(nusc.get("ego_pose", sd["ego_pose_token"])) @ _pose(cs)
            cam_list.append(
                Camera(
                    name=name,
                    K=np.asarray(cs["camera_intrinsic"], dtype=float),
                    T_world_to_cam=np.linalg.inv(t_cam_to_world),
                    width=int(sd["width"]),
                    height=int(sd["height"]),
                    image_path=Path(nusc.dataroot) / sd["filename"],
                )
            )
        anns = []
        for atok in sample["anns"]:
            a = nusc.get("sample_annotation", atok)
            name = detection_name(a["category_name"])
            anns.append(
                Annotation(
                    box=box7_from_nuscenes(a["translation"], a["size"], a["rotation"]),
                    label=name or a["category_name"],
                    instance_id=a["instance_token"],
                    num_pts=int(a["num_lidar_pts"]) + int(a["num_radar_pts"]),
                    visibility=int(a["visibility_token"]) if str(a.get("visibility_token", "")).isdigit() else -1,
                    category=a["category_name"],
                )
            )
        frames.append(
            Frame(
                index=i, timestamp=sample["timestamp"] / 1e6, token=tok, cameras=cam_list, T_ego_to_world=t_ego, annotations=anns
            )
        )
    return Sequence(name=find_scene(nusc, scene_name)["name"], frames=frames)


# ---------------------------------------------------------------------------- tracking results


def tracking_box_json(
    sample_token: str, box, track_id: int | str, score: float, name: str = "car", velocity=None
) -> dict[str, Any]:
    """One entry of the official tracking submission format (Python floats, str id)."""
    nb = nuscenes_from_box7(box)
    vel = [0.0, 0.0] if velocity is None else [float(v) for v in list(velocity)[:2]]
    return {
        "sample_token": sample_token,
        "translation": nb["translation"],
        "size": nb["size"],
        "rotation": nb["rotation"],
        "velocity": vel,
        "tracking_id": str(track_id),
        "tracking_name": name,
        "tracking_score": float(score),
    }


def tracking_results_json(sequence: Sequence, per_frame: list[list[dict]], meta: dict | None = None) -> dict[str, Any]:
    """The submission dict: ``per_frame[i]`` holds :func:`tracking_box_json` entries of frame i.
    Every sample gets an entry (empty list if nothing was tracked)."""
    if len(per_frame) != len(sequence.frames):
        raise ValueError(f"tracking results: {len(per_frame)} frames of results for {len(sequence.frames)} samples")
    base = {"use_camera": True, "use_lidar": False, "use_radar": False, "use_map": False, "use_external": False}
    base.update(meta or {})
    return {"meta": base, "results": {f.token: list(boxes) for f, boxes in zip(sequence.frames, per_frame, strict=True)}}
