"""Built-in synthetic street sequences rendered with diffrender (no download, no Blender).

A seeded scenario: an ego camera driving along world +x on a straight road (world z up,
ground at z = 0), procedural cars (:mod:`blinr.prior.procedural`, seeds >= 1_000_000, never
used to train the prior) parked on both sides and driving in both directions, one of them
passing behind parked cars (occlusion). Frames are 0.5 s apart (nuScenes keyframe rate).
Ground truth is BOX7 per car and frame with a stable instance id; visibility comes from
the rendered instance masks. The Cycles version of this lives in :mod:`blinr.blender.synth`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from blinr.datasets.types import Annotation, Frame, Sequence, visibility_level
from blinr.frames import rigid_transform, transform_points, yaw_rotation
from blinr.prior.procedural import ProceduralCar, generate_car
from blinr.scene import Camera

SEED_OFFSET = 1_000_000  # procedural seeds of synthetic scenes: disjoint from the prior's training seeds
CAMERA_HEIGHT = 1.6
# OpenCV camera looking along world +x: x_cam = -y_world, y_cam = -z_world, z_cam = x_world
R_WORLD_TO_FORWARD_CAM = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


@dataclass
class SyntheticCar:
    """A car of the scenario: a procedural car, its instance id and a straight trajectory."""

    car: ProceduralCar
    instance_id: str
    start_xy: tuple[float, float]
    yaw: float
    speed: float  # m/s along the heading

    def box(self, t: float) -> np.ndarray:
        """BOX7 at time ``t`` (s); the car stands on the ground (z = h / 2)."""
        l, w, h = self.car.size_lwh
        x = self.start_xy[0] + self.speed * t * math.cos(self.yaw)
        y = self.start_xy[1] + self.speed * t * math.sin(self.yaw)
        return np.array([x, y, h / 2.0, l, w, h, self.yaw])


@dataclass
class Scenario:
    seed: int
    cars: list[SyntheticCar]
    frames: int
    dt: float
    ego_speed: float
    width: int
    height: int
    focal: float

    def ego_pose(self, index: int) -> np.ndarray:
        """``T_ego_to_world`` at frame ``index``: the ego on the ground (z = 0), facing world +x."""
        return rigid_transform(np.eye(3), [self.ego_speed * index * self.dt, 0.0, 0.0])

    def camera(self, index: int, image_path: Path | None = None) -> Camera:
        """The ego's front camera at frame ``index`` (OpenCV intrinsics, principal point at the image centre)."""
        eye = self.ego_pose(index)[:3, 3] + [0.0, 0.0, CAMERA_HEIGHT]
        T = rigid_transform(R_WORLD_TO_FORWARD_CAM, -R_WORLD_TO_FORWARD_CAM @ eye)
        K = np.array([[self.focal, 0, (self.width - 1) / 2], [0, self.focal, (self.height - 1) / 2], [0, 0, 1]])
        return Camera("CAM_FRONT", K, T, self.width, self.height, image_path)


def make_scenario(seed: int = 0, frames: int = 10, width: int = 480, height: int = 270, mesh_resolution: float = 0.1,
                  n_parked: int = 4, n_moving: int = 3) -> Scenario:
    """A seeded street scenario (see module docstring)."""
    rng = np.random.default_rng(seed)
    cars: list[SyntheticCar] = []
    base = SEED_OFFSET + 1000 * int(seed)
    xs = 12.0 + np.cumsum(rng.uniform(6.5, 9.0, n_parked))
    for i, x in enumerate(xs):  # parked, alternating sides, slightly angled
        side = 1.0 if i % 2 == 0 else -1.0
        yaw = rng.normal(0.0, 0.05) + (0.0 if rng.random() < 0.7 else math.pi)
        cars.append(SyntheticCar(generate_car(base + i, resolution=mesh_resolution), f"syn{seed}-p{i}",
                                 (float(x), side * 4.6), float(yaw), 0.0))
    for j in range(n_moving):  # driving: same direction in the left lane, oncoming in the right
        oncoming = j % 2 == 1
        x0 = float(rng.uniform(14.0, 40.0))
        yaw = math.pi if oncoming else 0.0
        speed = float(rng.uniform(3.0, 6.0)) if oncoming else float(rng.uniform(6.5, 9.0))
        y = -2.0 if oncoming else 2.2
        cars.append(SyntheticCar(generate_car(base + 100 + j, resolution=mesh_resolution), f"syn{seed}-m{j}",
                                 (x0, y), yaw, speed))
    return Scenario(seed=seed, cars=cars, frames=frames, dt=0.5, ego_speed=5.0, width=width, height=height,
                    focal=0.9 * width)


