"""GET3D's custom ops as plain PyTorch (the math of the reference paths of its ``torch_utils.ops``).

GET3D's generator uses ``bias_act`` (bias, activation, gain, clamp), ``upfirdn2d`` (upsample with a FIR filter,
for the tri-plane synthesis' skip images), ``conv2d_resample`` (a 3x3 convolution with 2x upsampling: a
transposed convolution then the FIR filter) and the StyleGAN2 modulated convolutions (``modulated_conv2d``
and GET3D's ``modulated_fc`` for its implicit MLPs). ``filtered_lrelu`` (StyleGAN3) and ``grid_sample_gradfix``
are not needed: the first is unused by the generator, the second is ``torch.nn.functional.grid_sample``.
Everything here runs on any device and is differentiable by autograd.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

#: activation -> (function, default alpha, default gain), as GET3D's ``bias_act.activation_funcs``
ACTIVATIONS = {
    "linear": (lambda x, alpha: x, 0.0, 1.0),
    "relu": (lambda x, alpha: F.relu(x), 0.0, math.sqrt(2)),
    "lrelu": (lambda x, alpha: F.leaky_relu(x, alpha), 0.2, math.sqrt(2)),
    "tanh": (lambda x, alpha: torch.tanh(x), 0.0, 1.0),
    "sigmoid": (lambda x, alpha: torch.sigmoid(x), 0.0, 1.0),
}


def def_gain(act: str) -> float:
    return ACTIVATIONS[act][2]


def bias_act(x, b=None, dim=1, act="linear", alpha=None, gain=None, clamp=None):
    """``act(x + b) * gain``, clamped to ``[-clamp, clamp]`` (``clamp`` None: no clamp)."""
    fn, def_alpha, gain0 = ACTIVATIONS[act]
    alpha = float(def_alpha if alpha is None else alpha)
    gain = float(gain0 if gain is None else gain)
    if b is not None:
        x = x + b.reshape([-1 if i == dim else 1 for i in range(x.ndim)])
    x = fn(x, alpha)
    if gain != 1:
        x = x * gain
    if clamp is not None and clamp >= 0:
        x = x.clamp(-clamp, clamp)
    return x


def normalize_2nd_moment(x, dim=1, eps=1e-8):
    return x * (x.square().mean(dim=dim, keepdim=True) + eps).rsqrt()


def setup_filter(f, normalize=True) -> torch.Tensor:
    """The 2-D FIR filter of a 1-D tap list (outer product, normalised to unit DC gain): GET3D's ``setup_filter``
    for filters of fewer than 8 taps."""
    f = torch.as_tensor(f, dtype=torch.float32, device="cpu")  # a constant (also when modules are built on "meta")
    if f.ndim == 1:
        f = f[:, None] * f[None, :]
    if normalize:
        f = f / f.sum()
    return f


def _parse_padding(padding):
    if isinstance(padding, int):
        padding = [padding, padding]
    if len(padding) == 2:
        px, py = padding
        padding = [px, px, py, py]
    return [int(p) for p in padding]


def upfirdn2d(x, f, up=1, down=1, padding=0, flip_filter=False, gain=1):
    """Upsample (zero insertion), pad, FIR filter, downsample: ``upfirdn2d``'s reference path (2-D filters)."""
    if f is None:
        f = torch.ones([1, 1], dtype=torch.float32, device=x.device)
    B, C, H, W = x.shape
    px0, px1, py0, py1 = _parse_padding(padding)
    x = x.reshape(B, C, H, 1, W, 1)
    x = F.pad(x, [0, up - 1, 0, 0, 0, up - 1])
    x = x.reshape(B, C, H * up, W * up)
    x = F.pad(x, [max(px0, 0), max(px1, 0), max(py0, 0), max(py1, 0)])
    x = x[:, :, max(-py0, 0) : x.shape[2] - max(-py1, 0), max(-px0, 0) : x.shape[3] - max(-px1, 0)]
    f = (f * (gain ** (f.ndim / 2))).to(x.dtype)
    if not flip_filter:
        f = f.flip(list(range(f.ndim)))
    f = f[None, None].repeat([C, 1, 1, 1])
    x = F.conv2d(x, f, groups=C)
    return x[:, :, ::down, ::down]


