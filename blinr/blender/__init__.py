"""The Blender layer: the only package (with ``blender_addon/``) that imports ``bpy``.

Modules (each imports bpy inside its functions, so ``import blinr.blender.X`` stays cheap and works
without bpy for the bpy-free ones):

- :mod:`blinr.blender.camera`     OpenCV K + T_world_to_cam -> Blender camera (the one conversion)
- :mod:`blinr.blender.mesh`       TexturedMesh -> Blender mesh (numpy, UVs, packed texture)
- :mod:`blinr.blender.scene`      the object-centric scene graph of a frame or a run
- :mod:`blinr.blender.timeline`   the replay's decisions over time: poses, yaw unwrap, meshes shown, pass index, fps (bpy-free)
- :mod:`blinr.blender.render`     Cycles reference renders: colour, object-index masks and depth as arrays
- :mod:`blinr.blender.exr`        a numpy reader for the multilayer EXRs Blender writes (bpy-free)
- :mod:`blinr.blender.runs`       run folders -> scenes, explanations, meshes from latents (bpy-free)
- :mod:`blinr.blender.agreement`  diffrender's view of the same scene graph, mask agreement (bpy-free)
- :mod:`blinr.blender.replay`     tracking replays (PNG sequence, MP4, .blend)          [job]
- :mod:`blinr.blender.reference`  Cycles reference view of a fitted frame               [job]
- :mod:`blinr.blender.synth`      synthetic benchmark sequences of procedural cars      [job]
- :mod:`blinr.blender.demo`       synth -> detections -> tracker -> replay              [job]
- :mod:`blinr.blender.fitjob`     fitting one frame step by step (the add-on's modal operator)
- :mod:`blinr.blender.addon_build`, :mod:`blinr.blender.synth_format`, :mod:`blinr.blender.testing`

Jobs run both as ``blender -b --python blinr/blender/JOB.py -- ARGS`` and as
``python -m blinr.blender.JOB ARGS`` (see :func:`blinr.blender.util.script_args`). docs/blender.md.
"""

from blinr.blender.util import BlenderInputError

__all__ = ["BlenderInputError"]
