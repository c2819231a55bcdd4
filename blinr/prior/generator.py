"""Generator G: GET3D in miniature, fast enough for fitting on a CPU.

- Two mapping networks ``z -> w`` (shape, texture), ``w_avg`` for both, truncation.
- Geometry from ``w_S`` only: an MLP maps ``w_S`` to coefficients of a learned linear SDF basis over
  the vertices of a tet grid (initialised from a PCA of the training SDFs) and of a learned
  deformation basis; the deformation is bounded, ``tanh(d) / grid_res``. DMTet extracts the surface.
- Texture field at the extracted surface points: a part field (position encoding modulated by
  ``w_S``, i.e. GET3D's geometry features) gives soft part weights, and ``w_T`` gives one colour
  per part; RGB = weights @ colours. Changing ``w_T`` never moves a vertex; changing ``w_S`` at a
  fixed ``w_T`` keeps the paint colour.

SDF sign: negative inside. Canonical normalised frame (x forward, y left, z up, largest
half-extent about 0.45); the grid spans x in [-0.5, 0.5], y and z in [-0.25, 0.25].
"""

from __future__ import annotations

import math
import pickle
from collections.abc import Callable
from pathlib import Path

import torch
from torch import nn

from blinr.prior.dmtet import MarchingTets, PackedMesh
from blinr.prior.tetgrid import kuhn_tet_grid

WEIGHTS_PATH = Path(__file__).parent / "weights" / "prior.pt"
MATERIALS_WEIGHTS_PATH = Path(__file__).parent / "weights" / "prior_materials.pt"  # prior spec "materials"

DEFAULT_CONFIG = dict(
    z_dim=32,
    ws_dim=64,
    wt_dim=32,
    map_hidden=128,
    map_layers=4,
    head_hidden=256,
    n_basis=128,
    n_deform=24,
    cells=(32, 16, 16),
    lo=(-0.5, -0.25, -0.25),
    hi=(0.5, 0.25, 0.25),
    trunc=0.05,
    n_parts=7,
    pe_freqs=6,
    seg_hidden=64,
)


def mlp(dims, last_act=False) -> nn.Sequential:
    layers = []
    for i in range(len(dims) - 1):
        layers.append(nn.Linear(dims[i], dims[i + 1]))
        if i < len(dims) - 2 or last_act:
            layers.append(nn.LeakyReLU(0.2))
    return nn.Sequential(*layers)


def posenc(p: torch.Tensor, n_freqs: int, p_waves: torch.Tensor | None = None) -> torch.Tensor:
    """(N, 3 + 6 F) points and their sines and cosines at F octaves; ``p_waves``: the same points as another tensor
    for the waves (:meth:`Generator.colour_rows`)."""
    freqs = (2.0 ** torch.arange(n_freqs, dtype=p.dtype, device=p.device)) * math.pi
    x = (p if p_waves is None else p_waves).unsqueeze(-1) * freqs  # (N, 3, F)
    return torch.cat([p, torch.sin(x).flatten(1), torch.cos(x).flatten(1)], 1)


class _ThreeUses(torch.autograd.Function):
    """Three copies of ``x`` whose gradients are summed as (g0 + g1) + g2: the order autograd sums them in where
    the render (g0), then the position encoding's concatenation (g1), then its waves (g2) use one tensor."""

    @staticmethod
    def forward(ctx, x: torch.Tensor):
        return x.clone(), x.clone(), x.clone()

    @staticmethod
    def backward(ctx, *grads):
        total = None
        for g in grads:
            if g is not None:
                total = g if total is None else total + g
        return total


def _onehot(obj: torch.Tensor, n: int, dtype) -> torch.Tensor:
    return (obj.unsqueeze(1) == torch.arange(n, device=obj.device)).to(dtype)


class _RowsMatmul(torch.autograd.Function):
    """``a[rows] @ b`` for rows ``rows`` (sorted) of an (n, K) matrix ``a``, given as ``a_rows`` = ``a[rows]``, with the
    gradient of ``b`` reduced over all n rows (zeros for the others), as ``a @ b`` reduces it: the same bit for bit
    whichever rows are evaluated (a matmul's sum over fewer rows would round differently)."""

    @staticmethod
    def forward(ctx, a_rows: torch.Tensor, b: torch.Tensor, rows: torch.Tensor, n: int) -> torch.Tensor:
        ctx.save_for_backward(a_rows, b, rows)
        ctx.n = n
        return a_rows @ b

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        a_rows, b, rows = ctx.saved_tensors
        grad_a = grad @ b.t() if ctx.needs_input_grad[0] else None
        grad_b = None
        if ctx.needs_input_grad[1]:
            a = a_rows.new_zeros(ctx.n, a_rows.shape[1]).index_copy_(0, rows, a_rows)
            grad_b = a.t() @ grad.new_zeros(ctx.n, grad.shape[1]).index_copy_(0, rows, grad)
        return grad_a, grad_b, None, None


