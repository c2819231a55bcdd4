"""Perceptual distances between rendered and photographed object patches (Eq. 4).

All metrics share one interface: ``metric(x, y, layers=None, valid=None) -> (B,)`` for patches
``x``, ``y`` of shape (B, 3, H, W), RGB in [0, 1]; ``valid`` (B, 1, H, W) in [0, 1] marks the
pixels that hold photo data (a crop reaching past the image border has none there); ``layers``
picks feature levels 0-4 (fine to coarse, like VGG16's five blocks), ``None`` = all.

- :class:`LPIPSVGG` - LPIPS (Zhang et al. 2018) on VGG16 with LPIPS' linear heads (v0.1, shipped
  in ``weights/``, BSD-2, see ``weights/LICENSE.lpips``). ImageNet VGG16 weights are looked up in
  ``$BLINR_VGG16_WEIGHTS``, an explicit path, or torchvision's cache
  (``$TORCH_HOME/hub/checkpoints/vgg16-397923af.pth``); torchvision itself is never imported. With
  ``pretrained=False`` the backbone is randomly initialised (seeded): tests and the ``random_vgg``
  ablation use that.
- :class:`GradientPyramid` (``"gradpyr"``, the offline default) - needs no weights. A 5-level
  Gaussian pyramid; at every level the luminance gradient field and the local-contrast-normalised
  luminance, both divided by their local energy (so the metric compares *structure*, not
  absolute brightness or contrast, which a synthetic render never matches in a real photo), plus
  opponent colour at the coarse levels. The distance is the valid-weighted mean squared
  difference per level, averaged over the chosen levels.
- :class:`RandomConvPyramid` (``"randconv"``) - a small fixed random conv net (seeded), 5 levels, unit
  normalised channels, LPIPS-style distance with uniform heads.
- :class:`MSSSIM` (``"ssim"``) - 1 - SSIM of luminance at 5 scales.
- ``"l2"`` - plain valid-weighted mean squared RGB difference.

``make_perceptual(name, ...)`` builds one by name; measured against each other in
docs/benchmarks.md (fitting section).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

log = logging.getLogger(__name__)

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
LPIPS_HEADS = WEIGHTS_DIR / "lpips_vgg_v0.1.npz"
VGG16_FILENAME = "vgg16-397923af.pth"
# torchvision's vgg16().features indices of the 13 convolutions, and the ReLU after which each of the
# five LPIPS taps (relu1_2, relu2_2, relu3_3, relu4_3, relu5_3) is taken.
_VGG_CFG = [64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512, "M", 512, 512, 512]
_VGG_TAPS = (3, 8, 15, 22, 29)


def _masked_mean(d: torch.Tensor, valid: torch.Tensor | None) -> torch.Tensor:
    """Mean of ``d`` (B, C, H, W) over C, H, W, weighting pixels by ``valid`` resized to H x W."""
    if valid is None:
        return d.mean(dim=(1, 2, 3))
    v = valid if valid.shape[-2:] == d.shape[-2:] else F.adaptive_avg_pool2d(valid, d.shape[-2:])
    return (d * v).sum(dim=(1, 2, 3)) / (v.sum(dim=(1, 2, 3)) * d.shape[1]).clamp_min(1e-6)


def _levels(layers: Sequence[int] | None, n: int = 5) -> list[int]:
    out = list(range(n)) if layers is None else sorted({int(i) for i in layers})
    if not out or out[0] < 0 or out[-1] >= n:
        raise ValueError(f"perceptual layers must be a non-empty subset of 0..{n - 1}, got {layers}")
    return out


def find_vgg16_weights(path: str | Path | None = None) -> Path | None:
    """Locate ImageNet VGG16 weights: ``path``, ``$BLINR_VGG16_WEIGHTS``, then torchvision's cache."""
    candidates = []
    if path is not None:
        candidates.append(Path(path))
    if os.environ.get("BLINR_VGG16_WEIGHTS"):
        candidates.append(Path(os.environ["BLINR_VGG16_WEIGHTS"]))
    torch_home = Path(os.environ.get("TORCH_HOME", Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "torch"))
    candidates.append(torch_home / "hub" / "checkpoints" / VGG16_FILENAME)
    for c in candidates:
        if c.is_file():
            return c
    if path is not None:
        raise FileNotFoundError(f"VGG16 weights not found at {path}")
    return None


