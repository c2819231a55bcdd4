"""Loading GET3D checkpoints: the released file (``{'G': ..., 'G_ema': ..., 'D': ...}`` state dicts, GET3D's
``training_loop_3d.py``) or a bare ``G_ema`` state dict, by key name, refusing anything else.

The architecture is read off the tensors (latent size, mapping depth, tri-plane blocks and their channels,
feature and MLP widths); what the state dict cannot tell comes from the prior spec's options (``tet_res``,
``dmtet_scale``, ``deformation_multiplier``, ``forward``; defaults: the released car model). Every key and
shape is then checked against the generator built from that: a file that is not GET3D's fails with the
missing, unexpected and mis-shaped keys named.

The tet grid (``docs/get3d.md``): ``tets=FILE`` (a GET3D ``*_compress.npz``), else ``get3d=DIR`` (a GET3D
checkout: ``DIR/data/tets/<tet_res>_compress.npz``, also from the environment variable ``GET3D_ROOT``), else
a single ``<N>_compress.npz`` beside the checkpoint (its ``N`` is the ``tet_res``), else a Kuhn grid made in code.
"""

from __future__ import annotations

import logging
import os
import pickle
import re
from pathlib import Path

import torch

from blinr.prior.get3d.generator import FORWARD_AXES, GET3DPrior, build_networks, release_config
from blinr.prior.get3d.networks import no_init
from blinr.prior.get3d.tets import kuhn_grid, load_tet_file

log = logging.getLogger(__name__)

OPTIONS = {"tets", "get3d", "tet_res", "dmtet_scale", "deformation_multiplier", "forward", "grid"}
_LIST = 8  # keys named per category in an error


class NotAGet3dCheckpoint(ValueError):
    """The file is not a GET3D generator checkpoint (names the offending keys)."""


def _names(keys, n=_LIST) -> str:
    keys = sorted(keys)
    more = f" ... and {len(keys) - n} more" if len(keys) > n else ""
    return ", ".join(keys[:n]) + more


def _tensor_dict(d) -> bool:
    return isinstance(d, dict) and bool(d) and all(isinstance(v, torch.Tensor) for v in d.values())


def state_dict_of(ck, path) -> dict:
    """The ``G_ema`` state dict of a loaded file (or the file itself if it is a bare state dict of GET3D's
    generator); anything else raises :class:`NotAGet3dCheckpoint` naming what it holds."""
    if isinstance(ck, dict) and "G_ema" in ck:
        sd = ck["G_ema"]
        if not _tensor_dict(sd):
            raise NotAGet3dCheckpoint(f"{path}: 'G_ema' is not a state dict of tensors")
        return sd
    if _tensor_dict(ck) and any(k.startswith(("mapping.", "synthesis.")) for k in ck):
        return ck
    if isinstance(ck, dict):
        inner = next((v for v in ck.values() if _tensor_dict(v)), None)
        top = _names(map(str, ck))
        if inner is not None:
            _check_keys(inner, release_config(), f"{path}: not a GET3D checkpoint (no 'G_ema' entry; top-level keys: {top})")
        raise NotAGet3dCheckpoint(f"{path}: not a GET3D checkpoint (no 'G_ema' entry; top-level keys: {top})")
    raise NotAGet3dCheckpoint(f"{path}: not a GET3D checkpoint (a {type(ck).__name__}, not a dict with 'G_ema')")


def infer_config(sd: dict, path="") -> dict:
    """The architecture of a ``G_ema`` state dict (on top of the released defaults)."""
    cfg = release_config()
    try:
        n_map = len([k for k in sd if re.fullmatch(r"mapping\.fc\d+\.weight", k)])
        cfg["map_layers"] = n_map
        cfg["z_dim"] = int(sd["mapping.fc0.weight"].shape[1])
        cfg["w_dim"] = int(sd[f"mapping.fc{n_map - 1}.weight"].shape[0])
        tp = "synthesis.generator.tri_plane_synthesis."
        res = sorted({int(m.group(1)) for k in sd if (m := re.match(re.escape(tp) + r"b(\d+)\.", k))})
        cfg["channels"] = {r: int(sd[f"{tp}b{r}.conv1.weight"].shape[0]) for r in res}
        cfg["img_feat_dim"] = int(sd[f"{tp}b{res[0]}.togeo.weight"].shape[0]) // 3
        mlp = "synthesis.generator.mlp_synthesis_tex.layers."
        n_mlp = len([k for k in sd if re.fullmatch(re.escape(mlp) + r"\d+\.weight", k)])
        cfg["n_implicit_layer"] = n_mlp - 1
        cfg["mlp_latent_channel"] = int(sd[f"{mlp}0.weight"].shape[0])
        cfg["feat_channel"] = int(sd["synthesis.to_rgb.weight"].shape[1])
    except (KeyError, IndexError, ValueError) as exc:
        _check_keys(sd, release_config(), f"{path}: not a GET3D generator state dict ({exc!r} missing)")
        raise NotAGet3dCheckpoint(f"{path}: not a GET3D generator state dict ({exc!r})") from None
    if not res or n_map == 0 or n_mlp < 2:
        _check_keys(sd, release_config(), f"{path}: not a GET3D generator state dict")
    return cfg


def expected_shapes(cfg: dict) -> dict[str, tuple]:
    """Key -> shape of the generator of ``cfg`` (built without initialisation)."""
    with no_init():
        holder = torch.nn.Module()
        build_networks(holder, cfg)
    return {k: tuple(v.shape) for k, v in holder.state_dict().items()}