def upsample2d(x, f, up=2):
    fw = fh = f.shape[-1]
    p = [(fw + up - 1) // 2, (fw - up) // 2, (fh + up - 1) // 2, (fh - up) // 2]
    return upfirdn2d(x, f, up=up, padding=p, gain=up * up)


def conv2d_resample(x, w, f=None, up=1, padding=0, groups=1, flip_weight=True):
    """2-D convolution, optionally with ``up``-fold upsampling (``conv2d_resample`` without downsampling)."""
    out_c, in_per_group, kh, kw = w.shape
    fw = fh = 1 if f is None else f.shape[-1]
    px0, px1, py0, py1 = _parse_padding(padding)
    if up > 1:
        px0 += (fw + up - 1) // 2
        px1 += (fw - up) // 2
        py0 += (fh + up - 1) // 2
        py1 += (fh - up) // 2
        if kw == 1 and kh == 1:
            x = _conv(x, w, groups=groups, flip_weight=flip_weight)
            return upfirdn2d(x, f, up=up, padding=[px0, px1, py0, py1], gain=up**2)
        if groups == 1:
            w = w.transpose(0, 1)
        else:
            w = w.reshape(groups, out_c // groups, in_per_group, kh, kw).transpose(1, 2)
            w = w.reshape(groups * in_per_group, out_c // groups, kh, kw)
        px0 -= kw - 1
        px1 -= kw - up
        py0 -= kh - 1
        py1 -= kh - up
        pxt = max(min(-px0, -px1), 0)
        pyt = max(min(-py0, -py1), 0)
        x = _conv(x, w, stride=up, padding=[pyt, pxt], groups=groups, transpose=True, flip_weight=not flip_weight)
        return upfirdn2d(x, f, padding=[px0 + pxt, px1 + pxt, py0 + pyt, py1 + pyt], gain=up**2)
    if px0 == px1 and py0 == py1 and px0 >= 0 and py0 >= 0:
        return _conv(x, w, padding=[py0, px0], groups=groups, flip_weight=flip_weight)
    x = upfirdn2d(x, None, padding=[px0, px1, py0, py1])
    return _conv(x, w, groups=groups, flip_weight=flip_weight)


def _conv(x, w, stride=1, padding=0, groups=1, transpose=False, flip_weight=True):
    if not flip_weight and (w.shape[2] > 1 or w.shape[3] > 1):
        w = w.flip([2, 3])
    if transpose:
        return F.conv_transpose2d(x, w, stride=stride, padding=padding, groups=groups)
    return F.conv2d(x, w, stride=stride, padding=padding, groups=groups)


def modulated_conv2d(
    x, weight, styles, noise=None, up=1, padding=0, resample_filter=None, demodulate=True, flip_weight=True, fused=None
):
    """StyleGAN2's modulated convolution. ``fused`` (default: when no gradient is recorded): one grouped
    convolution, GET3D's ``fused_modconv`` path that its ``G_ema`` takes in eval mode; otherwise its other path
    (scale the input, one shared-weight convolution, scale the output: the same function, and a faster
    backward on CPUs)."""
    B = x.shape[0]
    out_c, in_c, kh, kw = weight.shape
    if fused is None:
        fused = not (torch.is_grad_enabled() and (x.requires_grad or styles.requires_grad))
    w = weight.unsqueeze(0) * styles.reshape(B, 1, -1, 1, 1)  # (B, O, I, k, k)
    dcoefs = (w.square().sum(dim=[2, 3, 4]) + 1e-8).rsqrt() if demodulate else None
    if not fused:
        x = x * styles.to(x.dtype).reshape(B, -1, 1, 1)
        x = conv2d_resample(x, weight.to(x.dtype), f=resample_filter, up=up, padding=padding, flip_weight=flip_weight)
        if dcoefs is not None:
            x = x * dcoefs.to(x.dtype).reshape(B, -1, 1, 1)
        return x if noise is None else x + noise
    if dcoefs is not None:
        w = w * dcoefs.reshape(B, -1, 1, 1, 1)
    x = x.reshape(1, -1, *x.shape[2:])
    w = w.reshape(-1, in_c, kh, kw)
    x = conv2d_resample(x, w.to(x.dtype), f=resample_filter, up=up, padding=padding, groups=B, flip_weight=flip_weight)
    x = x.reshape(B, -1, *x.shape[2:])
    if noise is not None:
        x = x + noise
    return x


def modulated_fc(x, weight, styles):
    """GET3D's modulated, demodulated fully connected layer: ``x`` (B, N, I), ``weight`` (O, I), ``styles`` (B, I)."""
    w = weight.unsqueeze(0) * styles.unsqueeze(1)  # (B, O, I)
    dcoefs = (w.square().sum(dim=2) + 1e-8).rsqrt()
    w = w * dcoefs.unsqueeze(-1)
    return torch.bmm(x, w.permute(0, 2, 1))


def grid_sample(planes, uv):
    """Bilinear samples of ``planes`` (B, C, H, W) at ``uv`` (B, 1, N, 2) in [-1, 1] (GET3D's settings)."""
    return F.grid_sample(planes, uv, mode="bilinear", padding_mode="zeros", align_corners=False)


__all__ = [
    "bias_act",
    "conv2d_resample",
    "def_gain",
    "grid_sample",
    "modulated_conv2d",
    "modulated_fc",
    "normalize_2nd_moment",
    "setup_filter",
    "upfirdn2d",
    "upsample2d",
]
