"""A large ground plane crossing the near plane (every street scene has one) renders without crashing."""

import numpy as np
import torch

import diffrender as dr


def test_ground_plane_through_near_plane():
    xs, ys = np.arange(-6.0, 82.0, 2.0), np.arange(-14.0, 15.0, 1.0)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    verts = np.stack([gx, gy, np.zeros_like(gx)], -1).reshape(-1, 3)
    idx = np.arange(gx.size).reshape(gx.shape)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    faces = torch.as_tensor(np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)]))
    R = np.array([[0.0, -1, 0], [0, 0, -1], [1, 0, 0]])  # OpenCV camera looking along world +x, 1.6 m up
    v_cam = torch.as_tensor((verts - [0, 0, 1.6]) @ R.T, dtype=torch.float32)
    K = torch.tensor([[432.0, 0, 239.5], [0, 432, 134.5], [0, 0, 1]])
    rast = dr.rasterize(v_cam, faces, torch.zeros(len(faces), dtype=torch.long), torch.zeros(len(faces), dtype=torch.long),
                        K[None], size=(270, 480))
    # the ground fills the centre below the horizon (row 134.5; the plane ends 82 m ahead, at row 143) and nothing above it
    assert rast.mask[0, 150:, 150:330].all() and not rast.mask[0, :130].any()
    assert torch.isfinite(rast.depth).all()


def test_near_degenerate_sliver_face_does_not_crash():
    """A sliver from marching cubes (two vertices 1e-7 m apart) once made the scanline spans NaN and crashed."""
    tri = torch.tensor([[-3.7646398544311523, 1.150061845779419, 34.93926239013672],
                        [-3.7611217498779297, 1.0500632524490356, 35.03919982910156],
                        [-3.761121988296509, 1.0500632524490356, 35.03919982910156]])
    K = torch.tensor([[432.0, 0, 239.5], [0, 432, 134.5], [0, 0, 1]])
    zero = torch.zeros(1, dtype=torch.long)
    rast = dr.rasterize(tri, torch.tensor([[0, 1, 2]]), zero, zero, K[None], size=(270, 480))
    assert rast.mask.sum() <= 2 and torch.isfinite(rast.depth).all()
