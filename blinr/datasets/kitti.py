"""KITTI tracking: label_02 / calib reader and writer, AB3DMOT-style detection files.

World frame
-----------
KITTI tracking labels live in the **rectified reference camera frame** (cam 0 after ``R_rect``:
x right, y down, z forward) of each frame; ego motion (oxts) is not used. blinr's world for a KITTI
sequence is that frame turned z-up (:data:`T_WORLD_FROM_RECT`)::

    x_world =  z_rect   (forward)
    y_world = -x_rect   (left)
    z_world = -y_rect   (up)

so the world moves with the ego car (like AB3DMOT, which tracks in the camera frame).
Boxes: KITTI's location is the bottom centre and ``rotation_y`` turns the object's x axis (its
length) about the camera's y axis (down); in BOX7 the centre is lifted by h/2 and
``yaw = -rotation_y - pi/2`` (so ``rotation_y = -pi/2``, heading along the optical axis, is
``yaw = 0``, heading along world +x).
Camera ``image_02`` (left colour): ``K = P2[:, :3]``, ``T_world_to_cam = [I | K^-1 P2[:, 3]] @ T_RECT_FROM_WORLD``.
Frames are 10 Hz: ``timestamp = frame / 10`` s, ``token = str(frame)``.
Types are lower-cased in blinr (``Car`` -> ``car``) and written back in KITTI's spelling.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from blinr.datasets.types import Annotation, Detection, Frame, Sequence
from blinr.frames import box7_corners, wrap_angle
from blinr.io import atomic_write_text
from blinr.scene import Camera

T_WORLD_FROM_RECT = np.array([[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
T_RECT_FROM_WORLD = T_WORLD_FROM_RECT.T.copy()
KITTI_TYPES = ("Car", "Van", "Truck", "Pedestrian", "Person_sitting", "Cyclist", "Tram", "Misc")
_TO_KITTI = {t.lower(): t for t in KITTI_TYPES}
AB3DMOT_TYPES = {1: "pedestrian", 2: "car", 3: "cyclist"}
FPS = 10.0
DEFAULT_SIZE = (1242, 375)
# frames per KITTI tracking training sequence (labels may stop earlier than the images)
TRAINING_LENGTHS = {
    "0000": 154, "0001": 447, "0002": 233, "0003": 144, "0004": 314, "0005": 297, "0006": 270, "0007": 800,
    "0008": 390, "0009": 803, "0010": 294, "0011": 373, "0012": 78, "0013": 340, "0014": 106, "0015": 376,
    "0016": 209, "0017": 145, "0018": 339, "0019": 1059, "0020": 837,
}  # fmt: skip


class KittiFormatError(ValueError):
    pass


def _read_text(path: Path, what: str) -> str:
    """The text of ``path``; FileNotFoundError / KittiFormatError naming the file (and ``what`` it should be)."""
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: {what} not found") from None
    except UnicodeDecodeError as exc:
        raise KittiFormatError(f"{path}: {what} is not UTF-8 text ({exc})") from None


def kitti_type(label: str) -> str:
    return _TO_KITTI.get(label.lower(), label[:1].upper() + label[1:])


def read_calib(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """KITTI tracking calib: P0-P3 (3x4), R_rect (3x3), Tr_velo_cam, Tr_imu_velo (3x4)."""
    path = Path(path)
    out: dict[str, np.ndarray] = {}
    lines = _read_text(path, "calibration file").splitlines()
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        key, _, rest = line.partition(":") if ":" in line.split()[0] else (line.split()[0], "", " ".join(line.split()[1:]))
        key = key.strip()
        try:
            vals = np.array([float(v) for v in rest.split()])
        except ValueError:
            raise KittiFormatError(f"{path}:{n}: field {key!r}: not numbers") from None
        if not np.isfinite(vals).all():
            raise KittiFormatError(f"{path}:{n}: field {key!r}: not finite")
        out[{"R0_rect": "R_rect", "Tr_velo_to_cam": "Tr_velo_cam", "Tr_imu_to_velo": "Tr_imu_velo"}.get(key, key)] = vals
    for key in ("P2",):
        if key not in out or out[key].size != 12:
            raise KittiFormatError(f"{path}: field {key!r} missing or not 12 numbers")
    calib = {k: (v.reshape(3, 4) if v.size == 12 else v.reshape(3, 3) if v.size == 9 else v) for k, v in out.items()}
    return calib


def camera_from_calib(
    calib: dict[str, np.ndarray], name: str = "image_02", p_key: str = "P2", size=DEFAULT_SIZE, image_path=None
):
    p = calib[p_key]
    k = p[:, :3].copy()
    t = np.linalg.solve(k, p[:, 3])
    cam_from_rect = np.eye(4)
    cam_from_rect[:3, 3] = t
    return Camera(name, k, cam_from_rect @ T_RECT_FROM_WORLD, int(size[0]), int(size[1]), image_path)


def box7_from_kitti(h: float, w: float, l: float, x: float, y: float, z: float, ry: float) -> np.ndarray:
    c = T_WORLD_FROM_RECT[:3, :3] @ np.array([x, y - h / 2.0, z])
    return np.array([c[0], c[1], c[2], l, w, h, wrap_angle(-ry - math.pi / 2.0)])


def kitti_from_box7(box) -> tuple[float, float, float, float, float, float, float]:
    """(h, w, l, x, y, z, rotation_y) in the rectified camera frame (bottom centre)."""
    bx, by, bz, l, w, h, yaw = (float(v) for v in box)
    c = T_RECT_FROM_WORLD[:3, :3] @ np.array([bx, by, bz])
    return h, w, l, float(c[0]), float(c[1] + h / 2.0), float(c[2]), wrap_angle(-yaw - math.pi / 2.0)


def _image_size(path: Path | None) -> tuple[int, int] | None:
    if path is None or not path.is_file():
        return None
    from PIL import Image

    with Image.open(path) as im:
        return im.size


def _checked_box7(path, n: int, h: float, w: float, l: float, x: float, y: float, z: float, ry: float) -> np.ndarray:
    """:func:`box7_from_kitti` of line ``n``; finite numbers near the float limit (1e308) that overflow are an error."""
    with np.errstate(over="ignore", invalid="ignore"):
        box = box7_from_kitti(h, w, l, x, y, z, ry)
    if not np.isfinite(box).all():
        raise KittiFormatError(f"{path}:{n}: size / location out of range (h w l = {h} {w} {l}, x y z = {x} {y} {z})")
    return box


def parse_label_line(path, n: int, line: str):
    parts = line.split()
    if len(parts) not in (17, 18):
        raise KittiFormatError(f"{path}:{n}: expected 17 or 18 fields (label_02), got {len(parts)}")
    try:
        frame, tid = int(parts[0]), int(parts[1])
        vals = [float(v) for v in parts[3:]]
    except ValueError:
        raise KittiFormatError(f"{path}:{n}: frame/track id must be integers and the rest numbers") from None
    if not all(math.isfinite(v) for v in vals):
        raise KittiFormatError(f"{path}:{n}: non-finite number")
    return frame, tid, parts[2], vals


def read_label_file(path: str | os.PathLike) -> dict[int, list[Annotation]]:
    """label_02 file -> annotations per frame (DontCare dropped)."""
    path = Path(path)
    per: dict[int, list[Annotation]] = {}
    text = _read_text(path, "label file")
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        frame, tid, typ, v = parse_label_line(path, n, line)
        if typ == "DontCare":
            continue
        trunc, occ, alpha, x1, y1, x2, y2, h, w, l, x, y, z, ry = v[:14]
        if min(h, w, l) <= 0:
            raise KittiFormatError(f"{path}:{n}: non-positive size h w l = {h} {w} {l}")
        extra = {"truncated": trunc, "alpha": alpha, "bbox": [x1, y1, x2, y2]}
        if len(v) > 14:
            extra["score"] = v[14]
        per.setdefault(frame, []).append(
            Annotation(_checked_box7(path, n, h, w, l, x, y, z, ry), typ.lower(), str(tid), -1, int(occ), typ, extra)
        )
    return per


def read_kitti_sequence(root: str | os.PathLike, seq: str, split: str = "training", n_frames: int | None = None) -> Sequence:
    """KITTI tracking sequence ``seq`` (e.g. "0001") under ``root/split`` (label_02, calib, image_02).

    Length: ``n_frames`` if given, else the largest of the last labelled frame, the last image, the
    oxts file's line count and (training split) KITTI's known sequence length."""
    root = Path(root)
    calib = read_calib(root / split / "calib" / f"{seq}.txt")
    labels_path = root / split / "label_02" / f"{seq}.txt"
    per = read_label_file(labels_path) if labels_path.is_file() else {}
    img_dir = root / split / "image_02" / seq
    imgs = sorted(img_dir.glob("*.png")) if img_dir.is_dir() else []
    if n_frames is None:
        oxts = root / split / "oxts" / f"{seq}.txt"
        cands = [max(per, default=-1) + 1] + [int(p.stem) + 1 for p in imgs if p.stem.isdigit()]
        cands.append(len(oxts.read_text().splitlines()) if oxts.is_file() else 0)
        cands.append(TRAINING_LENGTHS.get(seq, 0) if split == "training" else 0)
        n_frames = max(cands)
    elif per and max(per) >= n_frames:
        raise KittiFormatError(f"{labels_path}: labels reach frame {max(per)} but n_frames is {n_frames}")
    if n_frames <= 0:
        raise FileNotFoundError(f"{root / split}: sequence {seq}: no labels and no images")
    size = next((s for s in (_image_size(p) for p in imgs[:1]) if s), DEFAULT_SIZE)
    frames = []
    for i in range(n_frames):
        ip = img_dir / f"{i:06d}.png"
        cam = camera_from_calib(calib, size=size, image_path=ip if ip.is_file() else None)
        frames.append(
            Frame(index=i, timestamp=i / FPS, token=str(i), cameras=[cam], T_ego_to_world=np.eye(4), annotations=per.get(i, []))
        )
    return Sequence(name=seq, frames=frames)


def read_kitti_detections(path: str | os.PathLike, sequence: Sequence) -> list[list[Detection]]:
    """AB3DMOT-style detections ``frame,type,x1,y1,x2,y2,score,h,w,l,x,y,z,ry,alpha`` (type 1
    pedestrian, 2 car, 3 cyclist) -> detections per frame of ``sequence``."""
    path = Path(path)
    per: list[list[Detection]] = [[] for _ in sequence.frames]
    text = _read_text(path, "detections file")
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        parts = line.replace(",", " ").split()
        if len(parts) < 15:
            raise KittiFormatError(
                f"{path}:{n}: expected 15 fields (frame,type,x1,y1,x2,y2,score,h,w,l,x,y,z,ry,alpha), got {len(parts)}"
            )
        try:
            frame, typ = int(float(parts[0])), int(float(parts[1]))
            score, h, w, l, x, y, z, ry = (float(v) for v in parts[6:14])
        except ValueError:
            raise KittiFormatError(f"{path}:{n}: not numbers") from None
        if not all(math.isfinite(v) for v in (score, h, w, l, x, y, z, ry)):
            raise KittiFormatError(f"{path}:{n}: non-finite number (score/size/location/rotation_y)")
        if min(h, w, l) <= 0:
            raise KittiFormatError(f"{path}:{n}: non-positive size h w l = {h} {w} {l}")
        if not 0 <= frame < len(per):
            raise KittiFormatError(f"{path}:{n}: frame {frame} is not a frame of sequence {sequence.name} (0..{len(per) - 1})")
        per[frame].append(Detection(_checked_box7(path, n, h, w, l, x, y, z, ry), score, AB3DMOT_TYPES.get(typ, str(typ))))
    return per


def _bbox(box, camera: Camera | None) -> list[float]:
    if camera is None:
        return [-1.0, -1.0, -1.0, -1.0]
    corners = box7_corners(np.asarray(box)[None])[0]
    pc = corners @ camera.T_world_to_cam[:3, :3].T + camera.T_world_to_cam[:3, 3]
    if (pc[:, 2] <= 0.1).any():
        return [-1.0, -1.0, -1.0, -1.0]
    uv = pc @ camera.K.T
    uv = uv[:, :2] / uv[:, 2:3]
    x1, y1 = np.clip(uv.min(0), 0, [camera.width - 1, camera.height - 1])
    x2, y2 = np.clip(uv.max(0), 0, [camera.width - 1, camera.height - 1])
    return [float(x1), float(y1), float(x2), float(y2)]


def _num(v) -> str:
    v = float(v)
    return str(int(v)) if v.is_integer() and abs(v) < 1e9 else f"{v:.6f}"


def _line(frame: int, tid, typ: str, trunc, occ, alpha, bbox, box, score=None) -> str:
    h, w, l, x, y, z, ry = kitti_from_box7(box)
    floats = " ".join(f"{float(v):.6f}" for v in (alpha, *bbox, h, w, l, x, y, z, ry))
    return f"{frame} {tid} {typ} {_num(trunc)} {int(occ)} {floats}" + ("" if score is None else f" {float(score):.6f}")


def write_kitti_labels(path: str | os.PathLike, sequence: Sequence) -> Path:
    """Ground truth of ``sequence`` as a label_02 file (integer instance ids required)."""
    lines = []
    for f in sequence.frames:
        cam = f.cameras[0] if f.cameras else None
        for a in f.annotations:
            ex = a.extra or {}
            h, w, l, x, y, z, ry = kitti_from_box7(a.box)
            alpha = ex.get("alpha", wrap_angle(ry - math.atan2(x, z)))
            bbox = ex.get("bbox") or _bbox(a.box, cam)
            try:
                tid = int(a.instance_id)
            except ValueError:
                raise KittiFormatError(
                    f"frame {f.index}: instance_id {a.instance_id!r} is not an integer (KITTI track ids are)"
                ) from None
            lines.append(
                _line(
                    f.index,
                    tid,
                    kitti_type(a.category or a.label),
                    ex.get("truncated", 0),
                    max(a.visibility, 0),
                    alpha,
                    bbox,
                    a.box,
                )
            )
    return atomic_write_text(path, "\n".join(lines) + ("\n" if lines else ""))


def write_kitti_tracking(path: str | os.PathLike, sequence: Sequence, reported) -> Path:
    """Tracking results in KITTI's tracking format (label_02 fields + score), one line per reported
    track and frame; ``reported[i]`` holds the frame's track outputs (``track_id``, ``box``, ``score``, ``label``)."""
    lines = []
    for f, tracks in zip(sequence.frames, reported, strict=True):
        cam = f.cameras[0] if f.cameras else None
        for t in tracks:
            h, w, l, x, y, z, ry = kitti_from_box7(t.box)
            alpha = wrap_angle(ry - math.atan2(x, z))
            lines.append(_line(f.index, int(t.track_id), kitti_type(t.label), -1, -1, alpha, _bbox(t.box, cam), t.box, t.score))
    return atomic_write_text(path, "\n".join(lines) + ("\n" if lines else ""))
