"""Appearance terms of the fit: a perceptually uniform colour space, a robust colour loss, and the
texture pre-fit that moves w_T to the photographed car's colours before the schedule's steps.

Why (docs/benchmarks.md, "Appearance"): the offline perceptual metric compares normalised gradients
and ignores colour, and a few Adam steps at the schedule's texture rate move w_T by a fraction of the
|w_T - w_avg| of 3-6 that real paint colours need, so every car rendered as the prior's average.

- :func:`srgb_to_lab`: CIE L*a*b* (D65) of sRGB in [0, 1]; Euclidean distances there (Delta E) follow
  perception, so a dark and a light car differ as much as they look.
- :func:`robust_colour_loss`: per-view mask-weighted mean of a Charbonnier penalty on Delta E / 100
  (an L1-like, median-seeking loss: the paint, which covers most of a car, wins over glass, glare,
  shadow and the background a misplaced mask catches).
- :func:`prefit_texture`: with the geometry and the raster of the first step fixed, the render's
  colour at every covered pixel is linear in the vertex colours, so many cheap Adam steps on w_T
  alone (vertex colours -> barycentric interpolation -> Lab) fit the interior pixels of every view
  without rasterising again. Works for any prior with ``colour_field(points, obj, w_s)`` (a function of w_T).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

_XYZ_FROM_RGB = torch.tensor(  # linear sRGB -> CIE XYZ (D65)
    [[0.4124564, 0.3575761, 0.1804375], [0.2126729, 0.7151522, 0.0721750], [0.0193339, 0.1191920, 0.9503041]]
)
_WHITE_D65 = torch.tensor([0.95047, 1.0, 1.08883])


def to_colour_space(rgb: torch.Tensor, space: str, dim: int = -1) -> torch.Tensor:
    """``rgb`` (sRGB in [0, 1]) in the loss's colour space, scaled so that distances are about 100 x
    Delta E / 100: ``lab`` (CIE L*a*b*) or ``rgb`` (sRGB x 100, whose means are what a photo's mean colour is)."""
    if space == "lab":
        return srgb_to_lab(rgb, dim)
    if space == "rgb":
        return rgb * 100.0
    raise ValueError(f"colour space must be 'lab' or 'rgb', got {space!r}")


def srgb_to_linear(x: torch.Tensor) -> torch.Tensor:
    """Linear values of sRGB values (clamped to [0, 1]); differentiable."""
    x = x.clamp(0.0, 1.0)
    return torch.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055).clamp_min(1e-8) ** 2.4)


def linear_to_srgb(x: torch.Tensor) -> torch.Tensor:
    """sRGB values of linear values (clamped to [0, 1]; inverse of :func:`srgb_to_linear`); differentiable."""
    x = x.clamp(0.0, 1.0)
    return torch.where(x <= 0.0031308, 12.92 * x, 1.055 * x.clamp_min(1e-8) ** (1.0 / 2.4) - 0.055)


