"""Fitting losses: masked RGB L2 (Eq. 3), perceptual patch loss (Eq. 4, metrics in
:mod:`blinr.fit.perceptual`) and the embedding regulariser toward the average latent (Eq. 9)."""

from __future__ import annotations

import torch


def masked_rgb_l2(
    render: torch.Tensor, photo: torch.Tensor, mask: torch.Tensor, valid: torch.Tensor | None = None
) -> torch.Tensor:
    """Eq. 3 per patch: mean squared RGB error over the union of rendered masks.

    ``render``/``photo`` (B, 3, H, W); ``mask`` (B, 1, H, W) the (soft) union of all rendered object
    masks, min(sum M_p, 1); ``valid`` (B, 1, H, W) pixels that hold photo data. Returns (B,).
    Normalised by the mask area so that near and far objects weigh alike (the paper's norm grows
    with the object's pixel count)."""
    m = mask.clamp(0.0, 1.0)
    if valid is not None:
        m = m * valid
    err = ((render - photo) ** 2 * m).sum(dim=(1, 2, 3))
    return err / (3.0 * m.sum(dim=(1, 2, 3))).clamp_min(1.0)


def embedding_regulariser(w: torch.Tensor, w_avg: torch.Tensor, alpha: float = 0.7) -> torch.Tensor:
    """Eq. 9 as the reference implements it: mean |w - lerp(w_avg, w, alpha)| = (1 - alpha) mean |w - w_avg|,
    per row of ``w`` (N, D) -> (N,)."""
    target = w_avg.to(w) + alpha * (w - w_avg.to(w))
    return (w - target).abs().mean(dim=-1)
