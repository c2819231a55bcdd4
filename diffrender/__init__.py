"""diffrender: a small differentiable mesh rasterizer in pure PyTorch (CPU and CUDA, batched).

nvdiffrast-like composable ops on packed meshes (all meshes of all images in one call)::

    import diffrender as dr
    topo = dr.edge_topology(faces, face_image)  # once, while the faces stay the same (the only cache)
    rast = dr.rasterize(verts_cam, faces, face_image, face_object, K, size=(H, W))
    col = dr.interpolate(colors, rast, faces)
    img = dr.antialias(col, rast, verts_cam, faces, K, background, topology=topo)

``interpolate(..., packed=True)`` gives the covered pixels only, (M, C) in ``rast.pix`` order; shading works on
it as on images and ``antialias`` takes it (with a background): ~4 x less work when a quarter is covered.
``edge_topology(..., boundary_only=True)`` is enough where the back faces were culled before rasterizing.

Imports nothing from blinr.
"""

from .camera import crop_image, crop_intrinsics, full_frame_box, intrinsics, look_at, project, world_to_camera
from .raster import Raster, interpolate, rasterize
from .shading import composite, face_normals, shade_lambert, shade_sun_sky, sun_sky_factors, texture, vertex_normals
from .silhouette import EdgeTopology, antialias, edge_topology

__all__ = [
    "EdgeTopology", "Raster", "antialias", "composite", "crop_image", "crop_intrinsics", "edge_topology", "face_normals",
    "full_frame_box", "interpolate", "intrinsics", "look_at", "project", "rasterize", "shade_lambert", "shade_sun_sky",
    "sun_sky_factors", "texture", "vertex_normals", "world_to_camera",
]
