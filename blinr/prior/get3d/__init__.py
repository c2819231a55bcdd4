"""GET3D's generator (nv-tlabs/GET3D, the paper's prior) in plain PyTorch, behind blinr's prior interface.

``load_get3d("get3d:shapenet_car.pt?get3d=/path/to/GET3D")`` loads a released checkpoint (its ``G_ema``) into
:class:`GET3DPrior`; ``--prior get3d:PATH`` does the same in ``blinr track``. Modules: :mod:`.ops` (GET3D's
custom ops, reference math), :mod:`.networks` (its generator, key for key), :mod:`.tets` (its tet grid and
DMTet), :mod:`.generator` (the prior interface, latents, frames), :mod:`.checkpoint` (loading, checks).
See docs/get3d.md. NVIDIA's weights and GET3D's tet grids are not shipped.
"""

from __future__ import annotations

from blinr.prior.get3d.checkpoint import NotAGet3dCheckpoint, load_get3d, parse_spec
from blinr.prior.get3d.generator import GET3DPrior, get3d_to_canonical, release_config

__all__ = ["GET3DPrior", "NotAGet3dCheckpoint", "get3d_to_canonical", "load_get3d", "parse_spec", "release_config"]