class VGG16Features(nn.Module):
    """torchvision-compatible VGG16 ``features`` (same layer indices and state-dict keys
    ``features.<i>.weight``), returning the five LPIPS taps."""

    def __init__(self) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        c_in = 3
        for v in _VGG_CFG:
            if v == "M":
                layers.append(nn.MaxPool2d(2, 2))
            else:
                layers += [nn.Conv2d(c_in, int(v), 3, padding=1), nn.ReLU(inplace=False)]
                c_in = int(v)
        self.features = nn.Sequential(*layers)

    def load_torchvision(self, path: Path) -> None:
        sd = torch.load(path, map_location="cpu", weights_only=True)
        own = {k: v for k, v in sd.items() if k.startswith("features.")}
        missing, unexpected = self.load_state_dict(own, strict=False)
        if missing:
            raise ValueError(f"{path}: not a torchvision VGG16 state dict (missing {missing[:3]}...)")

    def forward(self, x: torch.Tensor, upto: int = 4) -> list[torch.Tensor]:
        taps = []
        last = _VGG_TAPS[upto]
        for i, layer in enumerate(self.features):
            x = layer(x)
            if i in _VGG_TAPS:
                taps.append(x)
            if i == last:
                break
        return taps


def _unit(x: torch.Tensor, eps: float = 1e-10) -> torch.Tensor:
    return x / (x.pow(2).sum(dim=1, keepdim=True).sqrt() + eps)


class LPIPSVGG(nn.Module):
    """LPIPS with a VGG16 backbone (pretrained if weights are found, else random when allowed)."""

    name = "lpips"

    def __init__(self, weights: str | Path | None = None, pretrained: bool = True, seed: int = 0) -> None:
        super().__init__()
        self.net = VGG16Features()
        self.pretrained = False
        if pretrained:
            found = find_vgg16_weights(weights)
            if found is None:
                raise FileNotFoundError(
                    "ImageNet VGG16 weights not found (set BLINR_VGG16_WEIGHTS, FitConfig.vgg_weights, or put "
                    f"{VGG16_FILENAME} in torchvision's cache ~/.cache/torch/hub/checkpoints/)"
                )
            self.net.load_torchvision(found)
            self.pretrained = True
            log.info("LPIPS: VGG16 weights from %s", found)
        else:
            g = torch.Generator().manual_seed(seed)
            for m in self.net.modules():
                if isinstance(m, nn.Conv2d):
                    fan_in = m.in_channels * 9
                    with torch.no_grad():
                        m.weight.copy_(torch.randn(m.weight.shape, generator=g) * (2.0 / fan_in) ** 0.5)
                        m.bias.zero_()
        heads = np.load(LPIPS_HEADS)
        self.heads = nn.ParameterList(
            [nn.Parameter(torch.from_numpy(heads[f"lin{i}"]).float(), requires_grad=False) for i in range(5)]
        )
        self.register_buffer("shift", torch.tensor([-0.030, -0.088, -0.188]).view(1, 3, 1, 1))
        self.register_buffer("scale", torch.tensor([0.458, 0.448, 0.450]).view(1, 3, 1, 1))
        for p in self.parameters():
            p.requires_grad_(False)

    def forward(self, x, y, layers=None, valid=None):
        lv = _levels(layers)
        n = x.shape[0]
        both = torch.cat([x, y], 0) * 2.0 - 1.0
        feats = self.net((both - self.shift) / self.scale, upto=lv[-1])
        total = x.new_zeros(n)
        for i in lv:
            f = _unit(feats[i])
            d = (f[:n] - f[n:]).pow(2) * self.heads[i].view(1, -1, 1, 1)
            total = total + _masked_mean(d, valid) * d.shape[1]  # LPIPS sums the weighted channels
        return total


