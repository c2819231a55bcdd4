"""Cycles reference views: CPU, seeded, small sample counts; colour, object-index mask and
planar depth come back as numpy arrays read from the multilayer EXR Blender writes (the Viewer
image and ``Render Result.pixels`` are empty in background mode).

Masks and depth are those of the first camera sample of each pixel (Cycles writes the data
passes on sample 0); with ``filter_width`` near 0 that sample is the pixel centre, the same
point a rasterizer samples, so masks compare one to one with diffrender's ``rast.object``.
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from blinr.blender.exr import read_exr

BACKGROUND_DEPTH = 1e9  # Cycles writes 1e10 where no surface is hit


@dataclass
class CyclesRender:
    """Arrays of one Cycles render: ``rgb`` (H, W, 3) linear float, ``alpha`` (H, W), ``object_index``
    (H, W) int32 (pass_index of the object seen at the pixel centre, 0 = none), ``depth`` (H, W)
    camera z in metres (inf = background), ``seconds`` the render wall time, ``exr`` the file."""

    rgb: np.ndarray
    alpha: np.ndarray
    object_index: np.ndarray
    depth: np.ndarray
    seconds: float
    exr: Path

    def mask(self, index: int) -> np.ndarray:
        return self.object_index == int(index)

    def srgb8(self) -> np.ndarray:
        """The colour as (H, W, 3) uint8 sRGB (for previews)."""
        return (np.clip(linear_to_srgb(self.rgb), 0, 1) * 255 + 0.5).astype(np.uint8)


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0, None)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def configure_cycles(scene=None, *, samples: int = 8, seed: int = 0, filter_width: float = 0.01, threads: int | None = None,
                     transparent: bool = False, max_bounces: int = 4) -> None:
    """Cycles on the CPU, ``samples`` per pixel, fixed ``seed`` (bit-identical reruns), no denoiser."""
    import bpy

    scene = scene or bpy.context.scene
    scene.render.engine = "CYCLES"
    c = scene.cycles
    c.device = "CPU"
    c.samples = int(samples)
    c.use_adaptive_sampling = False
    c.use_denoising = False
    c.seed = int(seed)
    c.use_animated_seed = False
    c.filter_width = float(filter_width)
    c.max_bounces = max_bounces
    c.diffuse_bounces = min(2, max_bounces)
    c.glossy_bounces = min(2, max_bounces)
    c.transmission_bounces = min(2, max_bounces)
    c.transparent_max_bounces = 4
    scene.render.film_transparent = transparent
    if threads:
        scene.render.threads_mode = "FIXED"
        scene.render.threads = int(threads)
    scene.render.use_persistent_data = False


def render_passes(scene=None, *, out_path: str | Path | None = None, samples: int = 8, seed: int = 0, filter_width: float = 0.01,
                  threads: int | None = None, frame: int | None = None, transparent: bool = False) -> CyclesRender:
    """Render the active camera of ``scene`` with Cycles and read colour, object index and depth back
    from the multilayer EXR at ``out_path`` (a temporary file if None)."""
    import bpy

    scene = scene or bpy.context.scene
    if scene.camera is None:
        raise ValueError("render_passes: the scene has no active camera")
    configure_cycles(scene, samples=samples, seed=seed, filter_width=filter_width, threads=threads, transparent=transparent)
    scene.render.resolution_percentage = 100  # masks and depth at the camera's own pixel grid
    if frame is not None:
        scene.frame_set(int(frame))
    vl = scene.view_layers[0]
    vl.use_pass_combined = True
    vl.use_pass_z = True
    vl.use_pass_object_index = True
    ims = scene.render.image_settings
    ims.media_type = "MULTI_LAYER_IMAGE"
    ims.file_format = "OPEN_EXR_MULTILAYER"
    ims.color_depth = "32"
    ims.exr_codec = "ZIP"
    tmpdir = None
    if out_path is None:
        tmpdir = tempfile.TemporaryDirectory(prefix="blinr_cycles_")
        out_path = Path(tmpdir.name) / "render.exr"
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    old = scene.render.filepath, scene.render.use_file_extension
    scene.render.filepath = str(out_path)
    scene.render.use_file_extension = False
    t0 = time.perf_counter()
    try:
        bpy.ops.render.render(write_still=True, scene=scene.name)
    finally:
        scene.render.filepath, scene.render.use_file_extension = old
    seconds = time.perf_counter() - t0
    ch = read_exr(out_path)
    prefix = vl.name + "."

    def get(name):
        for k in (prefix + name, name):
            if k in ch:
                return ch[k]
        raise KeyError(f"{out_path}: no channel {name!r} (have {sorted(ch)})")

    rgb = np.stack([get("Combined.R"), get("Combined.G"), get("Combined.B")], -1)
    alpha = get("Combined.A")
    index = np.rint(get("Object Index.X")).astype(np.int32)
    depth = get("Depth.Z").astype(np.float64)
    depth[depth >= BACKGROUND_DEPTH] = np.inf
    result = CyclesRender(rgb=rgb, alpha=alpha, object_index=index, depth=depth, seconds=seconds, exr=out_path)
    if tmpdir is not None:
        result.exr = Path("<deleted>")
        tmpdir.cleanup()
    return result


def render_png(path: str | Path, scene=None, *, samples: int = 16, seed: int = 0, frame: int | None = None,
               threads: int | None = None, filter_width: float = 1.5, transparent: bool = False) -> Path:
    """Render the active camera to an 8-bit sRGB PNG at ``path`` (replays, previews); RGBA with a
    transparent film when ``transparent``."""
    import bpy

    scene = scene or bpy.context.scene
    configure_cycles(scene, samples=samples, seed=seed, filter_width=filter_width, threads=threads, transparent=transparent)
    if frame is not None:
        scene.frame_set(int(frame))
    ims = scene.render.image_settings
    ims.media_type = "IMAGE"
    ims.file_format = "PNG"
    ims.color_mode = "RGBA" if transparent else "RGB"
    ims.color_depth = "8"
    scene.view_settings.view_transform = "Standard"
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    old = scene.render.filepath, scene.render.use_file_extension
    scene.render.filepath = str(path)
    scene.render.use_file_extension = False
    try:
        bpy.ops.render.render(write_still=True, scene=scene.name)
    finally:
        scene.render.filepath, scene.render.use_file_extension = old
    return path
