"""Image formation of a fit (``FitConfig.light = "sun_sky"``): one sun and sky per frame, shared by every car
of it, an exposure gain per camera, and a specular weight per vertex from the prior's material head (the ``materials``
prior) or from its parts (fixed weights per part, PART_SPECULAR).

A rendered pixel of camera c is, in sRGB,

    encode(g_c * (decode(albedo) * D + S)),   D, S = diffrender.sun_sky_factors(n, v, sun_dir, sun, sky, ground, spec)

with n the surface normal and v the direction to the eye in the world (z up), ``decode`` / ``encode`` the sRGB
transfer functions (light adds in linear values), albedo the prior's colour. The parameters (:class:`SunSky`):
the sun direction (a 3-vector, normalised), the sun, sky and ground colours (log, per channel) and the cameras'
log gains, centred over the cameras the frame uses (the overall level belongs to the light, so the gains only
say how the cameras differ). They are fitted with w_T in the colour pre-fit (:func:`blinr.fit.appearance.prefit_texture`),
where the raster, and so every pixel's n and v, is fixed; the schedule's steps keep them.

Why: a flat albedo cannot draw a lit roof over darker sides, dark glass or a highlight; without a light model the
fit puts that lightness into w_T (docs/benchmarks.md, "Image formation (session 9)").
"""

from __future__ import annotations

import math

import torch

import diffrender as dr
from blinr.fit.appearance import linear_to_srgb, srgb_to_linear

# a prior without a specular field (no parts) gets DEFAULT_SPECULAR everywhere; the shipped prior's weights per part:
# blinr.prior.procedural.PART_SPECULAR
DEFAULT_SPECULAR = 0.2
SHININESS = 48.0
GAIN_SIGMA = 0.1  # log-gain spread of the cameras' exposures that the prior expects
W_GAIN = 0.05  # weight of that prior beside the pre-fit's per-object colour loss (see SunSky.prior)


def sun_direction(elevation_deg: float, azimuth_deg: float) -> torch.Tensor:
    """Unit vector (3,) towards a sun at an elevation above the ground plane and an azimuth from world +x to +y."""
    el, az = math.radians(elevation_deg), math.radians(azimuth_deg)
    return torch.tensor([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])


def elevation_azimuth(direction: torch.Tensor) -> tuple[float, float]:
    """(elevation, azimuth) in degrees of a direction (3,) (inverse of :func:`sun_direction`)."""
    d = direction.detach().double() / direction.detach().double().norm().clamp_min(1e-12)
    return math.degrees(math.asin(float(d[2].clamp(-1, 1)))), math.degrees(math.atan2(float(d[1]), float(d[0])))


def _search_directions() -> torch.Tensor:
    """The sun directions :meth:`SunSky.search_sun` tries: elevations 10-80 deg every 14 deg, azimuths every 30 deg, zenith."""
    dirs = [sun_direction(el, az) for el in (10.0, 24.0, 38.0, 52.0, 66.0, 80.0) for az in range(-180, 180, 30)]
    return torch.stack([*dirs, sun_direction(90.0, 0.0)])


def _unit_vec(x: torch.Tensor) -> torch.Tensor:
    return x / x.norm().clamp_min(1e-12)


SEARCH_DIRECTIONS = _search_directions()