def _rows_matmul(a: torch.Tensor, b: torch.Tensor, rows: torch.Tensor | None, n: int) -> torch.Tensor:
    """``a @ b``; with ``rows``, ``a`` holds those rows of an (n, K) matrix (:class:`_RowsMatmul`)."""
    return a @ b if rows is None else _RowsMatmul.apply(a, b, rows, n)


class TetGridPrior(nn.Module):
    """What every prior extracting meshes on a tet grid shares: its marching-tets helper ``mt`` follows the
    module to a device, and ``device`` is where its grid (``grid_verts``) is."""

    def _apply(self, fn, *args, **kwargs):
        out = super()._apply(fn, *args, **kwargs)
        self.mt.to(self.grid_verts.device)
        return out

    @property
    def device(self):
        return self.grid_verts.device


class Generator(TetGridPrior):
    pointwise_colours = True  # colour_rows: the colours of some points alone cost less, with the same values

    def __init__(self, config: dict | None = None):
        super().__init__()
        cfg = dict(DEFAULT_CONFIG)
        cfg.update(config or {})
        cfg["cells"], cfg["lo"], cfg["hi"] = tuple(cfg["cells"]), tuple(cfg["lo"]), tuple(cfg["hi"])
        self.config = cfg
        zd, ws, wt, h = cfg["z_dim"], cfg["ws_dim"], cfg["wt_dim"], cfg["map_hidden"]
        self.map_shape = mlp([zd] + [h] * (cfg["map_layers"] - 1) + [ws])
        self.map_texture = mlp([zd] + [h] * (cfg["map_layers"] - 1) + [wt])
        self.register_buffer("w_avg_shape", torch.zeros(ws))
        self.register_buffer("w_avg_texture", torch.zeros(wt))
        self.grid = kuhn_tet_grid(cfg["cells"], cfg["lo"], cfg["hi"])
        V = len(self.grid.verts)
        self.register_buffer("grid_verts", torch.as_tensor(self.grid.verts))
        self.register_buffer("boundary", torch.as_tensor(self.grid.boundary))
        K, Kd = cfg["n_basis"], cfg["n_deform"]
        self.shape_head = mlp([ws, cfg["head_hidden"], cfg["head_hidden"], K + Kd])
        self.sdf_mean = nn.Parameter(torch.full((V,), cfg["trunc"]))
        self.sdf_basis = nn.Parameter(torch.randn(K, V) * 1e-3)
        self.deform_basis = nn.Parameter(torch.zeros(Kd, V * 3))
        self.deform_scale = float(cfg.get("deform_scale") or 1.0 / cfg["cells"][0])  # tanh(d) / grid_res
        sh, P = cfg["seg_hidden"], cfg["n_parts"]
        pe_dim = 3 + 6 * cfg["pe_freqs"]
        self.seg_in = nn.Linear(pe_dim, sh)
        self.seg_film = mlp([ws, 128, 3 * sh])
        self.seg_mid = nn.Linear(sh, sh)
        self.seg_out = nn.Linear(sh, P)
        self.palette_head = mlp([wt, 128, 128, P * 3])
        self.act = nn.LeakyReLU(0.2)
        self.mt = MarchingTets(self.grid)

    # ------------------------------------------------------------------ plumbing
    @property
    def ws_dim(self) -> int:
        return self.config["ws_dim"]

    @property
    def wt_dim(self) -> int:
        return self.config["wt_dim"]

    def truncate(self, w: torch.Tensor, psi: float = 0.7, kind: str | None = None) -> torch.Tensor:
        """``lerp(w_avg, w, psi)``; ``kind`` is 'shape' or 'texture' (default: from the last dim)."""
        if kind is None:
            if self.ws_dim == self.wt_dim:
                raise ValueError("truncate: pass kind='shape' or 'texture'")
            kind = "shape" if w.shape[-1] == self.ws_dim else "texture"
        avg = self.w_avg_shape if kind == "shape" else self.w_avg_texture
        return avg + psi * (w - avg)

    def sample_w(self, n: int, psi: float = 0.7, generator: torch.Generator | None = None):
        """Random (w_S, w_T) from z ~ N(0, I), truncated."""
        zd = self.config["z_dim"]
        zs = torch.randn(n, zd, generator=generator).to(self.device)
        zt = torch.randn(n, zd, generator=generator).to(self.device)
        return self.truncate(self.map_shape(zs), psi, "shape"), self.truncate(self.map_texture(zt), psi, "texture")

    @torch.no_grad()
    def update_w_avg(self, n: int = 10000, seed: int = 0) -> None:
        g = torch.Generator().manual_seed(seed)
        zd = self.config["z_dim"]
        self.w_avg_shape.copy_(self.map_shape(torch.randn(n, zd, generator=g).to(self.device)).mean(0))
        self.w_avg_texture.copy_(self.map_texture(torch.randn(n, zd, generator=g).to(self.device)).mean(0))

    def at_resolution(self, cells: tuple[int, int, int]) -> Generator:
        """A copy of this generator on another tet grid (``cells`` cubes per axis over the same box): the
        same networks, the per-vertex SDF and deformation bases resampled trilinearly, the deformation
        keeping its absolute bound (``config["deform_scale"]``). A coarser grid gives fewer faces (trained
        grid (32, 16, 16): ~10.4 k faces per car; (24, 12, 12): ~5.5 k, surfaces within ~1 % of the car's
        length, docs/benchmarks.md). Cached per ``cells``, device, dtype and weights version (a change of
        this generator's weights makes a new copy); returns ``self`` for its own grid."""
        cells = tuple(int(c) for c in cells)
        if cells == tuple(self.config["cells"]):
            return self
        if len(cells) != 3 or min(cells) < 2:
            raise ValueError(f"cells must be 3 integers >= 2, got {cells}")
        cache = self.__dict__.setdefault("_resolutions", {})
        dtype = self.sdf_basis.dtype
        version = tuple(t._version for t in (*self.parameters(), *self.buffers()))
        key = (cells, str(self.device), dtype, version)
        cache = {k: v for k, v in cache.items() if k[3] == version}  # older weights: stale copies
        self.__dict__["_resolutions"] = cache
        if key not in cache:
            n0 = tuple(c + 1 for c in self.config["cells"])
            n1 = tuple(c + 1 for c in cells)

            def resample(t: torch.Tensor, channels: int = 1) -> torch.Tensor:  # (K, V * channels)
                x = t.reshape(len(t), *n0, channels).permute(0, 4, 1, 2, 3)
                y = nn.functional.interpolate(x, size=n1, mode="trilinear", align_corners=True)
                return y.permute(0, 2, 3, 4, 1).reshape(len(t), -1)

            H = type(self)({**self.config, "cells": cells, "deform_scale": self.deform_scale}).to(self.device, dtype)
            state = {k: v for k, v in self.state_dict().items() if k not in ("grid_verts", "boundary")}
            with torch.no_grad():
                state["sdf_mean"] = resample(self.sdf_mean[None])[0]
                state["sdf_basis"] = resample(self.sdf_basis)
                state["deform_basis"] = resample(self.deform_basis, 3)
            H.load_state_dict(state, strict=False)
            H.meta = {**getattr(self, "meta", {}), "resampled_from": list(self.config["cells"])}
            cache[key] = H.eval().requires_grad_(False)
        return cache[key]

    # ------------------------------------------------------------------ geometry (w_S only)
    def shape_coeffs(self, w_s: torch.Tensor):
        c = self.shape_head(w_s)
        K = self.config["n_basis"]
        return c[:, :K], c[:, K:]

    def sdf_grid(self, w_s: torch.Tensor, coeffs=None) -> torch.Tensor:
        """SDF (B, V) at the tet grid vertices (normalised units, negative inside)."""
        c, _ = coeffs if coeffs is not None else self.shape_coeffs(w_s)
        return self.sdf_mean + c @ self.sdf_basis

    def grid_positions(self, w_s: torch.Tensor, coeffs=None) -> torch.Tensor:
        """Deformed grid vertex positions (B, V, 3)."""
        _, d = coeffs if coeffs is not None else self.shape_coeffs(w_s)
        off = torch.tanh(d @ self.deform_basis).view(len(w_s), -1, 3) * self.deform_scale
        return self.grid_verts + off

    def geometry(self, w_s: torch.Tensor) -> PackedMesh:
        coeffs = self.shape_coeffs(w_s)
        sdf = self.sdf_grid(w_s, coeffs)
        sdf = torch.where(self.boundary, sdf.detach().abs().clamp(min=1e-3), sdf)  # closed: outside at the box
        return self.mt(self.grid_positions(w_s, coeffs), sdf)

    # ------------------------------------------------------------------ texture field
    def specular_field(self, points: torch.Tensor, obj: torch.Tensor,
                       w_s: torch.Tensor) -> Callable[[torch.Tensor], torch.Tensor] | None:
        """Specular weights (N, 1) at ``points`` of objects ``obj`` as a function of w_T: the soft part weights
        times :data:`blinr.prior.procedural.PART_SPECULAR` (w_T does not change them); None without a part field
        over those parts."""
        from blinr.prior.procedural import PART_SPECULAR

        if not has_part_field(self):
            return None
        weights = torch.softmax(self.part_logits(points, obj, w_s), -1)
        spec = weights @ torch.tensor(PART_SPECULAR, dtype=weights.dtype, device=weights.device)[:, None]
        return lambda w_t: spec

    def part_logits(self, points: torch.Tensor, obj: torch.Tensor, w_s: torch.Tensor) -> torch.Tensor:
        """Part logits (N, P) at points (N, 3) of objects ``obj`` (N,) given their w_S (B, Ds)."""
        return self._part_logits(posenc(points, self.config["pe_freqs"]), obj, w_s)

    def _part_logits(self, pe: torch.Tensor, obj: torch.Tensor, w_s: torch.Tensor,
                     rows: torch.Tensor | None = None) -> torch.Tensor:
        """:meth:`part_logits` from the points' position encoding ``pe`` (N, E) of objects ``obj`` (N,); with ``rows``
        (sorted indices) ``pe`` holds those points' rows only, and the result too, with the same values and
        gradients bit for bit (:class:`_RowsMatmul`)."""
        sh, n = self.config["seg_hidden"], len(obj)
        film = self.seg_film(w_s)  # (B, 3 sh)
        b1, s2, b2 = film[:, :sh], film[:, sh : 2 * sh], film[:, 2 * sh :]
        if rows is not None:
            obj = obj.index_select(0, rows)
        onehot = _onehot(obj, len(w_s), pe.dtype)  # per-object gathers as matmuls (fast backward on CPU)
        if rows is None:
            g1, g2, g3 = onehot @ b1, onehot @ s2, onehot @ b2
        else:  # one matmul for the three (each sum has one non-zero term: the same values; columns reduce alike)
            g1, g2, g3 = _RowsMatmul.apply(onehot, film, rows, n).split(sh, 1)
        h = self.act(self.seg_in(pe) + g1)
        h = self.act(self.seg_mid(h) * (1 + g2) + g3)
        return self.seg_out(h)

    def palette(self, w_t: torch.Tensor) -> torch.Tensor:
        """One RGB per part (B, P, 3) in [0, 1], from w_T only."""
        return torch.sigmoid(self.palette_head(w_t)).view(len(w_t), self.config["n_parts"], 3)

    def _colour_field(self, pe: torch.Tensor, obj: torch.Tensor, w_s: torch.Tensor,
                      rows: torch.Tensor | None = None) -> Callable[[torch.Tensor], torch.Tensor]:
        n = len(obj)
        weights = torch.softmax(self._part_logits(pe, obj, w_s, rows), -1)  # (N, P)
        onehot = _onehot(obj if rows is None else obj.index_select(0, rows), len(w_s), pe.dtype)
        # sum_p weights[n, p] * pal[obj[n], p, :] as one matmul over (object, part) pairs
        mix = (onehot.unsqueeze(2) * weights.unsqueeze(1)).flatten(1)
        return lambda w_t: _rows_matmul(mix, self.palette(w_t).flatten(0, 1), rows, n)

    def colour_field(self, points: torch.Tensor, obj: torch.Tensor, w_s: torch.Tensor) -> Callable[[torch.Tensor], torch.Tensor]:
        """Colours at ``points`` (N, 3) of objects ``obj`` as a function of w_T (B, Dt) -> (N, 3): the part
        weights, which depend on w_S and the points only, are computed here once. The caller holds the result
        while w_S and the points stay fixed (the colour pre-fit, texture-only steps)."""
        return self._colour_field(posenc(points, self.config["pe_freqs"]), obj, w_s)

    def colors_at(self, points, obj, w_s, w_t) -> torch.Tensor:
        """Colours (N, 3) at ``points`` of objects ``obj`` (:meth:`colour_field` evaluated once)."""
        return self.colour_field(points, obj, w_s)(w_t)

    def colour_rows(self, points: torch.Tensor, obj: torch.Tensor, w_s: torch.Tensor,
                    w_t: torch.Tensor) -> tuple[torch.Tensor, Callable[[torch.Tensor], torch.Tensor]]:
        """:meth:`colors_at` of chosen points only: ``(points_out, f)``, ``f(rows)`` (sorted indices (U,)) -> colours
        (U, 3). The caller uses ``points_out`` (the same values) instead of ``points`` from here on: its gradient and
        the field's are summed as autograd sums them for ``points`` used by the caller and by :meth:`colors_at`,
        so values and gradients are the same bit for bit (:class:`_ThreeUses`)."""
        points_out, p_cat, p_waves = _ThreeUses.apply(points)

        def f(rows: torch.Tensor) -> torch.Tensor:
            pe = posenc(p_cat.index_select(0, rows), self.config["pe_freqs"], p_waves.index_select(0, rows))
            return self._colour_field(pe, obj, w_s, rows)(w_t)

        return points_out, f

    # ------------------------------------------------------------------ everything
    def generate(self, w_s: torch.Tensor, w_t: torch.Tensor | None = None) -> PackedMesh:
        """Packed textured meshes of the objects (B = len(w_s)); differentiable w.r.t. w_s and w_t."""
        if w_s.dim() == 1:
            w_s = w_s.unsqueeze(0)
        if w_t is not None and w_t.dim() == 1:
            w_t = w_t.unsqueeze(0)
        m = self.geometry(w_s)
        if w_t is not None:
            m.colors = self.colors_at(m.verts, m.vert_object, w_s, w_t)
        return m


