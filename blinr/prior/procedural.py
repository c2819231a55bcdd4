"""Seeded procedural cars: watertight meshes with per-part materials, built from a signed distance field.

Canonical frame (the object frame of ``blinr.frames``): x forward along the length, y to the left,
z up, origin at the centre of the car's bounding box; metres. ``ProceduralCar.scale`` maps metres
to the prior's normalised frame (largest half-extent 0.45, see docs/architecture.md).

The body is the extrusion of a side profile polygon (bumper, hood, windshield, roof, rear window,
deck, tail) along y, with a cabin taper, rounded edges, wheel wells cut out and, for pickups, a bed;
the wheels are rounded cylinders. The union is sampled on a grid and extracted with marching cubes
(scikit-image), so every mesh is closed. Parts (materials) are assigned per vertex from the
geometry: paint, glass, tyre, rim, head light, tail light, trim (grille / black cladding).

SDF sign convention: negative inside, positive outside, metres (``ProceduralCar.sdf``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from blinr.mesh import TexturedMesh

BODY_TYPES = ("sedan", "hatchback", "suv", "van", "pickup", "wagon", "coupe")
PARTS = ("paint", "glass", "tyre", "rim", "headlight", "taillight", "trim")
PAINT, GLASS, TYRE, RIM, HEADLIGHT, TAILLIGHT, TRIM = range(len(PARTS))
# specular weight of each part (PARTS order) under the fitter's light (blinr.fit.light): glossy paint, glass, matte
# rubber, chrome rims, lights, plastic trim
PART_SPECULAR = (0.3, 0.8, 0.02, 0.6, 0.6, 0.4, 0.1)
NORMALISED_HALF_EXTENT = 0.45

# (name, probability, base rgb, jitter): white, black, greys and silver dominate (global fleet statistics)
PAINT_COLOURS = (
    ("white", 0.25, (0.92, 0.92, 0.91), 0.03),
    ("black", 0.19, (0.05, 0.05, 0.06), 0.02),
    ("grey", 0.17, (0.38, 0.39, 0.40), 0.08),
    ("silver", 0.13, (0.70, 0.71, 0.72), 0.05),
    ("blue", 0.09, (0.10, 0.20, 0.52), 0.08),
    ("red", 0.08, (0.68, 0.07, 0.07), 0.07),
    ("brown", 0.03, (0.40, 0.28, 0.18), 0.06),
    ("green", 0.02, (0.12, 0.35, 0.18), 0.06),
    ("beige", 0.02, (0.78, 0.72, 0.58), 0.05),
    ("yellow", 0.01, (0.90, 0.75, 0.10), 0.05),
    ("orange", 0.01, (0.90, 0.42, 0.08), 0.05),
)

# body type -> probability and ranges of the main dimensions (metres)
_TYPE_SPECS = {
    "sedan": dict(p=0.26, L=(4.3, 5.1), W=(1.75, 1.92), H=(1.38, 1.52)),
    "hatchback": dict(p=0.18, L=(3.7, 4.4), W=(1.68, 1.82), H=(1.42, 1.58)),
    "suv": dict(p=0.22, L=(4.3, 5.0), W=(1.80, 2.00), H=(1.62, 1.85)),
    "van": dict(p=0.08, L=(4.6, 5.3), W=(1.85, 2.00), H=(1.85, 2.05)),
    "pickup": dict(p=0.08, L=(5.0, 5.6), W=(1.85, 2.00), H=(1.75, 1.95)),
    "wagon": dict(p=0.10, L=(4.5, 5.0), W=(1.78, 1.90), H=(1.45, 1.58)),
    "coupe": dict(p=0.08, L=(4.2, 4.8), W=(1.78, 1.95), H=(1.26, 1.40)),
}

# continuous shape parameters (all documented in ``ProceduralCar.params``)
SHAPE_PARAMS = (
    "length",
    "width",
    "height",
    "wheelbase_frac",
    "front_overhang_frac",
    "wheel_radius",
    "tyre_width",
    "track_inset",
    "ground_clearance",
    "belt_frac",
    "nose_frac",
    "hood_len_frac",
    "windshield_run",
    "roof_len_frac",
    "rear_window_run",
    "deck_frac",
    "tail_frac",
    "corner_radius",
    "cabin_taper",
    "rim_frac",
    "light_height",
    "bed_depth",
)


@dataclass
class ProceduralCar:
    """One procedural car. ``mesh`` is in metres in the canonical frame, with ``vertex_colors``."""

    seed: int
    body_type: str
    params: dict
    paint_name: str
    paint_rgb: tuple
    palette: np.ndarray  # (len(PARTS), 3) float32 rgb per part
    size_lwh: tuple  # metres, from the mesh's bounding box
    scale: float  # metres -> normalised frame (largest half-extent 0.45)
    mesh: TexturedMesh | None = None
    vertex_labels: np.ndarray | None = None  # (V,) part index per vertex
    face_labels: np.ndarray | None = None  # (F,) majority part per face
    _geom: dict = field(default_factory=dict, repr=False)

    def sdf(self, points: np.ndarray, normalised: bool = False) -> np.ndarray:
        """Signed distance (negative inside) at points (N, 3) of the canonical frame.

        With ``normalised`` the points and the result are in the normalised frame."""
        p = np.asarray(points, dtype=np.float64)
        if normalised:
            return _car_sdf(self._geom, p / self.scale)[0] * self.scale
        return _car_sdf(self._geom, p)[0]

    def labels_at(self, points: np.ndarray, normalised: bool = False) -> np.ndarray:
        """Part index (see ``PARTS``) of surface points (N, 3)."""
        p = np.asarray(points, dtype=np.float64)
        if normalised:
            p = p / self.scale
        return _labels(self._geom, p)

    def colours_at(self, points: np.ndarray, normalised: bool = False) -> np.ndarray:
        """RGB in [0, 1] of surface points (N, 3)."""
        return self.palette[self.labels_at(points, normalised)]

    def normalised_mesh(self) -> TexturedMesh:
        """The mesh scaled into the prior's normalised frame."""
        m = self.mesh
        return TexturedMesh(m.vertices * self.scale, m.faces, vertex_colors=m.vertex_colors, name=m.name)

    def shape_vector(self) -> np.ndarray:
        """Shape parameters as a vector: body type one-hot then the continuous parameters."""
        onehot = np.zeros(len(BODY_TYPES), np.float32)
        onehot[BODY_TYPES.index(self.body_type)] = 1.0
        return np.concatenate([onehot, np.array([self.params[k] for k in SHAPE_PARAMS], np.float32)])


