"""A monocular-detector-like detection simulator working from ground truth (seeded).

For each frame and each ground-truth box of the selected classes:

1. **Camera**: the box centre must project inside some camera's image (depth >= ``min_depth``);
   the detection belongs to the camera where the centre is most central (largest horizontal
   field-of-view margin). Boxes seen by no camera are never detected.
2. **Miss**: detected with probability ``p_max * sigmoid((r_half - r) / r_width) * vis[v]``,
   with r the depth in that camera and v the nuScenes visibility level (1: 0-40 %, 2: 40-60 %,
   3: 60-80 %, 4: 80-100 %; -1 unknown); boxes with no lidar/radar point are detected with the
   extra factor ``p_no_points``. So misses grow with range and with occlusion.
3. **Depth error along the camera ray** (the dominant error of monocular 3D detectors): the
   centre moves along its viewing ray by ``e * r`` with
   ``e ~ N(bias_i, (sigma_depth_0 / r + sigma_depth_rel)^2)``, i.e. a standard deviation of
   ``sigma_depth_0 + sigma_depth_rel * r`` metres, growing with range; ``bias_i`` is a
   per-object relative bias ``N(0, sigma_depth_bias)`` drawn once per instance (errors of a
   detector are correlated in time). **Lateral/vertical error**: ``sigma_px`` pixels in the image,
   i.e. ``sigma_px * r / f`` metres across the ray.
4. **Heading**: ``N(0, sigma_yaw)`` plus a flip by pi with probability ``p_flip``.
5. **Size**: each of l, w, h multiplied by ``exp(N(0, sigma_size))`` per frame and, with ``sigma_size_bias`` > 0,
   by a per-car factor ``exp(N(0, sigma_size_bias))`` drawn once per instance and dimension.
6. **False positives**: ``Poisson(fp_rate)`` per camera and frame, at a random pixel of that
   camera and a random depth in [``fp_min_depth``, ``fp_max_depth``], with a car-like size and a
   random heading.
7. **Scores correlated with quality**: ``q = exp(-centre_error / (1 + 0.05 r)) * vis[v]`` and
   ``score = clip(score_base + score_gain * q + N(0, score_noise), 0.01, 0.99)``; false positives
   get ``clip(fp_score_base + fp_score_gain * U(0, 1) + N(0, score_noise), 0.01, 0.99)``.

**Error modes** (:data:`ERROR_MODES`, ``blinr detections simulate --errors``): ``iid`` (the defaults above:
mostly independent noise per frame, a 3 % per-car depth bias) and ``persistent`` (:func:`persistent_errors`:
what real monocular detectors do, misjudging the same car the same way frame after frame: a per-car depth bias of
8 % and a per-car size bias of 8 %, plus a small jitter per frame, 2 % in depth and 2 % in size). The per-car size
biases come from a second random stream, so ``iid`` detections are the same as before the mode existed. ``lidar``
(:func:`lidar_errors`): the small errors of LiDAR boxes, for the ``lidar`` tracker preset on scenes without LiDAR
detections.

Same sequence, config and seed -> the same detections.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from blinr.datasets.motion import annotation_velocities
from blinr.datasets.types import Detection, Sequence
from blinr.frames import transform_points, wrap_angle
from blinr.scene import Camera


@dataclass(frozen=True)
class SimulatorConfig:
    labels: tuple[str, ...] = ("car",)
    min_depth: float = 1.0
    p_max: float = 0.95
    r_half: float = 45.0  # metres: range of 50 % of p_max
    r_width: float = 7.0
    vis: dict[int, float] = field(default_factory=lambda: {1: 0.35, 2: 0.7, 3: 0.9, 4: 1.0, -1: 0.9})
    p_no_points: float = 0.5
    sigma_depth_0: float = 0.2  # metres
    sigma_depth_rel: float = 0.05  # fraction of the range
    sigma_depth_bias: float = 0.03  # per-instance relative bias
    sigma_px: float = 3.0
    sigma_yaw_deg: float = 6.0
    p_flip: float = 0.1
    sigma_size: float = 0.07
    sigma_size_bias: float = 0.0  # per-instance relative size bias (each of l, w, h), drawn once per car
    fp_rate: float = 0.3  # per camera per frame
    fp_min_depth: float = 5.0
    fp_max_depth: float = 50.0
    fp_size: tuple[float, float, float] = (4.5, 1.9, 1.6)  # l, w, h
    score_base: float = 0.25
    score_gain: float = 0.65
    score_noise: float = 0.08
    fp_score_base: float = 0.05
    fp_score_gain: float = 0.45
    sigma_velocity: float | None = None  # m/s: detections carry the truth's velocity plus this noise (None: no velocity)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["vis"] = {str(k): v for k, v in self.vis.items()}
        return d


ERROR_MODES = ("iid", "persistent", "lidar")


def persistent_errors(config: SimulatorConfig | None = None) -> SimulatorConfig:
    """``config`` (default: the defaults) with errors that persist per car: depth bias 8 % and size bias 8 % drawn
    once per car, jitter 2 % in depth and 2 % in size per frame (the lateral pixel noise is unchanged)."""
    return replace(config or SimulatorConfig(), sigma_depth_bias=0.08, sigma_depth_rel=0.02, sigma_size_bias=0.08,
                   sigma_size=0.02)


def lidar_errors(config: SimulatorConfig | None = None) -> SimulatorConfig:
    """``config`` (default: the defaults) with the errors of LiDAR boxes (a CenterPoint-like detector): 0.1 m + 0.5 % of
    the range along the ray and 1.5 px across it, no per-car bias, heading 3 deg with 2 % flips, size 3 %. Misses,
    false positives and scores are the defaults' (what checks a LiDAR tracker on scenes without LiDAR detections)."""
    return replace(config or SimulatorConfig(), sigma_depth_0=0.1, sigma_depth_rel=0.005, sigma_depth_bias=0.0,
                   sigma_px=1.5, sigma_yaw_deg=3.0, p_flip=0.02, sigma_size=0.03)


