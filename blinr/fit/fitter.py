"""The inverse-rendering fitter: refine each detection's pose, scale and latents by rendering
all objects of a frame together and comparing them with the photos (paper sections 3.1-3.2).

Entry point: :func:`fit_frame` (one frame, all its cameras, one batched forward per step).

Parameters per object (optimised by Adam, one parameter group each, learning rates from the
schedule, :mod:`blinr.fit.schedule`): ``texture`` w_T, ``shape`` w_S, ``scale`` log s, ``rotation``
yaw (or an so(3) vector with ``rotation="so3"``), and the translation. With ``translation="ray"``
(default) the centre is expressed in the object's primary camera (the one it covers most pixels
of): ``depth`` is the log distance along the camera ray (relative steps: depth errors of camera
detectors grow with range) and ``translation`` the two lateral offsets in metres at the initial
depth; ``translation="world"`` optimises world xyz in metres (the reference code's choice).

Initialisation from a detection BOX7: centre, heading, scale = max(l, w, h) / 0.9 (the prior's
cars have largest half-extent ~0.45 in the normalised frame; world = scale x canonical);
latents per REFERENCE section 2: w_S = truncate(map_shape(-0.1 * 1)), w_T = truncate(map_texture(+0.1 * 1)),
psi 0.7 (``latent_init="avg"`` starts from the average latents instead).
"""

from __future__ import annotations

import contextlib
import copy
import logging
import math
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from blinr.datasets.types import Detection, Frame
from blinr.fit.appearance import prefit_texture, robust_colour_loss, to_colour_space
from blinr.fit.best import BestIterate, objective
from blinr.fit.light import SunSky, make_light, part_specular
from blinr.fit.losses import embedding_regulariser, masked_rgb_l2
from blinr.fit.perceptual import PERCEPTUAL, find_vgg16_weights, make_perceptual
from blinr.fit.render import ViewSet, build_views, end_on_angle, render_views, so3_exp, yaw_matrix
from blinr.fit.schedule import GROUPS, make_schedule
from blinr.fit.schedule import PRESETS as SCHEDULES
from blinr.frames import wrap_angle
from blinr.scene import Camera

log = logging.getLogger(__name__)

CANONICAL_EXTENT = 0.9  # the prior's cars: largest half-extent ~0.45 (docs/architecture.md)


class FitInputError(ValueError):
    """Unusable input to :func:`fit_frame` (the message names the file or field)."""