def srgb_to_lab(rgb: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """CIE L*a*b* (L in [0, 100]) of sRGB values in [0, 1] along ``dim``; differentiable."""
    lin = srgb_to_linear(rgb.movedim(dim, -1))
    xyz = lin @ _XYZ_FROM_RGB.to(lin).T / _WHITE_D65.to(lin)
    d = 6.0 / 29.0
    f = torch.where(xyz > d**3, xyz.clamp_min(1e-8) ** (1.0 / 3.0), xyz / (3 * d * d) + 4.0 / 29.0)
    lab = torch.stack([116.0 * f[..., 1] - 16.0, 500.0 * (f[..., 0] - f[..., 1]), 200.0 * (f[..., 1] - f[..., 2])], -1)
    return lab.movedim(-1, dim)


def charbonnier_delta_e(a_lab: torch.Tensor, b_lab: torch.Tensor, eps: float = 0.02, dim: int = -1) -> torch.Tensor:
    """sqrt((Delta E / 100)^2 + eps^2) - eps along ``dim`` (0 for equal colours)."""
    d2 = ((a_lab - b_lab) / 100.0).pow(2).sum(dim)
    return (d2 + eps * eps).sqrt() - eps


def robust_colour_loss(render: torch.Tensor, photo: torch.Tensor, mask: torch.Tensor, valid: torch.Tensor | None = None,
                       eps: float = 0.02, space: str = "lab", photo_in_space: torch.Tensor | None = None) -> torch.Tensor:
    """Per patch (B,): mask-weighted mean Charbonnier Delta E / 100 between ``render`` and ``photo``
    (B, 3, H, W) in sRGB [0, 1], over ``mask`` (B, 1, H, W) (the rendered objects' soft union) and
    ``valid`` (B, 1, H, W) pixels that hold photo data. ``photo_in_space``: ``to_colour_space(photo, space, 1)``
    where the caller holds it (a fit's photo patches do not change), instead of converting ``photo``."""
    m = mask.clamp(0.0, 1.0)
    if valid is not None:
        m = m * valid
    target = to_colour_space(photo, space, 1) if photo_in_space is None else photo_in_space
    d = charbonnier_delta_e(to_colour_space(render, space, 1), target, eps, dim=1)[:, None]
    return (d * m).sum(dim=(1, 2, 3)) / m.sum(dim=(1, 2, 3)).clamp_min(1.0)


def interior_pixels(rast, erode: int = 2) -> torch.Tensor:
    """(M,) bool over the raster's covered pixels: those at least ``erode`` pixels inside the covered
    area (their colour is the surface's, not a blend with the background at the outline)."""
    if erode <= 0:
        return torch.ones_like(rast.pix, dtype=torch.bool)
    k = 2 * erode + 1
    inside = -F.max_pool2d(-rast.mask[:, None].float(), k, stride=1, padding=erode)[:, 0] > 0.5
    return inside.flatten()[rast.pix]


def _subsample(view: torch.Tensor, keep: torch.Tensor, max_px: int) -> torch.Tensor:
    """(M,) bool: of the ``keep`` pixels of each view (``view`` (M,)), every k-th in pixel order so that at
    most about ``max_px`` remain per view (deterministic)."""
    idx = torch.nonzero(keep).flatten()
    v = view[idx]
    counts = torch.bincount(v)
    starts = torch.cumsum(counts, 0) - counts
    order = torch.argsort(v, stable=True)
    rank = torch.empty_like(order)
    rank[order] = torch.arange(len(idx), device=idx.device) - starts[v[order]]
    stride = (counts[v] + max_px - 1) // max_px
    out = torch.zeros_like(keep)
    out[idx[rank % stride.clamp_min(1) == 0]] = True
    return out


def prefit_texture(G, mesh, w_s: torch.Tensor, w_t: torch.Tensor, w_avg: torch.Tensor, rendered, photo: torch.Tensor,
                   valid: torch.Tensor, obj_of_view: torch.Tensor, *, iters: int = 40, lr: float = 0.15,
                   w_reg: float = 1.0, alpha: float = 0.7, eps: float = 0.02, space: str = "lab",
                   w_quantile: float = 0.0, max_px: int = 256, light=None) -> torch.Tensor:
    """w_T (N, Dt) fitted to the photo's colours at the interior pixels of every view, geometry fixed.

    ``mesh``: the generated geometry (``verts``, ``vert_object``) the ``rendered`` result (from
    :func:`blinr.fit.render.render_views` with ``keep_raster=True``) was drawn from; ``photo`` (B, 3, S, S)
    and ``valid`` (B, 1, S, S) per view; ``obj_of_view`` (B,) the view's object. Each pixel's loss is the
    robust colour distance of :func:`robust_colour_loss`; views count by their object (mean over its
    views of the view's pixel mean), plus ``w_quantile`` x the distance between the sorted colours of
    render and photo per view (their colour distributions), plus ``w_reg`` x Eq. 9 toward ``w_avg``. At
    most about ``max_px`` interior pixels per view are used. With shading in ``rendered``, the render's
    shading factor is kept fixed and multiplies the colours. With a ``light`` (:class:`blinr.fit.light.SunSky`, the
    one ``rendered`` was drawn with), the colours are shaded by it at each pixel's fixed normal and view direction, and
    its parameters move with w_T (Adam at ``light.lr``): the frame's light is fitted to all of its views at once. A
    third of the way, the sun's direction is searched (:meth:`blinr.fit.light.SunSky.search_sun`)."""
    rast = rendered.raster
    if rast is None or rast.pix.numel() == 0:
        return w_t
    H, W = rast.size
    keep = interior_pixels(rast) & (valid.flatten()[rast.pix] > 0.5)
    if int(keep.sum()) < 16:
        keep = valid.flatten()[rast.pix] > 0.5
    keep = keep & _subsample(rast.pix // (H * W), keep, max_px)
    pix = rast.pix[keep]
    corner = rendered.vert_index[rendered.faces[rast.pix_face[keep]]]  # (M, 3) mesh vertex of each corner
    bary = rast.pix_bary[keep].detach()
    shade = None if rendered.shade is None else rendered.shade.detach().reshape(-1, 1)[pix]  # (M, 1) fixed shading
    used, inverse = torch.unique(corner, return_inverse=True)
    photo_px = photo.permute(0, 2, 3, 1).reshape(-1, 3)[pix]
    target = to_colour_space(photo_px, space)
    view = pix // (H * W)
    n_views = photo.shape[0]
    per_view_px = torch.bincount(view, minlength=n_views).clamp_min(1).to(bary.dtype)
    n = w_t.shape[0]
    views_of_obj = torch.bincount(obj_of_view[torch.unique(view)], minlength=n).clamp_min(1).to(bary.dtype)
    pts, pobj = mesh.verts[used].detach(), mesh.vert_object[used]
    w0 = w_t.detach().clone()
    ws = w_s.detach()
    avg = w_avg.to(w0).reshape(-1)
    coef = torch.zeros_like(w0, requires_grad=True)  # w_T = w0 + coef
    opt = torch.optim.Adam([coef], lr=lr)
    surface = None
    if light is not None:
        surface = [None if x is None else x.detach()[keep] for x in rendered.surface]
        opt.add_param_group({"params": light.trainable(), "lr": light.lr})
    if w_quantile > 0:
        # per view and channel, the photo's pixel values in sorted order (1D optimal transport targets)
        offset = view[:, None].to(target.dtype) * 1000.0  # sorts by view first (colour values are < 1000 apart)
        offset_sorted = torch.sort(offset, 0).values
        t_sorted = torch.sort(target + offset, 0).values - offset_sorted
    colours = G.colour_field(pts, pobj, ws)  # what depends on the fixed geometry, once
    for it in range(iters):
        wt = w0 + coef
        col = colours(wt)  # (U, 3)
        rgb = (bary[:, :, None] * col[inverse]).sum(1)
        if surface is not None:
            if it == iters // 3:  # the albedo is roughly right now: search the sun's direction (gradients get stuck)
                light.search_sun(rgb.detach(), *surface, photo_px)
                for t in light.params.values():
                    opt.state.pop(t, None)
            rgb = light.shade(rgb, *surface)
        elif shade is not None:
            rgb = rgb * shade
        r_col = to_colour_space(rgb, space)
        d = charbonnier_delta_e(r_col, target, eps)
        if w_quantile > 0:
            r_sorted = torch.sort(r_col + offset, 0).values - offset_sorted
            d = d + w_quantile * ((r_sorted - t_sorted).abs().sum(1) / 100.0)
        per_view = torch.zeros(n_views, dtype=d.dtype).index_add(0, view, d) / per_view_px
        data = torch.zeros(n, dtype=d.dtype).index_add(0, obj_of_view, per_view) / views_of_obj
        reg = (1.0 - alpha) * (wt - avg).abs().mean(-1)
        loss = (data + w_reg * reg).sum() + (light.prior() if light is not None else 0.0)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    if light is not None:
        light.trainable(False)
    return (w0 + coef).detach()
