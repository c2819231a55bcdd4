"""OpenCV camera (K, T_world_to_cam, W x H) -> Blender camera: the one place the conversion lives.

Blender's camera looks down its local -z with y up; OpenCV's looks down +z with y down, so
``matrix_world = inv(T_world_to_cam) @ diag(1, -1, -1, 1)``. With a horizontal sensor fit
(``view_fac = W``): ``lens = fx * sensor_width / W``, ``shift_x = -(cx - (W-1)/2) / W``,
``shift_y = (cy - (H-1)/2) / W * pixel_aspect_y / pixel_aspect_x``, and
``pixel_aspect_y / pixel_aspect_x = fx / fy`` (pixel coordinates with (0, 0) at the centre of the
top-left pixel, as in :mod:`blinr.frames`).
"""

from __future__ import annotations

import numpy as np

from blinr.blender.util import BlenderInputError

FLIP_YZ = np.diag([1.0, -1.0, -1.0, 1.0])
SENSOR_WIDTH_MM = 36.0


def check_intrinsics(K, width: int, height: int, name: str = "camera") -> np.ndarray:
    K = np.asarray(K, dtype=float)
    if K.shape != (3, 3) or not np.isfinite(K).all():
        raise BlenderInputError(f"{name}: K must be a finite 3x3 matrix, got shape {K.shape}")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise BlenderInputError(f"{name}: focal length must be positive, got fx={K[0, 0]:g}, fy={K[1, 1]:g}")
    if abs(K[0, 1]) > 1e-9 * K[0, 0]:
        raise BlenderInputError(f"{name}: skewed intrinsics (K[0,1]={K[0, 1]:g}) cannot be represented by a Blender camera")
    if int(width) <= 0 or int(height) <= 0:
        raise BlenderInputError(f"{name}: image size must be positive, got {width}x{height}")
    return K


def camera_settings(K, width: int, height: int, name: str = "camera") -> dict:
    """Blender camera and render settings reproducing OpenCV intrinsics ``K`` for a W x H image."""
    K = check_intrinsics(K, width, height, name)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    w, h = int(width), int(height)
    ycor = fx / fy  # pixel_aspect_y / pixel_aspect_x
    aspect_x, aspect_y = (1.0, ycor) if ycor >= 1.0 else (1.0 / ycor, 1.0)
    view_fac = float(w)
    return {
        "lens": fx * SENSOR_WIDTH_MM / view_fac,
        "sensor_width": SENSOR_WIDTH_MM,
        "sensor_fit": "HORIZONTAL",
        "shift_x": -(cx - (w - 1) / 2.0) / view_fac,
        "shift_y": (cy - (h - 1) / 2.0) / view_fac * ycor,
        "resolution_x": w,
        "resolution_y": h,
        "pixel_aspect_x": aspect_x,
        "pixel_aspect_y": aspect_y,
    }


def blender_matrix_world(T_world_to_cam) -> np.ndarray:
    """Blender ``matrix_world`` of a camera whose OpenCV extrinsics are ``T_world_to_cam``."""
    T = np.asarray(T_world_to_cam, dtype=float)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise BlenderInputError(f"T_world_to_cam must be a finite 4x4 matrix, got shape {T.shape}")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-5) or np.linalg.det(R) < 0:
        raise BlenderInputError("T_world_to_cam must be rigid (a rotation and a translation)")
    return np.linalg.inv(T) @ FLIP_YZ


def opencv_to_blender_camera(K, T_world_to_cam, width: int, height: int, *, scene=None, cam_obj=None, name: str = "camera",
                             clip_start: float = 0.05, clip_end: float = 1000.0, frame: int | None = None):
    """Create (or update ``cam_obj``) a Blender camera object matching OpenCV ``K`` (3x3, pixels),
    ``T_world_to_cam`` (4x4) and the W x H image; sets the render resolution and pixel aspect of
    ``scene`` (default: the context scene) and links a new camera into it. With ``frame`` the pose,
    lens and shift are keyframed at that frame (cameras that move over a run)."""
    import bpy
    from mathutils import Matrix

    settings = camera_settings(K, width, height, name)
    mw = blender_matrix_world(T_world_to_cam)
    scene = scene or bpy.context.scene
    if cam_obj is None:
        data = bpy.data.cameras.new(name)
        cam_obj = bpy.data.objects.new(name, data)
        scene.collection.objects.link(cam_obj)
    cam = cam_obj.data
    cam.type = "PERSP"
    cam.sensor_fit = settings["sensor_fit"]
    cam.sensor_width = settings["sensor_width"]
    cam.lens_unit = "MILLIMETERS"
    cam.lens = settings["lens"]
    cam.shift_x = settings["shift_x"]
    cam.shift_y = settings["shift_y"]
    cam.clip_start = clip_start
    cam.clip_end = clip_end
    cam_obj.matrix_world = Matrix(mw.tolist())
    r = scene.render
    r.resolution_x = settings["resolution_x"]
    r.resolution_y = settings["resolution_y"]
    r.resolution_percentage = 100
    r.pixel_aspect_x = settings["pixel_aspect_x"]
    r.pixel_aspect_y = settings["pixel_aspect_y"]
    if frame is not None:
        cam_obj.keyframe_insert("location", frame=frame)
        cam_obj.keyframe_insert("rotation_euler", frame=frame)
        for prop in ("lens", "shift_x", "shift_y"):
            cam.keyframe_insert(prop, frame=frame)
    cam_obj["blinr_K"] = np.asarray(K, dtype=float).ravel().tolist()
    cam_obj["blinr_size"] = [int(width), int(height)]
    return cam_obj


def blender_project(scene, cam_obj, points_world) -> tuple[np.ndarray, np.ndarray]:
    """Project world points (N, 3) with Blender's own camera model
    (``bpy_extras.object_utils.world_to_camera_view``); pixels (N, 2) with (0, 0) at the centre
    of the top-left pixel and planar depth (N,)."""
    from bpy_extras.object_utils import world_to_camera_view
    from mathutils import Vector

    w, h = scene.render.resolution_x, scene.render.resolution_y
    out = np.empty((len(points_world), 2))
    depth = np.empty(len(points_world))
    for i, p in enumerate(np.asarray(points_world, dtype=float)):
        c = world_to_camera_view(scene, cam_obj, Vector(p.tolist()))
        out[i] = (c.x * w - 0.5, (1.0 - c.y) * h - 0.5)
        depth[i] = c.z
    return out, depth
