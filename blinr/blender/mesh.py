"""TexturedMesh (numpy) -> Blender mesh object, built straight from arrays: ``foreach_set`` for
geometry, ``foreach_set`` for UVs and vertex colours, ``images.new`` + ``pixels.foreach_set`` +
``pack()`` for the texture, so a saved .blend carries everything."""

from __future__ import annotations

import sys

import numpy as np

from blinr.blender.util import BlenderInputError
from blinr.mesh import TexturedMesh, welded_vertex_normals


def check_mesh(mesh: TexturedMesh, *, require_uvs: bool = False) -> None:
    """Raise :class:`BlenderInputError` for meshes Blender cannot show as given."""
    if len(mesh.faces) == 0:
        raise BlenderInputError(f"mesh {mesh.name!r} has no faces")
    if mesh.texture is not None and mesh.uvs is None:
        raise BlenderInputError(f"mesh {mesh.name!r} has a texture but no UVs: cannot map it (export UVs or drop the texture)")
    if require_uvs and mesh.uvs is None:
        raise BlenderInputError(f"mesh {mesh.name!r} has no UVs")
    if not np.isfinite(mesh.vertices).all():
        raise BlenderInputError(f"mesh {mesh.name!r} has non-finite vertices")


def image_from_array(name: str, rgb: np.ndarray, *, pack: bool = True):
    """A Blender image from an (H, W, 3|4) uint8 or float array with row 0 at the top."""
    import bpy

    arr = np.asarray(rgb)
    if arr.dtype == np.uint8:
        arr = arr.astype(np.float32) / 255.0
    arr = arr.astype(np.float32)
    h, w = arr.shape[:2]
    if arr.shape[2] == 3:
        arr = np.concatenate([arr, np.ones((h, w, 1), np.float32)], axis=2)
    img = bpy.data.images.new(name, width=w, height=h, alpha=False)
    img.pixels.foreach_set(np.ascontiguousarray(arr[::-1]).ravel())  # Blender rows start at the bottom
    img.update()
    if pack:
        img.pack()
    return img


def _material(name: str, *, image=None, vertex_colors: bool = False, color=(0.6, 0.6, 0.6, 1.0), roughness: float = 0.6,
              emissive: bool = False):
    """A Principled material coloured by ``image``, the vertex colours 'Col' or ``color``; ``emissive``: the colour
    is emitted as it is and nothing is reflected (a texture that already holds the scene's light)."""
    import bpy

    mat = bpy.data.materials.new(name)
    if mat.node_tree is None:  # Blender < 5.0
        mat.use_nodes = True
    nt = mat.node_tree
    bsdf = next(n for n in nt.nodes if n.type == "BSDF_PRINCIPLED")
    bsdf.inputs["Roughness"].default_value = roughness
    bsdf.inputs["Base Color"].default_value = color
    if image is not None:
        tex = nt.nodes.new("ShaderNodeTexImage")
        tex.image = image
        tex.interpolation = "Linear"
        nt.links.new(tex.outputs["Color"], bsdf.inputs["Emission Color" if emissive else "Base Color"])
        if emissive:
            bsdf.inputs["Base Color"].default_value = (0.0, 0.0, 0.0, 1.0)
            bsdf.inputs["Specular IOR Level"].default_value = 0.0
            bsdf.inputs["Emission Strength"].default_value = 1.0
    elif vertex_colors:
        attr = nt.nodes.new("ShaderNodeAttribute")
        attr.attribute_name = "Col"
        nt.links.new(attr.outputs["Color"], bsdf.inputs["Base Color"])
    mat.diffuse_color = color
    return mat


