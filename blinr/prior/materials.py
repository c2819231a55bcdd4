"""Procedural car materials and detail (recipe ``materials``): sub-part *slots* with their own colour and a
specular weight, on top of the procedural cars of :mod:`blinr.prior.procedural` (same geometry, same parts).

The shipped recipe paints every part in one colour (:data:`blinr.prior.procedural.PARTS`). This recipe splits
the surface into :data:`SLOTS`, each belonging to one of those parts (:data:`SLOT_PART`):

- paint: body, a *roof* panel (two-tone roofs: 15 % of cars, black or white), a *lower* band and a *sill* band
  (dirt: 45 % of cars, the sill twice as dirty as the band above it, the paint's specular weight lowered);
- glass; *frame*: the B-pillar between the side windows (black on 70 % of cars, body colour otherwise);
- *belt*: a strip along the beltline under the side windows (chrome 35 %, black 40 %, body colour 25 %);
- tyre, rim, head light, tail light, trim (grille, cladding), *plate*: front and rear licence plates
  (white 75 %, yellow 10 %, none 15 %: bumper colour).

Every slot has an albedo (RGB) and a specular weight (the weight of the sun lobe in :mod:`blinr.fit.light`): paint
with clearcoat 0.25-0.5 (10 % of cars a worn, matte paint: 0.08-0.18), glass ~0.8, chrome 0.9, rubber 0.02, ...

The material draws use the texture latent's dimensions that the shipped recipe leaves unused
(``z_T[TEXTURE_LATENT_DIM:]``, :data:`MATERIAL_LATENT_DIM` of them), so car i of the materials training set has
the shape and base palette of the shipped training car i; ``make_material_car(seed)`` draws the same
distribution from the seeded generator after ``make_car``'s draws (held-out cars). Plain ``make_car`` /
``car_from_latent`` are unchanged (the shipped prior's training stays reproducible).
"""

from __future__ import annotations

import numpy as np

from blinr.prior.procedural import (
    GLASS,
    HEADLIGHT,
    PAINT,
    PARTS,
    RIM,
    TAILLIGHT,
    TEXTURE_LATENT_DIM,
    TRIM,
    TYRE,
    ProceduralCar,
    _car_sdf,
    _half_width,
    _labels,
    _phi,
    car_from_latent,
    make_car,
)

SLOTS = ("paint", "roof", "lower", "sill", "glass", "frame", "belt", "tyre", "rim", "headlight", "taillight", "trim",
         "plate")
(S_PAINT, S_ROOF, S_LOWER, S_SILL, S_GLASS, S_FRAME, S_BELT, S_TYRE, S_RIM, S_HEAD, S_TAIL, S_TRIM,
 S_PLATE) = range(len(SLOTS))
# the part (procedural.PARTS index) each slot belongs to: frames, belt strips and plates are trim
SLOT_PART = (PAINT, PAINT, PAINT, PAINT, GLASS, TRIM, TRIM, TYRE, RIM, HEADLIGHT, TAILLIGHT, TRIM, TRIM)
_PART_SLOT = {PAINT: S_PAINT, GLASS: S_GLASS, TYRE: S_TYRE, RIM: S_RIM, HEADLIGHT: S_HEAD, TAILLIGHT: S_TAIL,
              TRIM: S_TRIM}
MATERIAL_LATENT_DIM = 12  # z_T[17:29]: the shipped recipe's unused texture dimensions (z_dim 32)
CHROME = np.array([0.80, 0.81, 0.83])
DIRT = np.array([0.33, 0.29, 0.23])


def _u(z):
    return float(_phi(z))