def _check_keys(sd: dict, cfg: dict, what: str) -> None:
    want = expected_shapes(cfg)
    missing = sorted(set(want) - set(sd))
    unexpected = sorted(set(sd) - set(want))
    shapes = sorted(
        f"{k} {tuple(sd[k].shape)} (expected {want[k]})" for k in set(want) & set(sd) if tuple(sd[k].shape) != want[k]
    )
    if missing or unexpected or shapes:
        parts = []
        if missing:
            parts.append(f"missing {len(missing)} keys: {_names(missing)}")
        if unexpected:
            parts.append(f"unexpected {len(unexpected)} keys: {_names(unexpected)}")
        if shapes:
            parts.append(f"{len(shapes)} keys of the wrong shape: {_names(shapes)}")
        raise NotAGet3dCheckpoint(f"{what}: " + "; ".join(parts))


def parse_spec(spec: str) -> tuple[Path, dict]:
    """``get3d:PATH[?key=value&...]`` (or just ``PATH[?...]``) -> (path, options)."""
    body = spec[len("get3d:") :] if spec.startswith("get3d:") else spec
    path, _, query = body.partition("?")
    if not path:
        raise ValueError(f"prior spec {spec!r}: no checkpoint path (get3d:PATH)")
    opts: dict = {}
    for item in filter(None, query.split("&")):
        k, eq, v = item.partition("=")
        if not eq or k not in OPTIONS:
            raise ValueError(f"prior spec {spec!r}: bad option {item!r} (options: {', '.join(sorted(OPTIONS))})")
        opts[k] = v
    for k in ("tet_res",):
        if k in opts:
            opts[k] = int(opts[k])
    for k in ("dmtet_scale", "deformation_multiplier"):
        if k in opts:
            opts[k] = float(opts[k])
    if "forward" in opts and opts["forward"] not in FORWARD_AXES:
        raise ValueError(f"prior spec {spec!r}: forward must be one of {', '.join(FORWARD_AXES)}")
    if "grid" in opts and not re.fullmatch(r"kuhn(:\d+)?", opts["grid"]):
        raise ValueError(f"prior spec {spec!r}: grid must be kuhn or kuhn:N")
    return Path(path).expanduser(), opts


def find_tets(path: Path, opts: dict, tet_res: int | None) -> tuple[Path | None, int | None]:
    """(tets file or None, the tet_res it implies)."""
    if opts.get("tets"):
        f = Path(opts["tets"]).expanduser()
        if not f.is_file():
            raise FileNotFoundError(f"tets file {f} not found")
        m = re.fullmatch(r"(\d+)_compress\.npz", f.name)
        return f, (int(m.group(1)) if m else None)
    root = opts.get("get3d") or os.environ.get("GET3D_ROOT")
    res = tet_res or release_config()["tet_res"]
    if root:
        f = Path(root).expanduser() / "data" / "tets" / f"{res}_compress.npz"
        if not f.is_file():
            raise FileNotFoundError(f"GET3D checkout {root}: {f} not found (tet_res {res})")
        return f, res
    beside = sorted(path.parent.glob("*_compress.npz"))
    if tet_res is not None:
        beside = [f for f in beside if f.name == f"{tet_res}_compress.npz"]
    if len(beside) == 1:
        return beside[0], int(beside[0].name.split("_")[0])
    return None, tet_res


def load_get3d(spec: str | Path, device="cpu") -> GET3DPrior:
    """GET3D's generator from a checkpoint (``get3d:PATH[?options]`` or a path), in eval mode, weights frozen."""
    path, opts = parse_spec(str(spec))
    if not path.is_file():
        raise FileNotFoundError(f"no GET3D checkpoint at {path}")
    try:  # data only: tensors and plain containers, never code
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError) as exc:
        raise NotAGet3dCheckpoint(f"{path}: not a GET3D checkpoint ({str(exc).splitlines()[0]})") from None
    sd = state_dict_of(ck, path)
    cfg = infer_config(sd, path)
    tets_file, res = find_tets(path, opts, opts.get("tet_res"))
    cfg["tet_res"] = int(opts.get("tet_res") or res or cfg["tet_res"])
    for k in ("dmtet_scale", "deformation_multiplier", "forward"):
        if k in opts:
            cfg[k] = opts[k]
    _check_keys(sd, cfg, f"{path}: not the GET3D generator its tensors describe")
    if opts.get("grid", "").startswith("kuhn"):
        tets_file = None
    if tets_file is not None:
        grid = load_tet_file(tets_file, cfg["dmtet_scale"])
    else:
        n = int(opts["grid"].split(":")[1]) if ":" in opts.get("grid", "") else max(2, cfg["tet_res"] // 2)
        if "grid" not in opts:
            log.warning(
                "GET3D prior %s: no GET3D tets file found (tets=, get3d= or GET3D_ROOT); using a Kuhn grid of "
                "%d cells per side made in code",
                path,
                n,
            )
        grid = kuhn_grid(n, cfg["dmtet_scale"])
    with no_init():
        G = GET3DPrior(cfg, grid=grid)
    G.load_state_dict({k: v.float() for k, v in sd.items()}, strict=True)
    G.meta = {
        "kind": "get3d",
        "checkpoint": str(path),
        "tets": grid.source,
        "tet_res": cfg["tet_res"],
        "options": {k: v for k, v in opts.items()},
    }
    return G.to(device).eval().requires_grad_(False)