def simulator_config(errors: str = "iid", **overrides) -> SimulatorConfig:
    """The simulator's config for an error mode (:data:`ERROR_MODES`), then ``overrides`` (field -> value)."""
    if errors not in ERROR_MODES:
        raise ValueError(f"unknown detection error mode {errors!r}; choose from {', '.join(ERROR_MODES)}")
    base = {"persistent": persistent_errors, "lidar": lidar_errors}.get(errors, SimulatorConfig)()
    return replace(base, **overrides)


def _cam_point(cam: Camera, p_world: np.ndarray) -> np.ndarray:
    return transform_points(cam.T_world_to_cam, p_world[None])[0]


def _in_image(cam: Camera, pc: np.ndarray, min_depth: float) -> tuple[bool, float]:
    """Whether a camera-frame point projects inside the image, and its horizontal margin in pixels."""
    if pc[2] < min_depth:
        return False, -math.inf
    u = cam.K[0, 0] * pc[0] / pc[2] + cam.K[0, 2]
    v = cam.K[1, 1] * pc[1] / pc[2] + cam.K[1, 2]
    margin = min(u + 0.5, cam.width - 0.5 - u)
    inside = -0.5 <= u <= cam.width - 0.5 and -0.5 <= v <= cam.height - 0.5
    return inside, margin


def _best_view(frame, box: np.ndarray, min_depth: float):
    """The camera that sees the box centre farthest from its image border, and the centre in that camera's
    frame (OpenCV); ``(None, None)`` when no camera sees it."""
    best, best_m, best_pc = None, -math.inf, None
    for cam in frame.cameras:
        pc = _cam_point(cam, box[:3])
        inside, m = _in_image(cam, pc, min_depth)
        if inside and m > best_m:
            best, best_m, best_pc = cam, m, pc
    return best, best_pc


def _noisy_detection(ann, box: np.ndarray, cam, pc_true: np.ndarray, depth_bias: float, size_bias: np.ndarray,
                     noise: tuple, vis: float, cfg: SimulatorConfig) -> Detection:
    """The detection of a seen annotation: depth error along the ray (the car's bias plus noise growing with
    range), image-plane jitter across it, yaw noise and flips, size noise, a score that falls with the error."""
    _, n_depth, n_lat, n_yaw, u_flip, n_size, n_score = noise
    r = float(pc_true[2])
    dist = float(np.linalg.norm(pc_true))
    ray = pc_true / dist
    sigma_rel = cfg.sigma_depth_0 / r + cfg.sigma_depth_rel
    e = depth_bias + sigma_rel * n_depth
    pc = pc_true + ray * (e * dist)
    # across the ray: image-plane noise in pixels -> metres at this depth
    a = np.cross(ray, [0.0, 1.0, 0.0])
    a /= max(np.linalg.norm(a), 1e-9)
    b = np.cross(ray, a)
    lat = cfg.sigma_px * r / cam.K[0, 0]
    pc = pc + lat * (n_lat[0] * a + n_lat[1] * b)
    centre = transform_points(cam.T_cam_to_world, pc[None])[0]
    yaw = box[6] + math.radians(cfg.sigma_yaw_deg) * n_yaw + (math.pi if u_flip < cfg.p_flip else 0.0)
    size = box[3:6] * np.exp(cfg.sigma_size * n_size + size_bias)
    err = float(np.linalg.norm(centre[:2] - box[:2]))
    q = math.exp(-err / (1.0 + 0.05 * r)) * vis
    score = float(np.clip(cfg.score_base + cfg.score_gain * q + cfg.score_noise * n_score, 0.01, 0.99))
    return Detection(box=np.array([*centre, *size, wrap_angle(yaw)]), score=round(score, 4), label=ann.label, camera=cam.name)