# ----------------------------------------------------------------------------------------------- sampling


def _pick(rng: np.random.Generator, items, probs):
    probs = np.asarray(probs, dtype=float)
    return items[int(rng.choice(len(items), p=probs / probs.sum()))]


def sample_paint(rng: np.random.Generator) -> tuple[str, np.ndarray]:
    name, _, base, jit = _pick(rng, PAINT_COLOURS, [c[1] for c in PAINT_COLOURS])
    rgb = np.clip(np.asarray(base) + rng.normal(0, jit, 3) + rng.normal(0, jit * 0.5), 0.0, 1.0)
    return name, rgb.astype(np.float32)


BASE_RANGES = {  # continuous parameters shared by all body types (length/width/height come from _TYPE_SPECS)
    "wheelbase_frac": (0.57, 0.63),
    "front_overhang_frac": (0.42, 0.56),
    "wheel_radius": (0.30, 0.35),
    "tyre_width": (0.19, 0.26),
    "track_inset": (0.02, 0.06),
    "ground_clearance": (0.13, 0.19),
    "belt_frac": (0.52, 0.60),  # beltline height / height
    "nose_frac": (0.40, 0.50),  # hood front height / height
    "hood_len_frac": (0.22, 0.30),  # windshield base from the front / length
    "windshield_run": (0.55, 0.85),  # horizontal run of the windshield (metres)
    "roof_len_frac": (0.26, 0.34),
    "rear_window_run": (0.45, 0.75),
    "deck_frac": (0.56, 0.63),  # rear deck height / height
    "tail_frac": (0.50, 0.58),  # tail (top of rear bumper) height / height
    "corner_radius": (0.05, 0.11),
    "cabin_taper": (0.08, 0.18),
    "rim_frac": (0.55, 0.72),
    "light_height": (0.08, 0.14),
}
TYPE_RANGES = {  # per body type overrides, drawn after the base parameters (in this order)
    "sedan": {},
    "hatchback": {
        "hood_len_frac": (0.20, 0.26),
        "roof_len_frac": (0.34, 0.42),
        "rear_window_run": (0.25, 0.45),
        "wheelbase_frac": (0.60, 0.66),
    },
    "suv": {
        "wheel_radius": (0.34, 0.40),
        "ground_clearance": (0.19, 0.25),
        "belt_frac": (0.55, 0.62),
        "nose_frac": (0.48, 0.56),
        "roof_len_frac": (0.40, 0.48),
        "rear_window_run": (0.10, 0.25),
        "windshield_run": (0.50, 0.70),
    },
    "van": {
        "hood_len_frac": (0.10, 0.16),
        "windshield_run": (0.55, 0.80),
        "roof_len_frac": (0.58, 0.66),
        "rear_window_run": (0.04, 0.12),
        "belt_frac": (0.48, 0.55),
        "nose_frac": (0.40, 0.48),
        "wheel_radius": (0.31, 0.36),
        "wheelbase_frac": (0.58, 0.64),
    },
    "pickup": {
        "wheel_radius": (0.36, 0.41),
        "ground_clearance": (0.21, 0.27),
        "hood_len_frac": (0.24, 0.30),
        "roof_len_frac": (0.16, 0.22),
        "windshield_run": (0.50, 0.70),
        "rear_window_run": (0.04, 0.10),
        "belt_frac": (0.56, 0.62),
        "nose_frac": (0.52, 0.58),
        "bed_depth": (0.35, 0.50),
    },
    "wagon": {"roof_len_frac": (0.44, 0.52), "rear_window_run": (0.12, 0.25)},
    "coupe": {
        "hood_len_frac": (0.27, 0.34),
        "windshield_run": (0.80, 1.05),
        "roof_len_frac": (0.16, 0.22),
        "rear_window_run": (0.80, 1.10),
        "belt_frac": (0.55, 0.62),
        "deck_frac": (0.58, 0.64),
        "cabin_taper": (0.14, 0.24),
    },
}


