"""diffrender speed/accuracy benchmark: forward+backward of car-like meshes, patches and a full frame.

Prints a human-readable table and, as its last stdout line, one JSON object:
faces, res, b1_ms, b8_ms, b32_ms (128x128 patches, one ~2k-face closed car each, covering ~1/4 of the
patch), frame_ms (1600x900, 10 cars, depth-composited), peak_mb (process peak RSS after the b32 runs),
grad_rel_err (translation gradient vs central finite differences of the supersampled ideal image, averaged
over sub-pixel shifts), *_cpu_ms (process CPU time, a load-robust companion of each wall time), and,
when mitsuba is importable, mitsuba_b1_ms (llvm_ad_rgb, direct_projective, 4 spp, same mesh/camera/res)
and speedup_vs_mitsuba = mitsuba_b1_ms / b1_ms. Timings are medians.

    python benchmarks/raster.py [--quick] [--threads N] [--no-mitsuba]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import statistics
import sys
import time
from pathlib import Path

# the fit runs under `import blinr`'s passive OpenMP wait policy; without it two spinning threads on a loaded 2-core
# machine make every parallel op ~100 x slower (b1 ~0.5 s instead of ~12 ms at load 2); set before torch loads
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(1, str(Path(__file__).resolve().parent))
import diffrender as dr  # noqa: E402
from diffrender.primitives import car_like, yaw_matrix  # noqa: E402

RES = 128
CAR_SCALE = 4.5  # metres: canonical half-length 0.45 -> a 4 m car
LIGHT = (0.3, -1.0, -0.6)
BG = (0.55, 0.6, 0.65)


def patch_scene(batch: int, seed: int = 0):
    """``batch`` car patches: canonical verts, per-image pose, K (B, 3, 3) so that a car covers ~1/4 of a patch."""
    g = torch.Generator().manual_seed(seed)
    v, f = car_like()
    yaw = (torch.rand(batch, generator=g) - 0.5) * 2 * math.pi
    dist = 10.0 + 5 * torch.rand(batch, generator=g)
    trans = torch.stack([(torch.rand(batch, generator=g) - 0.5) * 0.4, 0.1 * torch.rand(batch, generator=g), dist], -1)
    fx = 1.0 * RES * dist / CAR_SCALE  # a 4 m car spans ~0.85 of the patch: mask ~1/4 of the patch on average
    K = torch.zeros(batch, 3, 3)
    K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = fx, fx, (RES - 1) / 2, (RES - 1) / 2, 1
    return v, f, yaw, trans, K


# object (x fwd, y left, z up) -> camera (x right, y down, z fwd), seen from behind-ish, tilted down a little
TILT = torch.tensor([[1.0, 0.0, 0.0], [0.0, math.cos(0.25), -math.sin(0.25)], [0.0, math.sin(0.25), math.cos(0.25)]])


def pose_verts(v: torch.Tensor, yaw: torch.Tensor, trans: torch.Tensor, scale: torch.Tensor | float = CAR_SCALE) -> torch.Tensor:
    """Packed camera-frame verts (B * V, 3) of B cars with yaw (B,), camera-frame translation (B, 3)."""
    R = TILT @ torch.tensor([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]]) @ yaw_matrix(yaw)  # (B, 3, 3)
    vc = (v[None] * scale) @ R.transpose(-1, -2) + trans[:, None]
    return vc.reshape(-1, 3)


def render(vc, faces, face_image, face_object, K, size, colors, topology=None, aa=True):
    """The fit's pipeline: rasterize, interpolate, Lambert shading, antialias (``aa``; else a hard composite)."""
    # closed, outward-wound cars: back faces are never visible (the fitter culls them too, blinr/fit/render.py)
    rast = dr.rasterize(vc, faces, face_image, face_object, K, size, cull_backfaces=True)
    normals = dr.vertex_normals(vc, faces)
    # albedo and normals in one pass; shaded on the covered pixels only (packed) when antialias composites
    attr = dr.interpolate(torch.cat([colors, normals], -1), rast, faces, packed=aa)
    col = dr.shade_lambert(attr[..., :3], attr[..., 3:], LIGHT, 0.35)
    bg = torch.tensor(BG)
    if aa:
        return dr.antialias(col, rast, vc, faces, K, bg, topology=topology), rast
    return dr.composite(col, rast.mask, bg), rast


def packed(v, f, batch):
    nv, nf = v.shape[0], f.shape[0]
    faces = (f[None] + (torch.arange(batch) * nv)[:, None, None]).reshape(-1, 3)
    face_image = torch.arange(batch).repeat_interleave(nf)
    return faces, face_image, face_image.clone()


def car_colors(nv, batch, seed=1):
    g = torch.Generator().manual_seed(seed)
    base = 0.2 + 0.7 * torch.rand(batch, 1, 3, generator=g)
    return base.expand(batch, nv, 3).reshape(-1, 3).contiguous()


