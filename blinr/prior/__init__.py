"""The generative car prior: procedural cars, generator G, training, export (docs/architecture.md)."""

from __future__ import annotations


def load_prior(device="cpu", path=None):
    """The generator with the shipped weights (``blinr/prior/weights/prior.pt``), in eval mode."""
    from blinr.prior.generator import load_prior as _load

    return _load(device=device, path=path)


__all__ = ["load_prior"]