@dataclass
class FitConfig:
    """Everything that steers a fit; the defaults are what ``blinr track`` uses.

    Schedule: ``preset`` (``blinr``, ``paper``, ``reference``, ``none``), ``repeat`` (each step
    repeated), ``steps`` (length of ``none``), ``lr`` (per-group overrides).
    Loss: ``w_rgb`` x masked RGB L2 (Eq. 3) + ``w_perc`` x perceptual (Eq. 4, metric ``perceptual``:
    ``gradpyr`` offline default, ``lpips`` with ImageNet VGG16 weights from ``vgg_weights`` /
    ``$BLINR_VGG16_WEIGHTS`` / torchvision's cache, ``auto`` = lpips when found, or ``random_vgg``,
    ``randconv``, ``ssim``, ``l2``) + ``w_embed_shape`` / ``w_embed_texture`` x Eq. 9 with ``alpha``
    + ``w_colour`` x the robust colour loss (:func:`blinr.fit.appearance.robust_colour_loss`, in the
    schedule's texture steps; the default schedule has none).
    Appearance: before the schedule, the colour pre-fit (:func:`blinr.fit.appearance.prefit_texture`)
    moves w_T for ``prefit_iters`` Adam iterations at ``prefit_lr`` to the photo's colours on the raster of
    the initial pose: per pixel a Charbonnier penalty (``colour_eps``) on the distance in ``colour_space``
    (``lab``: Delta E / 100) plus ``w_quantile`` x the distance between the sorted colours of render and
    photo per view (their colour distributions), with Eq. 9 at ``w_embed_texture``. ``prefit_iters`` 0:
    no pre-fit (sessions 1-4).
    ``min_visible_px``: objects with fewer own pixels (working resolution) in all views at the first
    step are not refined (reported unfitted, "occluded"). ``min_rotation_px``: the heading of objects
    whose projected box is smaller than this (larger side, source pixels) is kept from the detection
    (measured on nuScenes: refining it from fewer pixels makes it worse); nor of objects truncated by the
    image border (``rotation_untruncated``) or seen more than ``rotation_max_view_deg`` from end-on (None:
    any angle), where the outline hardly depends on the heading (:func:`heading_observable`).
    ``w_anchor`` > 0 adds a Gaussian prior of the detector's errors, 0.5 w ((log d/d0 / sigma_d)^2 + (log s/s0 / scale_sigma)^2),
    sigma_d = depth_sigma_abs / range + depth_sigma_rel (relative), so that a change of apparent size is
    shared between depth and scale by their uncertainties (the image alone cannot tell them apart).
    Rendering: ``patch_size`` (working resolution of each object-centred patch), ``pad_frac`` /
    ``pad_image_frac`` (window padding), ``background`` (``photo``: renders are composited over the
    photo patch, ``black``), ``shading`` (Lambert blend), ``light`` (``sun_sky``: one sun and sky per frame and a gain
    per camera, fitted in the colour pre-fit at ``light_lr``, :mod:`blinr.fit.light`; ``sun_sky_grey``: the same with
    one intensity, not a colour, per sun, sky and ground; ``none``: the albedo).
    ``labels``: detection classes fitted
    (others are returned unfitted). ``size_from``: ``detection`` (refined size = detection size x
    s / s0) or ``mesh`` (generated mesh's extent x s). ``flip_test``: also try yaw + pi at the start
    and keep the better of the two per object. ``mesh_cells``: tet grid the prior's surface is
    extracted on while fitting (None: the prior's own, (32, 16, 16) shipped). The default (24, 12, 12)
    has ~5.4 k faces per car instead of ~10.2 k (held-out Chamfer 0.99 % vs 0.88 % of the length) and
    halves the step time (docs/benchmarks.md; :meth:`blinr.prior.generator.Generator.at_resolution`).
    ``patch_dir``: write the rendered/photo/mask patches
    as PNG there.
    """

    preset: str = "blinr"
    repeat: int = 1
    steps: int | None = None
    lr: dict[str, float] = field(default_factory=dict)
    rotation: str = "yaw"
    translation: str = "ray"
    perceptual: str = "gradpyr"
    vgg_weights: str | None = None
    w_rgb: float = 2.0
    w_perc: float = 10.0
    w_colour: float = 4.0
    w_embed_shape: float = 3.0
    w_embed_texture: float = 0.1
    prefit_iters: int = 80
    prefit_lr: float = 0.3
    colour_eps: float = 0.1
    colour_space: str = "lab"
    w_quantile: float = 1.0
    alpha: float = 0.7
    patch_size: int = 96
    pad_frac: float = 0.15
    pad_image_frac: float = 0.005
    min_px: float = 6.0
    min_visible_px: float = 24.0
    min_rotation_px: float = 400.0
    rotation_max_view_deg: float | None = 30.0
    rotation_untruncated: bool = True
    w_anchor: float = 0.0
    depth_sigma_abs: float = 0.2
    depth_sigma_rel: float = 0.05
    scale_sigma: float = 0.07
    background: str = "plate"
    shading: float = 0.0
    light: str = "none"
    light_lr: float = 0.05
    cull_backfaces: bool = True
    latent_init: str = "reference"
    labels: tuple[str, ...] = ("car",)
    size_from: str = "detection"
    mesh_cells: tuple[int, int, int] | None = (24, 12, 12)
    flip_test: bool = False
    patch_dir: str | None = None
    seed: int = 0
    device: str = "cpu"

    def __post_init__(self) -> None:
        _check_scalar_types(self)
        if isinstance(self.labels, str):
            self.labels = (self.labels,)
        self.labels = tuple(self.labels)
        for name, allowed in (
            ("rotation", ("yaw", "so3")), ("translation", ("ray", "world")), ("background", ("plate", "photo", "black")),
            ("latent_init", ("reference", "avg")), ("size_from", ("detection", "mesh")), ("preset", SCHEDULES),
            ("perceptual", (*PERCEPTUAL, "auto")), ("colour_space", ("lab", "rgb")),
            ("light", ("none", "sun_sky", "sun_sky_grey")),
        ):
            if getattr(self, name) not in allowed:
                raise ValueError(f"FitConfig.{name} must be one of {allowed}, got {getattr(self, name)!r}")
        if self.light != "none" and self.shading > 0:
            raise ValueError(f"FitConfig.shading must be 0 with light={self.light!r} (the light shades), got {self.shading!r}")
        if self.patch_size < 16:
            raise ValueError(f"FitConfig.patch_size must be >= 16, got {self.patch_size}")
        bad = set(self.lr) - set(GROUPS)
        if bad:
            raise ValueError(f"FitConfig.lr: unknown groups {sorted(bad)} (have {GROUPS})")
        if self.perceptual == "lpips" and find_vgg16_weights(self.vgg_weights) is None:
            raise FileNotFoundError(
                f"FitConfig.perceptual 'lpips' needs ImageNet VGG16 weights: none at vgg_weights={self.vgg_weights!r}, "
                "$BLINR_VGG16_WEIGHTS or torchvision's cache (use perceptual='auto' to fall back to 'gradpyr')"
            )
        if self.rotation_max_view_deg is not None and not 0.0 <= self.rotation_max_view_deg <= 90.0:
            raise ValueError(f"FitConfig.rotation_max_view_deg must be None or in [0, 90], got {self.rotation_max_view_deg!r}")
        if self.mesh_cells is not None:
            cells = tuple(self.mesh_cells)
            if len(cells) != 3 or not all(isinstance(c, int) and c >= 2 for c in cells):
                raise ValueError(f"FitConfig.mesh_cells must be 3 integers >= 2 or None, got {self.mesh_cells!r}")
            self.mesh_cells = cells


@dataclass
class FitResult:
    """The fit of one detection (``detection_index`` into the list given to :func:`fit_frame`).

    ``fitted`` False: the detection was not optimised (``skip_reason`` says why); ``box`` is then
    the detection's box and the latents/embedding are None. Otherwise: ``box`` the refined BOX7
    in the world, ``scale`` (world = scale x canonical), ``w_shape`` / ``w_texture`` the latents,
    ``embedding`` = concat(w_shape, w_texture) (what the tracker compares), ``losses`` the object's
    total loss before each step (under that step's objective) plus the loss of the returned parameters under the
    final step's objective (len = steps + 1); the fit returns its best iterate under that objective (the schedule's
    start, a step with the final objective, or the last parameters; :mod:`blinr.fit.best`): ``best_step`` says which
    (0: the start, k: before step k, steps: the last), ``start_loss`` is the start's loss under that objective, so
    ``losses[-1] <= start_loss``; ``loss_terms`` per term (a term that was off at a step is None there; a term off at
    every step is left out),
    ``camera`` the primary camera (largest visible area) and ``cameras`` all cameras it was fitted
    in; ``patch_render`` (S, S, 3) float render over black, ``patch_mask`` (S, S) bool its own
    instance mask (after occlusion), ``patch_photo`` (S, S, 3) the same window of the photo, and
    ``patch_box`` that window (x0, y0, x1, y1, source pixels) in ``camera``; ``patch_paths`` if
    written; ``stage_renders`` the same window rendered over the photo after each optimisation stage (``stage_labels``:
    "init", "colour pre-fit", then what each run of schedule steps moved; the last is the final render)."""

    detection_index: int
    box_init: np.ndarray
    box: np.ndarray
    label: str
    score: float
    fitted: bool = True
    skip_reason: str = ""
    scale: float | None = None
    w_shape: np.ndarray | None = None
    w_texture: np.ndarray | None = None
    embedding: np.ndarray | None = None
    losses: list[float] = field(default_factory=list)
    loss_terms: dict[str, list[float | None]] = field(default_factory=dict)
    best_step: int | None = None
    start_loss: float | None = None
    camera: str | None = None
    cameras: list[str] = field(default_factory=list)
    patch_box: np.ndarray | None = None
    patch_render: np.ndarray | None = None
    patch_mask: np.ndarray | None = None
    patch_photo: np.ndarray | None = None
    patch_paths: dict[str, str] = field(default_factory=dict)
    stage_labels: list[str] = field(default_factory=list)
    stage_renders: list[np.ndarray] = field(default_factory=list)


