"""GET3D's generator networks in plain PyTorch, module for module, so its ``G_ema`` state dict loads by key name.

The released car model (``--one_3d_generator 1``, DMTet): two 8-layer mapping networks ``z -> w`` (``mapping``
for texture, ``mapping_geo`` for geometry), each broadcasting its w to all the layers that read it; a
StyleGAN2 tri-plane synthesis network (``synthesis.generator.tri_plane_synthesis``, blocks ``b4`` ... ``b256``)
whose convolution trunk is modulated by the geometry ws, with two skip branches per block: ``togeo``
(geometry ws) and ``totex`` (texture ws), summed over the blocks into 3 geometry and 3 texture feature planes of
32 channels; implicit MLPs (``mlp_synthesis_sdf``, ``mlp_synthesis_def``, ``mlp_synthesis_tex``) on the
sum of the three planes' bilinear samples at a point; a 1x1 modulated ``to_rgb`` from the texture features.

Names and attributes follow ``training/geometry_predictor.py`` and ``training/networks_get3d.py`` of
nv-tlabs/GET3D; the math follows their reference paths (``blinr.prior.get3d.ops``). Only inference and
inversion are implemented (no style mixing, no EMA updates, noise ``const`` as GET3D's ``get_feature`` uses).
"""

from __future__ import annotations

import contextlib
import math

import torch
from torch import nn

from blinr.prior.get3d import ops

IMG_FEAT_DIM = 32  # GET3D's TriPlaneTexGeo.img_feat_dim ("follows Koki's paper")


_INIT = {"random": True}


@contextlib.contextmanager
def no_init():
    """Build the networks without initialising them (``torch.empty``): for loading a state dict over them."""
    _INIT["random"] = False
    try:
        yield
    finally:
        _INIT["random"] = True


def _empty(*shape, device=None):
    """GET3D's initialisation of weights, constants and noise (standard normal), or uninitialised."""
    return torch.randn(*shape, device=device) if _INIT["random"] else torch.empty(*shape, device=device)


class FullyConnectedLayer(nn.Module):
    def __init__(self, in_features, out_features, bias=True, activation="linear", lr_multiplier=1.0, bias_init=0.0, device=None):
        super().__init__()
        self.in_features, self.out_features, self.activation = in_features, out_features, activation
        self.weight = nn.Parameter(_empty(out_features, in_features, device=device) / lr_multiplier)
        self.bias = nn.Parameter(torch.full([out_features], float(bias_init), device=device)) if bias else None
        self.weight_gain = lr_multiplier / math.sqrt(in_features)
        self.bias_gain = lr_multiplier

    def forward(self, x):
        w = self.weight.to(x.dtype) * self.weight_gain
        b = self.bias
        if b is not None:
            b = b.to(x.dtype)
            if self.bias_gain != 1:
                b = b * self.bias_gain
        if self.activation == "linear" and b is not None:
            return torch.addmm(b.unsqueeze(0), x, w.t())
        return ops.bias_act(x.matmul(w.t()), b, act=self.activation)


class MappingNetwork(nn.Module):
    """z -> w (B, w_dim); :meth:`forward` broadcasts to (B, num_ws, w_dim) and truncates like GET3D's."""

    def __init__(self, z_dim, w_dim, num_ws, num_layers=8, lr_multiplier=0.01, device=None):
        super().__init__()
        self.z_dim, self.w_dim, self.num_ws, self.num_layers = z_dim, w_dim, num_ws, num_layers
        dims = [z_dim] + [w_dim] * num_layers
        for i in range(num_layers):
            setattr(
                self,
                f"fc{i}",
                FullyConnectedLayer(dims[i], dims[i + 1], activation="lrelu", lr_multiplier=lr_multiplier, device=device),
            )
        self.register_buffer("w_avg", torch.zeros([w_dim], device=device))

    def map(self, z):
        x = ops.normalize_2nd_moment(z.to(torch.float32))
        for i in range(self.num_layers):
            x = getattr(self, f"fc{i}")(x)
        return x

    def forward(self, z, c=None, truncation_psi=1.0):
        x = self.map(z).unsqueeze(1).repeat([1, self.num_ws, 1])
        if truncation_psi != 1:
            x = self.w_avg.lerp(x, truncation_psi)
        return x


