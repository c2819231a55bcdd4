"""A stand-in for the generative prior, for tests and benchmarks that must not depend on trained
weights: one fixed procedural car mesh (:mod:`blinr.prior.procedural`) in the normalised frame.
It is NOT a generator: ``w_S`` only stretches the template along its three axes (up to +-15 %) and
``w_T`` sets its paint colour (sigmoid of the first three entries). It has the Prior API that the fitter uses (``map_shape``,
``map_texture``, ``truncate``, ``w_avg_shape``, ``w_avg_texture``, ``config['z_dim']``,
``generate(w_s, w_t)`` -> packed mesh, ``geometry(w_s)`` and ``colors_at(points, obj, w_s, w_t)`` for the
colour pre-fit)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn


@dataclass
class PackedMesh:
    verts: torch.Tensor
    faces: torch.Tensor
    vert_object: torch.Tensor
    face_object: torch.Tensor
    colors: torch.Tensor | None = None


class TemplatePrior(nn.Module):
    def __init__(self, seed: int = 3, resolution: float = 0.15, ws_dim: int = 8, wt_dim: int = 8, z_dim: int = 8):
        super().__init__()
        from blinr.prior.procedural import generate_car

        car = generate_car(seed, resolution=resolution)
        m = car.normalised_mesh()
        self.register_buffer("paint", torch.as_tensor(car.vertex_labels == 0, dtype=torch.float32)[:, None])
        self.register_buffer("template", torch.as_tensor(m.vertices, dtype=torch.float32))
        self.register_buffer("template_faces", torch.as_tensor(m.faces, dtype=torch.long))
        self.register_buffer("template_colors", torch.as_tensor(m.vertex_colors, dtype=torch.float32))
        self.config = {"z_dim": z_dim, "ws_dim": ws_dim, "wt_dim": wt_dim}
        g = torch.Generator().manual_seed(0)
        self.map_shape = nn.Linear(z_dim, ws_dim)
        self.map_texture = nn.Linear(z_dim, wt_dim)
        with torch.no_grad():
            for lin in (self.map_shape, self.map_texture):
                lin.weight.copy_(torch.randn(lin.weight.shape, generator=g) * 0.3)
                lin.bias.zero_()
        self.register_buffer("w_avg_shape", torch.zeros(ws_dim))
        self.register_buffer("w_avg_texture", torch.zeros(wt_dim))
        for p in self.parameters():
            p.requires_grad_(False)

    def truncate(self, w, psi: float = 0.7, kind: str | None = None):
        shape = kind == "shape" or (kind is None and w.shape[-1] == self.config["ws_dim"])
        avg = self.w_avg_shape if shape else self.w_avg_texture
        return avg + psi * (w - avg)

    @staticmethod
    def _stretch(w_s: torch.Tensor) -> torch.Tensor:
        return 1.0 + 0.15 * torch.tanh(w_s[:, :3])  # (n, 3)

    def geometry(self, w_s: torch.Tensor) -> PackedMesh:
        """The stretched templates, without colours."""
        if w_s.dim() == 1:
            w_s = w_s[None]
        n, nv, nf = len(w_s), len(self.template), len(self.template_faces)
        verts = (self.template[None] * self._stretch(w_s)[:, None]).reshape(-1, 3)
        faces = (self.template_faces[None] + nv * torch.arange(n)[:, None, None]).reshape(-1, 3)
        vobj = torch.arange(n).repeat_interleave(nv)
        fobj = torch.arange(n).repeat_interleave(nf)
        return PackedMesh(verts, faces, vobj, fobj)

    def colour_field(self, points: torch.Tensor, obj: torch.Tensor, w_s: torch.Tensor):
        """Colours (N, 3) at surface points of objects ``obj`` as a function of w_T: the template colour of the
        nearest template vertex (un-stretched), its paint replaced by sigmoid(w_T[:3]); the nearest vertices are
        found here once."""
        local = points / self._stretch(w_s)[obj]
        nearest = torch.cdist(local.detach(), self.template).argmin(1)
        paint = self.paint[nearest]  # (N, 1)
        rest = (1.0 - paint) * self.template_colors[nearest]
        return lambda w_t: paint * torch.sigmoid(w_t[:, :3])[obj] + rest  # mid grey at w_t = 0

    def colors_at(self, points: torch.Tensor, obj: torch.Tensor, w_s: torch.Tensor, w_t: torch.Tensor) -> torch.Tensor:
        return self.colour_field(points, obj, w_s)(w_t)

    def generate(self, w_s: torch.Tensor, w_t: torch.Tensor | None = None) -> PackedMesh:
        if w_s.dim() == 1:
            w_s = w_s[None]
        m = self.geometry(w_s)
        if w_t is not None:
            if w_t.dim() == 1:
                w_t = w_t[None]
            n, nv = len(w_s), len(self.template)
            paint = torch.sigmoid(w_t[:, :3])[:, None]  # (n, 1, 3): mid grey at w_t = 0
            m.colors = (self.paint[None] * paint + (1.0 - self.paint[None]) * self.template_colors[None]).reshape(n * nv, 3)
        return m