# ------------------------------------------------------------------------------------------ inputs


def load_image(path) -> np.ndarray:
    """RGB float32 (H, W, 3) in [0, 1]; FitInputError naming the file if missing or unreadable."""
    from PIL import Image, UnidentifiedImageError

    p = Path(path)
    if not p.is_file():
        raise FitInputError(f"camera image not found: {p}")
    try:
        with Image.open(p) as im:
            arr = np.asarray(im.convert("RGB"), dtype=np.float32) / 255.0
    except (UnidentifiedImageError, OSError, ValueError) as e:
        raise FitInputError(f"camera image unreadable (corrupt or not an image): {p}: {e}") from e
    return arr


def _check_image(name: str, img, cam) -> torch.Tensor:
    a = np.asarray(img)
    where = f"images[{name!r}]" + (f" ({cam.image_path})" if cam.image_path else "")
    if a.ndim != 3 or a.shape[2] not in (3, 4):
        raise FitInputError(f"{where}: expected an (H, W, 3) RGB image, got shape {a.shape}")
    if a.shape[:2] != (cam.height, cam.width):
        raise FitInputError(f"{where}: image is {a.shape[1]}x{a.shape[0]} but the camera says {cam.width}x{cam.height}")
    a = a[..., :3]
    if a.dtype == np.uint8:
        a = a.astype(np.float32) / 255.0
    a = np.asarray(a, dtype=np.float32)
    if not np.isfinite(a).all():
        raise FitInputError(f"{where}: image holds NaN or infinite values")
    return torch.from_numpy(np.clip(a, 0.0, 1.0))


def _check_detection(i: int, d: Detection) -> str:
    b = np.asarray(d.box, dtype=float)
    if b.shape != (7,):
        return f"detection {i}: box must be 7 numbers (x, y, z, l, w, h, yaw), got shape {b.shape}"
    if not np.isfinite(b).all():
        return f"detection {i}: box holds NaN or infinite values {b.tolist()}"
    if (b[3:6] <= 0).any():
        return f"detection {i}: box size (l, w, h) must be positive, got {b[3:6].tolist()}"
    return ""


# ------------------------------------------------------------------------------------------ latents


def _z_dim(G, which: str) -> int:
    cfg = getattr(G, "config", None)
    if isinstance(cfg, dict) and "z_dim" in cfg:
        return int(cfg["z_dim"])
    for name in (f"z_dim_{which}", f"{which}_z_dim", "z_dim"):
        if hasattr(G, name):
            return int(getattr(G, name))
    net = getattr(G, f"map_{which}")
    for p in (net.parameters() if hasattr(net, "parameters") else []):
        if p.dim() == 2:
            return int(p.shape[1])
    raise AttributeError(f"prior has no z dimension for {which!r}")


def initial_latents(G, n: int, mode: str = "reference") -> tuple[torch.Tensor, torch.Tensor]:
    """(n, Ds), (n, Dt) starting latents (REFERENCE section 2, or the average latents)."""
    ws_avg = torch.as_tensor(G.w_avg_shape).float().reshape(-1)
    wt_avg = torch.as_tensor(G.w_avg_texture).float().reshape(-1)
    if mode == "avg":
        return ws_avg.expand(n, -1).clone(), wt_avg.expand(n, -1).clone()
    with torch.no_grad():
        zs = -0.1 * torch.ones(1, _z_dim(G, "shape"))
        zt = 0.1 * torch.ones(1, _z_dim(G, "texture"))
        ws = G.truncate(G.map_shape(zs), psi=0.7, kind="shape").reshape(1, -1)
        wt = G.truncate(G.map_texture(zt), psi=0.7, kind="texture").reshape(1, -1)
    return ws.expand(n, -1).clone().float(), wt.expand(n, -1).clone().float()


# ------------------------------------------------------------------------------------------ fitting