def time_patches(batch: int, reps: int) -> tuple[float, float]:
    v, f, yaw, trans, K = patch_scene(batch)
    faces, fimg, fobj = packed(v, f, batch)
    colors = car_colors(v.shape[0], batch)
    topo = dr.edge_topology(faces, fimg if batch > 1 else None)  # the faces are fixed: one topology for every render
    with torch.no_grad():
        target = render(pose_verts(v, yaw + 0.1, trans + 0.05), faces, fimg, fobj, K, (RES, RES), colors, topo)[0]
    times, cpu, cover = [], [], 0.0
    for i in range(reps + 2):
        t = trans.clone().requires_grad_(True)
        y = yaw.clone().requires_grad_(True)
        t0, c0 = time.perf_counter(), time.process_time()
        img, rast = render(pose_verts(v, y, t), faces, fimg, fobj, K, (RES, RES), colors, topo)
        loss = (img - target).square().mean()
        loss.backward()
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
        if i >= 2:
            times.append(dt * 1e3)
            cpu.append(dc * 1e3)
        cover = float(rast.mask.float().mean())
    return statistics.median(times), cover, statistics.median(cpu)


def time_frame(reps: int, seed: int = 3) -> tuple[float, int]:
    """1600x900 frame with 10 cars on a ground plane in front of the camera (overlapping), fwd+bwd."""
    g = torch.Generator().manual_seed(seed)
    v, f = car_like()
    n = 10
    yaw = (torch.rand(n, generator=g) - 0.5) * 2 * math.pi
    dist = 7 + 30 * torch.rand(n, generator=g)
    lateral = (torch.rand(n, generator=g) - 0.5) * 0.9 * dist
    trans = torch.stack([lateral, 1.2 + 0 * dist, dist], -1)  # camera 1.2 m above the car centres
    K = dr.intrinsics(1266.0, 1266.0, 816.0, 491.0)
    faces, _, fobj = packed(v, f, n)
    fimg = torch.zeros_like(fobj)
    colors = car_colors(v.shape[0], n)
    topo = dr.edge_topology(faces)  # one image: no face_image needed
    with torch.no_grad():
        target = render(pose_verts(v, yaw + 0.05, trans + 0.05), faces, fimg, fobj, K, (900, 1600), colors, topo)[0]
    times, cpu = [], []
    for i in range(reps + 1):
        t = trans.clone().requires_grad_(True)
        t0, c0 = time.perf_counter(), time.process_time()
        img, rast = render(pose_verts(v, yaw, t), faces, fimg, fobj, K, (900, 1600), colors, topo)
        loss = (img - target).square().mean()
        loss.backward()
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
        if i >= 1:
            times.append(dt * 1e3)
            cpu.append(dc * 1e3)
    return statistics.median(times), int(rast.object.unique().numel() - 1), statistics.median(cpu)


def grad_rel_err(shifts: int = 6, h: float = 0.01, ss: int = 4) -> float:
    """|g - g_fd| / |g_fd| for the translation gradient of a weighted image loss: analytic (antialiased render) vs
    central differences of the ideal image (hard render at ss x ss supersampling, box-downsampled), both averaged
    over sub-pixel shifts."""
    v, f, yaw, trans, K = patch_scene(1, seed=5)
    faces, fimg, fobj = packed(v, f, 1)
    colors = car_colors(v.shape[0], 1)
    topo = dr.edge_topology(faces)
    g = torch.Generator().manual_seed(7)
    low = torch.rand(1, 3, 6, 6, generator=g)
    wimg = torch.nn.functional.interpolate(low, size=(RES, RES), mode="bicubic", align_corners=True).permute(0, 2, 3, 1) + 0.5
    K_ss = dr.crop_intrinsics(K, dr.full_frame_box(RES, RES)[None], (RES * ss, RES * ss))

    def ideal(t):
        img, _ = render(pose_verts(v, yaw, t), faces, fimg, fobj, K_ss, (RES * ss, RES * ss), colors, aa=False)
        return torch.nn.functional.avg_pool2d(img.permute(0, 3, 1, 2), ss).permute(0, 2, 3, 1)

    px = float(trans[0, 2] / K[0, 0, 0])  # metres per pixel at the car
    ga, gf = torch.zeros(3), torch.zeros(3)
    for _ in range(shifts):
        t = trans + torch.cat([(torch.rand(1, 2, generator=g) - 0.5) * px, torch.zeros(1, 1)], -1)
        tt = t.clone().requires_grad_(True)
        img, _ = render(pose_verts(v, yaw, tt), faces, fimg, fobj, K, (RES, RES), colors, topo)
        (img * wimg).sum().backward()
        ga += tt.grad[0]
        with torch.no_grad():
            for ax in range(3):
                e = torch.zeros(1, 3)
                e[0, ax] = h * (3 if ax == 2 else 1)
                gf[ax] += ((ideal(t + e) - ideal(t - e)) * wimg).sum() / (2 * e[0, ax])
    return float((ga - gf).norm() / gf.norm())