# Principled BSDF settings per part of the generative prior (blinr.prior.procedural.PARTS), on top of the part's
# fitted colour: clear-coated paint, smooth dark glass, rough rubber, metal rims, lamps that glow a little, plastic
# trim. A part not listed keeps the plain material.
PART_SHADING: dict[str, dict[str, float]] = {
    "paint": {"Roughness": 0.35, "Coat Weight": 1.0, "Coat Roughness": 0.05},
    "glass": {"Roughness": 0.04, "Specular IOR Level": 0.8, "Coat Weight": 0.5, "Coat Roughness": 0.02},
    "tyre": {"Roughness": 0.9, "Specular IOR Level": 0.2},
    "rim": {"Roughness": 0.25, "Metallic": 1.0},
    "headlight": {"Roughness": 0.08, "Coat Weight": 1.0, "Emission Strength": 0.3},
    "taillight": {"Roughness": 0.1, "Coat Weight": 1.0, "Emission Strength": 0.4},
    "trim": {"Roughness": 0.5},
}


def _part_material(base_name: str, part: str, **kw):
    """The mesh's material (:func:`_material` with ``kw``) for one part, with PART_SHADING's settings; a lamp's
    emission takes its base colour (texture or vertex colours) so that it glows in the fitted colour."""
    mat = _material(f"{base_name}_{part}", **kw)
    nt = mat.node_tree
    bsdf = next(n for n in nt.nodes if n.type == "BSDF_PRINCIPLED")
    for key, value in PART_SHADING.get(part, {}).items():
        bsdf.inputs[key].default_value = value
    if PART_SHADING.get(part, {}).get("Emission Strength", 0.0) > 0:
        links = [lk for lk in nt.links if lk.to_socket == bsdf.inputs["Base Color"]]
        if links:
            nt.links.new(links[0].from_socket, bsdf.inputs["Emission Color"])
        else:
            bsdf.inputs["Emission Color"].default_value = bsdf.inputs["Base Color"].default_value
    return mat


def flat_material(name: str, color, *, emission: float = 0.0, roughness: float = 0.6):
    """A plain Principled material of RGBA ``color`` (optionally glowing, for labels/wireframes)."""
    mat = _material(name, color=tuple(color), roughness=roughness)
    if emission > 0:
        bsdf = next(n for n in mat.node_tree.nodes if n.type == "BSDF_PRINCIPLED")
        bsdf.inputs["Emission Color"].default_value = tuple(color)
        bsdf.inputs["Emission Strength"].default_value = emission
    return mat


def mesh_data_from_numpy(mesh: TexturedMesh, name: str | None = None, *, require_uvs: bool = False):
    """Blender mesh datablock of ``mesh`` with its UV layer, vertex colours ('Col') and a material
    (image texture when ``mesh.texture`` is set, vertex colours when only those are, grey else); with
    ``mesh.face_parts``, one such material per part present, set up by PART_SHADING, each face in its part's;
    shaded smooth where ``mesh.smooth``, with one normal per position across UV seams (:func:`welded_vertex_normals`)."""
    import bpy

    check_mesh(mesh, require_uvs=require_uvs)
    name = name or mesh.name
    me = bpy.data.meshes.new(name)
    loop_verts = np.ascontiguousarray(mesh.faces.reshape(-1), dtype=np.int32)
    # foreach_set is ~3x faster than from_pydata on 10k-face meshes; loops follow each face's vertex order
    me.vertices.add(len(mesh.vertices))
    me.vertices.foreach_set("co", np.ascontiguousarray(mesh.vertices, dtype=np.float32).ravel())
    me.loops.add(len(loop_verts))
    me.loops.foreach_set("vertex_index", loop_verts)
    me.polygons.add(len(mesh.faces))
    me.polygons.foreach_set("loop_start", np.arange(0, len(loop_verts), 3, dtype=np.int32))
    me.update(calc_edges=True)
    if mesh.uvs is not None:
        uv = me.uv_layers.new(name="UVMap")
        uv.data.foreach_set("uv", np.ascontiguousarray(mesh.uvs[loop_verts], dtype=np.float32).ravel())
    if mesh.vertex_colors is not None:
        col = me.color_attributes.new("Col", "FLOAT_COLOR", "POINT")
        rgba = np.concatenate([mesh.vertex_colors, np.ones((len(mesh.vertices), 1), np.float32)], axis=1)
        col.data.foreach_set("color", np.ascontiguousarray(rgba, dtype=np.float32).ravel())
    if mesh.texture is not None:
        kw = {"image": image_from_array(f"{name}_texture", mesh.texture), "emissive": mesh.emissive}
    elif mesh.vertex_colors is not None:
        kw = {"vertex_colors": True}
    else:
        print(f"blinr: warning: mesh {name!r} has neither a texture nor vertex colours; using grey", file=sys.stderr)
        kw = {}
    if mesh.face_parts is None:
        me.materials.append(_material(f"{name}_material", **kw))
    else:
        present = np.unique(mesh.face_parts)
        for k in present:
            me.materials.append(_part_material(f"{name}_material", mesh.part_names[int(k)], **kw))
        me.polygons.foreach_set("material_index", np.searchsorted(present, mesh.face_parts).astype(np.int32))
    if mesh.smooth:
        me.polygons.foreach_set("use_smooth", np.ones(len(mesh.faces), dtype=bool))
    me.validate(verbose=False)  # after the faces' materials: a face it drops takes its material index with it
    me.update()
    if mesh.smooth and len(me.vertices) == len(mesh.vertices):  # UV seams split vertices: one normal per position
        me.normals_split_custom_set_from_vertices(welded_vertex_normals(mesh.vertices, mesh.faces))
        me.update()
    return me