def param_range(body_type: str, key: str) -> tuple[float, float]:
    """The uniform range of a continuous shape parameter for a body type ((0, 0) if unused)."""
    spec = _TYPE_SPECS[body_type]
    if key in ("length", "width", "height"):
        return spec[key[0].upper()]
    if key in TYPE_RANGES[body_type]:
        return TYPE_RANGES[body_type][key]
    return BASE_RANGES.get(key, (0.0, 0.0))


def sample_params(rng: np.random.Generator, body_type: str | None = None) -> tuple[str, dict]:
    """Draw a body type (or use the given one) and its continuous shape parameters."""
    if body_type is None:
        body_type = _pick(rng, list(_TYPE_SPECS), [s["p"] for s in _TYPE_SPECS.values()])
    spec = _TYPE_SPECS[body_type]
    p = {"length": rng.uniform(*spec["L"]), "width": rng.uniform(*spec["W"]), "height": rng.uniform(*spec["H"])}
    p.update({k: rng.uniform(*r) for k, r in BASE_RANGES.items()})
    p["bed_depth"] = 0.0
    p.update({k: rng.uniform(*r) for k, r in TYPE_RANGES[body_type].items()})
    return body_type, {k: float(v) for k, v in p.items()}


# ------------------------------------------------------------------------- latent-driven sampler (prior training)
SHAPE_LATENT_DIM = 1 + len(SHAPE_PARAMS)  # body type, then one dimension per continuous parameter
TEXTURE_LATENT_DIM = 17


def _phi(z):
    from scipy.special import ndtr

    return np.clip(ndtr(np.asarray(z, dtype=np.float64)), 1e-9, 1 - 1e-9)


def params_from_latent(z: np.ndarray) -> tuple[str, dict]:
    """Shape parameters from a standard-normal vector (first ``SHAPE_LATENT_DIM`` entries used).

    z ~ N(0, I) gives exactly the distribution of ``sample_params``: the body type from Phi(z_0)
    against the cumulative type probabilities, each parameter ``lo + (hi - lo) * Phi(z_k)``."""
    u = _phi(np.asarray(z)[:SHAPE_LATENT_DIM])
    types = list(_TYPE_SPECS)
    probs = np.array([_TYPE_SPECS[t]["p"] for t in types])
    cdf = np.cumsum(probs / probs.sum())
    body_type = types[int(min(np.searchsorted(cdf, u[0], side="right"), len(types) - 1))]
    p = {}
    for i, k in enumerate(SHAPE_PARAMS):
        lo, hi = param_range(body_type, k)
        p[k] = float(lo + (hi - lo) * u[1 + i])
    return body_type, p