def ab_patches(other, batch: int, reps: int) -> dict:
    """Paired A/B of one fwd+bwd step of ``batch`` patches: this tree's pipeline (new) against ``other``'s (old:
    this benchmark module of that tree),
    alternated step by step in one process. Medians of each and of the per-pair ratios new / old, and the largest
    differences of the image and of the pose gradients between them."""
    v, f, yaw, trans, K = patch_scene(batch)
    faces, fimg, fobj = packed(v, f, batch)
    colors = car_colors(v.shape[0], batch)
    libs = {"new": sys.modules[__name__], "old": other}
    topos = {k: m.dr.edge_topology(faces, fimg if batch > 1 else None) for k, m in libs.items()}
    with torch.no_grad():
        target = other.render(pose_verts(v, yaw + 0.1, trans + 0.05), faces, fimg, fobj, K, (RES, RES), colors,
                              topos["old"])[0]

    def step(k):
        t, y = trans.clone().requires_grad_(True), yaw.clone().requires_grad_(True)
        t0 = time.perf_counter()
        img, _ = libs[k].render(pose_verts(v, y, t), faces, fimg, fobj, K, (RES, RES), colors, topos[k])
        (img - target).square().mean().backward()
        return (time.perf_counter() - t0) * 1e3, img.detach(), torch.cat([t.grad.flatten(), y.grad.flatten()])

    times: dict = {"new": [], "old": []}
    ratios, d_img, d_grad = [], 0.0, 0.0
    for i in range(reps + 2):
        order = ("new", "old") if i % 2 == 0 else ("old", "new")
        res = {k: step(k) for k in order}
        if i >= 2:
            for k in libs:
                times[k].append(res[k][0])
            ratios.append(res["new"][0] / res["old"][0])
        d_img = max(d_img, float((res["new"][1] - res["old"][1]).abs().max()))
        gn, go = res["new"][2], res["old"][2]
        d_grad = max(d_grad, float(((gn - go).abs() / go.abs().clamp_min(1e-3)).max()))
    return {f"b{batch}_ms": round(statistics.median(times["new"]), 2),
            f"b{batch}_old_ms": round(statistics.median(times["old"]), 2), f"b{batch}_ratio": round(statistics.median(ratios), 3),
            f"b{batch}_max_img_diff": d_img, f"b{batch}_max_grad_rel_diff": d_grad}


MITSUBA_PROBE = "import drjit, mitsuba as mi; mi.set_variant('llvm_ad_rgb'); mi.load_dict({'type': 'scene'})"


