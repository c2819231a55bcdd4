"""The ``materials`` prior: :class:`blinr.prior.generator.Generator` whose texture field draws sub-part *slots*
(:data:`blinr.prior.materials.SLOTS`: roof, dirt bands, B-pillar, beltline strip, plates, ... besides the parts),
each with its own colour and specular weight from w_T.

- Slot field: the part field's network (position encoding FiLM-modulated by w_S) with one logit per slot; soft
  slot weights = softmax. The part weights (``part_logits``, what exports and parts read) are the slot weights
  summed over each part's slots (``config["slot_part"]``), so the prior still has a part field over
  :data:`blinr.prior.procedural.PARTS`.
- Albedo: one RGB per slot from w_T (``palette_head``, (B, S, 3)); RGB = slot weights @ slot colours, the
  shipped prior's colour path with S slots instead of P parts (``colour_field`` / ``colour_rows`` unchanged).
- Material: one specular weight per slot from w_T (``spec_head``, sigmoid); per point = slot weights @ them
  (:meth:`specular_field`), which overrides the shipped prior's fixed weight per part (``PART_SPECULAR``).

Geometry and the mapping network of w_S are the shipped prior's (copied at the start of training and frozen,
:mod:`blinr.prior.train_materials`): the same w_S gives the same mesh in both priors.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn

from blinr.prior.generator import DEFAULT_CONFIG, Generator, _onehot, mlp, posenc
from blinr.prior.materials import SLOT_PART, SLOTS

MATERIAL_CONFIG = dict(DEFAULT_CONFIG, n_slots=len(SLOTS), slot_part=list(SLOT_PART), spec_hidden=64)


class MaterialGenerator(Generator):
    def __init__(self, config: dict | None = None):
        cfg = dict(MATERIAL_CONFIG)
        cfg.update(config or {})
        super().__init__(cfg)
        S, P, sh, wt = cfg["n_slots"], cfg["n_parts"], cfg["seg_hidden"], cfg["wt_dim"]
        self.config["slot_part"] = [int(k) for k in cfg["slot_part"]]
        self.seg_out = nn.Linear(sh, S)  # slot logits
        self.palette_head = mlp([wt, 128, 128, S * 3])
        self.spec_head = mlp([wt, cfg["spec_hidden"], S])
        self.register_buffer("slot_to_part", _onehot(torch.as_tensor(self.config["slot_part"]), P, torch.float32))

    @property
    def n_slots(self) -> int:
        return self.config["n_slots"]

    def slot_logits(self, points: torch.Tensor, obj: torch.Tensor, w_s: torch.Tensor) -> torch.Tensor:
        """Slot logits (N, S) at points (N, 3) of objects ``obj`` given their w_S."""
        return self._part_logits(posenc(points, self.config["pe_freqs"]), obj, w_s)

    def part_logits(self, points: torch.Tensor, obj: torch.Tensor, w_s: torch.Tensor) -> torch.Tensor:
        """Part log-probabilities (N, P): the slot weights summed per part (softmax of them = the part weights)."""
        w = torch.softmax(self.slot_logits(points, obj, w_s), -1) @ self.slot_to_part.to(points.dtype)
        return w.clamp_min(1e-12).log()

    def palette(self, w_t: torch.Tensor) -> torch.Tensor:
        """One RGB per slot (B, S, 3) in [0, 1], from w_T only."""
        return torch.sigmoid(self.palette_head(w_t)).view(len(w_t), self.n_slots, 3)

    def slot_specular(self, w_t: torch.Tensor) -> torch.Tensor:
        """One specular weight per slot (B, S) in [0, 1], from w_T only."""
        return torch.sigmoid(self.spec_head(w_t))

    def specular_field(self, points: torch.Tensor, obj: torch.Tensor,
                       w_s: torch.Tensor) -> Callable[[torch.Tensor], torch.Tensor]:
        """Specular weights (N, 1) at ``points`` of objects ``obj`` as a function of w_T (the slot weights, which
        depend on w_S and the points only, computed here once)."""
        weights = torch.softmax(self.slot_logits(points, obj, w_s), -1)  # (N, S)
        onehot = _onehot(obj, len(w_s), points.dtype)
        mix = (onehot.unsqueeze(2) * weights.unsqueeze(1)).flatten(1)  # (N, B S)
        return lambda w_t: mix @ self.slot_specular(w_t).reshape(-1, 1)

    def specular_at(self, points, obj, w_s, w_t) -> torch.Tensor:
        """Specular weights (N, 1) at ``points`` of objects ``obj``."""
        return self.specular_field(points, obj, w_s)(w_t)

    @torch.no_grad()
    def init_from(self, G: Generator) -> None:
        """Copy a shipped-format generator's weights (geometry, both mappings, the part field); the slot logits and
        slot colours start as their part's (so the start renders like ``G``: the same colours and part weights);
        the specular head starts at the shipped fixed per-part weights (:data:`blinr.prior.procedural.PART_SPECULAR`)."""
        from blinr.prior.procedural import PART_SPECULAR

        last_pal = f"palette_head.{len(G.palette_head) - 1}."
        state = {k: v for k, v in G.state_dict().items() if not k.startswith(("seg_out.", last_pal))}
        missing, unexpected = self.load_state_dict(state, strict=False)
        assert not unexpected, unexpected
        part = torch.as_tensor(self.config["slot_part"])
        self.seg_out.weight.copy_(G.seg_out.weight[part])
        count = torch.bincount(part, minlength=self.config["n_parts"]).float()
        self.seg_out.bias.copy_(G.seg_out.bias[part] - count[part].log())  # a part's slots sum to its weight
        last, glast = self.palette_head[-1], G.palette_head[-1]
        rows = (part[:, None] * 3 + torch.arange(3)).reshape(-1)
        last.weight.copy_(glast.weight[rows])
        last.bias.copy_(glast.bias[rows])
        spec = torch.as_tensor(PART_SPECULAR, dtype=torch.float32)[part].clamp(0.02, 0.98)
        self.spec_head[-1].weight.mul_(0.1)
        self.spec_head[-1].bias.copy_(torch.log(spec / (1 - spec)))