class SunSky:
    """The light of one frame and the gains of its cameras; ``params`` are the fitted tensors (leaves)."""

    def __init__(self, n_cameras: int, used: torch.Tensor | None = None, elevation_deg: float = 60.0,
                 azimuth_deg: float = 0.0, sun: float = 0.5, sky: float = 0.6, ground: float = 0.2, lr: float = 0.05,
                 channels: int = 3):
        self.used = torch.ones(n_cameras, dtype=torch.bool) if used is None else used.bool()
        self.lr = lr
        self.params = {
            "sun_dir": sun_direction(elevation_deg, azimuth_deg),
            "log_sun": torch.full((channels,), math.log(sun)),
            "log_sky": torch.full((channels,), math.log(sky)),
            "log_ground": torch.full((channels,), math.log(ground)),
            "log_gain": torch.zeros(n_cameras),
        }

    def gains(self) -> torch.Tensor:
        """(C,) exposure gains, geometric mean 1 over the used cameras."""
        lg = self.params["log_gain"]
        return torch.exp(lg - lg[self.used].mean()) if self.used.any() else torch.ones_like(lg)

    def prior(self) -> torch.Tensor:
        """``W_GAIN / 2 sum_c (log g_c / GAIN_SIGMA)^2``: a camera's gain alone is confounded with the albedo of the cars
        only it sees, so it moves only where the cars it shares with other cameras, or many of its own, ask for it."""
        lg = self.params["log_gain"][self.used]
        if lg.numel() < 2:
            return lg.sum() * 0.0
        return 0.5 * W_GAIN * (((lg - lg.mean()) / GAIN_SIGMA) ** 2).sum()

    def shade(self, albedo: torch.Tensor, normals: torch.Tensor, view_dirs: torch.Tensor, specular: torch.Tensor | None,
              cam: torch.Tensor) -> torch.Tensor:
        """sRGB colour (M, 3) of pixels with sRGB ``albedo`` (M, 3), world ``normals`` / ``view_dirs`` (M, 3),
        specular weights (M, 1) (None: DEFAULT_SPECULAR) seen by cameras ``cam`` (M,)."""
        p = self.params
        spec = DEFAULT_SPECULAR if specular is None else specular
        d, s = dr.sun_sky_factors(normals, view_dirs, p["sun_dir"], p["log_sun"].exp(), p["log_sky"].exp(),
                                  p["log_ground"].exp(), spec, SHININESS)
        return linear_to_srgb(self.gains()[cam, None] * (srgb_to_linear(albedo) * d + s))

    @torch.no_grad()
    def search_sun(self, albedo: torch.Tensor, normals: torch.Tensor, view_dirs: torch.Tensor, specular: torch.Tensor | None,
                   cam: torch.Tensor, photo: torch.Tensor) -> float:
        """Set the sun direction to the best of SEARCH_DIRECTIONS and the sun, sky and ground colours to their least
        squares fit for it: at a fixed direction the linear render is linear in the three colours (per channel),
        ``g_c (a (sun max(0, n.l) + sky (1 + n_z) / 2 + ground (1 - n_z) / 2) + spec sun lobe)``. Pixels as in
        :meth:`shade`, ``photo`` (M, 3) sRGB. Returns the angle (degrees) the sun moved. Gradient steps alone from
        the start direction get stuck (sun strength goes to 0 before the direction turns)."""
        a = srgb_to_linear(albedo) * self.gains()[cam, None]
        y = srgb_to_linear(photo)
        spec = torch.as_tensor(DEFAULT_SPECULAR if specular is None else specular, dtype=a.dtype)
        one, zero = torch.ones(3, dtype=a.dtype), torch.zeros(3, dtype=a.dtype)
        sky, _ = dr.sun_sky_factors(normals, view_dirs, zero + 1.0, zero, one, zero)
        ground = 1.0 - sky
        best = (math.inf, None, None)
        for d in SEARCH_DIRECTIONS.to(a.dtype):
            sun_d, sun_s = dr.sun_sky_factors(normals, view_dirs, d, one, zero, zero, spec, SHININESS)
            X = torch.stack([a * sun_d + self.gains()[cam, None] * sun_s, a * sky, a * ground], -1)  # (M, 3 channels, 3)
            coef = torch.linalg.lstsq(X.transpose(0, 1), y.transpose(0, 1)[..., None]).solution[..., 0]  # (3, 3)
            coef = coef.clamp_min(1e-3)
            err = float(((X * coef[None]).sum(-1) - y).pow(2).sum())
            if err < best[0]:
                best = (err, d, coef)
        _, d, coef = best
        moved = math.degrees(math.acos(float((_unit_vec(self.params["sun_dir"]) * d).sum().clamp(-1, 1))))
        for name, k in (("log_sun", 0), ("log_sky", 1), ("log_ground", 2)):
            c = coef[:, k].log()
            self.params[name].copy_(c if self.params[name].numel() == 3 else c.mean(0, keepdim=True))
        self.params["sun_dir"].copy_(d)
        return moved

    def trainable(self, on: bool = True) -> list[torch.Tensor]:
        """The parameter tensors, with gradients switched ``on`` (or off)."""
        for t in self.params.values():
            t.requires_grad_(on)
        return list(self.params.values())

    def summary(self, camera_names: list[str]) -> dict:
        """The fitted light as plain numbers: sun elevation / azimuth (degrees), linear colours, gains per camera."""
        el, az = elevation_azimuth(self.params["sun_dir"])
        rgb = {k: [round(float(x), 4) for x in self.params[f"log_{k}"].detach().exp()] for k in ("sun", "sky", "ground")}
        gains = self.gains().detach()
        return dict(sun_elevation_deg=round(el, 2), sun_azimuth_deg=round(az, 2), **{f"{k}_rgb": v for k, v in rgb.items()},
                    gain={n: round(float(gains[c]), 4) for c, n in enumerate(camera_names) if self.used[c]})


@torch.no_grad()
def part_specular(G, mesh, w_s: torch.Tensor, cache: dict, w_t: torch.Tensor | None = None) -> torch.Tensor | None:
    """(V, 1) specular weight of every vertex of ``mesh``: the prior's ``specular_field`` (the shipped prior: its soft
    part weights times PART_SPECULAR; the ``materials`` prior: its slot weights times the slots' weights at the
    current ``w_t``), or None for a prior without one (the constant DEFAULT_SPECULAR). The point-dependent part is
    cached per vertex tensor (the geometry stays while w_S is frozen); no gradient flows to the latents through it."""
    field = getattr(G, "specular_field", None)
    if field is None:
        return None
    if cache.get("specular_of") is not mesh.verts:
        cache["specular"] = field(mesh.verts.detach(), mesh.vert_object, w_s.detach())
        cache["specular_of"] = mesh.verts
    return None if cache["specular"] is None else cache["specular"](None if w_t is None else w_t.detach())


def make_light(kind: str, vs, n_cameras: int, lr: float) -> SunSky | None:
    """The light a ``FitConfig.light`` names for a view set (None for ``none``): gains for the cameras with views."""
    if kind == "none":
        return None
    used = torch.bincount(vs.cam_of_view, minlength=n_cameras)[:n_cameras] > 0
    return SunSky(n_cameras, used=used, lr=lr, channels=1 if kind == "sun_sky_grey" else 3)
