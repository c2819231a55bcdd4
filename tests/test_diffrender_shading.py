"""diffrender's sun-and-sky shading: exact values for normals facing the sun, the sky, the ground and the mirror
direction, broadcasting of per-pixel lights, and float64 gradients of every input (gradcheck)."""

from __future__ import annotations

import math

import torch

import diffrender as dr

SUN = torch.tensor([0.9, 0.8, 0.7])
SKY = torch.tensor([0.3, 0.4, 0.6])
GROUND = torch.tensor([0.1, 0.1, 0.05])


def test_diffuse_is_sun_plus_the_sky_hemisphere_blend():
    n = torch.tensor([[0.0, 0, 1], [0, 0, -1], [1, 0, 0], [0, 0, 0], [math.sqrt(0.75), 0, 0.5]])
    d, s = dr.sun_sky_factors(n, n, [0.0, 0.0, 3.0], SUN, SKY, GROUND)
    assert torch.allclose(d[0], SUN + SKY)  # faces the sun and the sky
    assert torch.allclose(d[1], GROUND)  # faces the ground, away from the sun
    assert torch.allclose(d[2], 0.5 * SKY + 0.5 * GROUND)  # horizontal: grazing sun, half sky, half ground
    assert torch.allclose(d[3], 0.5 * SKY + 0.5 * GROUND)  # zero normal
    assert torch.allclose(d[4], 0.5 * SUN + 0.75 * SKY + 0.25 * GROUND)  # 60 degrees from the sun
    assert torch.equal(s, torch.zeros_like(s))  # no specular weight
    no_ground, _ = dr.sun_sky_factors(n[1:2], n[1:2], [0.0, 0.0, 1.0], SUN, SKY)
    assert torch.equal(no_ground, torch.zeros(1, 3))


def test_specular_lobe_peaks_in_the_mirror_direction():
    n = torch.tensor([[0.0, 0, 1]] * 3)
    sun = torch.tensor([1.0, 0.0, 1.0])  # 45 degrees elevation
    view = torch.tensor([[-1.0, 0, 1], [1.0, 0, 1], [0.0, 0, 1]])  # mirror, back towards the sun, overhead
    albedo = torch.tensor([0.2, 0.5, 0.1])
    out = dr.shade_sun_sky(albedo, n, view, sun, SUN, SKY, GROUND, specular=0.5, shininess=20.0)
    d, s = dr.sun_sky_factors(n, view, sun, SUN, SKY, GROUND, specular=0.5, shininess=20.0)
    assert torch.allclose(out, albedo * d + s)
    peak = 0.5 * SUN * 28.0 / (8.0 * math.pi) / math.sqrt(2.0)  # n . h = 1, n . l = 1 / sqrt 2
    assert torch.allclose(s[0], peak)
    cos_h = math.cos(math.radians(45.0)) ** 20  # viewed from the sun: h = l, 45 degrees from n
    assert torch.allclose(s[1], peak * cos_h, rtol=1e-5)
    assert (s[2] < s[0]).all() and (s[2] > s[1]).all()
    assert torch.allclose(d[0], SUN / math.sqrt(2.0) + SKY)
    # per-pixel weights (..., 1) and lights (..., 3) broadcast like scalars and (3,)
    w = torch.tensor([[0.5], [0.0], [1.0]])
    _, s2 = dr.sun_sky_factors(n, view, sun.expand(3, 3), SUN, SKY, GROUND, specular=w, shininess=20.0)
    assert torch.allclose(s2, s * torch.tensor([[1.0], [0.0], [2.0]]))


def test_sun_sky_gradients_gradcheck():
    g = torch.Generator().manual_seed(0)

    def rnd(*shape, lo=0.1, hi=1.0):
        return (lo + (hi - lo) * torch.rand(*shape, generator=g, dtype=torch.float64)).requires_grad_()

    albedo = rnd(6, 3)
    normals = (torch.tensor([[0.1, 0.2, 1.0]], dtype=torch.float64) + 0.3 * torch.rand(6, 3, generator=g,
                                                                                         dtype=torch.float64)).requires_grad_()
    view = (torch.tensor([[-0.6, 0.1, 1.0]], dtype=torch.float64) + 0.2 * torch.rand(6, 3, generator=g,
                                                                                      dtype=torch.float64)).requires_grad_()
    sun_dir = torch.tensor([0.5, -0.2, 1.0], dtype=torch.float64, requires_grad=True)
    sun, sky, ground = rnd(3), rnd(3), rnd(3)
    spec = rnd(6, 1)
    shin = torch.tensor(12.0, dtype=torch.float64, requires_grad=True)
    args = (albedo, normals, view, sun_dir, sun, sky, ground, spec, shin)
    assert torch.autograd.gradcheck(dr.shade_sun_sky, args, eps=1e-6, atol=1e-6)
    out = dr.shade_sun_sky(*args)
    out.sum().backward()
    assert all(a.grad is not None and torch.isfinite(a.grad).all() and a.grad.abs().sum() > 0 for a in args)