def palette_from_latent(z: np.ndarray) -> tuple[str, np.ndarray]:
    """Paint name and part palette from a standard-normal vector (first ``TEXTURE_LATENT_DIM`` used);
    z ~ N(0, I) gives exactly the distribution of ``sample_paint`` / ``_palette``."""
    z = np.asarray(z, dtype=np.float64)[:TEXTURE_LATENT_DIM]
    probs = np.array([c[1] for c in PAINT_COLOURS])
    cdf = np.cumsum(probs / probs.sum())
    k = int(min(np.searchsorted(cdf, _phi(z[0]), side="right"), len(PAINT_COLOURS) - 1))
    name, _, base, jit = PAINT_COLOURS[k]
    pal = np.zeros((len(PARTS), 3), np.float32)
    pal[PAINT] = np.clip(np.asarray(base) + jit * z[1:4] + 0.5 * jit * z[4], 0, 1)
    pal[GLASS] = np.clip(np.array([0.07, 0.09, 0.11]) + 0.015 * z[5:8], 0, 1)
    pal[TYRE] = np.clip(0.05 + 0.01 * z[8], 0, 1)
    rim_cdf = np.cumsum([0.6, 0.25, 0.15])
    rim_kind = int(min(np.searchsorted(rim_cdf, _phi(z[9]), side="right"), 2))
    pal[RIM] = [(0.72, 0.72, 0.74), (0.18, 0.18, 0.19), (0.45, 0.45, 0.47)][rim_kind]
    pal[HEADLIGHT] = np.clip(np.array([0.90, 0.90, 0.86]) + 0.02 * z[10:13], 0, 1)
    pal[TAILLIGHT] = np.clip(np.array([0.70, 0.06, 0.05]) + 0.03 * z[13:16], 0, 1)
    pal[TRIM] = np.clip(0.10 + 0.015 * z[16], 0, 1)
    return name, pal


def car_from_latent(z_shape: np.ndarray, z_texture: np.ndarray, resolution: float | None = None, seed: int = -1) -> ProceduralCar:
    """A procedural car driven by standard-normal vectors (same distribution as ``make_car``)."""
    body_type, params = params_from_latent(z_shape)
    paint_name, palette = palette_from_latent(z_texture)
    return _assemble(seed, body_type, params, paint_name, palette, resolution)