def mesh_object_from_numpy(mesh: TexturedMesh, name: str | None = None, *, collection=None, parent=None,
                           pass_index: int = 0, require_uvs: bool = False):
    """A Blender mesh object of ``mesh`` linked into ``collection`` (default: the scene's), parented
    to ``parent`` (keeping the mesh in the parent's local frame) with ``pass_index`` for masks."""
    import bpy

    me = mesh_data_from_numpy(mesh, name, require_uvs=require_uvs)
    ob = bpy.data.objects.new(name or mesh.name, me)
    (collection or bpy.context.scene.collection).objects.link(ob)
    if parent is not None:
        ob.parent = parent
    ob.pass_index = int(pass_index)
    return ob


def box_mesh(name: str = "box", size=(1.0, 1.0, 1.0)) -> TexturedMesh:
    """A closed axis-aligned box centred at the origin (canonical frame)."""
    sx, sy, sz = (0.5 * float(s) for s in size)
    v = np.array([[x, y, z] for z in (-sz, sz) for y in (-sy, sy) for x in (-sx, sx)], np.float32)
    f = np.array([[0, 2, 3], [0, 3, 1], [4, 5, 7], [4, 7, 6], [0, 1, 5], [0, 5, 4],
                  [2, 6, 7], [2, 7, 3], [0, 4, 6], [0, 6, 2], [1, 3, 7], [1, 7, 5]], np.int32)
    return TexturedMesh(v, f, vertex_colors=np.full((8, 3), 0.6, np.float32), name=name)


def wireframe_box_object(name: str, *, collection=None, parent=None, thickness: float = 0.04, material=None):
    """A unit-cube edge cage (12 edges, rendered through a Wireframe modifier) for box replays."""
    import bpy

    me = bpy.data.meshes.new(name)
    v = [(x, y, z) for z in (-0.5, 0.5) for y in (-0.5, 0.5) for x in (-0.5, 0.5)]
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    me.from_pydata(v, [], quads)
    me.update()
    ob = bpy.data.objects.new(name, me)
    (collection or bpy.context.scene.collection).objects.link(ob)
    if parent is not None:
        ob.parent = parent
    mod = ob.modifiers.new("wire", "WIREFRAME")
    mod.thickness = thickness
    mod.use_relative_offset = False
    mod.use_even_offset = False
    if material is not None:
        me.materials.append(material)
    return ob