class _Objects:
    """The optimised parameters of the fitted objects and their mapping to R, t, s."""

    def __init__(self, boxes: np.ndarray, primary_T: np.ndarray, ws: torch.Tensor, wt: torch.Tensor, cfg: FitConfig):
        n = len(boxes)
        self.cfg = cfg
        b = torch.tensor(boxes, dtype=torch.float32)
        self.s0 = b[:, 3:6].amax(1) / CANONICAL_EXTENT
        self.params: dict[str, torch.Tensor] = {
            "texture": wt.clone(),
            "shape": ws.clone(),
            "scale": torch.zeros(n),
        }
        if cfg.rotation == "yaw":
            self.params["rotation"] = b[:, 6].clone()
        else:
            self.params["rotation"] = torch.stack([torch.zeros(n), torch.zeros(n), b[:, 6]], 1)
        if cfg.translation == "world":
            self.t0 = b[:, :3].clone()
            self.params["translation"] = torch.zeros(n, 3)
        else:
            T = torch.tensor(primary_T, dtype=torch.float32)  # (n, 4, 4) world -> primary camera
            self.R_cw = T[:, :3, :3].transpose(1, 2)
            self.c_w = -(self.R_cw @ T[:, :3, 3:])[..., 0]
            pc = (T[:, :3, :3] @ b[:, :3, None])[..., 0] + T[:, :3, 3]
            self.z0 = pc[:, 2]
            self.uv0 = pc[:, :2] / self.z0[:, None]
            self.params["translation"] = torch.zeros(n, 2)
            self.params["depth"] = torch.zeros(n)
            self.sigma_depth = cfg.depth_sigma_abs / pc.norm(dim=1).clamp_min(1.0) + cfg.depth_sigma_rel
        for p in self.params.values():
            p.requires_grad_(False)

    def pose(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        p = self.params
        R = yaw_matrix(p["rotation"]) if self.cfg.rotation == "yaw" else so3_exp(p["rotation"])
        if self.cfg.translation == "world":
            t = self.t0 + p["translation"]
        else:
            z = self.z0 * torch.exp(p["depth"])
            xy = z[:, None] * (self.uv0 + p["translation"] / self.z0[:, None])
            pc = torch.cat([xy, z[:, None]], 1)
            t = (self.R_cw @ pc[..., None])[..., 0] + self.c_w
        s = self.s0 * torch.exp(p["scale"])
        return R, t, s

    def yaw(self) -> torch.Tensor:
        r = self.params["rotation"]
        if self.cfg.rotation == "yaw":
            return r
        R = so3_exp(r)
        return torch.atan2(R[:, 1, 0], R[:, 0, 0])


def _metric_target(metric, photo: torch.Tensor, layers, cache: dict):
    if not hasattr(metric, "target"):
        return photo
    key = tuple(layers)
    if key not in cache:
        with torch.no_grad():
            cache[key] = metric.target(photo, layers)
    return cache[key]


def _photo_in_space(photo: torch.Tensor, space: str, cache: dict) -> torch.Tensor:
    """The photo patches in the colour loss's space (:func:`blinr.fit.appearance.to_colour_space`), once per fit."""
    key = ("photo_in_space", space)
    if key not in cache:
        with torch.no_grad():
            cache[key] = to_colour_space(photo, space, 1)
    return cache[key]


def reindex_views(vs: ViewSet, keep: list[int], cams: list[Camera]) -> tuple[torch.Tensor, dict[int, int], np.ndarray]:
    """Renumber the views' objects to the ``keep`` list (in place) and return the object of each view
    (V,), each object's primary view (the one with the largest visible area) and its world -> primary
    camera transform (n, 4, 4)."""
    remap = {k: j for j, k in enumerate(keep)}
    for v in vs.views:
        v.obj, v.draw = remap[v.obj], [remap[j] for j in v.draw]
    vs.pairs = [(remap[o], c) for o, c in vs.pairs]
    obj_of_view = torch.tensor([v.obj for v in vs.views], dtype=torch.long)
    primary: dict[int, int] = {}
    for vi, v in enumerate(vs.views):
        if v.obj not in primary or v.visible_px > vs.views[primary[v.obj]].visible_px:
            primary[v.obj] = vi
    primary_T = np.stack([cams[vs.views[primary[j]].cam].T_world_to_cam for j in range(len(keep))])
    return obj_of_view, primary, primary_T


def _check_scalar_types(cfg: FitConfig) -> None:
    """Numbers and flags of a FitConfig have their declared type (an int passes for a float)."""
    import dataclasses

    for f in dataclasses.fields(cfg):
        kind = f.type.split(" | ")[0]
        value = getattr(cfg, f.name)
        if value is None and "None" in f.type:
            continue
        ok = {
            "float": isinstance(value, (int, float)) and not isinstance(value, bool),
            "int": isinstance(value, int) and not isinstance(value, bool),
            "bool": isinstance(value, bool),
            "str": isinstance(value, str),
        }.get(kind, True)
        if not ok:
            raise ValueError(f"FitConfig.{f.name} must be {f.type}, got {value!r}")


def heading_observable(extent: torch.Tensor, views: list, cams: list[Camera], boxes: np.ndarray, cfg: FitConfig) -> torch.Tensor:
    """(n,) bool: objects whose heading is refined. Kept from the detection: projected boxes smaller than
    ``min_rotation_px`` (larger side, pixels, over all views); and, in the object's primary ``views``,
    truncated by the image border (``rotation_untruncated``) or seen more than ``rotation_max_view_deg``
    from end-on (:func:`blinr.fit.render.end_on_angle`: broadside, a turn barely changes the outline)."""
    ok = extent >= cfg.min_rotation_px
    max_angle = math.inf if cfg.rotation_max_view_deg is None else math.radians(cfg.rotation_max_view_deg)
    for j, v in enumerate(views):
        if (cfg.rotation_untruncated and v.inside_frac < 0.999) or end_on_angle(cams[v.cam], boxes[j]) > max_angle:
            ok[j] = False
    return ok


def _generate(G, objs: _Objects, step, cache: dict):
    """G.generate, reusing the extracted geometry and its colour field (``G.colour_field``) while w_S is frozen
    (texture-only and pose-only steps), and the colours too while w_T is frozen as well. Where w_S moves, a prior
    with ``pointwise_colours`` gives them as a field (``G.colour_rows``, :func:`blinr.fit.render._with_colours`):
    evaluated at the drawn vertices only, the same colours and gradients."""
    ws, wt = objs.params["shape"], objs.params["texture"]
    if step is None or "shape" in step.groups or not (hasattr(G, "geometry") and hasattr(G, "colour_field")):
        cache.pop("geometry", None)
        if not getattr(G, "pointwise_colours", False):
            return G.generate(ws, wt)
        m = G.geometry(ws)  # the colours as a field: the render evaluates it at the vertices it draws only
        m.verts, m.colors = G.colour_rows(m.verts, m.vert_object, ws, wt)
        return m
    geo = cache.get("geometry")
    if geo is None or not torch.equal(cache["geometry_ws"], ws.detach()):
        with torch.no_grad():
            geo = G.geometry(ws)
        cache["geometry"], cache["geometry_ws"] = geo, ws.detach().clone()
        cache.pop("colors", None)
    if cache.get("colour_field_of") is not geo:
        with torch.no_grad():  # w_S and the weights are frozen: only w_T needs gradients
            cache["colour_field"], cache["colour_field_of"] = G.colour_field(geo.verts, geo.vert_object, ws), geo
    m = copy.copy(geo)
    if "texture" in step.groups:
        m.colors = cache["colour_field"](wt)
        cache.pop("colors", None)
    else:
        if "colors" not in cache or not torch.equal(cache["colors_wt"], wt.detach()):
            with torch.no_grad():
                cache["colors"] = cache["colour_field"](wt)
            cache["colors_wt"] = wt.detach().clone()
        m.colors = cache["colors"]
    return m


def stage_label(groups: frozenset[str]) -> str:
    """A person's name for what a run of schedule steps moved: "shape+scale+pose", "scale+pose", "texture"..."""
    names = {"texture": "texture", "shape": "shape", "scale": "scale", "rotation": "pose", "translation": "pose", "depth": "pose"}
    return "+".join(dict.fromkeys(names[g] for g in GROUPS if g in groups)) or "none"


def prefit_options(cfg: FitConfig) -> dict:
    """The keyword arguments of :func:`blinr.fit.appearance.prefit_texture` that ``cfg`` sets."""
    return dict(iters=cfg.prefit_iters, lr=cfg.prefit_lr, w_reg=cfg.w_embed_texture, alpha=cfg.alpha, eps=cfg.colour_eps,
                space=cfg.colour_space, w_quantile=cfg.w_quantile)


@contextlib.contextmanager
def deterministic_torch() -> Iterator[None]:
    """torch's deterministic algorithms while inside (the previous setting is restored after).

    With more than one intra-op thread, the backward of indexing (``index_put_`` with ``accumulate``, e.g. of
    ``verts[faces]``) adds float32 values in parallel with atomics, in an order that changes from run to run:
    the same fit differed in the last bits between identical runs, so a resumed run was not byte-identical to
    an uninterrupted one. The deterministic kernels add in a fixed order. ``warn_only``: an op without a
    deterministic kernel warns instead of failing; uninitialised memory is not filled with NaN (no cost)."""
    import torch.utils.deterministic as tud

    before = (torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled())
    fill = tud.fill_uninitialized_memory
    torch.use_deterministic_algorithms(True, warn_only=True)
    tud.fill_uninitialized_memory = False
    try:
        yield
    finally:
        tud.fill_uninitialized_memory = fill
        torch.use_deterministic_algorithms(before[0], warn_only=before[1])


@dataclass
class FitTimings:
    """Wall-clock seconds of one :func:`fit_frame` call: ``setup`` (checks, images, views, prior, latents),
    ``steps`` (one per Adam step: forward + backward + update), ``final`` (last evaluation, patches), and
    inside those the time spent in ``generate`` / ``render`` / ``perceptual``; ``views``, ``objects``."""

    setup: float = 0.0
    steps: list[float] = field(default_factory=list)
    final: float = 0.0
    generate: float = 0.0
    render: float = 0.0
    perceptual: float = 0.0
    views: int = 0
    objects: int = 0


class FrameFits(list):
    """What :func:`fit_frame` returns: the list of :class:`FitResult` (one per detection, in order) with the
    call's :class:`FitTimings` as ``timings`` (and with ``FitConfig.light`` the fitted light as ``light``)."""

    def __init__(self, results=(), timings: FitTimings | None = None):
        super().__init__(results)
        self.timings = timings or FitTimings()
        self.light: dict | None = None  # FitConfig.light: the frame's fitted light (SunSky.summary)


@dataclass
class FitProblem:
    """One frame's fit between its phases: :func:`prepare_fit` builds it, :func:`optimise` moves ``objs``,
    :func:`collect` writes the fitted objects into ``results``. ``keep[j]`` indexes ``todo`` for fitted
    object j; ``todo[k]`` is a detection index; views are per object and camera (``vs``)."""

    frame: Frame
    cfg: FitConfig
    results: FrameFits
    todo: list[int]
    keep: list[int]
    cams: list[Camera]
    vs: ViewSet
    obj_of_view: torch.Tensor
    primary: dict[int, int]
    G: object
    objs: _Objects
    sched: object
    metric: object
    kept_boxes: np.ndarray
    cache: dict = field(default_factory=dict)
    # filled by optimise(): the render of each object's primary view after each stage, the per-step losses
    stages: list[tuple[str, torch.Tensor]] = field(default_factory=list)
    hist: list[torch.Tensor] = field(default_factory=list)
    terms_hist: dict[str, list[torch.Tensor]] = field(default_factory=lambda: {"rgb": [], "colour": [], "perceptual": [],
                                                                                  "embed": []})
    occluded: dict[int, str] = field(default_factory=dict)
    best: BestIterate | None = None  # filled by optimise() when the schedule has steps
    light: SunSky | None = None  # the frame's light (FitConfig.light), fitted in the colour pre-fit
    start_loss: torch.Tensor | None = None
    final_render: object = None  # filled by collect(): the final render of every view, over black

    @property
    def n(self) -> int:
        return len(self.keep)

    @property
    def timings(self) -> FitTimings:
        return self.results.timings

    @property
    def primary_views(self) -> torch.Tensor:
        return torch.tensor([self.primary[j] for j in range(self.n)], dtype=torch.long)

    @property
    def background(self) -> torch.Tensor | None:
        """What the renders of the loss are drawn over (``FitConfig.background``; None: black)."""
        return {"plate": self.vs.plate, "photo": self.vs.photo}.get(self.cfg.background)

    def over_photo(self, out, background: torch.Tensor | None) -> torch.Tensor:
        """A render (drawn over ``background``, None: black) put over the photo instead: the optimisation strips show
        every stage over the same photo."""
        a, img = out.alpha.detach(), out.rgb.detach() + (1.0 - out.alpha.detach()) * self.vs.photo
        return img if background is None else img - (1.0 - a) * background

    def render(self, mesh, background: torch.Tensor | None, keep_raster: bool = False):
        """:func:`render_views` of the current pose with the config's image formation (and the frame's light)."""
        R, t, s = self.objs.pose()
        spec = None if self.light is None else part_specular(self.G, mesh, self.objs.params["shape"], self.cache,
                                                             self.objs.params["texture"])
        return render_views(mesh, R, t, s, self.vs, background=background, shading=self.cfg.shading,
                            cull_backfaces=self.cfg.cull_backfaces, keep_raster=keep_raster, light=self.light, specular=spec)

    def losses(self, step):
        """Per-object total loss (n,), the per-object terms, the render and the mesh at the current parameters."""
        G, objs, vs, cfg, n, obj_of_view = self.G, self.objs, self.vs, self.cfg, self.n, self.obj_of_view
        t0 = time.perf_counter()
        mesh = _generate(G, objs, step, self.cache)
        t1 = time.perf_counter()
        out = self.render(mesh, self.background)
        t2 = time.perf_counter()
        perc = self.metric(out.rgb, _metric_target(self.metric, vs.photo, step.layers, self.cache), layers=step.layers,
                           valid=vs.valid)
        self.timings.generate += t1 - t0
        self.timings.render += t2 - t1
        self.timings.perceptual += time.perf_counter() - t2
        rgb = masked_rgb_l2(out.rgb, vs.photo, out.alpha, vs.valid) if step.rgb else torch.zeros_like(perc)
        colour = torch.zeros_like(perc)
        if cfg.w_colour > 0 and "texture" in step.groups:
            colour = robust_colour_loss(out.rgb, vs.photo, out.alpha, vs.valid, eps=cfg.colour_eps, space=cfg.colour_space,
                                        photo_in_space=_photo_in_space(vs.photo, cfg.colour_space, self.cache))
        per_view = cfg.w_rgb * rgb + cfg.w_perc * perc + cfg.w_colour * colour
        nviews = torch.bincount(obj_of_view, minlength=n).clamp_min(1).float()
        data = torch.zeros(n).index_add(0, obj_of_view, per_view) / nviews
        emb_s = embedding_regulariser(objs.params["shape"], torch.as_tensor(G.w_avg_shape).float().reshape(-1), cfg.alpha)
        emb_t = embedding_regulariser(objs.params["texture"], torch.as_tensor(G.w_avg_texture).float().reshape(-1), cfg.alpha)
        emb = cfg.w_embed_shape * emb_s + cfg.w_embed_texture * emb_t
        anchor = torch.zeros(n)
        if cfg.w_anchor > 0:
            # detector-uncertainty prior: the image pins the apparent size (scale / depth); how a change of it is
            # shared between depth and scale follows the detector's relative errors of the two
            anchor = (objs.params["scale"] / cfg.scale_sigma) ** 2
            if "depth" in objs.params:
                anchor = anchor + (objs.params["depth"] / objs.sigma_depth) ** 2
            anchor = 0.5 * cfg.w_anchor * anchor
        emb = emb + anchor
        on = {"rgb": step.rgb and cfg.w_rgb > 0, "colour": cfg.w_colour > 0 and "texture" in step.groups,
              "perceptual": cfg.w_perc > 0}
        terms = {k: torch.zeros(n).index_add(0, obj_of_view, v.detach()) / nviews if on[k] else None
                 for k, v in (("rgb", rgb), ("colour", colour), ("perceptual", perc))}
        terms["embed"] = emb.detach()
        return data + emb, terms, out, mesh

    @torch.no_grad()
    def prefit_colours(self) -> torch.Tensor:
        """Move w_T to the photographed colours (:func:`blinr.fit.appearance.prefit_texture`) on the raster of
        the initial pose and shape; the extracted geometry goes into the cache (reused by a schedule whose first
        steps leave w_S alone). Returns the initial render of every view over the photo (V, 3, S, S), before the pre-fit."""
        G, objs, vs, cfg = self.G, self.objs, self.vs, self.cfg
        ws, wt = objs.params["shape"], objs.params["texture"]
        geo = G.geometry(ws)
        self.cache["geometry"], self.cache["geometry_ws"] = geo, ws.detach().clone()
        mesh = copy.copy(geo)
        if getattr(G, "pointwise_colours", False):  # a field: the render reads the colours of the drawn vertices only
            mesh.colors = G.colour_rows(geo.verts, geo.vert_object, ws, wt)[1]
        else:
            mesh.colors = G.colors_at(geo.verts, geo.vert_object, ws, wt)
        out = self.render(mesh, None, keep_raster=True)
        w_avg = torch.as_tensor(G.w_avg_texture).float().reshape(-1)
        with torch.enable_grad():
            new = prefit_texture(G, geo, ws, wt, w_avg, out, vs.photo, vs.valid, self.obj_of_view, **prefit_options(cfg),
                                 light=self.light)
        wt.copy_(new)
        return self.over_photo(out, None)

    @torch.no_grad()
    def flip_test(self) -> None:
        """Evaluate yaw and yaw + pi; keep the better per object."""
        if not self.sched.steps:
            return
        from blinr.fit.schedule import Step

        probe = Step(frozenset(), layers=(0, 1, 2, 3, 4), rgb=True)
        rot = self.objs.params["rotation"]
        base, _, _, _ = self.losses(probe)
        orig = rot.clone()
        if self.cfg.rotation == "yaw":
            rot.add_(math.pi)
        else:
            rot[:, 2].add_(math.pi)
        flipped, _, _, _ = self.losses(probe)
        better = flipped < base
        rot.copy_(torch.where(better.view(-1, *([1] * (rot.dim() - 1))), rot, orig))
        if better.any():
            log.info("flip test: %d of %d objects turned by pi", int(better.sum()), self.n)


@deterministic_torch()
def fit_frame(
    frame: Frame,
    detections: list[Detection],
    images: dict[str, np.ndarray] | None = None,
    config: FitConfig | None = None,
    prior=None,
) -> FrameFits:
    """Fit every detection of ``frame`` by inverse rendering; one :class:`FitResult` per detection,
    in order (``fitted`` False with a ``skip_reason`` for those not optimised: other labels, bad
    boxes, outside every camera), with the call's :class:`FitTimings` as ``.timings``.

    ``images``: camera name -> RGB (H, W, 3) float in [0, 1] (or uint8); cameras missing from it are
    loaded from their ``image_path`` (FitInputError naming the file if missing or corrupt).
    ``prior``: the generator (default ``blinr.prior.load_prior()``). Seeded and deterministic, also with several
    torch threads (:func:`deterministic_torch`). The phases: :func:`prepare_fit`, :func:`optimise`,
    :func:`collect`."""
    problem = prepare_fit(frame, detections, images, config, prior)
    if isinstance(problem, FrameFits):  # nothing to optimise
        return problem
    optimise(problem)
    collect(problem)
    return problem.results


def prepare_fit(frame: Frame, detections: list[Detection], images: dict[str, np.ndarray] | None = None,
                config: FitConfig | None = None, prior=None) -> FitProblem | FrameFits:
    """Check the detections, load the images that are needed, cut the views, start the latents and the pose
    parameters. Returns the :class:`FitProblem`, or the finished :class:`FrameFits` when nothing is left to fit."""
    cfg = config or FitConfig()
    torch.manual_seed(cfg.seed)
    t_start = time.perf_counter()
    results = FrameFits()
    todo: list[int] = []
    for i, d in enumerate(detections):
        why = _check_detection(i, d)
        box = np.asarray(d.box, dtype=float).reshape(-1)
        r = FitResult(detection_index=i, box_init=box.copy(), box=box.copy(), label=d.label, score=float(d.score))
        if not why and cfg.labels and d.label not in cfg.labels:
            why = f"label {d.label!r} is not fitted (FitConfig.labels = {cfg.labels})"
        if why:
            r.fitted, r.skip_reason = False, why
            log.info("frame %d: skip %s", frame.index, why)
        else:
            todo.append(i)
        results.append(r)
    if not todo:
        return results

    cams = list(frame.cameras)
    boxes = [np.asarray(detections[i].box, dtype=float) for i in todo]
    imgs = _images_needed(frame, cams, boxes, images, cfg)
    vs, no_view = build_views(cams, boxes, imgs, cfg.patch_size, cfg.pad_frac, cfg.pad_image_frac, cfg.min_px)
    keep = [k for k in range(len(todo)) if k not in no_view]
    for k, why in no_view.items():
        r = results[todo[k]]
        r.fitted, r.skip_reason = False, f"outside every camera ({why})"
        log.info("frame %d: skip detection %d: %s", frame.index, todo[k], r.skip_reason)
    if not keep:
        return results
    n = len(keep)
    obj_of_view, primary, primary_T = reindex_views(vs, keep, cams)

    G = prior
    if G is None:
        from blinr.prior import load_prior

        G = load_prior(device=cfg.device)
    if cfg.mesh_cells is not None and hasattr(G, "at_resolution"):
        G = G.at_resolution(cfg.mesh_cells)
    ws, wt = initial_latents(G, n, cfg.latent_init)
    kept_boxes = np.stack([boxes[k] for k in keep])
    objs = _Objects(kept_boxes, primary_T, ws, wt, cfg)
    sched = make_schedule(cfg.preset, repeat=cfg.repeat, steps=cfg.steps, lr=cfg.lr)
    metric = make_perceptual(cfg.perceptual, cfg.vgg_weights, seed=cfg.seed)
    problem = FitProblem(frame=frame, cfg=cfg, results=results, todo=todo, keep=keep, cams=cams, vs=vs,
                         obj_of_view=obj_of_view, primary=primary, G=G, objs=objs, sched=sched, metric=metric,
                         kept_boxes=kept_boxes, light=make_light(cfg.light, vs, len(cams), cfg.light_lr))
    results.timings.setup = time.perf_counter() - t_start
    results.timings.views, results.timings.objects = len(vs.views), n
    return problem


def _images_needed(frame: Frame, cams: list[Camera], boxes: list[np.ndarray], images: dict[str, np.ndarray] | None,
                   cfg: FitConfig) -> dict[str, torch.Tensor]:
    """The given images, checked, and from disk those of the other cameras that could see some box."""
    from blinr.fit.render import visibility

    imgs: dict[str, torch.Tensor] = {}
    for cam in cams:
        if images is not None and cam.name in images:
            imgs[cam.name] = _check_image(cam.name, images[cam.name], cam)
    need = {c for c, cam in enumerate(cams)
            if cam.name not in imgs and any(visibility(cam, b, cfg.min_px)[0] is not None for b in boxes)}
    for c in sorted(need):
        cam = cams[c]
        if cam.image_path is None:
            raise FitInputError(f"frame {frame.index}: camera {cam.name!r} has no image_path and no image was given")
        imgs[cam.name] = _check_image(cam.name, load_image(cam.image_path), cam)
    return imgs


def optimise(problem: FitProblem) -> None:
    """The colour pre-fit, the flip test (``FitConfig.flip_test``) and the schedule's Adam steps. Objects hidden
    in all their views get no updates (``occluded``); the heading stays where the image cannot tell it."""
    p, cfg, sched, objs, n = problem, problem.cfg, problem.sched, problem.objs, problem.n
    t_start = time.perf_counter()
    groups = [g for g in GROUPS if g in objs.params]
    opt = torch.optim.Adam([{"params": [objs.params[g]], "lr": sched.lr.get(g, 0.0), "name": g} for g in groups])
    primary_views = p.primary_views
    prefit = cfg.prefit_iters > 0 and hasattr(p.G, "colour_field")
    if prefit:
        p.stages.append(("init", p.prefit_colours()[primary_views]))
    if cfg.flip_test:
        p.flip_test()
    if sched.steps:  # the start, under the final step's objective: what the returned iterate must not be worse than
        final_objective = objective(sched.steps[-1], cfg.w_colour)
        with torch.no_grad():
            p.start_loss = p.losses(sched.steps[-1])[0]
        p.best = BestIterate.empty(n)
        p.best.offer(0, p.start_loss, objs.params)
    frozen: torch.Tensor | None = None
    extent = torch.zeros(n)
    for v in p.vs.views:
        extent[v.obj] = max(float(extent[v.obj]), v.extent_px)
    small_rot = ~heading_observable(extent, [p.vs.views[p.primary[j]] for j in range(n)], p.cams, p.kept_boxes, cfg)
    p.timings.setup += time.perf_counter() - t_start
    for k_step, step in enumerate(sched.steps):
        t_step = time.perf_counter()
        for pg in opt.param_groups:
            pg["lr"] = sched.lr.get(pg["name"], 0.0) * sched.lr_factor(k_step)
        for g in groups:
            objs.params[g].requires_grad_(g in step.groups)
            objs.params[g].grad = None
        loss, terms, out, _ = p.losses(step)
        if k_step == 0:
            p.stages.append(("colour pre-fit" if prefit else "init", p.over_photo(out, p.background)[primary_views]))
        elif step.groups != sched.steps[k_step - 1].groups:
            p.stages.append((stage_label(sched.steps[k_step - 1].groups), p.over_photo(out, p.background)[primary_views]))
        if frozen is None:
            # objects (almost) hidden behind others in all their views get no updates: Adam would turn their
            # vanishing gradients into full-size random steps
            own_px = torch.zeros(n).index_add(0, p.obj_of_view, out.own.flatten(1).sum(1).float())
            frozen = own_px < cfg.min_visible_px
            for j in torch.nonzero(frozen).flatten().tolist():
                p.occluded[j] = (f"occluded: {int(own_px[j])} own pixels visible at the working resolution "
                                 f"(< {cfg.min_visible_px})")
        p.hist.append(loss.detach())
        for k, v in terms.items():
            p.terms_hist[k].append(v)
        if objective(step, cfg.w_colour) == final_objective:
            p.best.offer(k_step, loss, objs.params)
        opt.zero_grad(set_to_none=True)
        loss.sum().backward()
        if frozen.any():
            for g in groups:
                if objs.params[g].grad is not None:
                    objs.params[g].grad[frozen] = 0.0
        if small_rot.any() and objs.params["rotation"].grad is not None:
            objs.params["rotation"].grad[small_rot] = 0.0
        opt.step()
        p.timings.steps.append(time.perf_counter() - t_step)
    for g in groups:
        objs.params[g].requires_grad_(False)


def collect(problem: FitProblem) -> None:
    """The losses after the last step, the final render and patches; every fitted object's box, scale, latents,
    losses, cameras and optimisation strip go into its :class:`FitResult` (patches written with ``patch_dir``)."""
    p, cfg, objs, n, vs, cams = problem, problem.cfg, problem.objs, problem.n, problem.vs, problem.cams
    t_final = time.perf_counter()
    with torch.no_grad():
        last = p.sched.steps[-1] if p.sched.steps else make_schedule("none", steps=1).steps[0]
        loss, terms, _, mesh = p.losses(last)
        if p.best is not None:  # keep the best iterate: put the earlier one back where it was lower
            p.best.offer(len(p.sched.steps), loss, objs.params, ties=True)
            if p.best.restore(objs.params, len(p.sched.steps)).any():
                loss, terms, _, mesh = p.losses(last)
        p.hist.append(loss)
        for k, v in terms.items():
            p.terms_hist[k].append(v)
        R, t, s = objs.pose()
        out = p.final_render = p.render(mesh, None)
        if p.sched.steps:
            p.stages.append((stage_label(p.sched.steps[-1].groups), p.over_photo(out, None)[p.primary_views]))
        yaw = objs.yaw()
        extent = _mesh_extent(mesh, n) if cfg.size_from == "mesh" else None
    H = torch.stack(p.hist, 1).numpy()
    TH = {k: v for k, v in p.terms_hist.items() if any(x is not None for x in v)}  # terms on at some step
    for j, k in enumerate(p.keep):
        r = p.results[p.todo[k]]
        b = r.box_init.copy()
        b[:3] = t[j].numpy()
        b[6] = wrap_angle(float(yaw[j]))
        if extent is not None:
            b[3:6] = extent[j] * float(s[j])
        else:
            b[3:6] = r.box_init[3:6] * float(s[j] / objs.s0[j])
        r.box = b
        r.scale = float(s[j])
        r.w_shape = objs.params["shape"][j].numpy().copy()
        r.w_texture = objs.params["texture"][j].numpy().copy()
        r.embedding = np.concatenate([r.w_shape, r.w_texture]).astype(np.float32)
        r.losses = [float(x) for x in H[j]]
        r.loss_terms = {key: [None if x is None else float(x[j]) for x in TH[key]] for key in TH}
        if p.best is not None:
            r.best_step, r.start_loss = int(p.best.step[j]), float(p.start_loss[j])
        vi = p.primary[j]
        v = vs.views[vi]
        r.camera = cams[v.cam].name
        r.cameras = sorted({cams[w.cam].name for w in vs.views if w.obj == j})
        r.patch_box = v.box.copy()
        r.patch_render = out.rgb[vi].permute(1, 2, 0).numpy().copy()
        r.patch_mask = out.own[vi].numpy().copy()
        r.patch_photo = vs.photo[vi].permute(1, 2, 0).numpy().copy()
        r.stage_labels = [label for label, _ in p.stages]
        r.stage_renders = [img[j].permute(1, 2, 0).numpy().copy() for _, img in p.stages]
        if j in p.occluded:
            r.fitted, r.skip_reason = False, p.occluded[j]
            r.box = r.box_init.copy()
            log.info("frame %d: detection %d not refined: %s", p.frame.index, r.detection_index, r.skip_reason)
        if cfg.patch_dir:
            r.patch_paths = _write_patches(Path(cfg.patch_dir), p.frame.index, r)
    p.timings.final = time.perf_counter() - t_final
    if p.light is not None:
        p.results.light = p.light.summary([c.name for c in cams])


def _mesh_extent(mesh, n: int) -> np.ndarray:
    """(n, 3) canonical bounding-box extent of each object's generated mesh."""
    out = np.zeros((n, 3))
    v = mesh.verts.detach()
    vo = mesh.vert_object.long()
    for j in range(n):
        pts = v[vo == j]
        if len(pts):
            out[j] = (pts.amax(0) - pts.amin(0)).numpy()
    return out


def _write_patches(folder: Path, frame_index: int, r: FitResult) -> dict[str, str]:
    from PIL import Image

    folder.mkdir(parents=True, exist_ok=True)
    stem = f"{frame_index:06d}_det{r.detection_index:03d}"
    paths = {}
    for key, arr in (("render", r.patch_render), ("photo", r.patch_photo), ("mask", r.patch_mask)):
        a = np.asarray(arr, dtype=np.float32)
        img = (np.clip(a, 0, 1) * 255 + 0.5).astype(np.uint8)
        p = folder / f"{stem}_{key}.png"
        Image.fromarray(img).save(p)
        paths[key] = str(p)
    if r.stage_renders:  # one strip, the stages side by side (JPEG: they are for people, the final PNG is exact)
        strip = (np.clip(np.concatenate(r.stage_renders, axis=1), 0, 1) * 255 + 0.5).astype(np.uint8)
        p = folder / f"{stem}_stages.jpg"
        Image.fromarray(strip).save(p, quality=90)
        paths["stages"] = str(p)
    return paths
