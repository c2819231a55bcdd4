"""The generative car prior: procedural cars, generator G, training, export (docs/architecture.md).

A prior is named by a spec (``blinr track --prior SPEC``): ``shipped`` (blinr's own generator and weights, the
default), ``materials`` (the shipped geometry with a texture field over material slots, colour and specular weight
per slot: ``blinr/prior/weights/prior_materials.pt``, MODEL_CARD.md), ``standin`` (a template car, no weights;
tests) or ``get3d:PATH[?options]`` (a GET3D checkpoint, the paper's prior; docs/get3d.md).
"""

from __future__ import annotations

PRIOR_SPECS = ("shipped", "materials", "standin", "get3d:PATH")


def load_prior(device="cpu", path=None):
    """The generator with the shipped weights (``blinr/prior/weights/prior.pt``), in eval mode."""
    from blinr.prior.generator import load_prior as _load

    return _load(device=device, path=path)


def check_prior_spec(spec: str) -> str:
    """``spec`` if it names a prior (no file is read); ``ValueError`` saying which specs exist otherwise."""
    if spec in ("shipped", "materials", "standin"):
        return spec
    if isinstance(spec, str) and spec.startswith("get3d:"):
        from blinr.prior.get3d.checkpoint import parse_spec

        parse_spec(spec)
        return spec
    raise ValueError(f"unknown prior {spec!r}: use one of {', '.join(PRIOR_SPECS)}")


def load_prior_spec(spec: str, device="cpu"):
    """The prior a spec names (see the module docstring), in eval mode with frozen weights."""
    check_prior_spec(spec)
    if spec == "shipped":
        return load_prior(device=device)
    if spec == "materials":
        from blinr.prior.generator import MATERIALS_WEIGHTS_PATH

        return load_prior(device=device, path=MATERIALS_WEIGHTS_PATH)
    if spec == "standin":
        from blinr.prior.standin import TemplatePrior

        return TemplatePrior().to(device)
    from blinr.prior.get3d import load_get3d

    return load_get3d(spec, device=device)


__all__ = ["PRIOR_SPECS", "check_prior_spec", "load_prior", "load_prior_spec"]