class SynthesisLayer(nn.Module):
    def __init__(self, in_channels, out_channels, w_dim, resolution, kernel_size=3, up=1, conv_clamp=None, device=None):
        super().__init__()
        self.in_channels, self.out_channels, self.w_dim = in_channels, out_channels, w_dim
        self.resolution, self.up, self.conv_clamp = resolution, up, conv_clamp
        self.activation = "lrelu"
        self.register_buffer("resample_filter", ops.setup_filter([1, 3, 3, 1]).to(device))
        self.padding = kernel_size // 2
        self.act_gain = ops.def_gain(self.activation)
        self.affine = FullyConnectedLayer(w_dim, in_channels, bias_init=1, device=device)
        self.weight = nn.Parameter(_empty(out_channels, in_channels, kernel_size, kernel_size, device=device))
        self.register_buffer("noise_const", _empty(resolution, resolution, device=device))
        self.noise_strength = nn.Parameter(torch.zeros([], device=device))
        self.bias = nn.Parameter(torch.zeros([out_channels], device=device))

    def forward(self, x, w):
        styles = self.affine(w)
        noise = self.noise_const * self.noise_strength  # noise_mode 'const' (GET3D's get_feature)
        x = ops.modulated_conv2d(
            x,
            self.weight,
            styles,
            noise=noise,
            up=self.up,
            padding=self.padding,
            resample_filter=self.resample_filter,
            flip_weight=(self.up == 1),
        )
        return ops.bias_act(x, self.bias.to(x.dtype), act=self.activation, gain=self.act_gain, clamp=self.conv_clamp)


class ToRGBLayer(nn.Module):
    def __init__(self, in_channels, out_channels, w_dim, kernel_size=1, conv_clamp=None, device=None):
        super().__init__()
        self.in_channels, self.out_channels, self.w_dim, self.conv_clamp = in_channels, out_channels, w_dim, conv_clamp
        self.affine = FullyConnectedLayer(w_dim, in_channels, bias_init=1, device=device)
        self.weight = nn.Parameter(_empty(out_channels, in_channels, kernel_size, kernel_size, device=device))
        self.bias = nn.Parameter(torch.zeros([out_channels], device=device))
        self.weight_gain = 1 / math.sqrt(in_channels * kernel_size**2)

    def forward(self, x, w):
        styles = self.affine(w) * self.weight_gain
        x = ops.modulated_conv2d(x, self.weight, styles, demodulate=False)
        return ops.bias_act(x, self.bias.to(x.dtype), clamp=self.conv_clamp)

    def forward_points(self, feat, w):
        """The same 1x1 layer on per-point features ``feat`` (B, N, C) -> (B, N, out)."""
        styles = self.affine(w) * self.weight_gain  # (B, C)
        wt = self.weight[:, :, 0, 0].unsqueeze(0) * styles.unsqueeze(1)  # (B, O, C)
        return ops.bias_act(torch.bmm(feat, wt.transpose(1, 2)), self.bias.to(feat.dtype), dim=2, clamp=self.conv_clamp)


class SynthesisBlockTexGeo(nn.Module):
    def __init__(self, in_channels, out_channels, w_dim, resolution, img_channels, geo_channel, conv_clamp=256, device=None):
        super().__init__()
        self.in_channels, self.w_dim, self.resolution = in_channels, w_dim, resolution
        self.img_channels, self.geo_channel = img_channels, geo_channel
        self.register_buffer("resample_filter", ops.setup_filter([1, 3, 3, 1]).to(device))
        self.num_conv = 0
        if in_channels == 0:
            self.const = nn.Parameter(_empty(out_channels, resolution, resolution, device=device))
        else:
            self.conv0 = SynthesisLayer(in_channels, out_channels, w_dim, resolution, up=2, conv_clamp=conv_clamp, device=device)
            self.num_conv += 1
        self.conv1 = SynthesisLayer(out_channels, out_channels, w_dim, resolution, conv_clamp=conv_clamp, device=device)
        self.num_conv += 1
        self.totex = ToRGBLayer(out_channels, img_channels, w_dim, conv_clamp=conv_clamp, device=device)
        self.togeo = ToRGBLayer(out_channels, geo_channel, w_dim, conv_clamp=conv_clamp, device=device)
        self.num_torgb = self.num_togeo = 1

    def forward(self, x, img, ws_geo):
        """The trunk and the geometry skip of this block: (features x, geometry planes so far). The texture skip
        (``totex``) is :meth:`SynthesisNetworkTexGeo.texture` (GET3D sums both skips in one image; the upsampling
        filter works per channel, so summing them apart is the same)."""
        geo = iter(ws_geo.unbind(dim=1))
        if self.in_channels == 0:
            x = self.const.unsqueeze(0).repeat([ws_geo.shape[0], 1, 1, 1])
            x = self.conv1(x, next(geo))
        else:
            x = self.conv0(x, next(geo))
            x = self.conv1(x, next(geo))
        if img is not None:
            img = ops.upsample2d(img, self.resample_filter)
        y = self.togeo(x, next(geo))
        img = img + y if img is not None else y
        return x, img


