"""GET3D's generator behind blinr's prior interface (:class:`blinr.prior.generator.Generator`'s methods).

Latents. GET3D maps ``z`` to one w per modality and repeats it over every layer that reads it (``mapping_geo``:
the tri-plane trunk, ``togeo`` and the SDF/deformation MLPs; ``mapping``: ``totex``, the texture MLP and
``to_rgb``). blinr's ``w_S`` is the geometry w and ``w_T`` the texture w, each one 512-d vector broadcast to all
of its layers (GET3D's own sampling without style mixing, and the usual W (not W+) inversion). ``w_avg_shape`` /
``w_avg_texture`` are the checkpoint's ``mapping_geo.w_avg`` / ``mapping.w_avg``; truncation is GET3D's
``w_avg.lerp(w, psi)``.

Dependencies. The geometry depends on ``w_S`` only. The texture planes are ``totex`` skips off the trunk that
``w_S`` modulates, so colours depend on both (as in GET3D); changing ``w_T`` never moves a vertex.
``generate(w_s, w_t)`` runs the trunk once for both.

Frame. GET3D's (ShapeNet's) frame has y up; its cars were rendered with their longest side 0.9 (GET3D's
``render_shapenet_data``, car scale 0.9) inside the tet grid's box [-0.5, 0.5]^3 (``dmtet_scale`` 1). That is
blinr's normalised size already (largest half-extent ~0.45), so :func:`get3d_to_canonical` only rotates:
canonical x (forward) = GET3D's ``forward`` axis (default ``-z``, an option of the prior spec, see
``docs/get3d.md``), z (up) = GET3D's y, y (left) = z x x. Colours are GET3D's image range [-1, 1] mapped to
[0, 1] and clamped (as GET3D writes its images).
"""

from __future__ import annotations

import torch
from torch import nn

from blinr.prior.dmtet import PackedMesh
from blinr.prior.generator import TetGridPrior
from blinr.prior.get3d.networks import MappingNetwork, Synthesis
from blinr.prior.get3d.tets import GET3DMarchingTets, Get3dTetGrid, kuhn_grid

FORWARD_AXES = {"-z": (0.0, 0.0, -1.0), "+z": (0.0, 0.0, 1.0), "+x": (1.0, 0.0, 0.0), "-x": (-1.0, 0.0, 0.0)}


def get3d_to_canonical(forward: str = "-z") -> torch.Tensor:
    """The rotation R (3, 3) from GET3D's frame (y up) to blinr's canonical frame (x forward, y left, z up):
    ``p_canonical = R @ p_get3d``. Rows: forward, up x forward, up; ``forward`` is the GET3D axis the cars face."""
    if forward not in FORWARD_AXES:
        raise ValueError(f"forward must be one of {sorted(FORWARD_AXES)}, got {forward!r}")
    f = torch.tensor(FORWARD_AXES[forward])
    up = torch.tensor([0.0, 1.0, 0.0])
    return torch.stack([f, torch.linalg.cross(up, f), up])