def _false_positives(frame, cfg: SimulatorConfig, rng: np.random.Generator) -> list[Detection]:
    """Poisson(``fp_rate``) false detections per camera, standing on the ego's ground level."""
    out = []
    for cam in frame.cameras:
        for _ in range(int(rng.poisson(cfg.fp_rate))):
            u = rng.uniform(0, cam.width - 1)
            z = rng.uniform(cfg.fp_min_depth, cfg.fp_max_depth)
            pc = np.array([(u - cam.K[0, 2]) * z / cam.K[0, 0], 0.0, z])
            centre = transform_points(cam.T_cam_to_world, pc[None])[0]
            size = np.array(cfg.fp_size) * np.exp(cfg.sigma_size * rng.normal(size=3))
            centre[2] = frame.T_ego_to_world[2, 3] + size[2] / 2
            yaw = rng.uniform(-math.pi, math.pi)
            score = float(
                np.clip(cfg.fp_score_base + cfg.fp_score_gain * rng.random() + cfg.score_noise * rng.normal(), 0.01, 0.99)
            )
            box = np.array([*centre, *size, wrap_angle(yaw)])
            out.append(Detection(box=box, score=round(score, 4), label=cfg.labels[0], camera=cam.name))
    return out


def simulate_detections(sequence: Sequence, seed: int = 0, config: SimulatorConfig | None = None) -> list[list[Detection]]:
    """Simulated monocular detections per frame (each with ``camera`` set)."""
    cfg = config or SimulatorConfig()
    rng = np.random.default_rng(seed)
    car_rng = np.random.default_rng([seed, 1])  # per-car size biases: a stream of their own (iid streams unchanged)
    bias: dict[str, float] = {}
    size_bias: dict[str, np.ndarray] = {}
    out: list[list[Detection]] = []
    for frame in sequence.frames:
        if not frame.cameras:
            raise ValueError(f"frame {frame.index} ({frame.token}): no cameras; the simulator needs them")
        dets: list[Detection] = []
        for ann in frame.annotations:
            if ann.label not in cfg.labels:
                continue
            box = np.asarray(ann.box, dtype=float)
            cam, pc = _best_view(frame, box, cfg.min_depth)
            # draw every random number in a fixed order whatever happens, for stable streams
            noise = (rng.random(), rng.normal(), rng.normal(size=2), rng.normal(), rng.random(), rng.normal(size=3), rng.normal())
            if ann.instance_id not in bias:
                bias[ann.instance_id] = float(rng.normal(0.0, cfg.sigma_depth_bias))
                size_bias[ann.instance_id] = (car_rng.normal(0.0, cfg.sigma_size_bias, size=3) if cfg.sigma_size_bias > 0
                                              else np.zeros(3))
            if cam is None:
                continue
            vis = cfg.vis.get(int(ann.visibility), cfg.vis.get(-1, 1.0))
            p = cfg.p_max / (1.0 + math.exp(-(cfg.r_half - float(pc[2])) / cfg.r_width)) * vis
            if ann.num_pts == 0:
                p *= cfg.p_no_points
            if noise[0] >= p:
                continue
            dets.append(_noisy_detection(ann, box, cam, pc, bias[ann.instance_id], size_bias[ann.instance_id], noise, vis, cfg))
        dets.extend(_false_positives(frame, cfg, rng))
        dets.sort(key=lambda d: -d.score)
        out.append(dets)
    if cfg.sigma_velocity is not None:
        add_velocities(sequence, out, cfg.sigma_velocity, seed, cfg.labels)
    return out


def add_velocities(sequence: Sequence, detections: list[list[Detection]], sigma: float, seed: int = 0,
                   labels: tuple[str, ...] = ("car",)) -> None:
    """Give every detection (in place) a velocity (vx, vy, world, m/s): its car's true velocity (the nearest
    annotation of ``labels`` in the frame within 3 m; none: a false positive, at rest) plus N(0, ``sigma``^2) per
    axis, from a stream of its own (seed ``[seed, 2]``: the boxes and their other errors stay the same)."""
    rng = np.random.default_rng([seed, 2])
    truth = annotation_velocities(sequence, None)
    for frame, dets in zip(sequence.frames, detections, strict=True):
        anns = [a for a in frame.annotations if a.label in labels]
        for d in dets:
            dist = [float(np.linalg.norm(np.asarray(a.box[:2]) - d.box[:2])) for a in anns]
            v = np.zeros(2)
            if dist and min(dist) < 3.0:
                v = truth[(frame.index, anns[int(np.argmin(dist))].instance_id)]
            d.velocity = v + rng.normal(0.0, sigma, size=2)
