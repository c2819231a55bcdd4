"""Small closed test meshes (consistently wound, outward normals): UV sphere, box, a car-like body."""

from __future__ import annotations

import math

import torch

__all__ = ["uv_sphere", "box", "car_like", "yaw_matrix"]


def uv_sphere(rings: int = 16, segments: int = 32, radius: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Closed UV sphere: verts (V, 3) float32, faces (F, 3) long, F = 2 * segments * (rings - 1)."""
    th = torch.linspace(0, math.pi, rings + 1, dtype=torch.float64)[1:-1]
    ph = torch.linspace(0, 2 * math.pi, segments + 1, dtype=torch.float64)[:-1]
    T, P = torch.meshgrid(th, ph, indexing="ij")
    v = torch.stack([torch.sin(T) * torch.cos(P), torch.sin(T) * torch.sin(P), torch.cos(T)], -1).reshape(-1, 3)
    v = torch.cat([v, torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]], dtype=torch.float64)]) * radius
    n, m = rings - 1, segments
    top, bot = n * m, n * m + 1
    i, j = torch.meshgrid(torch.arange(n - 1), torch.arange(m), indexing="ij")
    a, b = i * m + j, i * m + (j + 1) % m
    c, d = (i + 1) * m + j, (i + 1) * m + (j + 1) % m
    quads = torch.cat([torch.stack([a, c, b], -1).reshape(-1, 3), torch.stack([b, c, d], -1).reshape(-1, 3)])
    j = torch.arange(m)
    caps = torch.cat([torch.stack([torch.full_like(j, top), j, (j + 1) % m], -1),
                      torch.stack([torch.full_like(j, bot), (n - 1) * m + (j + 1) % m, (n - 1) * m + j], -1)])
    return v.float(), torch.cat([quads, caps]).long()


def box(size=(1.0, 1.0, 1.0)) -> tuple[torch.Tensor, torch.Tensor]:
    """Axis-aligned closed box centred at the origin: 8 verts, 12 faces."""
    s = torch.tensor(size, dtype=torch.float32) / 2
    v = torch.tensor([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=torch.float32) * s
    f = torch.tensor([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                      [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return v, f


def car_like(rings: int = 23, segments: int = 44) -> tuple[torch.Tensor, torch.Tensor]:
    """A closed, car-like body in the canonical frame (x forward, z up, half-length 0.45); ~2k faces by default.

    A boxy superellipsoid (0.9 x 0.4 x 0.25) with a cabin raised over the middle of the roof.
    """
    v, f = uv_sphere(rings, segments)
    e = 0.5  # exponent < 1: boxy
    sv = torch.sign(v) * v.abs().pow(e)
    x, y, z = sv[:, 0] * 0.45, sv[:, 1] * 0.2, sv[:, 2] * 0.12
    cabin = torch.exp(-((x + 0.03) / 0.2).pow(4)) * (sv[:, 2].clamp_min(0)).pow(0.5) * 0.12
    narrow = 1 - 0.25 * (z + cabin).clamp_min(0) / 0.24
    return torch.stack([x, y * narrow, z + cabin], -1).float(), f


def yaw_matrix(yaw: torch.Tensor) -> torch.Tensor:
    """Rotation about +z by ``yaw`` (...,) -> (..., 3, 3) (differentiable)."""
    c, s = torch.cos(yaw), torch.sin(yaw)
    o, z = torch.ones_like(c), torch.zeros_like(c)
    return torch.stack([torch.stack([c, -s, z], -1), torch.stack([s, c, z], -1), torch.stack([z, z, o], -1)], -2)
