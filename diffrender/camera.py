"""Pinhole cameras (OpenCV): intrinsics, world->camera transforms, projection, crop windows.

Pixel convention: continuous coordinates, (0, 0) is the centre of the top-left pixel, so an
image of width W spans x in [-0.5, W - 0.5]. ``K`` maps camera points to these coordinates.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["intrinsics", "world_to_camera", "project", "crop_intrinsics", "full_frame_box", "crop_image", "look_at"]


def intrinsics(fx: float, fy: float, cx: float, cy: float, *, dtype=torch.float32, device=None) -> torch.Tensor:
    """OpenCV pinhole matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` (3, 3)."""
    return torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=dtype, device=device)


def world_to_camera(points: torch.Tensor, T: torch.Tensor) -> torch.Tensor:
    """Apply 4x4 world->camera matrices ``T`` (..., 4, 4) to points (..., N, 3) -> (..., N, 3)."""
    return points @ T[..., :3, :3].transpose(-1, -2) + T[..., None, :3, 3]


def project(points_cam: torch.Tensor, K: torch.Tensor, eps: float = 1e-9) -> tuple[torch.Tensor, torch.Tensor]:
    """Project camera-frame points (..., N, 3) with intrinsics ``K`` (..., 3, 3) or (3, 3).

    Returns pixels (..., N, 2) and depth z (..., N). Points with |z| < eps are divided by +-eps
    (finite, but meaningless: cull them by depth).
    """
    uvw = points_cam @ K.transpose(-1, -2)
    z = points_cam[..., 2]
    w = uvw[..., 2:3]
    w = torch.where(w.abs() < eps, torch.where(w < 0, -eps, eps), w)
    return uvw[..., :2] / w, z


def full_frame_box(width: int, height: int, *, dtype=torch.float32, device=None) -> torch.Tensor:
    """The crop box (4,) that is a whole ``width`` x ``height`` image: (-0.5, -0.5, W - 0.5, H - 0.5)."""
    return torch.tensor([-0.5, -0.5, width - 0.5, height - 0.5], dtype=dtype, device=device)


def crop_intrinsics(K: torch.Tensor, box: torch.Tensor, out_size: tuple[int, int]) -> torch.Tensor:
    """Intrinsics that render the window ``box`` of the source image at ``out_size`` = (H, W).

    ``K`` (B, 3, 3) or (3, 3); ``box`` (B, 4) or (4,) = x0, y0, x1, y1: the window's outer edges in the
    source's continuous pixel coordinates (the whole image is ``full_frame_box(W, H)``). Returns (B, 3, 3)
    (or (3, 3) when both inputs are unbatched). Differentiable w.r.t. K and box.
    """
    h, w = out_size
    squeeze = K.dim() == 2 and box.dim() == 1
    Kb = K.reshape(-1, 3, 3)
    boxb = box.reshape(-1, 4).to(Kb)
    n = max(Kb.shape[0], boxb.shape[0])
    Kb, boxb = Kb.expand(n, 3, 3), boxb.expand(n, 4)
    sx = (boxb[:, 2] - boxb[:, 0]) / w
    sy = (boxb[:, 3] - boxb[:, 1]) / h
    if not bool(((sx > 0) & (sy > 0)).all()):
        raise ValueError("crop_intrinsics: box must have x1 > x0 and y1 > y0")
    row0 = Kb[:, 0] / sx[:, None]
    row1 = Kb[:, 1] / sy[:, None]
    shift0 = torch.stack([torch.zeros_like(sx), torch.zeros_like(sx), boxb[:, 0] / sx + 0.5], -1)
    shift1 = torch.stack([torch.zeros_like(sy), torch.zeros_like(sy), boxb[:, 1] / sy + 0.5], -1)
    out = torch.stack([row0 - shift0, row1 - shift1, Kb[:, 2]], 1)
    return out[0] if squeeze else out


def crop_image(images: torch.Tensor, box: torch.Tensor, out_size: tuple[int, int]) -> torch.Tensor:
    """Bilinearly resample windows ``box`` (B, 4) of ``images`` (B, H, W, C) to (B, h, w, C).

    Same window convention as :func:`crop_intrinsics`, so a photo patch lines up with a render made
    with ``crop_intrinsics(K, box, out_size)``. Outside the image: zeros.
    """
    b, H, W, _ = images.shape
    h, w = out_size
    box = box.reshape(-1, 4).to(images).expand(b, 4)
    xs = (torch.arange(w, device=images.device, dtype=images.dtype) + 0.5) / w
    ys = (torch.arange(h, device=images.device, dtype=images.dtype) + 0.5) / h
    # source continuous coordinates of the output pixel centres, then grid_sample's [-1, 1] (align_corners=False)
    gx = box[:, None, 0] + xs[None] * (box[:, None, 2] - box[:, None, 0])
    gy = box[:, None, 1] + ys[None] * (box[:, None, 3] - box[:, None, 1])
    gx = (gx + 0.5) / W * 2 - 1
    gy = (gy + 0.5) / H * 2 - 1
    grid = torch.stack([gx[:, None, :].expand(b, h, w), gy[:, :, None].expand(b, h, w)], -1)
    out = F.grid_sample(images.permute(0, 3, 1, 2), grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    return out.permute(0, 2, 3, 1)


@torch.no_grad()
def look_at(eye, target, up=(0.0, 0.0, 1.0), *, dtype=torch.float32, device=None) -> torch.Tensor:
    """World->camera 4x4 (OpenCV: x right, y down, z forward) for a camera at ``eye`` looking at ``target``."""
    eye = torch.as_tensor(eye, dtype=dtype, device=device)
    target = torch.as_tensor(target, dtype=dtype, device=device)
    up = torch.as_tensor(up, dtype=dtype, device=device)
    z = target - eye
    z = z / z.norm()
    x = torch.linalg.cross(z, up)
    if float(x.norm()) < 1e-8:
        raise ValueError("look_at: view direction is parallel to up")
    x = x / x.norm()
    y = torch.linalg.cross(z, x)
    R = torch.stack([x, y, z], 0)
    T = torch.eye(4, dtype=dtype, device=device)
    T[:3, :3] = R
    T[:3, 3] = -R @ eye
    return T