def save_weights(G: Generator, path, meta: dict | None = None) -> Path:
    """Weights in float16 (the package ships them), with the config and a metadata dict."""
    import io

    from blinr.io import atomic_write_bytes

    state = {k: (v.half() if v.is_floating_point() and k not in ("grid_verts",) else v) for k, v in G.state_dict().items()}
    state = {k: v for k, v in state.items() if k not in ("grid_verts", "boundary")}  # rebuilt from the config
    buf = io.BytesIO()
    torch.save({"config": G.config, "state": state, "meta": meta or {}}, buf)
    return atomic_write_bytes(path, buf.getvalue())


def has_part_field(G) -> bool:
    """Whether prior ``G`` has a part field over the procedural cars' parts (:data:`blinr.prior.procedural.PARTS`):
    ``part_logits`` and ``config["n_parts"]`` equal to their number (blinr's own priors; GET3D has none)."""
    from blinr.prior.procedural import PARTS

    config = getattr(G, "config", None)
    return hasattr(G, "part_logits") and isinstance(config, dict) and config.get("n_parts") == len(PARTS)


def generator_class(config: dict) -> type:
    """The class of a prior file's config: :class:`Generator`, or with material slots (``n_slots``, the
    ``materials`` recipe) :class:`blinr.prior.material_generator.MaterialGenerator`."""
    if isinstance(config, dict) and config.get("n_slots"):
        from blinr.prior.material_generator import MaterialGenerator

        return MaterialGenerator
    return Generator


def load_prior(device="cpu", path=None) -> Generator:
    path = Path(path) if path is not None else WEIGHTS_PATH
    if not path.exists():
        raise FileNotFoundError(f"no prior weights at {path}; train them with `blinr prior train`")
    try:  # data only: tensors and plain containers, never code (a prior file is a file users hand us)
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError) as exc:
        raise ValueError(f"{path}: not a blinr prior file ({exc})") from None
    if not isinstance(ck, dict) or not {"config", "state"} <= set(ck):
        raise ValueError(f"{path}: not a blinr prior file (fields 'config' and 'state' expected)")
    G = generator_class(ck["config"])(ck["config"])
    missing, unexpected = G.load_state_dict({k: v.float() for k, v in ck["state"].items()}, strict=False)
    missing = [k for k in missing if k not in ("grid_verts", "boundary")]
    if missing or unexpected:
        raise RuntimeError(f"prior weights {path}: missing {missing}, unexpected {unexpected}")
    G.meta = ck.get("meta", {})
    return G.to(device).eval().requires_grad_(False)