class SynthesisNetworkTexGeo(nn.Module):
    def __init__(self, w_dim, channels: dict[int, int], img_channels, geo_channel, conv_clamp=256, device=None):
        super().__init__()
        self.w_dim = w_dim
        self.block_resolutions = sorted(channels)
        self.img_resolution = self.block_resolutions[-1]
        self.num_ws_geo = self.num_ws_tex = 0
        for res in self.block_resolutions:
            in_c = channels[res // 2] if res > 4 else 0
            block = SynthesisBlockTexGeo(in_c, channels[res], w_dim, res, img_channels, geo_channel, conv_clamp, device)
            self.num_ws_geo += block.num_conv + block.num_togeo
            self.num_ws_tex += block.num_torgb
            setattr(self, f"b{res}", block)

    def trunk(self, ws_geo):
        """The convolution trunk and its geometry skips: (features of every block, geometry planes)."""
        x = img = None
        xs, i = [], 0
        for res in self.block_resolutions:
            block = getattr(self, f"b{res}")
            n = block.num_conv + block.num_togeo
            x, img = block(x, img, ws_geo[:, i : i + n])
            xs.append(x)
            i += n
        return xs, img

    def texture(self, xs, ws_tex):
        """The texture skips (``totex``) off the trunk's features ``xs``: texture planes."""
        img = None
        for k, res in enumerate(self.block_resolutions):
            block = getattr(self, f"b{res}")
            if img is not None:
                img = ops.upsample2d(img, block.resample_filter)
            y = block.totex(xs[k], ws_tex[:, k])
            img = img + y if img is not None else y
        return img

    def forward(self, ws_tex, ws_geo, texture=True):
        """(B, num_ws_tex, w), (B, num_ws_geo, w) -> planes (B, geo_channel [+ img_channels], R, R); ``texture``
        False skips the texture branch (geometry planes only)."""
        xs, geo = self.trunk(ws_geo)
        return torch.cat([geo, self.texture(xs, ws_tex)], dim=1) if texture else geo


class ImplicitSynthesisLayer(nn.Module):
    def __init__(self, in_channels, out_channels, w_dim, activation="lrelu", device=None):
        super().__init__()
        self.in_channels, self.out_channels, self.w_dim, self.activation = in_channels, out_channels, w_dim, activation
        self.act_gain = ops.def_gain(activation)
        self.affine = FullyConnectedLayer(w_dim, in_channels, bias_init=1, device=device)
        self.weight = nn.Parameter(_empty(out_channels, in_channels, device=device))
        self.bias = nn.Parameter(torch.zeros([out_channels], device=device))

    def forward(self, w, x):
        x = ops.modulated_fc(x, self.weight, self.affine(w))
        return ops.bias_act(x, self.bias.to(x.dtype), act=self.activation, gain=self.act_gain, dim=2)


class ImplicitSynthesisNetwork(nn.Module):
    def __init__(self, w_dim, input_channel, out_channels, latent_channel, n_layers, device=None):
        super().__init__()
        self.n_layer = n_layers
        layers = [
            ImplicitSynthesisLayer(input_channel if i == 0 else latent_channel, latent_channel, w_dim, device=device)
            for i in range(n_layers)
        ]
        layers.append(ImplicitSynthesisLayer(latent_channel, out_channels, w_dim, activation="linear", device=device))
        self.layers = nn.ModuleList(layers)
        self.num_ws = n_layers + 1

    def forward(self, ws, x):
        for i in range(self.n_layer):
            x = self.layers[i](ws[:, i], x)
        return self.layers[-1](ws[:, self.n_layer], x)


def sample_triplane(planes: torch.Tensor, position: torch.Tensor, shape_min: float, shape_length: float) -> torch.Tensor:
    """Sum of the bilinear samples of the three planes (B, 3 C, R, R) at ``position`` (B, N, 3) -> (B, N, C).
    Planes: (x, y), (y, z), (x, z); positions normalised by the grid's box and clamped; the sample positions are
    detached (as in GET3D: no gradient through the query points)."""
    p = ((position - shape_min) / shape_length).clamp(0, 1) * 2.0 - 1.0
    p = p.detach()
    tri = torch.split(planes, planes.shape[1] // 3, dim=1)
    f = (
        ops.grid_sample(tri[0], p[:, None, :, [0, 1]])
        + ops.grid_sample(tri[1], p[:, None, :, [1, 2]])
        + ops.grid_sample(tri[2], p[:, None, :, [0, 2]])
    )
    return f.squeeze(2).permute(0, 2, 1)


class TriPlaneTexGeo(nn.Module):
    def __init__(
        self,
        w_dim,
        img_channels,
        channels,
        mlp_latent_channel,
        n_implicit_layer,
        shape_min=-0.5,
        shape_length=1.0,
        img_feat_dim=IMG_FEAT_DIM,
        conv_clamp=256,
        device=None,
    ):
        super().__init__()
        self.img_feat_dim, self.w_dim = img_feat_dim, w_dim
        self.shape_min, self.shape_length = float(shape_min), float(shape_length)
        self.tri_plane_synthesis = SynthesisNetworkTexGeo(w_dim, channels, img_feat_dim * 3, img_feat_dim * 3, conv_clamp, device)
        mk = lambda out: ImplicitSynthesisNetwork(w_dim, img_feat_dim, out, mlp_latent_channel, n_implicit_layer, device)  # noqa: E731
        self.mlp_synthesis_tex = mk(img_channels)
        self.mlp_synthesis_sdf = mk(1)
        self.mlp_synthesis_def = mk(3)
        self.num_ws_geo = self.tri_plane_synthesis.num_ws_geo + self.mlp_synthesis_sdf.num_ws
        self.num_ws_tex = self.tri_plane_synthesis.num_ws_tex + self.mlp_synthesis_tex.num_ws

    def get_feature(self, ws_tex, ws_geo, texture=True):
        """(sdf planes, texture planes or None)."""
        tp = self.tri_plane_synthesis
        planes = tp(ws_tex[:, : tp.num_ws_tex] if texture else None, ws_geo[:, : tp.num_ws_geo], texture)
        n = self.img_feat_dim * 3
        return planes[:, :n], (planes[:, n:] if texture else None)

    def get_sdf_def_prediction(self, sdf_feature, position, ws_geo):
        f = sample_triplane(sdf_feature, position, self.shape_min, self.shape_length)
        return self.mlp_synthesis_sdf(ws_geo, f), self.mlp_synthesis_def(ws_geo, f)

    def get_texture_prediction(self, tex_feature, position, ws_tex):
        return self.mlp_synthesis_tex(ws_tex, sample_triplane(tex_feature, position, self.shape_min, self.shape_length))


class Synthesis(nn.Module):
    """``synthesis`` of GET3D's ``GeneratorDMTETMesh``: the tri-plane generator and the final ``to_rgb``."""

    def __init__(
        self, w_dim, channels, feat_channel, mlp_latent_channel, n_implicit_layer, img_feat_dim=IMG_FEAT_DIM, device=None
    ):
        super().__init__()
        self.generator = TriPlaneTexGeo(
            w_dim, feat_channel, channels, mlp_latent_channel, n_implicit_layer, img_feat_dim=img_feat_dim, device=device
        )
        self.to_rgb = ToRGBLayer(feat_channel, 3, w_dim, conv_clamp=256, device=device)