def _gauss_kernel(sigma: float, device, dtype) -> torch.Tensor:
    r = max(1, int(round(2.5 * sigma)))
    t = torch.arange(-r, r + 1, device=device, dtype=dtype)
    k = torch.exp(-0.5 * (t / sigma) ** 2)
    return k / k.sum()


def _blur(x: torch.Tensor, sigma: float) -> torch.Tensor:
    """Separable Gaussian blur of (B, C, H, W), replicate padding."""
    k = _gauss_kernel(sigma, x.device, x.dtype)
    r = (k.numel() - 1) // 2
    c = x.shape[1]
    x = F.conv2d(F.pad(x, (r, r, 0, 0), mode="replicate"), k.view(1, 1, 1, -1).expand(c, 1, 1, -1), groups=c)
    return F.conv2d(F.pad(x, (0, 0, r, r), mode="replicate"), k.view(1, 1, -1, 1).expand(c, 1, -1, 1), groups=c)


def _down(x: torch.Tensor) -> torch.Tensor:
    return F.avg_pool2d(_blur(x, 0.8), 2, ceil_mode=True)


def _opponent(x: torch.Tensor) -> torch.Tensor:
    """(B, 3, H, W) RGB -> luminance, red-green, yellow-blue (B, 3, H, W)."""
    r, g, b = x[:, 0:1], x[:, 1:2], x[:, 2:3]
    return torch.cat([0.299 * r + 0.587 * g + 0.114 * b, r - g, 0.5 * (r + g) - b], 1)


