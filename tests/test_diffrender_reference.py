"""diffrender against the outputs and gradients of the code before the speed round (issue 26, base 4c21a55).

The fixture tests/data/diffrender_reference.pt was written by that code (``python tests/test_diffrender_reference.py
OUT`` with the base tree's diffrender first on ``sys.path``); the cases are the benchmark's (benchmarks/raster.py):
two car patches, two-sided and back-face culled, dense and packed shading, plus a crowded patch of several
overlapping cars (occlusion edges). Images, depth, face ids and the gradients to every vertex must agree to 1e-5.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import pytest
import torch

import diffrender as dr
from diffrender.primitives import car_like, yaw_matrix

FIXTURE = Path(__file__).parent / "data" / "diffrender_reference.pt"
RES = 48
LIGHT, BG = (0.3, -1.0, -0.6), (0.55, 0.6, 0.65)


def _cars(n_img: int, per_img: int, seed: int):
    """``per_img`` closed cars in each of ``n_img`` patches, packed: verts_cam, faces, face_image, face_object, K,
    colours (the benchmark's pose convention: seen from behind-ish, tilted down, ~10-15 m away)."""
    g = torch.Generator().manual_seed(seed)
    v, f = car_like(13, 24)
    n = n_img * per_img
    yaw = (torch.rand(n, generator=g) - 0.5) * 2 * math.pi
    dist = 10.0 + 5 * torch.rand(n, generator=g)
    trans = torch.stack([(torch.rand(n, generator=g) - 0.5) * 3, 0.4 * torch.rand(n, generator=g), dist], -1)
    tilt = torch.tensor([[1.0, 0.0, 0.0], [0.0, math.cos(0.25), -math.sin(0.25)], [0.0, math.sin(0.25), math.cos(0.25)]])
    R = tilt @ torch.tensor([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]]) @ yaw_matrix(yaw)
    vc = ((v[None] * 4.5) @ R.transpose(-1, -2) + trans[:, None]).reshape(-1, 3)
    faces = (f[None] + (torch.arange(n) * v.shape[0])[:, None, None]).reshape(-1, 3)
    obj = torch.arange(n).repeat_interleave(f.shape[0])
    fx = RES * 12.5 / 4.5 / (1.0 if per_img == 1 else 1.6)
    K = dr.intrinsics(fx, fx, (RES - 1) / 2, (RES - 1) / 2).expand(n_img, 3, 3).clone()
    colors = (0.2 + 0.7 * torch.rand(n, 1, 3, generator=g)).expand(n, v.shape[0], 3).reshape(-1, 3).contiguous()
    return vc, faces, obj // per_img, obj, K, colors


CASES = {"two_patches": (2, 1, 0), "crowded": (1, 4, 1)}


def run_case(name: str, cull: bool, packed: bool) -> dict:
    """One fwd+bwd of the benchmark's pipeline; ``packed`` shades the covered pixels only (needs the new API)."""
    vc, faces, fimg, fobj, K, colors = _cars(*CASES[name])
    vc = vc.clone().requires_grad_(True)
    colors = colors.clone().requires_grad_(True)
    rast = dr.rasterize(vc, faces, fimg, fobj, K, (RES, RES), cull_backfaces=cull)
    attr = torch.cat([colors, dr.vertex_normals(vc, faces)], -1)
    attr = dr.interpolate(attr, rast, faces, packed=True) if packed else dr.interpolate(attr, rast, faces)
    col = dr.shade_lambert(attr[..., :3], attr[..., 3:], LIGHT, 0.35)
    topo = dr.edge_topology(faces, fimg if K.shape[0] > 1 else None)
    img = dr.antialias(col, rast, vc, faces, K, torch.tensor(BG), topology=topo)
    w = torch.linspace(0.5, 1.5, img.numel()).view_as(img)
    ((img * w).sum() + rast.depth.sum() * 1e-3).backward()
    return {"img": img.detach(), "depth": rast.depth.detach(), "face": rast.face.int(), "grad_v": vc.grad, "grad_c": colors.grad}


@pytest.fixture(scope="module")
def reference():
    return torch.load(FIXTURE, weights_only=True)


@pytest.mark.parametrize("name", list(CASES))
@pytest.mark.parametrize("cull", [False, True])
@pytest.mark.parametrize("packed", [False, True])
def test_matches_the_code_before_the_speed_round(reference, name, cull, packed):
    ref = reference[f"{name}/{int(cull)}"]
    out = run_case(name, cull, packed)
    assert int((out["face"] >= 0).sum()) > 300  # the case draws something
    assert torch.equal(out["face"], ref["face"])
    for k in ("img", "depth", "grad_c"):
        torch.testing.assert_close(out[k], ref[k], rtol=0, atol=1e-5, msg=k)
    scale = ref["grad_v"].abs().max()
    torch.testing.assert_close(out["grad_v"], ref["grad_v"], rtol=0, atol=1e-5 * float(scale), msg="grad_v")
    assert float(out["grad_v"].abs().sum()) > 0


if __name__ == "__main__":  # write the fixture with the diffrender first on sys.path (the base commit's)
    ref = {f"{n}/{int(c)}": run_case(n, c, packed=False) for n in CASES for c in (False, True)}
    torch.save(ref, sys.argv[1])
    print(dr.__file__, {k: int((v["face"] >= 0).sum()) for k, v in ref.items()})
