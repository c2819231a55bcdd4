"""Write the GET3D reference fixture from GET3D's own code (nothing of GET3D is copied into blinr).

    python tests/data/get3d/make_fixture.py --get3d /path/to/GET3D [--out tests/data/get3d]

It imports nv-tlabs/GET3D from the given checkout at run time, builds its generator
(``training.networks_get3d.GeneratorDMTETMesh``, the released architecture: ``one_3d_generator``, DMTet,
tri-plane synthesis, 8-layer mapping networks) at a reduced size (32-d latents, 16 px tri-planes, narrow
channels, a 16-cell tet grid) on the CPU from a seeded random initialisation, and runs it with its reference
(non-CUDA) ops. It writes

- ``fixture.pt``: ``{"G_ema": state_dict}``, the released checkpoint format (data only);
- ``16_compress.npz``: the tet grid in GET3D's ``data/tets`` format (``vertices``, ``tets``), a Kuhn grid
  made by blinr (GET3D's own grids are Quartet meshes; none is copied);
- ``fixture_outputs.pt``: the latents and GET3D's outputs for them (mapped ws, vertices and faces of every
  mesh, the raw ``to_rgb`` output of the texture branch at fixed surface points), the settings used, a case
  without a surface (GET3D's fix) and the same weights with ``dmtet_scale`` 0.8 / ``deformation_multiplier`` 2.

Monkeypatches, all here: ``nvdiffrast`` (rendering only, never called) is a stub module; the tet file is read
from a temporary ``data/tets`` folder (GET3D opens it relative to the working directory); ``device='cpu'``
everywhere (GET3D's ops take their reference paths for CPU tensors: ``bias_act``, ``upfirdn2d``,
``conv2d_gradfix``, ``grid_sample_gradfix``).
"""

from __future__ import annotations

import argparse
import copy
import os
import sys
import tempfile
import types
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[2]

#: the reduced generator (the released car model: latent 512, tri-planes 256, channel_base 32768, max 512)
SMALL = dict(
    z_dim=32,
    w_dim=32,
    tri_plane_resolution=16,
    channel_base=256,
    channel_max=32,
    feat_channel=16,
    mlp_latent_channel=32,
    n_implicit_layer=1,
    tet_res=16,
    dmtet_scale=1.0,
    deformation_multiplier=1.0,
)
SEED = 16
N_SHAPES = 3
PSI = 0.7
ZERO_SURFACE_BIAS = 50.0
SCALED = dict(dmtet_scale=0.8, deformation_multiplier=2.0)


def stub_nvdiffrast() -> None:
    dr = types.ModuleType("nvdiffrast.torch")

    def _missing(*_a, **_k):
        raise RuntimeError("nvdiffrast is stubbed out in make_fixture.py (rendering is not part of the fixture)")

    for name in ("RasterizeGLContext", "RasterizeCudaContext", "rasterize", "interpolate", "antialias", "texture"):
        setattr(dr, name, _missing)
    pkg = types.ModuleType("nvdiffrast")
    pkg.torch = dr
    sys.modules["nvdiffrast"] = pkg
    sys.modules["nvdiffrast.torch"] = dr


def write_tets(folder: Path, res: int) -> Path:
    sys.path.insert(0, str(REPO))
    from blinr.prior.tetgrid import kuhn_tet_grid

    g = kuhn_tet_grid((res, res, res), (0.0, 0.0, 0.0), (1.0, 1.0, 1.0))  # Quartet's grids span [0, 1]^3 too
    path = folder / f"{res}_compress.npz"
    np.savez_compressed(path, vertices=g.verts.astype(np.float32), tets=g.tets.astype(np.int32))
    return path


def build(get3d: Path, tets_file: Path, **overrides):
    small = {**SMALL, **overrides}
    stub_nvdiffrast()
    sys.path.insert(0, str(get3d))
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / "data" / "tets").mkdir(parents=True)
        (Path(tmp) / "data" / "tets" / tets_file.name).write_bytes(tets_file.read_bytes())
        cwd = os.getcwd()
        os.chdir(tmp)
        try:
            from training.networks_get3d import GeneratorDMTETMesh

            torch.manual_seed(SEED)
            G = GeneratorDMTETMesh(
                z_dim=small["z_dim"],
                c_dim=0,
                w_dim=small["w_dim"],
                img_resolution=64,
                img_channels=3,
                mapping_kwargs=dict(num_layers=8),
                device="cpu",
                use_style_mixing=False,
                iso_surface="dmtet",
                one_3d_generator=True,
                n_implicit_layer=small["n_implicit_layer"],
                deformation_multiplier=small["deformation_multiplier"],
                dmtet_scale=small["dmtet_scale"],
                feat_channel=small["feat_channel"],
                mlp_latent_channel=small["mlp_latent_channel"],
                tri_plane_resolution=small["tri_plane_resolution"],
                n_views=1,
                render_type="neural_render",
                use_tri_plane=True,
                tet_res=small["tet_res"],
                geometry_type="conv3d",
                data_camera_mode="shapenet_car",
                channel_base=small["channel_base"],
                channel_max=small["channel_max"],
                fused_modconv_default="inference_only",
            )
        finally:
            os.chdir(cwd)
    return G