def materials_from_latent(z: np.ndarray, palette: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict]:
    """(slot albedo (S, 3), slot specular (S,), the draws as a dict) from standard-normal ``z``
    (MATERIAL_LATENT_DIM entries used) and the car's part palette (:func:`procedural.palette_from_latent`)."""
    z = np.asarray(z, dtype=np.float64)[:MATERIAL_LATENT_DIM]
    paint = palette[PAINT].astype(np.float64)
    alb = np.stack([palette[SLOT_PART[s]] for s in range(len(SLOTS))]).astype(np.float64)
    spec = np.zeros(len(SLOTS))
    # paint: clearcoat, or (10 %) a worn matte paint
    u = _u(z[0])
    paint_spec = 0.08 + 0.10 * (u / 0.1) if u < 0.1 else 0.25 + 0.25 * (u - 0.1) / 0.9
    # two-tone roof
    u = _u(z[1])
    two_tone = "none" if u < 0.85 else ("black" if u < 0.955 else "white")
    roof = {"none": paint, "black": np.array([0.05, 0.05, 0.06]), "white": np.array([0.90, 0.90, 0.89])}[two_tone]
    alb[S_ROOF] = roof
    # dirt toward the sills
    u = _u(z[2])
    dirt = 0.0 if u < 0.55 else 0.15 + 0.55 * (u - 0.55) / 0.45
    dirt_rgb = np.clip(DIRT + 0.04 * z[3], 0, 1)
    alb[S_PAINT] = paint
    alb[S_LOWER] = (1 - 0.5 * dirt) * paint + 0.5 * dirt * dirt_rgb
    alb[S_SILL] = (1 - dirt) * paint + dirt * dirt_rgb
    # B-pillar frame
    black_frame = _u(z[4]) < 0.7
    alb[S_FRAME] = np.array([0.04, 0.04, 0.05]) if black_frame else paint
    # beltline strip
    u = _u(z[5])
    belt = "chrome" if u < 0.35 else ("black" if u < 0.75 else "body")
    alb[S_BELT] = {"chrome": CHROME, "black": np.array([0.06, 0.06, 0.07]), "body": paint}[belt]
    # licence plates
    u = _u(z[6])
    plate = "white" if u < 0.75 else ("yellow" if u < 0.85 else "none")
    alb[S_PLATE] = {"white": np.array([0.86, 0.86, 0.84]), "yellow": np.array([0.88, 0.74, 0.12]),
                    "none": paint}[plate] + (0.02 * z[7] if plate != "none" else 0.0)
    # specular weights
    spec[[S_PAINT, S_ROOF]] = paint_spec
    spec[S_LOWER] = paint_spec * (1 - 0.5 * dirt)
    spec[S_SILL] = paint_spec * (1 - 0.9 * dirt)
    spec[S_GLASS] = 0.8 + 0.05 * np.clip(z[8], -2, 2)
    spec[S_FRAME] = 0.15 if black_frame else paint_spec
    spec[S_BELT] = {"chrome": 0.9, "black": 0.15, "body": paint_spec}[belt]
    spec[S_TYRE] = 0.02
    rim_bright = float(palette[RIM].mean()) > 0.6
    spec[S_RIM] = 0.7 if rim_bright else 0.35
    spec[S_HEAD] = 0.6 + 0.05 * np.clip(z[9], -2, 2)
    spec[S_TAIL] = 0.4 + 0.05 * np.clip(z[10], -2, 2)
    spec[S_TRIM] = 0.1 + 0.03 * np.clip(z[11], -2, 2)
    spec[S_PLATE] = 0.25 if plate != "none" else paint_spec
    draws = dict(paint_specular=round(float(paint_spec), 4), two_tone=two_tone, dirt=round(float(dirt), 4),
                 frame="black" if black_frame else "body", belt=belt, plate=plate)
    return np.clip(alb, 0, 1).astype(np.float32), np.clip(spec, 0, 1).astype(np.float32), draws


