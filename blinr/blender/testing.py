"""A tiny synthetic run folder (docs/run_format.md) for tests and demos of the Blender layer: two
cars driving past a fixed camera, one of them with a fitted textured mesh (GLB) per frame."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def look_at(eye, target, up=(0, 0, 1)) -> np.ndarray:
    """OpenCV ``T_world_to_cam`` of a camera at ``eye`` looking at ``target`` (z up)."""
    eye, target, up = (np.asarray(v, float) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z])
    T[:3, 3] = -T[:3, :3] @ eye
    return T


def uv_ball(radius: float = 0.45, *, rings: int = 10, segments: int = 20, texture_size: int = 32, grey: int = 128):
    """A UV-mapped sphere (xatlas) with a uniformly grey atlas: a stand-in for a generated car (canonical frame,
    ``radius`` 0.45 spans a car's normalised length) in tests of texture baking."""
    from blinr.mesh import TexturedMesh
    from blinr.prior.export import uv_unwrap
    from diffrender.primitives import uv_sphere

    v, f = uv_sphere(rings, segments, radius)
    vmap, faces, uvs = uv_unwrap(v.numpy(), f.numpy())
    return TexturedMesh(v.numpy()[vmap], faces, uvs=uvs, texture=np.full((texture_size, texture_size, 3), grey, np.uint8),
                        name="ball")


def _textured_box_glb(path: Path, size=(0.9, 0.4, 0.3), color=(200, 40, 40)) -> None:
    import trimesh
    from PIL import Image

    box = trimesh.creation.box(extents=size)
    uv = np.stack([(box.vertices[:, 0] / size[0] + 0.5), (box.vertices[:, 2] / size[2] + 0.5)], -1)
    tex = np.zeros((8, 8, 3), np.uint8)
    tex[:] = color
    tex[:4] = (240, 240, 240)
    mat = trimesh.visual.material.PBRMaterial(baseColorTexture=Image.fromarray(tex))
    box.visual = trimesh.visual.TextureVisuals(uv=uv, material=mat)
    path.parent.mkdir(parents=True, exist_ok=True)
    box.export(str(path))


def write_demo_run(path, *, frames: int = 3, width: int = 64, height: int = 48, meshes: bool = True,
                   image_dir: Path | None = None, patches: bool = False) -> Path:
    """Write a run folder at ``path`` (must not exist or be empty) and return it; ``patches``: with the
    fits' patch images (render and photo PNGs, as ``blinr track`` writes them)."""
    from blinr.run import RunFolder

    path = Path(path)
    run = RunFolder.create(path, command="demo", config={"frames": frames}, dataset="blinr", sequence="demo",
                           method="inr", cameras=["front"])
    f = 0.9 * width
    K = [[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]]
    T = look_at((0.0, -14.0, 3.0), (0.0, 0.0, 0.6))
    rng = np.random.default_rng(0)
    for i in range(frames):
        image_path = None
        if image_dir is not None:
            import cv2

            image_dir.mkdir(parents=True, exist_ok=True)
            img = np.zeros((height, width, 3), np.uint8)
            img[: height // 2] = (200, 170, 120)
            img[height // 2 :] = (60, 60, 60)
            image_path = str(image_dir / f"{i:06d}.png")
            cv2.imwrite(image_path, img)
        cams = [{"name": "front", "K": K, "T_world_to_cam": T.tolist(), "width": width, "height": height,
                 "image_path": image_path}]
        box_a = [-4.0 + 1.5 * i, 0.0, 0.75, 4.5, 1.9, 1.5, 0.0]
        box_b = [3.0 - 1.0 * i, 4.0, 0.75, 4.2, 1.8, 1.4, np.pi]
        dets = [{"box": box_a, "score": 0.9, "label": "car"}, {"box": box_b, "score": 0.8, "label": "car"}]
        fits = []
        if meshes:
            mesh_rel = f"meshes/f{i:06d}_o000.glb"
            _textured_box_glb(path / mesh_rel)
            fits.append({"object_id": 0, "detection_index": 0, "camera": "front", "box_init": box_a, "box": box_a, "scale": 5.0,
                         "w_shape": rng.normal(size=4).tolist(), "w_texture": rng.normal(size=4).tolist(),
                         "losses": [{"step": s, "total": 1.0 / (s + 1), "rgb": 0.5 / (s + 1), "perc": 0.4 / (s + 1)}
                                    for s in range(3)],
                         "patch_render": None, "patch_photo": None, "mask": None, "mesh": mesh_rel})
            if patches:
                import cv2

                for key, colour in (("patch_render", (90, 90, 200)), ("patch_photo", (80, 100, 180))):
                    rel = f"patches/{i:06d}_detection000_{key.split('_')[1]}.png"
                    (path / rel).parent.mkdir(parents=True, exist_ok=True)
                    cv2.imwrite(str(path / rel), np.full((16, 16, 3), colour, np.uint8))
                    fits[-1][key] = rel
        state = "new" if i == 0 else "tracked"
        aff = None if i == 0 else {"iou": 0.6, "latent": 0.2, "centroid": 1.5, "total": 0.7}
        tracks = [
            {"track_id": 1, "box": box_a, "score": 0.9, "label": "car", "state": state, "age": i, "hits": i + 1, "lost_count": 0,
             "reported": True, "detection_index": 0, "affinity": aff},
            {"track_id": 2, "box": box_b, "score": 0.8, "label": "car", "state": state, "age": i, "hits": i + 1, "lost_count": 0,
             "reported": True, "detection_index": 1, "affinity": aff},
        ]
        run.write_frame({"frame_index": i, "timestamp": 0.5 * i, "token": f"demo-{i}", "cameras": cams, "detections": dets,
                         "fits": fits, "tracks": tracks})
    return path
