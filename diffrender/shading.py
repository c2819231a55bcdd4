"""Texture lookup, Lambert and sun-and-sky shading, vertex normals and compositing."""

from __future__ import annotations

import math

import torch

__all__ = ["texture", "shade_lambert", "shade_sun_sky", "sun_sky_factors", "composite", "vertex_normals", "face_normals"]


def texture(images: torch.Tensor, uv: torch.Tensor, image_index: torch.Tensor | int | None = None, *,
            v_up: bool = True, wrap: str = "clamp") -> torch.Tensor:
    """Bilinear lookup of ``images`` (T, Ht, Wt, C) at ``uv`` (B, H, W, 2) -> (B, H, W, C).

    ``image_index``: which texture each pixel reads, (B,) per image, (B, H, W) per pixel, an int, or None
    (texture 0 if T == 1, else texture b for image b). uv in [0, 1]; ``v_up`` (default, OpenGL/Blender/
    glTF-as-exported-by-trimesh convention) puts v = 1 at the first row. ``wrap``: "clamp" or "repeat".
    Differentiable w.r.t. ``images`` and ``uv``.
    """
    t, ht, wt, c = images.shape
    b, h, w, _ = uv.shape
    if image_index is None:
        image_index = torch.zeros(b, dtype=torch.long, device=uv.device) if t == 1 else torch.arange(b, device=uv.device)
    image_index = torch.as_tensor(image_index, dtype=torch.long, device=uv.device)
    if image_index.dim() == 0:
        image_index = image_index.expand(b)
    if image_index.dim() == 1:
        image_index = image_index[:, None, None].expand(b, h, w)
    if image_index.numel() and (int(image_index.min()) < 0 or int(image_index.max()) >= t):
        raise ValueError(f"texture: image_index out of range [0, {t})")
    uv = torch.nan_to_num(uv)
    x = uv[..., 0] * wt - 0.5
    y = ((1 - uv[..., 1]) if v_up else uv[..., 1]) * ht - 0.5
    x0f, y0f = torch.floor(x), torch.floor(y)
    fx, fy = (x - x0f)[..., None], (y - y0f)[..., None]
    x0, y0 = x0f.long(), y0f.long()

    def fix(i, n):
        return i.remainder(n) if wrap == "repeat" else i.clamp(0, n - 1)

    if wrap not in ("clamp", "repeat"):
        raise ValueError(f"texture: wrap must be 'clamp' or 'repeat', got {wrap!r}")
    xa, xb = fix(x0, wt), fix(x0 + 1, wt)
    ya, yb = fix(y0, ht), fix(y0 + 1, ht)
    flat = images.reshape(-1, c)
    base = image_index * (ht * wt)

    def tap(yy, xx):
        return flat.index_select(0, (base + yy * wt + xx).reshape(-1)).view(b, h, w, c)

    top = tap(ya, xa) * (1 - fx) + tap(ya, xb) * fx
    bot = tap(yb, xa) * (1 - fx) + tap(yb, xb) * fx
    return top * (1 - fy) + bot * fy


def shade_lambert(albedo: torch.Tensor, normals: torch.Tensor, light_dir, ambient: float = 0.3,
                  diffuse: float | None = None, two_sided: bool = True) -> torch.Tensor:
    """``albedo * (ambient + diffuse * max(0, n . l))``; ``diffuse`` defaults to 1 - ambient.

    albedo (..., C); normals (..., 3) (normalised here; zero normals give ambient only); light_dir (3,)
    or (..., 3), pointing towards the light (camera frame if the normals are). ``two_sided`` uses |n . l|.
    """
    if diffuse is None:
        diffuse = 1.0 - ambient
    light = torch.as_tensor(light_dir, dtype=normals.dtype, device=normals.device)
    light = light / light.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    # n . l / |n| on one channel instead of normalising the 3-channel normals (fewer full-size ops)
    # (a matmul for the dot product and rsqrt of the squared norm: cheaper backward than a generic norm)
    if (light.dim() == 1 and normals.dim() >= 2 and albedo.shape[:-1] == normals.shape[:-1] and not light.requires_grad
            and isinstance(ambient, (int, float)) and isinstance(diffuse, (int, float))):
        return _LambertFn.apply(albedo, normals, light, float(ambient), float(diffuse), bool(two_sided))
    if light.dim() == 1 and normals.dim() >= 1:
        dot = normals @ light[:, None]
    else:
        dot = (normals * light).sum(-1, keepdim=True)
    ndl = dot * torch.rsqrt((normals * normals).sum(-1, keepdim=True).clamp_min(1e-24))
    ndl = ndl.abs() if two_sided else ndl.clamp_min(0)
    return albedo * (ambient + diffuse * ndl)


