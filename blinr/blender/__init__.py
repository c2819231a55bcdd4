"""The Blender layer: the only package (with ``blender_addon/``) that imports ``bpy``.

Modules (each imports bpy itself, so ``import blinr.blender`` stays cheap):

- :mod:`blinr.blender.camera`   OpenCV K + T_world_to_cam -> Blender camera (the one conversion)
- :mod:`blinr.blender.mesh`     TexturedMesh -> Blender mesh (numpy, UVs, packed texture)
- :mod:`blinr.blender.scene`    the object-centric scene graph of a frame or a run
- :mod:`blinr.blender.render`   Cycles reference views, object-index masks and depth as arrays
- :mod:`blinr.blender.replay`   tracking replays (image sequence, MP4, .blend)
- :mod:`blinr.blender.synth`    synthetic benchmark sequences of procedural cars
- :mod:`blinr.blender.exr`      a numpy reader for the multilayer EXRs Blender writes (no bpy)

Jobs run both as ``blender -b --python blinr/blender/JOB.py -- ARGS`` and as
``python -m blinr.blender.JOB ARGS`` (see :func:`blinr.blender.util.script_args`).
"""

from blinr.blender.util import BlenderInputError

__all__ = ["BlenderInputError"]
