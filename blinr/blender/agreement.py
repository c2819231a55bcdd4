"""Agreement between Cycles and diffrender on the same scene graph (bpy-free; torch + diffrender
imported when :func:`diffrender_object_map` runs).

Both sample each pixel at its centre (Cycles: the first camera sample with ``filter_width`` ~ 0,
:mod:`blinr.blender.render`), so object masks compare one to one. Object ids: 1 + object id
(the ``pass_index`` the scene builder gives each mesh), 0 = background/ground.
"""

from __future__ import annotations

import numpy as np

from blinr.scene import Camera, Scene


def scene_meshes_in_camera(scene: Scene, camera: Camera, extra: list | None = None):
    """Packed (verts_cam (V, 3), faces (F, 3), face_object (F,)) of every object's mesh seen by
    ``camera``; ``extra`` = [(verts_world, faces, object_id)] adds static geometry (ground)."""
    verts, faces, fobj, n = [], [], [], 0
    for o in scene.objects:
        if o.mesh is None:
            continue
        T = o.canonical_to_camera(camera)
        v = o.mesh.vertices.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
        verts.append(v)
        faces.append(o.mesh.faces.astype(np.int64) + n)
        fobj.append(np.full(len(o.mesh.faces), 1 + int(o.object_id)))
        n += len(v)
    for vw, f, oid in extra or []:
        T = camera.T_world_to_cam
        verts.append(np.asarray(vw, float) @ T[:3, :3].T + T[:3, 3])
        faces.append(np.asarray(f, np.int64) + n)
        fobj.append(np.full(len(f), int(oid)))
        n += len(vw)
    return np.concatenate(verts), np.concatenate(faces), np.concatenate(fobj)


def diffrender_object_map(scene: Scene, camera: Camera, extra: list | None = None,
                          near: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """diffrender's per-pixel object id (H, W) (0 = background) and depth (H, W) (inf = background)."""
    import torch

    import diffrender as dr

    v, f, fo = scene_meshes_in_camera(scene, camera, extra)
    vt = torch.as_tensor(v, dtype=torch.float32)
    ft = torch.as_tensor(f, dtype=torch.long)
    rast = dr.rasterize(vt, ft, torch.zeros(len(f), dtype=torch.long), torch.as_tensor(fo, dtype=torch.long),
                        torch.as_tensor(camera.K, dtype=torch.float32), size=(camera.height, camera.width), near=near)
    obj = rast.object[0].numpy().copy()
    obj[obj < 0] = 0
    depth = rast.depth[0].detach().numpy().astype(np.float64)
    depth[~rast.mask[0].numpy()] = np.inf
    return obj, depth


def mask_agreement(index_a: np.ndarray, index_b: np.ndarray, ids) -> dict:
    """Per-object IoU and mask-centroid distance (px) between two object-index maps."""
    per = {}
    yy, xx = np.mgrid[0 : index_a.shape[0], 0 : index_a.shape[1]]
    for i in ids:
        a, b = index_a == i, index_b == i
        union = int((a | b).sum())
        if union == 0:
            continue
        iou = float((a & b).sum() / union)
        if a.any() and b.any():
            ca = np.array([xx[a].mean(), yy[a].mean()])
            cb = np.array([xx[b].mean(), yy[b].mean()])
            cerr = float(np.linalg.norm(ca - cb))
        else:
            cerr = float("inf")
        per[int(i)] = {"iou": iou, "centroid_err_px": cerr, "pixels_a": int(a.sum()), "pixels_b": int(b.sum())}
    return per