def _ground(x0: float, x1: float, half_width: float = 14.0, tile: float = 2.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A tiled ground quad (asphalt road, paler kerbside) with per-vertex colours."""
    xs = np.arange(x0, x1 + tile, tile)
    ys = np.arange(-half_width, half_width + 1e-6, tile / 2)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    verts = np.stack([gx, gy, np.zeros_like(gx)], -1).reshape(-1, 3)
    nx, ny = gx.shape
    idx = np.arange(nx * ny).reshape(nx, ny)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    road = np.abs(verts[:, 1]) <= 3.6
    colours = np.where(road[:, None], [0.30, 0.30, 0.32], [0.55, 0.53, 0.50]).astype(np.float32)
    return verts, faces, colours


@torch.no_grad()
def render_frame(scenario: Scenario, index: int) -> tuple[np.ndarray, np.ndarray]:
    """Render frame ``index``: RGB (H, W, 3) float32 in [0, 1] and instance ids (H, W) int
    (index into ``scenario.cars``; -1 background and ground)."""
    import diffrender as dr

    cam = scenario.camera(index)
    t = index * scenario.dt
    verts, faces, colours, face_obj = [], [], [], []
    offset = 0
    for k, sc in enumerate(scenario.cars):
        box = sc.box(t)
        m = sc.car.mesh
        world = transform_points(rigid_transform(yaw_rotation(box[6]), box[:3]), m.vertices)
        verts.append(world)
        faces.append(m.faces + offset)
        colours.append(m.vertex_colors)
        face_obj.append(np.full(len(m.faces), k))
        offset += len(world)
    ex = cam.T_cam_to_world[0, 3]
    gv, gf, gc = _ground(ex - 6.0, ex + 80.0)
    verts.append(gv)
    faces.append(gf + offset)
    colours.append(gc)
    face_obj.append(np.full(len(gf), len(scenario.cars)))
    v_world = torch.as_tensor(np.concatenate(verts), dtype=torch.float32)
    f = torch.as_tensor(np.concatenate(faces), dtype=torch.long)
    T = torch.as_tensor(cam.T_world_to_cam, dtype=torch.float32)
    K = torch.as_tensor(cam.K, dtype=torch.float32)
    v_cam = dr.world_to_camera(v_world, T)
    fo = torch.as_tensor(np.concatenate(face_obj), dtype=torch.long)
    rast = dr.rasterize(v_cam, f, torch.zeros(len(f), dtype=torch.long), fo, K[None], size=(cam.height, cam.width))
    albedo = dr.interpolate(torch.as_tensor(np.concatenate(colours), dtype=torch.float32), rast, f)
    normals = dr.interpolate(dr.vertex_normals(v_world, f), rast, f)
    sun = torch.tensor([0.4, -0.3, 0.85])
    shaded = dr.shade_lambert(albedo, normals, sun / sun.norm(), ambient=0.45)
    rows = torch.linspace(0.0, 1.0, cam.height)[:, None, None].expand(cam.height, cam.width, 1)
    sky = (torch.tensor([0.62, 0.74, 0.90]) * (1 - 0.4 * rows) + 0.4 * rows * torch.tensor([0.85, 0.87, 0.90]))[None]
    img = dr.antialias(shaded, rast, v_cam, f, K[None], sky)
    inst = rast.object[0].clone()
    inst[inst == len(scenario.cars)] = -1
    return img[0].clamp(0, 1).numpy().astype(np.float32), inst.numpy()


def make_sequence(scenario: Scenario, image_dir: Path, progress: bool = False) -> Sequence:
    """Render every frame to ``image_dir/NNNNNN.png`` and return the sequence with ground truth.

    A car is annotated while its box centre is in front of the camera and some of it is
    visible; ``visibility`` compares its visible pixels with its unoccluded projected area,
    and ``num_pts`` is its visible pixel count (a stand-in for lidar points: 0 = unseen).
    """
    import io

    from PIL import Image

    from blinr.io import atomic_write_bytes

    image_dir = Path(image_dir)
    image_dir.mkdir(parents=True, exist_ok=True)
    frames: list[Frame] = []
    it = range(scenario.frames)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc="render synthetic", unit="frame")
    for i in it:
        img, inst = render_frame(scenario, i)
        path = image_dir / f"{i:06d}.png"
        buf = io.BytesIO()
        Image.fromarray((img * 255 + 0.5).astype(np.uint8)).save(buf, format="PNG")
        if not (path.is_file() and path.read_bytes() == buf.getvalue()):  # a resumed run keeps its identical images
            atomic_write_bytes(path, buf.getvalue())
        cam = scenario.camera(i, path)
        anns = []
        for k, sc in enumerate(scenario.cars):
            box = sc.box(i * scenario.dt)
            visible = int((inst == k).sum())
            depth = transform_points(cam.T_world_to_cam, box[None, :3])[0, 2]
            if visible == 0 or depth <= 0.5:
                continue
            full = _unoccluded_area(cam, box)
            anns.append(Annotation(box=box, label="car", instance_id=sc.instance_id, num_pts=visible,
                                   visibility=visibility_level(visible / max(full, 1.0))))
        frames.append(Frame(index=i, timestamp=i * scenario.dt, token=f"syn{scenario.seed}-{i:06d}", cameras=[cam],
                            T_ego_to_world=scenario.ego_pose(i), annotations=anns))
    return Sequence(name=f"synthetic-{scenario.seed}", frames=frames)


def _unoccluded_area(cam: Camera, box: np.ndarray) -> float:
    """Approximate image area (px) of a box seen alone: the area of its projected corners' hull."""
    import cv2

    from blinr.frames import box7_corners, project_points

    pix, z = project_points(cam.K, cam.T_world_to_cam, box7_corners(box[None])[0])
    if (z <= 0.1).any():
        return float(cam.width * cam.height)
    hull = cv2.convexHull(pix.astype(np.float32))
    pts = hull[:, 0].copy()
    pts[:, 0] = pts[:, 0].clip(0, cam.width)
    pts[:, 1] = pts[:, 1].clip(0, cam.height)
    return float(cv2.contourArea(pts)) * 0.8  # a car fills about 80 % of its box's silhouette