def _geometry(body_type: str, p: dict) -> dict:
    """Derived geometry (ground frame: z = 0 is the road, x = 0 the middle of the length)."""
    L, W, H, r = p["length"], p["width"], p["height"], p["corner_radius"]
    xf, xr = L / 2, -L / 2
    wb = p["wheelbase_frac"] * L
    front_oh = p["front_overhang_frac"] * (L - wb)
    front_oh = max(front_oh, p["wheel_radius"] + 0.25)
    x_wf = xf - front_oh
    x_wr = x_wf - wb
    if xr + p["wheel_radius"] + 0.25 > x_wr:  # keep a rear overhang
        x_wr = xr + p["wheel_radius"] + 0.25
    zc = p["ground_clearance"]
    z_belt = p["belt_frac"] * H
    z_nose = p["nose_frac"] * H
    z_deck = min(p["deck_frac"] * H, z_belt + 0.03)
    z_tail = min(p["tail_frac"] * H, z_deck - 0.04)
    top = H - r
    x_ws_base = xf - p["hood_len_frac"] * L
    x_ws_top = x_ws_base - p["windshield_run"]
    x_rf_rear = x_ws_top - p["roof_len_frac"] * L
    x_rw_base = x_rf_rear - p["rear_window_run"]
    # keep the rear window base (deck) in front of the tail
    min_deck_x = xr + r + 0.04
    if body_type in ("hatchback", "suv", "van", "wagon"):
        x_rw_base = max(x_rw_base, min_deck_x)
        x_rf_rear = max(x_rf_rear, x_rw_base + 0.05)
        z_deck = min(z_deck, z_belt)
    else:
        x_rw_base = max(x_rw_base, xr + 0.55)
        x_rf_rear = max(x_rf_rear, x_rw_base + 0.1)
    if body_type == "coupe":
        x_rw_base = max(x_rw_base, xr + 0.45)
    x_ws_top = max(x_ws_top, x_rf_rear + 0.2)
    poly = [
        (xr + r, zc + r),
        (xf - r, zc + r),
        (xf - r, z_nose - r - 0.06),
        (xf - r - 0.12, z_nose - r),
        (x_ws_base, z_belt - r),
        (x_ws_top, top),
        (x_rf_rear, top),
        (x_rw_base, z_deck - r),
    ]
    if body_type in ("hatchback", "suv", "van", "wagon"):
        poly.append((xr + r, z_deck - r - 0.05))
    else:
        poly += [(xr + r + 0.10, z_deck - r), (xr + r, z_tail - r)]
    tyre_outer = W / 2 - p["track_inset"]
    g = dict(
        body_type=body_type,
        L=L,
        W=W,
        H=H,
        r=r,
        zc=zc,
        z_belt=z_belt,
        z_nose=z_nose,
        z_deck=z_deck,
        z_tail=z_tail,
        x_ws_base=x_ws_base,
        x_ws_top=x_ws_top,
        x_rf_rear=x_rf_rear,
        x_rw_base=x_rw_base,
        poly=np.asarray(poly, dtype=np.float64),
        hw=W / 2 - r,
        taper=p["cabin_taper"],
        wheels_x=(x_wf, x_wr),
        wr=p["wheel_radius"],
        tw=p["tyre_width"],
        wy=tyre_outer - p["tyre_width"] / 2,
        rim_frac=p["rim_frac"],
        light_h=p["light_height"],
        bed_depth=p["bed_depth"],
        cladding=body_type in ("suv", "pickup") and p["rim_frac"] < 0.63,
        centre=np.array([0.0, 0.0, H / 2]),
    )
    return g


# ----------------------------------------------------------------------------------------------- SDF


