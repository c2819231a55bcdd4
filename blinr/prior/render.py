"""Preview renders of the prior with diffrender: sample grids and interpolation strips."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch


@torch.no_grad()
def render_objects(
    G,
    w_s: torch.Tensor,
    w_t: torch.Tensor,
    size: int = 192,
    azimuth_deg: float = 35.0,
    elevation_deg: float = 18.0,
    distance: float = 2.2,
    background=(1.0, 1.0, 1.0),
) -> np.ndarray:
    """One image (N, size, size, 3) float in [0, 1] per car, Lambert-shaded, three-quarter front view."""
    import diffrender as dr

    m = G.generate(w_s, w_t)
    n = len(w_s)
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    eye = (distance * math.cos(el) * math.cos(az), distance * math.cos(el) * math.sin(az), distance * math.sin(el))
    T = dr.look_at(eye, (0.0, 0.0, -0.03), dtype=m.verts.dtype)
    f = size * 1.9
    K = dr.intrinsics(f, f, (size - 1) / 2, (size - 1) / 2, dtype=m.verts.dtype)
    if len(m.faces) == 0:
        return np.ones((n, size, size, 3), np.float32) * np.asarray(background, np.float32)
    verts_cam = dr.world_to_camera(m.verts, T)
    rast = dr.rasterize(verts_cam, m.faces, m.face_object, m.face_object, K, size=(size, size), num_images=n)
    normals = dr.vertex_normals(verts_cam, m.faces)
    albedo = dr.interpolate(m.colors, rast, m.faces)
    nrm = dr.interpolate(normals, rast, m.faces)
    shaded = dr.shade_lambert(albedo, nrm, (-0.4, -0.8, -0.6), ambient=0.45)
    img = dr.composite(shaded, rast.mask, background)
    return img.clamp(0, 1).cpu().numpy()


def tile(images: np.ndarray, cols: int) -> np.ndarray:
    n, h, w, c = images.shape
    rows = math.ceil(n / cols)
    out = np.ones((rows * h, cols * w, c), images.dtype)
    for i, im in enumerate(images):
        r, q = divmod(i, cols)
        out[r * h : (r + 1) * h, q * w : (q + 1) * w] = im
    return out


def sample_grid(G, n: int = 16, seed: int = 0, psi: float = 0.7, size: int = 192) -> np.ndarray:
    g = torch.Generator().manual_seed(seed)
    w_s, w_t = G.sample_w(n, psi=psi, generator=g)
    return tile(render_objects(G, w_s, w_t, size), int(math.ceil(math.sqrt(n))))


def interpolation_strip(G, steps: int = 8, seed: int = 0, psi: float = 0.7, size: int = 192) -> np.ndarray:
    """Linear interpolation in W (shape and texture together) between two random latents."""
    g = torch.Generator().manual_seed(seed + 1)
    w_s, w_t = G.sample_w(2, psi=psi, generator=g)
    a = torch.linspace(0, 1, steps).unsqueeze(1)
    ws = w_s[0] * (1 - a) + w_s[1] * a
    wt = w_t[0] * (1 - a) + w_t[1] * a
    return tile(render_objects(G, ws, wt, size), steps)


def _save_png(img: np.ndarray, path: Path, overwrite: bool) -> Path:
    import io

    from PIL import Image

    from blinr.io import atomic_write_bytes, check_new_output

    check_new_output(path, overwrite)
    buf = io.BytesIO()
    Image.fromarray((np.clip(img, 0, 1) * 255).round().astype(np.uint8)).save(buf, format="PNG")
    return atomic_write_bytes(path, buf.getvalue())


def sample_command(args) -> int:
    import json

    from blinr.io import check_new_output
    from blinr.prior.generator import load_prior

    out = Path(args.out)
    interp = Path(args.interp_out) if args.interp_out else out.with_name(out.stem + "_interp" + (out.suffix or ".png"))
    check_new_output(out, args.overwrite)
    check_new_output(interp, args.overwrite)
    G = load_prior("cpu", args.weights)
    _save_png(sample_grid(G, args.n, args.seed, args.psi, args.size), out, args.overwrite)
    _save_png(interpolation_strip(G, args.steps, args.seed, args.psi, args.size), interp, args.overwrite)
    print(json.dumps({"samples": str(out), "interpolation": str(interp)}))
    return 0