@torch.no_grad()
def randomise(G) -> None:
    """GET3D initialises biases and noise strengths to zero and w_avg to zero: give every parameter and
    buffer a seeded non-trivial value (so the fixture checks each one), then w_avg = mean mapped w."""
    g = torch.Generator().manual_seed(SEED + 1)
    for name, p in G.named_parameters():
        if name.endswith("bias") or name.endswith("noise_strength"):
            p.copy_(0.2 * torch.randn(p.shape, generator=g))
    for m in (G.mapping, G.mapping_geo):
        z = torch.randn(2000, m.z_dim, generator=g)
        m.w_avg.copy_(m(z, None)[:, 0].mean(0))


@torch.no_grad()
def outputs(G, n_shapes: int = N_SHAPES, zero_surface: bool = True) -> dict:
    syn = G.synthesis
    gen = syn.generator
    tp = gen.tri_plane_synthesis
    g = torch.Generator().manual_seed(SEED + 2)
    z_geo = torch.randn(N_SHAPES, SMALL["z_dim"], generator=g)[:n_shapes]
    z_tex = torch.randn(N_SHAPES, SMALL["z_dim"], generator=g)[:n_shapes]
    ws = G.mapping(z_tex, None, truncation_psi=PSI)
    ws_geo = G.mapping_geo(z_geo, None, truncation_psi=PSI)
    sdf_feature, tex_feature = gen.get_feature(ws[:, : tp.num_ws_tex], ws_geo[:, : tp.num_ws_geo])
    ws_rest, ws_geo_rest = ws[:, tp.num_ws_tex :], ws_geo[:, tp.num_ws_geo :]
    mesh_v, mesh_f, sdf, deformation, v_deformed, _ = syn.get_geometry_prediction(ws_geo_rest, sdf_feature)
    points, rgb = [], []
    for b in range(n_shapes):
        # fixed surface points: every 7th extracted vertex (the texture query is independent of the mesh)
        pts = mesh_v[b][::7].contiguous()
        feat = gen.get_texture_prediction(tex_feature[b : b + 1], pts[None], ws_rest[b : b + 1])  # (1, N, C)
        img = feat.permute(0, 2, 1).unsqueeze(-1)  # (1, C, N, 1): the 1x1 to_rgb as GET3D applies it per pixel
        out = syn.to_rgb(img, ws_rest[b : b + 1, -1])  # (1, 3, N, 1), GET3D's image range [-1, 1]
        points.append(pts)
        rgb.append(out[0, :, :, 0].t().contiguous())
    out = {
        "z_geo": z_geo,
        "z_tex": z_tex,
        "psi": PSI,
        "ws_tex": ws,
        "ws_geo": ws_geo,
        "sdf": sdf[..., 0],
        "deformation": deformation,
        "verts": [v.contiguous() for v in mesh_v],
        "faces": [f.contiguous() for f in mesh_f],
        "points": points,
        "rgb": rgb,
        "num_ws_tex": int(G.num_ws),
        "num_ws_geo": int(G.num_ws_geo),
    }
    if not zero_surface:
        return out
    # GET3D's fix for an object without a surface: with a large SDF bias every vertex is inside
    zero = copy.deepcopy(G)
    zero.synthesis.generator.mlp_synthesis_sdf.layers[-1].bias.fill_(ZERO_SURFACE_BIAS)
    zsf, _ = zero.synthesis.generator.get_feature(ws[:2, : tp.num_ws_tex], ws_geo[:2, : tp.num_ws_geo])
    zv, zf, zsdf, *_ = zero.synthesis.get_geometry_prediction(ws_geo_rest[:2], zsf)
    out["zero_surface"] = {"bias": ZERO_SURFACE_BIAS, "sdf": zsdf[..., 0], "verts": list(zv), "faces": list(zf)}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--get3d", type=Path, required=True, help="a checkout of https://github.com/nv-tlabs/GET3D")
    ap.add_argument("--out", type=Path, default=HERE)
    args = ap.parse_args(argv)
    get3d = args.get3d.resolve()
    if not (get3d / "training" / "networks_get3d.py").is_file():
        ap.error(f"{get3d} is not a GET3D checkout (training/networks_get3d.py missing)")
    args.out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(1)
    tets_file = write_tets(args.out, SMALL["tet_res"])
    G = build(get3d, tets_file)
    G_ema = copy.deepcopy(G).eval()  # as GET3D's training loop keeps it
    randomise(G_ema)
    out = outputs(G_ema)
    out["config"] = dict(SMALL)
    # the same weights in GET3D's generator with another box and deformation bound (the chair model's 0.8)
    G2 = copy.deepcopy(build(get3d, tets_file, **SCALED)).eval()
    G2.load_state_dict(G_ema.state_dict())
    out["scaled"] = {**outputs(G2, n_shapes=1, zero_surface=False), "options": dict(SCALED)}
    torch.save({"G_ema": G_ema.state_dict()}, args.out / "fixture.pt")
    torch.save(out, args.out / "fixture_outputs.pt")
    nv = [len(v) for v in out["verts"]]
    nf = [len(f) for f in out["faces"]]
    print(f"wrote {args.out}: {len(G_ema.state_dict())} tensors, meshes {nv} verts / {nf} faces")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
