"""The fit's best iterate: per object, the lowest loss seen under one objective, at which iterate, and its
parameters (so that a fit returns its best parameters, not merely its last).

Steps of a schedule weigh the loss differently (feature levels, RGB and colour terms on or off), so losses of
two steps are comparable only when the steps share an objective (:func:`objective`). The fitter compares
iterates under the final step's objective: the schedule's start (evaluated once more for this), every step that
has that objective, and the final parameters.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch


def objective(step, w_colour: float) -> tuple:
    """What a step's loss measures: its feature levels, whether the RGB and the colour terms are on."""
    return (tuple(step.layers), bool(step.rgb), w_colour > 0 and "texture" in step.groups)


@dataclass
class BestIterate:
    """Per object (n,): the lowest loss offered so far (``loss``), the iterate it came from (``step``: 0 is the
    schedule's start, k the parameters before step k, len(steps) the final ones) and a copy of those parameters."""

    loss: torch.Tensor
    step: torch.Tensor
    params: dict[str, torch.Tensor] = field(default_factory=dict)

    @classmethod
    def empty(cls, n: int) -> BestIterate:
        return cls(torch.full((n,), math.inf), torch.zeros(n, dtype=torch.long))

    def offer(self, k: int, loss: torch.Tensor, params: dict[str, torch.Tensor], ties: bool = False) -> None:
        """Keep iterate ``k`` for the objects whose ``loss`` is lower (``ties``: or equal) than the best so far."""
        loss = loss.detach()
        better = loss <= self.loss if ties else loss < self.loss
        if not better.any():
            return
        self.loss = torch.where(better, loss, self.loss)
        self.step = torch.where(better, torch.full_like(self.step, k), self.step)
        for g, v in params.items():
            mask = better.view(-1, *([1] * (v.dim() - 1)))
            self.params[g] = torch.where(mask, v.detach(), self.params[g]) if g in self.params else v.detach().clone()

    @torch.no_grad()
    def restore(self, params: dict[str, torch.Tensor], final_step: int) -> torch.Tensor:
        """Put the kept parameters back (in place) for the objects whose best is not ``final_step``; returns their mask."""
        back = self.step != final_step
        if back.any():
            for g, v in params.items():
                mask = back.view(-1, *([1] * (v.dim() - 1)))
                v.copy_(torch.where(mask, self.params[g], v))
        return back