def _polygon_sdf(p: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Exact signed distance of 2-D points (N, 2) to a simple polygon (M, 2); negative inside."""
    d = np.sum((p - v[0]) ** 2, axis=1)
    s = np.ones(len(p))
    n = len(v)
    for i in range(n):
        j = i - 1
        e = v[j] - v[i]
        w = p - v[i]
        t = np.clip((w @ e) / (e @ e), 0.0, 1.0)
        b = w - t[:, None] * e
        d = np.minimum(d, np.sum(b * b, axis=1))
        c1 = p[:, 1] >= v[i, 1]
        c2 = p[:, 1] < v[j, 1]
        c3 = e[0] * w[:, 1] > e[1] * w[:, 0]
        flip = (c1 & c2 & c3) | (~c1 & ~c2 & ~c3)
        s[flip] *= -1.0
    return s * np.sqrt(d)


def _smin(a, b, k):
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b * (1 - h) + a * h - k * h * (1 - h)


def _smax(a, b, k):
    return -_smin(-a, -b, k)


def _half_width(g: dict, z: np.ndarray) -> np.ndarray:
    t = np.clip((z - g["z_belt"]) / max(g["H"] - g["z_belt"], 1e-3), 0.0, 1.0)
    return g["hw"] * (1.0 - g["taper"] * t)


def _body_sdf(g: dict, q: np.ndarray) -> np.ndarray:
    d2 = _polygon_sdf(q[:, [0, 2]], g["poly"])
    dy = np.abs(q[:, 1]) - _half_width(g, q[:, 2])
    a = np.maximum(d2, dy)
    d = np.minimum(a, 0.0) + np.sqrt(np.maximum(d2, 0) ** 2 + np.maximum(dy, 0) ** 2) - g["r"]
    # wheel wells
    inner = g["W"] / 2 - g["tw"] - 0.10
    for xw in g["wheels_x"]:
        rho = np.sqrt((q[:, 0] - xw) ** 2 + (q[:, 2] - g["wr"]) ** 2)
        well = np.maximum(rho - (g["wr"] + 0.05), inner - np.abs(q[:, 1]))
        d = _smax(d, -well, 0.03)
    if g["bed_depth"] > 0:  # pickup bed
        xmin, xmax = -g["L"] / 2 + 0.10, g["x_rw_base"] - 0.06
        cx, hx = (xmin + xmax) / 2, (xmax - xmin) / 2
        zbot = g["z_deck"] - g["bed_depth"]
        hy = g["W"] / 2 - 0.09
        bq = np.stack([np.abs(q[:, 0] - cx) - hx, np.abs(q[:, 1]) - hy, zbot - q[:, 2]], 1)
        box = np.linalg.norm(np.maximum(bq, 0), axis=1) + np.minimum(bq.max(1), 0)
        d = np.maximum(d, -box)
    return d


def _tyre_sdf(g: dict, q: np.ndarray) -> np.ndarray:
    rr = 0.045
    out = np.full(len(q), np.inf)
    for xw in g["wheels_x"]:
        rho = np.sqrt((q[:, 0] - xw) ** 2 + (q[:, 2] - g["wr"]) ** 2)
        ay = np.abs(np.abs(q[:, 1]) - g["wy"])
        a, b = rho - g["wr"] + rr, ay - g["tw"] / 2 + rr
        d = np.minimum(np.maximum(a, b), 0) + np.sqrt(np.maximum(a, 0) ** 2 + np.maximum(b, 0) ** 2) - rr
        out = np.minimum(out, d)
    return out


def _car_sdf(g: dict, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """SDF of the whole car at canonical (centred) points; also the body and tyre SDFs."""
    q = p + g["centre"]
    body = _body_sdf(g, q)
    tyre = _tyre_sdf(g, q)
    return np.minimum(body, tyre), body, tyre


def _labels(g: dict, p: np.ndarray) -> np.ndarray:
    _, body, tyre = _car_sdf(g, p)
    q = p + g["centre"]
    x, y, z = q[:, 0], np.abs(q[:, 1]), q[:, 2]
    L, W, H = g["L"], g["W"], g["H"]
    lab = np.full(len(p), PAINT, dtype=np.int64)
    # glass: the greenhouse between beltline and roof, minus the pillars
    hw = _half_width(g, z) + g["r"]
    band = (z > g["z_belt"] + 0.04) & (z < H - 0.07)
    zt = max(H - g["r"], g["z_belt"] + 1e-3)
    tz = np.clip((z - g["z_belt"]) / (zt - g["z_belt"]), 0, 1)
    x_front = g["x_ws_base"] + (g["x_ws_top"] - g["x_ws_base"]) * tz
    x_back = g["x_rw_base"] + (g["x_rf_rear"] - g["x_rw_base"]) * tz
    side = y > hw - 0.07
    x_b = 0.5 * (g["x_ws_top"] + g["x_rf_rear"])
    side_glass = side & (x < x_front - 0.12) & (x > x_back + 0.10) & (np.abs(x - x_b) > 0.05)
    end_glass = ~side & (y < hw - 0.10)
    glass = band & (side_glass | end_glass) & (body < tyre)
    lab[glass] = GLASS
    # lights and grille
    zl = g["z_nose"] - 0.07
    front = (x > L / 2 - 0.18) & (np.abs(z - zl) < g["light_h"] / 2) & (body < tyre)
    lab[front & (y > 0.50 * W / 2) & (y < 0.92 * W / 2)] = HEADLIGHT
    lab[front & (y < 0.40 * W / 2)] = TRIM
    zt_l = (g["z_tail"] if g["body_type"] not in ("hatchback", "suv", "van", "wagon") else g["z_deck"] - 0.06) - 0.05
    rear = (x < -L / 2 + 0.16) & (np.abs(z - zt_l) < g["light_h"] / 2) & (body < tyre) & ~glass
    lab[rear & (y > 0.50 * W / 2) & (y < 0.95 * W / 2)] = TAILLIGHT
    if g["cladding"]:
        lab[(z < g["zc"] + 0.14) & (body < tyre)] = TRIM
    # tyres and rims
    wheel = tyre <= body
    rim = np.zeros(len(p), bool)
    for xw in g["wheels_x"]:
        rho = np.sqrt((x - xw) ** 2 + (z - g["wr"]) ** 2)
        rim |= rho < g["rim_frac"] * g["wr"]
    lab[wheel] = TYRE
    lab[wheel & rim] = RIM
    return lab


# ----------------------------------------------------------------------------------------------- car


def _palette(rng: np.random.Generator, paint: np.ndarray) -> np.ndarray:
    pal = np.zeros((len(PARTS), 3), np.float32)
    pal[PAINT] = paint
    pal[GLASS] = np.clip(np.array([0.07, 0.09, 0.11]) + rng.normal(0, 0.015, 3), 0, 1)
    pal[TYRE] = np.clip(0.05 + rng.normal(0, 0.01), 0, 1)
    rim_kind = rng.choice(3, p=[0.6, 0.25, 0.15])
    pal[RIM] = [(0.72, 0.72, 0.74), (0.18, 0.18, 0.19), (0.45, 0.45, 0.47)][rim_kind]
    pal[HEADLIGHT] = np.clip(np.array([0.90, 0.90, 0.86]) + rng.normal(0, 0.02, 3), 0, 1)
    pal[TAILLIGHT] = np.clip(np.array([0.70, 0.06, 0.05]) + rng.normal(0, 0.03, 3), 0, 1)
    pal[TRIM] = np.clip(0.10 + rng.normal(0, 0.015), 0, 1)
    return pal


def make_car(seed: int, body_type: str | None = None, resolution: float | None = 0.03) -> ProceduralCar:
    """A car from ``seed`` (optionally of a given body type). ``resolution`` is the marching-cubes
    cell size in metres; ``None`` skips the mesh (SDF and labels stay available)."""
    rng = np.random.default_rng(int(seed))
    body_type, params = sample_params(rng, body_type)
    paint_name, paint = sample_paint(rng)
    palette = _palette(rng, paint)
    return _assemble(seed, body_type, params, paint_name, palette, resolution)


def _assemble(seed, body_type, params, paint_name, palette, resolution) -> ProceduralCar:
    paint = palette[PAINT]
    g = _geometry(body_type, params)
    size = (g["L"], g["W"], g["H"])
    car = ProceduralCar(
        seed=int(seed),
        body_type=body_type,
        params=params,
        paint_name=paint_name,
        paint_rgb=tuple(float(c) for c in paint),
        palette=palette,
        size_lwh=size,
        scale=NORMALISED_HALF_EXTENT / (max(size) / 2),
        _geom=g,
    )
    if resolution is not None:
        _mesh(car, resolution)
    return car


def generate_car(seed: int, body_type: str | None = None, resolution: float = 0.03) -> ProceduralCar:
    """Seeded procedural car with its mesh (metres, canonical frame, per-vertex colours)."""
    return make_car(seed, body_type, resolution)


def _mesh(car: ProceduralCar, res: float) -> None:
    from skimage.measure import marching_cubes

    g = car._geom
    lo = -np.array(car.size_lwh) / 2 - 2.5 * res
    n = np.ceil((np.array(car.size_lwh) + 5 * res) / res).astype(int) + 1
    axes = [lo[i] + res * np.arange(n[i]) for i in range(3)]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    vol = _car_sdf(g, pts)[0].reshape(n)
    # pad with "outside" so the surface is closed even if it touched the box
    vol = np.pad(vol, 1, constant_values=1.0)
    verts, faces, _, _ = marching_cubes(-vol, level=0.0, spacing=(res, res, res), allow_degenerate=False)
    verts = verts + (lo - res)
    faces = faces[:, ::-1].copy()  # outward normals
    labels = _labels(g, verts)
    colours = car.palette[labels]
    fl = labels[faces]
    face_labels = np.where(fl[:, 1] == fl[:, 2], fl[:, 1], fl[:, 0])
    car.mesh = TexturedMesh(verts.astype(np.float32), faces.astype(np.int32), vertex_colors=colours, name=f"car_{car.seed}")
    car.vertex_labels = labels
    car.face_labels = face_labels
    ext = verts.max(0) - verts.min(0)
    car.size_lwh = tuple(float(e) for e in ext)  # the analytic size (and ``scale``) agree to about a cell


def dataset_record(car: ProceduralCar) -> dict:
    """JSON-able description of a car (what ``blinr prior dataset`` writes next to each mesh)."""
    return {
        "seed": car.seed,
        "body_type": car.body_type,
        "params": car.params,
        "paint_name": car.paint_name,
        "paint_rgb": list(car.paint_rgb),
        "palette": {k: car.palette[i].tolist() for i, k in enumerate(PARTS)},
        "size_lwh": list(car.size_lwh),
        "scale": car.scale,
    }