def mitsuba_unusable(timeout_s: float = 120.0) -> str | None:
    """Why the Mitsuba peer cannot run here (None when it can). The probe runs in a child process: mitsuba's
    LLVM variant aborts the whole interpreter with an LLVM dump when ``libllvm`` is missing, which no
    ``try`` in this process could catch."""
    import subprocess

    try:
        proc = subprocess.run([sys.executable, "-c", MITSUBA_PROBE], capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return f"the llvm_ad_rgb probe did not finish in {timeout_s:.0f} s"
    if proc.returncode == 0:
        return None
    lines = [ln.strip() for ln in (proc.stderr or proc.stdout).splitlines() if ln.strip()]
    if any("ModuleNotFoundError" in ln for ln in lines):
        return "mitsuba is not installed"
    last = lines[-1][:160] if lines else f"exit status {proc.returncode}"
    return f"its llvm_ad_rgb variant does not load (is libllvm installed?): {last}"


def mitsuba_b1(reps: int, guiding: str = "none") -> float | None:
    """Mitsuba 3 peer: same mesh/camera/res, llvm_ad_rgb, direct_projective at 4 spp, fwd+bwd to the vertex
    positions (through a translation offset). ``guiding`` is the integrator's guiding structure for indirect
    visibility (its default "octree" is rebuilt on every render; nothing here needs it: no shadow receivers).
    None, after one line on stderr, when the peer cannot run here (see :func:`mitsuba_unusable`)."""
    reason = mitsuba_unusable()
    if reason is not None:
        print(f"mitsuba peer skipped: {reason}", file=sys.stderr)
        return None
    import drjit
    import mitsuba as mi

    mi.set_variant("llvm_ad_rgb")
    mi.set_log_level(mi.LogLevel.Error)
    v, f, yaw, trans, K = patch_scene(1)
    vc = pose_verts(v, yaw, trans)
    fx = float(K[0, 0, 0])
    fov = math.degrees(2 * math.atan(RES / 2 / fx))
    # OpenCV camera frame -> mitsuba (looks along +z, y up): flip x and y
    pos = (vc * torch.tensor([-1.0, -1.0, 1.0])).numpy()
    mesh = mi.Mesh("car", vertex_count=len(pos), face_count=len(f), has_vertex_normals=False)
    params0 = mi.traverse(mesh)
    params0["vertex_positions"] = mi.Float(pos.reshape(-1).tolist())
    params0["faces"] = mi.UInt32(f.numpy().reshape(-1).astype("uint32").tolist())
    params0.update()
    scene = mi.load_dict({
        "type": "scene",
        "integrator": {"type": "direct_projective", "guiding": guiding},
        "sensor": {"type": "perspective", "fov": fov, "fov_axis": "x",
                   "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, 0], target=[0, 0, 1], up=[0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": RES, "height": RES, "rfilter": {"type": "box"}},
                   "sampler": {"type": "independent", "sample_count": 4}},
        "emitter": {"type": "constant", "radiance": {"type": "rgb", "value": list(BG)}},
        "car": mesh,
        "light": {"type": "directional", "direction": [-x for x in LIGHT], "irradiance": {"type": "rgb", "value": 2.0}},
    })
    params = mi.traverse(scene)
    key = "car.vertex_positions"
    initial = mi.Float(params[key])
    target = mi.render(scene, spp=4)
    times = []
    for i in range(reps + 2):
        t0 = time.perf_counter()
        offset = mi.Vector3f(0.0, 0.0, 0.0)
        drjit.enable_grad(offset)
        p = drjit.unravel(mi.Point3f, initial) + offset
        params[key] = drjit.ravel(p)
        params.update()
        img = mi.render(scene, params, spp=4, seed=0)
        loss = drjit.mean(drjit.square(img - target))
        drjit.backward(loss)
        _ = drjit.grad(offset)
        drjit.eval(_)
        dt = time.perf_counter() - t0
        print(f"mitsuba iteration {i}: {dt * 1e3:.0f} ms", file=sys.stderr)
        if i >= 2:
            times.append(dt * 1e3)
    return statistics.median(times)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repetitions (< 1 min)")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    ap.add_argument("--no-mitsuba", action="store_true")
    ap.add_argument("--ab", metavar="TREE", default=None,
                    help="only b1 and b8, paired against the diffrender of another checkout TREE (the old code)")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.ab:
        return ab_main(args)
    reps = 5 if args.quick else 20
    out: dict = {"faces": int(car_like()[1].shape[0]), "res": RES, "threads": torch.get_num_threads(),
                 "load_avg_1m": round(os.getloadavg()[0], 2)}
    for b in (1, 8, 32):
        ms, cover, cpu_ms = time_patches(b, reps if b < 32 else max(3, reps // 3))
        out[f"b{b}_ms"] = round(ms, 2)
        out[f"b{b}_cpu_ms"] = round(cpu_ms, 2)  # process CPU time: less sensitive to other processes' load
        print(f"b{b}: {ms:.1f} ms  (mask coverage {cover:.2f})", file=sys.stderr)
    out["coverage"] = round(cover, 3)
    out["peak_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    ms, visible, cpu_ms = time_frame(max(2, reps // 2))
    out["frame_ms"] = round(ms, 1)
    out["frame_cpu_ms"] = round(cpu_ms, 1)
    out["frame_visible_cars"] = visible
    out["grad_rel_err"] = round(grad_rel_err(4 if args.quick else 8), 4)
    if not args.no_mitsuba:
        mi_ms = mitsuba_b1(3 if args.quick else 10)
        if mi_ms is not None:
            out["mitsuba_b1_ms"] = round(mi_ms, 1)
            out["speedup_vs_mitsuba"] = round(mi_ms / out["b1_ms"], 1)
        else:
            out["mitsuba_b1_ms"] = None
    for k, val in out.items():
        print(f"{k:>20}: {val}", file=sys.stderr)
    sys.stdout.flush()
    print("\n" + json.dumps(out), flush=True)
    return out


def ab_main(args) -> dict:
    """``--ab``: b1 and b8 of this tree and of ``args.ab`` alternated in one process (see :func:`ab_patches`)."""
    from abtree import load_from_tree

    other = load_from_tree(args.ab, "benchmarks/raster.py", "raster_bench_ab")
    reps = 10 if args.quick else 40
    out: dict = {"threads": torch.get_num_threads(), "load_avg_1m": round(os.getloadavg()[0], 2), "old_tree": args.ab}
    for b in (1, 8):
        out.update(ab_patches(other, b, reps if b == 1 else max(5, reps // 2)))
    out["load_avg_1m_end"] = round(os.getloadavg()[0], 2)
    for k, val in out.items():
        print(f"{k:>20}: {val}", file=sys.stderr)
    print("\n" + json.dumps(out), flush=True)
    return out


if __name__ == "__main__":
    main()