def release_config() -> dict:
    """The released ShapeNet car generator (``train_3d.py`` defaults with the README's car command)."""
    return dict(
        z_dim=512,
        w_dim=512,
        map_layers=8,
        channels={r: min(32768 // r, 512) for r in (4, 8, 16, 32, 64, 128, 256)},
        feat_channel=16,
        mlp_latent_channel=32,
        n_implicit_layer=1,
        img_feat_dim=32,
        tet_res=90,
        dmtet_scale=1.0,
        deformation_multiplier=1.0,
        forward="-z",
    )


def build_networks(module: nn.Module, config: dict, device=None) -> dict:
    """Give ``module`` GET3D's ``synthesis``, ``mapping`` and ``mapping_geo`` for ``config``; returns the config
    with integer channel keys."""
    cfg = dict(config)
    cfg["channels"] = {int(k): int(v) for k, v in cfg["channels"].items()}
    module.synthesis = Synthesis(
        cfg["w_dim"],
        cfg["channels"],
        cfg["feat_channel"],
        cfg["mlp_latent_channel"],
        cfg["n_implicit_layer"],
        cfg.get("img_feat_dim", 32),
        device=device,
    )
    gen = module.synthesis.generator
    module.mapping = MappingNetwork(cfg["z_dim"], cfg["w_dim"], gen.num_ws_tex, cfg["map_layers"], device=device)
    module.mapping_geo = MappingNetwork(cfg["z_dim"], cfg["w_dim"], gen.num_ws_geo, cfg["map_layers"], device=device)
    return cfg


class GET3DPrior(TetGridPrior):
    """GET3D's generator (``G_ema``'s modules: ``mapping``, ``mapping_geo``, ``synthesis``) on a tet grid."""

    def __init__(self, config: dict, grid: Get3dTetGrid | None = None, device=None):
        super().__init__()
        cfg = build_networks(self, config, device)
        gen = self.synthesis.generator
        cfg.update(
            ws_dim=cfg["w_dim"],
            wt_dim=cfg["w_dim"],
            num_ws_tex=gen.num_ws_tex,
            num_ws_geo=gen.num_ws_geo,
            tri_plane_resolution=max(cfg["channels"]),
            kind="get3d",
        )
        self.config = cfg
        self.meta: dict = {}
        self._set_grid(grid if grid is not None else kuhn_grid(max(2, cfg["tet_res"] // 2), cfg["dmtet_scale"]), device)
        self.register_buffer("axes", get3d_to_canonical(cfg.get("forward", "-z")).to(device), persistent=False)

    def _set_grid(self, grid: Get3dTetGrid, device=None) -> None:
        self.grid = grid
        gen = self.synthesis.generator  # GET3D: the tri-planes span the grid's box (getAABB), per dmtet_scale
        gen.shape_min = float(grid.verts.min())
        gen.shape_length = float(grid.verts.max()) - gen.shape_min
        self.register_buffer("grid_verts", torch.as_tensor(grid.verts, device=device), persistent=False)
        self.mt = GET3DMarchingTets(grid, self.grid_verts.device)
        self.center_index = int(grid.center_index)
        self.register_buffer("boundary_indices", torch.as_tensor(grid.boundary_indices, device=device), persistent=False)

    # ------------------------------------------------------------------ the prior interface
    @property
    def ws_dim(self) -> int:
        return self.config["w_dim"]

    @property
    def wt_dim(self) -> int:
        return self.config["w_dim"]

    @property
    def w_avg_shape(self) -> torch.Tensor:
        return self.mapping_geo.w_avg

    @property
    def w_avg_texture(self) -> torch.Tensor:
        return self.mapping.w_avg

    def map_shape(self, z: torch.Tensor) -> torch.Tensor:
        """Geometry w (B, w_dim) of ``z`` (GET3D's ``mapping_geo`` before the broadcast)."""
        return self.mapping_geo.map(z.to(self.device))

    def map_texture(self, z: torch.Tensor) -> torch.Tensor:
        """Texture w (B, w_dim) of ``z`` (GET3D's ``mapping``)."""
        return self.mapping.map(z.to(self.device))

    def truncate(self, w: torch.Tensor, psi: float = 0.7, kind: str | None = None) -> torch.Tensor:
        """``w_avg.lerp(w, psi)``; ``kind`` 'shape' or 'texture' is required: GET3D's w_S and w_T are both
        ``w_dim`` wide."""
        if kind not in ("shape", "texture"):
            raise ValueError("truncate: pass kind='shape' or 'texture' (GET3D's w_S and w_T have the same size)")
        avg = self.w_avg_shape if kind == "shape" else self.w_avg_texture
        return avg.lerp(w, psi)

    def sample_w(self, n: int, psi: float = 0.7, generator: torch.Generator | None = None):
        zd = self.config["z_dim"]
        zs = torch.randn(n, zd, generator=generator).to(self.device)
        zt = torch.randn(n, zd, generator=generator).to(self.device)
        return self.truncate(self.map_shape(zs), psi, "shape"), self.truncate(self.map_texture(zt), psi, "texture")

    # ------------------------------------------------------------------ GET3D's forward pass
    @staticmethod
    def _rows(w: torch.Tensor) -> torch.Tensor:
        return w.unsqueeze(0) if w.dim() == 1 else w

    def ws_geo(self, w_s: torch.Tensor) -> torch.Tensor:
        return self._rows(w_s).unsqueeze(1).expand(-1, self.config["num_ws_geo"], -1)

    def ws_tex(self, w_t: torch.Tensor) -> torch.Tensor:
        return self._rows(w_t).unsqueeze(1).expand(-1, self.config["num_ws_tex"], -1)

    def planes(self, ws_geo: torch.Tensor, ws_tex: torch.Tensor | None):
        """GET3D's ``get_feature``: (sdf planes, texture planes or None without ``ws_tex``)."""
        tp = self.synthesis.generator.tri_plane_synthesis
        xs, geo = tp.trunk(ws_geo[:, : tp.num_ws_geo])
        tex = None if ws_tex is None else tp.texture(xs, ws_tex[:, : tp.num_ws_tex])
        return geo, tex

    def sdf_deformation(self, sdf_planes: torch.Tensor, ws_geo: torch.Tensor):
        """GET3D's ``get_sdf_deformation_prediction``: SDF (B, V) (positive inside) and bounded deformation
        (B, V, 3) at the grid vertices, with its fix for objects without a surface."""
        gen = self.synthesis.generator
        B = ws_geo.shape[0]
        rest = ws_geo[:, gen.tri_plane_synthesis.num_ws_geo :]
        pos = self.grid_verts.unsqueeze(0).expand(B, -1, -1)
        sdf, deformation = gen.get_sdf_def_prediction(sdf_planes, pos, rest)
        deformation = torch.tanh(deformation) / (self.config["tet_res"] * self.config["deformation_multiplier"])
        sdf = sdf[..., 0]
        with torch.no_grad():
            zero_surface = ((sdf > 0).sum(-1) == 0) | ((sdf < 0).sum(-1) == 0)
        if bool(zero_surface.any()):
            update = torch.zeros_like(sdf[:1])
            update[:, self.center_index] += 1.0 - sdf.min()
            update[:, self.boundary_indices] += -1 - sdf.max()
            new = torch.where(zero_surface[:, None], update.expand_as(sdf), torch.zeros_like(sdf))
            mask = (new == 0).to(sdf.dtype)
            sdf = sdf * mask + new * (1 - mask)
            keep = (~zero_surface)[:, None].to(sdf.dtype)
            sdf = sdf * keep + sdf.detach() * (1 - keep)  # no gradient for the fixed ones
            deformation = deformation * keep[..., None] + deformation.detach() * (1 - keep[..., None])
        return sdf, deformation

    def extract(self, sdf: torch.Tensor, deformation: torch.Tensor):
        """DMTet on the deformed grid, in GET3D's frame: verts, faces, vert_object, face_object."""
        return self.mt(self.grid_verts.unsqueeze(0) + deformation, sdf)

    def texture_rgb(self, tex_planes: torch.Tensor, points: torch.Tensor, obj: torch.Tensor, ws_tex: torch.Tensor):
        """GET3D's texture branch and ``to_rgb`` at ``points`` (N, 3) in GET3D's frame -> raw RGB (N, 3) in [-1, 1]-ish."""
        gen = self.synthesis.generator
        rest = ws_tex[:, gen.tri_plane_synthesis.num_ws_tex :]
        out = points.new_zeros(len(points), 3)
        for b in torch.unique(obj).tolist():
            sel = torch.nonzero(obj == b).squeeze(1)
            feat = gen.get_texture_prediction(tex_planes[b : b + 1], points[sel].unsqueeze(0), rest[b : b + 1])
            rgb = self.synthesis.to_rgb.forward_points(feat, rest[b : b + 1, -1])[0]
            out = out.index_put((sel,), rgb)
        return out

    # ------------------------------------------------------------------ frames
    def to_canonical(self, p: torch.Tensor) -> torch.Tensor:
        return p @ self.axes.t()

    def from_canonical(self, p: torch.Tensor) -> torch.Tensor:
        return p @ self.axes

    @staticmethod
    def rgb_to_colour(rgb: torch.Tensor) -> torch.Tensor:
        return ((rgb + 1.0) * 0.5).clamp(0.0, 1.0)

    # ------------------------------------------------------------------ blinr's generator methods
    def _mesh(self, sdf_planes: torch.Tensor, ws_geo: torch.Tensor) -> PackedMesh:
        sdf, deformation = self.sdf_deformation(sdf_planes, ws_geo)
        v, f, vo, fo = self.extract(sdf, deformation)
        return PackedMesh(self.to_canonical(v), f, vo, fo, None, len(ws_geo))

    def geometry(self, w_s: torch.Tensor) -> PackedMesh:
        """Packed meshes (canonical frame, no colours) of the objects; differentiable in ``w_s``."""
        ws_geo = self.ws_geo(w_s)
        sdf_planes, _ = self.planes(ws_geo, None)
        return self._mesh(sdf_planes, ws_geo)

    def colour_field(self, points: torch.Tensor, obj: torch.Tensor, w_s: torch.Tensor):
        """Colours (N, 3) in [0, 1] at canonical-frame ``points`` of objects ``obj`` as a function of w_T: the
        tri-plane trunk, which depends on w_S only, runs here once, so each call costs the texture skips and
        MLP. The caller holds the result while w_S and the points stay fixed (the colour pre-fit, texture steps)."""
        tp = self.synthesis.generator.tri_plane_synthesis
        xs, _ = tp.trunk(self.ws_geo(w_s)[:, : tp.num_ws_geo])
        p = self.from_canonical(points)

        def colours(w_t: torch.Tensor) -> torch.Tensor:
            ws_tex = self.ws_tex(w_t)
            return self.rgb_to_colour(self.texture_rgb(tp.texture(xs, ws_tex[:, : tp.num_ws_tex]), p, obj, ws_tex))

        return colours

    def colors_at(self, points: torch.Tensor, obj: torch.Tensor, w_s: torch.Tensor, w_t: torch.Tensor) -> torch.Tensor:
        """Colours (N, 3) in [0, 1] at canonical-frame ``points`` of objects ``obj``."""
        return self.colour_field(points, obj, w_s)(w_t)

    def generate(self, w_s: torch.Tensor, w_t: torch.Tensor | None = None) -> PackedMesh:
        """Packed textured meshes (B = len(w_s)), canonical frame; differentiable in ``w_s`` and ``w_t``."""
        w_s = self._rows(w_s)
        if w_t is None:
            return self.geometry(w_s)
        ws_geo, ws_tex = self.ws_geo(w_s), self.ws_tex(w_t)
        sdf_planes, tex_planes = self.planes(ws_geo, ws_tex)
        m = self._mesh(sdf_planes, ws_geo)
        rgb = self.texture_rgb(tex_planes, self.from_canonical(m.verts), m.vert_object, ws_tex)
        m.colors = self.rgb_to_colour(rgb)
        return m

    def at_resolution(self, cells) -> GET3DPrior:
        """The same networks on a Kuhn grid made in code with uniform cells of side ``1 / max(cells)`` over GET3D's
        box (the shipped prior's cell size for the same ``FitConfig.mesh_cells``: its box is 1.0 long). The
        deformation keeps its trained bound. Cached per ``cells``; ``mesh_cells=None`` keeps the checkpoint's grid."""
        n = max(int(c) for c in cells)
        if n < 2:
            raise ValueError(f"cells must be integers >= 2, got {cells}")
        cache = self.__dict__.setdefault("_resolutions", {})
        key = (n, str(self.device))
        if key not in cache:
            H = GET3DPrior.__new__(GET3DPrior)
            nn.Module.__init__(H)
            for name in ("synthesis", "mapping", "mapping_geo"):
                setattr(H, name, getattr(self, name))  # shared, not copied
            H.config = dict(self.config)
            H.meta = {**self.meta, "resampled_grid": f"kuhn:{n}"}
            H._set_grid(kuhn_grid(n, self.config["dmtet_scale"]), self.device)
            H.register_buffer("axes", self.axes.clone(), persistent=False)
            cache[key] = H
        return cache[key]