def _sum_last(x: torch.Tensor) -> torch.Tensor:
    """``x.sum(-1, keepdim=True)`` (on columns for a few channels: CPU reductions over a short axis are slow)."""
    if x.shape[-1] > 4:
        return x.sum(-1, keepdim=True)
    out = x[..., :1]
    for i in range(1, x.shape[-1]):
        out = out + x[..., i:i + 1]
    return out


class _LambertFn(torch.autograd.Function):
    """:func:`shade_lambert` with a unit light (3,) that needs no gradient: the same forward ops, one autograd node
    with an analytic backward to the albedo and the normals."""

    @staticmethod
    def forward(ctx, albedo, normals, light, ambient, diffuse, two_sided):
        dot = normals @ light[:, None]
        q = (normals * normals).sum(-1, keepdim=True)
        r = torch.rsqrt(q.clamp_min(1e-24))
        s = dot * r
        f = ambient + diffuse * (s.abs() if two_sided else s.clamp_min(0))
        ctx.save_for_backward(albedo, normals, light, dot, q, r, s, f)
        ctx.diffuse, ctx.two_sided = diffuse, two_sided
        return albedo * f

    @staticmethod
    def backward(ctx, g):
        albedo, normals, light, dot, q, r, s, f = ctx.saved_tensors
        g_albedo = g * f if ctx.needs_input_grad[0] else None
        g_normals = None
        if ctx.needs_input_grad[1]:
            g_s = _sum_last(g * albedo) * ctx.diffuse
            g_s = g_s * (torch.sign(s) if ctx.two_sided else (s >= 0).to(s.dtype))
            # s = dot rsqrt(max(q, 1e-24)): d/d dot = r, d/dq = -dot r^3 / 2 (0 below the clamp)
            g_q = torch.where(q >= 1e-24, g_s * dot * r * r * r * -0.5, 0)
            g_normals = g_s * r * light + (2 * g_q) * normals
        return g_albedo, g_normals, None, None, None, None


def _unit(x: torch.Tensor) -> torch.Tensor:
    """``x / |x|`` along the last axis (zero vectors stay zero)."""
    return x * torch.rsqrt((x * x).sum(-1, keepdim=True).clamp_min(1e-24))


def sun_sky_factors(normals: torch.Tensor, view_dirs: torch.Tensor, sun_dir, sun_rgb, sky_rgb, ground_rgb=None,
                    specular=0.0, shininess=32.0) -> tuple[torch.Tensor, torch.Tensor]:
    """The diffuse factor D and the specular term S of a sun and a sky: colour = albedo * D + S.

    Args:
        normals: (..., 3) surface normals (normalised here; a zero normal sees half sky, half ground).
        view_dirs: (..., 3) from the surface towards the eye (normalised here).
        sun_dir: (3,) or (..., 3) towards the sun (normalised here).
        sun_rgb, sky_rgb, ground_rgb: (C,) or (..., C) radiance factors: a surface facing the sun gets
            ``sun_rgb`` from it; the sky's ``sky_rgb`` (from +z) and ``ground_rgb`` (from -z, None: 0) are blended by
            the normal's z, ``sky (1 + n_z) / 2 + ground (1 - n_z) / 2`` (a hemispherical ambient).
        specular: scalar, (..., 1) or (..., C) weight of a normalised Blinn-Phong lobe of the sun,
            ``(s + 8) / (8 pi) max(0, n . h)^s max(0, n . l)``, h the half vector of l and v, s = ``shininess``.
    Returns:
        D (..., C) = ``sun max(0, n . l) + sky(n)`` and S (..., C) = ``specular sun lobe``.

    Every input is in the same frame, z up (world space: one light for all views). Differentiable w.r.t. all of
    them (the lobe's derivative at n . h = 0 needs shininess > 1)."""
    like = dict(dtype=normals.dtype, device=normals.device)
    sun, sky = torch.as_tensor(sun_rgb, **like), torch.as_tensor(sky_rgb, **like)
    ground = torch.zeros_like(sky) if ground_rgb is None else torch.as_tensor(ground_rgb, **like)
    n, v = _unit(normals), _unit(view_dirs)
    light = _unit(torch.as_tensor(sun_dir, **like))
    ndl = (n * light).sum(-1, keepdim=True).clamp_min(0.0)
    nz = n[..., 2:3]
    diffuse = sun * ndl + sky * (0.5 + 0.5 * nz) + ground * (0.5 - 0.5 * nz)
    s = torch.as_tensor(shininess, **like)
    ndh = (n * _unit(light + v)).sum(-1, keepdim=True).clamp_min(0.0)
    lobe = (s + 8.0) / (8.0 * math.pi) * ndh.pow(s) * ndl
    return diffuse, torch.as_tensor(specular, **like) * sun * lobe


