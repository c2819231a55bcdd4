"""Build the installable add-on zip (Blender >= 4.2 extension: ``blender_manifest.toml`` at the zip
root next to ``__init__.py``). bpy-free; deterministic bytes (fixed timestamps, sorted entries)."""

from __future__ import annotations

import io
import tomllib
import zipfile
from pathlib import Path

ADDON_DIR = Path(__file__).resolve().parents[2] / "blender_addon"
REQUIRED = ("schema_version", "id", "version", "name", "tagline", "maintainer", "type", "blender_version_min", "license")


def read_manifest(addon_dir: Path = ADDON_DIR) -> dict:
    path = addon_dir / "blender_manifest.toml"
    try:
        manifest = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: missing (the add-on folder must hold blender_manifest.toml)") from None
    missing = [k for k in REQUIRED if k not in manifest]
    if missing:
        raise ValueError(f"{path}: fields missing: {missing}")
    if manifest["type"] != "add-on":
        raise ValueError(f"{path}: type must be 'add-on', got {manifest['type']!r}")
    return manifest


def build_addon_zip(out_dir, addon_dir: Path = ADDON_DIR, overwrite: bool = False) -> Path:
    """Write ``OUT_DIR/<id>-<version>.zip`` and return its path."""
    from blinr.io import atomic_write_bytes, check_new_output

    manifest = read_manifest(addon_dir)
    out = check_new_output(Path(out_dir) / f"{manifest['id']}-{manifest['version']}.zip", overwrite=overwrite)
    files = sorted(p for p in addon_dir.rglob("*") if p.is_file() and "__pycache__" not in p.parts and p.suffix != ".pyc")
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for p in files:
            info = zipfile.ZipInfo(p.relative_to(addon_dir).as_posix(), date_time=(2024, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, p.read_bytes())
    return atomic_write_bytes(out, buf.getvalue())
