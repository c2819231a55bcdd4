"""A small OpenEXR reader (numpy only, no bpy): scanline images, single- or multi-part,
uncompressed, ZIPS or ZIP compressed, half/float/uint channels.

Blender 5.0 writes multilayer EXRs as multi-part files (one part per view layer/pass group);
:func:`read_exr` returns every channel of every part by its full name, e.g.
``"ViewLayer.Combined.R"``, ``"ViewLayer.Depth.Z"``, ``"ViewLayer.IndexOB.X"``.
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np

_MAGIC = 20000630
_DTYPES = {0: np.dtype("<u4"), 1: np.dtype("<f2"), 2: np.dtype("<f4")}
_LINES = {0: 1, 1: 1, 2: 1, 3: 16}  # NONE, RLE (unsupported), ZIPS, ZIP
_COMPRESSION_NAMES = {0: "NONE", 1: "RLE", 2: "ZIPS", 3: "ZIP", 4: "PIZ", 5: "PXR24", 6: "B44", 7: "B44A", 8: "DWAA", 9: "DWAB"}


class ExrError(ValueError):
    """The file is not an EXR this reader understands (it says why)."""


def _cstr(buf: bytes, pos: int) -> tuple[str, int]:
    end = buf.index(b"\0", pos)
    return buf[pos:end].decode("latin-1"), end + 1


def _parse_header(buf: bytes, pos: int) -> tuple[dict, int]:
    header: dict = {}
    while buf[pos] != 0:
        name, pos = _cstr(buf, pos)
        typ, pos = _cstr(buf, pos)
        (size,) = struct.unpack_from("<i", buf, pos)
        pos += 4
        value = buf[pos : pos + size]
        pos += size
        if typ == "chlist":
            chans, p = [], 0
            while value[p] != 0:
                cname, p = _cstr(value, p)
                ptype, _lin, xs, ys = struct.unpack_from("<iB3xii", value, p)
                p += 16
                chans.append((cname, ptype, xs, ys))
            header[name] = chans
        elif typ == "box2i":
            header[name] = struct.unpack("<4i", value)
        elif typ == "compression":
            header[name] = value[0]
        elif typ == "int":
            header[name] = struct.unpack("<i", value)[0]
        elif typ == "string":
            header[name] = value.decode("latin-1")
        else:
            header[name] = value
    return header, pos + 1


def _undo_zip(data: bytes, expected: int) -> bytes:
    if len(data) == expected:  # stored raw when compression would not help
        return data
    raw = np.frombuffer(zlib.decompress(data), dtype=np.uint8)
    t = (np.cumsum(raw.astype(np.int64)) - 128 * np.arange(len(raw))) % 256  # undo the byte predictor
    t = t.astype(np.uint8)
    t[0] = raw[0]
    out = np.empty_like(t)
    half = (len(t) + 1) // 2
    out[0::2] = t[:half]
    out[1::2] = t[half:]
    return out.tobytes()


def read_exr(path: str | Path) -> dict[str, np.ndarray]:
    """All channels of an EXR file as ``{name: (H, W) array}`` (float32 for half/float, uint32 for uint),
    row 0 at the top of the image."""
    path = Path(path)
    buf = path.read_bytes()
    if len(buf) < 8 or struct.unpack_from("<i", buf, 0)[0] != _MAGIC:
        raise ExrError(f"{path}: not an OpenEXR file")
    version = struct.unpack_from("<i", buf, 4)[0]
    if version & 0x200:
        raise ExrError(f"{path}: tiled EXR is not supported (write scanline images)")
    if version & 0x800:
        raise ExrError(f"{path}: deep EXR is not supported")
    multipart = bool(version & 0x1000)
    pos = 8
    headers = []
    if multipart:
        while buf[pos] != 0:
            h, pos = _parse_header(buf, pos)
            headers.append(h)
        pos += 1
    else:
        h, pos = _parse_header(buf, pos)
        headers.append(h)
    for h in headers:
        comp = h.get("compression", 0)
        if comp not in (0, 2, 3):
            raise ExrError(f"{path}: compression {_COMPRESSION_NAMES.get(comp, comp)} is not supported (use NONE, ZIPS or ZIP)")
        if h.get("type", "scanlineimage") not in ("scanlineimage",):
            raise ExrError(f"{path}: part type {h.get('type')!r} is not supported")
    # offset tables
    tables = []
    for h in headers:
        x0, y0, x1, y1 = h["dataWindow"]
        n = h.get("chunkCount", -(-(y1 - y0 + 1) // _LINES[h.get("compression", 0)]))
        tables.append(np.frombuffer(buf, dtype="<u8", count=n, offset=pos))
        pos += 8 * n
    out: dict[str, np.ndarray] = {}
    for h, table in zip(headers, tables, strict=True):
        x0, y0, x1, y1 = h["dataWindow"]
        width, height = x1 - x0 + 1, y1 - y0 + 1
        comp = h.get("compression", 0)
        lines = _LINES[comp]
        chans = h["channels"]
        if any(xs != 1 or ys != 1 for _, _, xs, ys in chans):
            raise ExrError(f"{path}: subsampled channels are not supported")
        arrays = {name: np.zeros((height, width), dtype=np.uint32 if pt == 0 else np.float32) for name, pt, _, _ in chans}
        for off in table:
            p = int(off)
            if multipart:
                p += 4  # part number
            y, size = struct.unpack_from("<ii", buf, p)
            p += 8
            nl = min(lines, y1 - y + 1)
            row_bytes = sum(_DTYPES[pt].itemsize for _, pt, _, _ in chans) * width
            data = buf[p : p + size]
            if comp in (2, 3):
                data = _undo_zip(data, row_bytes * nl)
            q = 0
            for r in range(nl):
                for name, pt, _, _ in chans:
                    dt = _DTYPES[pt]
                    arrays[name][y - y0 + r] = np.frombuffer(data, dtype=dt, count=width, offset=q)
                    q += dt.itemsize * width
        prefix = h.get("name", "")
        for name, arr in arrays.items():
            full = name if (not prefix or name.startswith(prefix + ".") or not multipart) else f"{prefix}.{name}"
            out[full] = arr
    return out