def _box(x: torch.Tensor, k: int) -> torch.Tensor:
    """Box filter (stride 1, same size, borders averaged over the pixels inside)."""
    return F.avg_pool2d(x, k, stride=1, padding=k // 2, count_include_pad=False)


class GradientPyramid(nn.Module):
    """Offline structure distance: normalised gradient fields and local-contrast-normalised
    luminance on a 5-level pyramid, opponent colour on the coarse levels (see module doc).

    ``target(y)`` computes the photo side once (it does not change during a fit); ``forward``
    accepts either a tensor or such a target as ``y``."""

    name = "gradpyr"

    def __init__(self, eps: float = 0.03, colour_weight: float = 0.5, window: int = 5) -> None:
        super().__init__()
        self.eps = eps
        self.colour_weight = colour_weight
        self.window = window
        sob = torch.tensor([[-1.0, 0.0, 1.0], [-2.0, 0.0, 2.0], [-1.0, 0.0, 1.0]]) / 8.0
        self.register_buffer("sobel", torch.stack([sob, sob.t()]).unsqueeze(1))

    def _features(self, o: torch.Tensor, level: int) -> torch.Tensor:
        lum = o[:, 0:1]
        g = F.conv2d(F.pad(lum, (1, 1, 1, 1), mode="replicate"), self.sobel)
        g = g * torch.rsqrt(_box(g.pow(2).sum(1, keepdim=True), self.window) + self.eps**2)
        hp = lum - _box(lum, self.window)
        hp = hp * torch.rsqrt(_box(hp.pow(2), self.window) + self.eps**2)
        feats = [g, 0.5 * hp]
        if level >= 2 and self.colour_weight > 0:
            feats.append(self.colour_weight * 4.0 * o[:, 1:3])
        return torch.cat(feats, 1)

    def target(self, y: torch.Tensor, layers=None) -> dict[int, torch.Tensor]:
        lv = _levels(layers)
        o = _opponent(y)
        out = {}
        for level in range(lv[-1] + 1):
            if level > 0:
                o = F.avg_pool2d(o, 2, ceil_mode=True)
            if level in lv:
                out[level] = self._features(o, level)
        return out

    def forward(self, x, y, layers=None, valid=None):
        lv = _levels(layers)
        ty = y if isinstance(y, dict) else self.target(y, lv)
        o = _opponent(x)
        total = x.new_zeros(x.shape[0])
        for level in range(lv[-1] + 1):
            if level > 0:
                o = F.avg_pool2d(o, 2, ceil_mode=True)
            if level in lv:
                f = self._features(o, level)
                total = total + _masked_mean((f - ty[level]).pow(2), valid)
        return total / len(lv)


class RandomConvPyramid(nn.Module):
    """A fixed, seeded random conv net (5 levels, 16-64 channels), LPIPS-style unit-normalised
    channel distance with uniform heads."""

    name = "randconv"

    def __init__(self, seed: int = 0, widths: Sequence[int] = (16, 32, 48, 64, 64)) -> None:
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        convs = []
        c_in = 3
        for w in widths:
            conv = nn.Conv2d(c_in, w, 3, padding=1)
            with torch.no_grad():
                conv.weight.copy_(torch.randn(conv.weight.shape, generator=g) * (2.0 / (c_in * 9)) ** 0.5)
                conv.bias.copy_(torch.randn(w, generator=g) * 0.05)
            convs.append(conv)
            c_in = w
        self.convs = nn.ModuleList(convs)
        for p in self.parameters():
            p.requires_grad_(False)

    def forward(self, x, y, layers=None, valid=None):
        lv = _levels(layers)
        n = x.shape[0]
        h = torch.cat([x, y], 0) * 2.0 - 1.0
        total = x.new_zeros(n)
        for i, conv in enumerate(self.convs):
            if i > 0:
                h = F.avg_pool2d(h, 2, ceil_mode=True)
            h = F.leaky_relu(conv(h), 0.2)
            if i in lv:
                f = _unit(h)
                total = total + _masked_mean((f[:n] - f[n:]).pow(2), valid) * f.shape[1] / 4.0
            if i == lv[-1]:
                break
        return total / len(lv)


class MSSSIM(nn.Module):
    """1 - SSIM of luminance, averaged over the chosen pyramid levels."""

    name = "ssim"

    def forward(self, x, y, layers=None, valid=None):
        lv = _levels(layers)
        n = x.shape[0]
        lum = _opponent(torch.cat([x, y], 0))[:, 0:1]
        c1, c2 = 0.01**2, 0.03**2
        total = x.new_zeros(n)
        for level in range(lv[-1] + 1):
            if level > 0:
                lum = _down(lum)
            if level not in lv:
                continue
            a, b = lum[:n], lum[n:]
            mu_a, mu_b = _blur(a, 1.5), _blur(b, 1.5)
            va = _blur(a * a, 1.5) - mu_a**2
            vb = _blur(b * b, 1.5) - mu_b**2
            cov = _blur(a * b, 1.5) - mu_a * mu_b
            ssim = ((2 * mu_a * mu_b + c1) * (2 * cov + c2)) / ((mu_a**2 + mu_b**2 + c1) * (va + vb + c2))
            total = total + _masked_mean(1.0 - ssim, valid)
        return total / len(lv)


class PlainL2(nn.Module):
    name = "l2"

    def forward(self, x, y, layers=None, valid=None):
        return _masked_mean((x - y).pow(2), valid)


PERCEPTUAL = ("gradpyr", "lpips", "random_vgg", "randconv", "ssim", "l2")


def make_perceptual(name: str = "gradpyr", vgg_weights: str | Path | None = None, seed: int = 0) -> nn.Module:
    """Build a perceptual metric by name (see :data:`PERCEPTUAL`). ``"lpips"`` needs ImageNet VGG16
    weights (:func:`find_vgg16_weights`); ``"auto"`` is LPIPS when they are found, else ``gradpyr``."""
    if name == "auto":
        name = "lpips" if find_vgg16_weights(vgg_weights) is not None else "gradpyr"
    if name == "lpips":
        return LPIPSVGG(vgg_weights, pretrained=True)
    if name == "random_vgg":
        return LPIPSVGG(pretrained=False, seed=seed)
    if name == "gradpyr":
        return GradientPyramid()
    if name == "randconv":
        return RandomConvPyramid(seed=seed)
    if name == "ssim":
        return MSSSIM()
    if name == "l2":
        return PlainL2()
    raise ValueError(f"unknown perceptual metric {name!r} (choose from {', '.join(PERCEPTUAL)} or 'auto')")