def slots_of(g: dict, p: np.ndarray) -> np.ndarray:
    """Slot index (:data:`SLOTS`) of surface points (N, 3) of the canonical frame (metres) of a car's geometry ``g``."""
    lab = _labels(g, p)
    _, body, tyre = _car_sdf(g, p)
    q = p + g["centre"]
    x, y, z = q[:, 0], np.abs(q[:, 1]), q[:, 2]
    L, W, H = g["L"], g["W"], g["H"]
    slot = np.array([_PART_SLOT[int(k)] for k in range(len(PARTS))])[lab]
    paint = lab == PAINT
    on_body = body < tyre
    # roof panel: the paint above the greenhouse
    slot[paint & (z > H - 0.08)] = S_ROOF
    # dirt bands toward the sills (paint and the sides of the bumpers)
    slot[paint & (z < g["zc"] + 0.30)] = S_LOWER
    slot[paint & (z < g["zc"] + 0.13)] = S_SILL
    # B-pillar: between the side windows, in the greenhouse band
    hw = _half_width(g, z) + g["r"]
    band = (z > g["z_belt"] + 0.04) & (z < H - 0.07)
    side = y > hw - 0.07
    x_b = 0.5 * (g["x_ws_top"] + g["x_rf_rear"])
    slot[(paint | (lab == GLASS)) & band & side & (np.abs(x - x_b) < 0.07) & on_body] = S_FRAME
    # beltline strip under the side windows
    zt = max(H - g["r"], g["z_belt"] + 1e-3)
    x_front = g["x_ws_base"] + (g["x_ws_top"] - g["x_ws_base"]) * np.clip(0.04 / (zt - g["z_belt"]), 0, 1)
    x_back = g["x_rw_base"] + (g["x_rf_rear"] - g["x_rw_base"]) * np.clip(0.04 / (zt - g["z_belt"]), 0, 1)
    belt = paint & side & (np.abs(z - g["z_belt"]) < 0.035) & (x < x_front - 0.12) & (x > x_back + 0.10)
    slot[belt] = S_BELT
    # licence plates: front below the grille, rear below the tail lights, on the bumper faces
    zl = g["z_nose"] - 0.07 - g["light_h"] / 2
    z_front = max(0.5 * (g["zc"] + g["r"] + zl), g["zc"] + 0.16)
    hatch = g["body_type"] in ("hatchback", "suv", "van", "wagon")
    zt_l = (g["z_deck"] - 0.06 if hatch else g["z_tail"]) - 0.05 - g["light_h"] / 2
    z_rear = max(zt_l - 0.10, g["zc"] + g["r"] + 0.08)
    plate_w = 0.26
    front = (x > L / 2 - 0.10) & (y < plate_w) & (np.abs(z - z_front) < 0.06)
    rear = (x < -L / 2 + 0.10) & (y < plate_w) & (np.abs(z - z_rear) < 0.06)
    slot[(front | rear) & on_body & (lab != GLASS) & (y < 0.45 * W)] = S_PLATE
    return slot


def add_materials(car: ProceduralCar, z_material: np.ndarray) -> ProceduralCar:
    """Give a procedural car the materials of ``z_material`` (in place; returns it): ``car.slot_albedo`` (S, 3),
    ``car.slot_specular`` (S,), ``car.material_draws``; its mesh (if any) recoloured per slot, ``car.vertex_slots``."""
    alb, spec, draws = materials_from_latent(z_material, car.palette)
    car.slot_albedo, car.slot_specular, car.material_draws = alb, spec, draws
    if car.mesh is not None:
        slots = slots_of(car._geom, car.mesh.vertices.astype(np.float64))
        car.vertex_slots = slots
        car.mesh.vertex_colors = alb[slots]
    return car


def material_car_from_latent(z_shape: np.ndarray, z_texture: np.ndarray, resolution: float | None = None,
                             seed: int = -1) -> ProceduralCar:
    """:func:`procedural.car_from_latent` with materials from ``z_texture[TEXTURE_LATENT_DIM:]``."""
    car = car_from_latent(z_shape, z_texture, resolution, seed)
    z_mat = np.asarray(z_texture, dtype=np.float64)[TEXTURE_LATENT_DIM:TEXTURE_LATENT_DIM + MATERIAL_LATENT_DIM]
    if len(z_mat) < MATERIAL_LATENT_DIM:
        raise ValueError(f"z_texture needs {TEXTURE_LATENT_DIM + MATERIAL_LATENT_DIM} dimensions, got {len(z_texture)}")
    return add_materials(car, z_mat)


def make_material_car(seed: int, body_type: str | None = None, resolution: float | None = 0.03) -> ProceduralCar:
    """``make_car(seed)`` (same shape and palette) with materials drawn after its draws (held-out cars)."""
    car = make_car(seed, body_type, resolution)
    rng = np.random.default_rng([int(seed), 23])  # an independent stream: make_car's own draws stay as they are
    return add_materials(car, rng.standard_normal(MATERIAL_LATENT_DIM))


def slot_targets_at(car: ProceduralCar, points: np.ndarray, normalised: bool = False):
    """(slots (N,), albedo (N, 3), specular (N,)) of a material car at surface points."""
    p = np.asarray(points, dtype=np.float64)
    if normalised:
        p = p / car.scale
    s = slots_of(car._geom, p)
    return s, car.slot_albedo[s], car.slot_specular[s]