def shade_sun_sky(albedo: torch.Tensor, normals: torch.Tensor, view_dirs: torch.Tensor, sun_dir, sun_rgb, sky_rgb,
                  ground_rgb=None, specular=0.0, shininess=32.0) -> torch.Tensor:
    """``albedo * D + S`` (..., C) of :func:`sun_sky_factors` (same arguments; albedo (..., C), linear values)."""
    diffuse, spec = sun_sky_factors(normals, view_dirs, sun_dir, sun_rgb, sky_rgb, ground_rgb, specular, shininess)
    return albedo * diffuse + spec


def composite(color: torch.Tensor, mask: torch.Tensor, background) -> torch.Tensor:
    """``color`` (B, H, W, C) where ``mask`` (B, H, W), else ``background`` (broadcastable to color)."""
    bg = torch.as_tensor(background, dtype=color.dtype, device=color.device)
    return torch.where(mask[..., None], color, bg.expand_as(color))


def face_normals(verts: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Unnormalised face normals (F, 3) = (v1 - v0) x (v2 - v0) (length = 2 x area)."""
    tri = verts.index_select(0, faces.reshape(-1)).view(-1, 3, 3)
    return torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])


def vertex_normals(verts: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Area-weighted unit vertex normals (V, 3) (zero for unused vertices). Differentiable (one autograd node
    with an analytic backward)."""
    return _VertexNormals.apply(verts, faces.long())


def _vertex_normals(verts: torch.Tensor, faces: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    fn = face_normals(verts, faces)
    vn = torch.zeros_like(verts).index_add(0, faces.reshape(-1), fn.repeat_interleave(3, 0))
    c = vn.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return vn / c, vn, c


class _VertexNormals(torch.autograd.Function):
    """:func:`vertex_normals`: out = vn / max(|vn|, 1e-12), vn = sum of the adjacent faces' (v1 - v0) x (v2 - v0)."""

    @staticmethod
    def forward(ctx, verts, faces):
        out, vn, c = _vertex_normals(verts, faces)
        ctx.save_for_backward(verts, faces, out, c)
        return out

    @staticmethod
    def backward(ctx, g):
        verts, faces, out, c = ctx.saved_tensors
        # through the normalisation (no gradient through the clamp below 1e-12)
        # (sums of 3 on columns: CPU reductions over a size-3 axis are slow)
        g_dot = g[:, :1] * out[:, :1] + g[:, 1:2] * out[:, 1:2] + g[:, 2:] * out[:, 2:]
        g_vn = (g - torch.where(c > 1e-12, g_dot, 0) * out) / c
        g3 = g_vn.index_select(0, faces.reshape(-1)).view(-1, 3, 3)
        g_fn = g3[:, 0] + g3[:, 1] + g3[:, 2]
        tri = verts.index_select(0, faces.reshape(-1)).view(-1, 3, 3)
        a, b = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
        g_a, g_b = torch.linalg.cross(b, g_fn, dim=-1), torch.linalg.cross(g_fn, a, dim=-1)
        g_tri = torch.stack([-(g_a + g_b), g_a, g_b], 1)
        return torch.zeros_like(verts).index_add_(0, faces.reshape(-1), g_tri.view(-1, 3)), None
