"""Optimisation schedules: which parameter groups move at each Adam step, their learning rates,
and which perceptual feature levels / loss terms are on.

Parameter groups: ``texture`` (w_T), ``shape`` (w_S), ``scale`` (log scale), ``rotation`` (yaw, or
an so(3) vector), ``translation`` (lateral offset in metres at the initial depth, or world xyz)
and ``depth`` (log depth along the primary camera's ray; relative units).

Presets (see ../shared/REFERENCE.md sections 1-2):

- ``paper``: 2 texture-only steps on feature levels 0-1, then shape + scale, with rotation and
  translation added in the last 2 of those 3 steps; all levels; RGB term every step.
- ``reference``: the authors' code: steps 0-2 texture (lr 0.3, all 5 levels + RGB term), steps 3-4
  shape (lr 0.06), steps 3-5 yaw, translation (0.03) and scale (1e-6), levels 2-4 and no RGB term
  once shape or pose move.
- ``none``: every group from the first step, all levels, RGB term on (the ablation).
- ``blinr``: tuned here for the CPU working resolution and our prior (pose, shape and scale together
  for 4 steps, then pose and scale for 2; no RGB term; learning rates decayed (cosine) to 0.2x by the
  last step); the default. It has no texture steps: w_T is fitted before the schedule by the colour
  pre-fit (:func:`blinr.fit.appearance.prefit_texture`, ``FitConfig.prefit_iters``), which replaced
  the 2 texture-only steps of sessions 1-4 (docs/benchmarks.md, "Appearance"). Its depth
  learning rate is 0: on nuScenes scene-0916 every depth step we tried made the median centre
  error worse (the image fixes only the apparent size, scale / depth, and with the simulator's
  size noise that is no better a depth cue than the detection's own depth; see docs/benchmarks.md).

``repeat`` multiplies every step (a preset of n steps runs n x repeat steps, in the same order).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

GROUPS = ("texture", "shape", "scale", "rotation", "translation", "depth")
POSE = frozenset({"rotation", "translation", "depth"})


@dataclass(frozen=True)
class Step:
    """One Adam step: the groups that move, the perceptual levels used, whether the RGB term is on."""

    groups: frozenset[str]
    layers: tuple[int, ...] = (0, 1, 2, 3, 4)
    rgb: bool = True


@dataclass
class Schedule:
    name: str
    steps: list[Step]
    lr: dict[str, float] = field(default_factory=dict)
    final_lr_factor: float = 1.0  # cosine decay of every learning rate to this factor at the last step

    def lr_factor(self, k: int) -> float:
        """Learning-rate multiplier at step ``k``."""
        n = len(self.steps)
        if n <= 1 or self.final_lr_factor == 1.0:
            return 1.0
        return self.final_lr_factor + (1.0 - self.final_lr_factor) * 0.5 * (1.0 + math.cos(math.pi * k / (n - 1)))

    def __post_init__(self) -> None:
        for s in self.steps:
            bad = set(s.groups) - set(GROUPS)
            if bad:
                raise ValueError(f"schedule {self.name!r}: unknown parameter groups {sorted(bad)} (have {GROUPS})")
        missing = set().union(*(s.groups for s in self.steps)) - set(self.lr) if self.steps else set()
        if missing:
            raise ValueError(f"schedule {self.name!r}: no learning rate for {sorted(missing)}")

    @property
    def active_groups(self) -> set[str]:
        return set().union(*(s.groups for s in self.steps)) if self.steps else set()


_LR_REFERENCE = {"texture": 0.3, "shape": 0.06, "scale": 1e-6, "rotation": 0.03, "translation": 0.03, "depth": 0.002}
_LR_BLINR = {"texture": 0.1, "shape": 0.03, "scale": 0.01, "rotation": 0.04, "translation": 0.04, "depth": 0.0}

PRESETS = ("blinr", "paper", "reference", "none")


def make_schedule(name: str = "blinr", repeat: int = 1, steps: int | None = None, lr: dict[str, float] | None = None) -> Schedule:
    """A named preset (:data:`PRESETS`). ``repeat`` repeats each step; ``steps`` sets the length of
    ``none`` (default 6 x repeat); ``lr`` overrides learning rates per group."""
    if repeat < 1:
        raise ValueError(f"schedule repeat must be >= 1, got {repeat}")
    all_ = (0, 1, 2, 3, 4)
    tex = frozenset({"texture"})
    if name == "paper":
        base = [Step(tex, (0, 1))] * 2 + [Step(frozenset({"shape", "scale"}), all_)]
        base += [Step(frozenset({"shape", "scale"}) | POSE, all_)] * 2
        rates = dict(_LR_REFERENCE, scale=0.01)
    elif name == "reference":
        base = [Step(tex, all_, rgb=True)] * 3
        base += [Step(frozenset({"shape", "scale"}) | POSE, (2, 3, 4), rgb=False)] * 2
        base += [Step(frozenset({"scale"}) | POSE, (2, 3, 4), rgb=False)]
        rates = dict(_LR_REFERENCE)
    elif name == "none":
        n = steps if steps is not None else 6
        base = [Step(frozenset(GROUPS), all_)] * n
        rates = dict(_LR_BLINR)
    elif name == "blinr":
        # no texture-only steps: the colour pre-fit (FitConfig.prefit_iters) fits w_T before the schedule
        base = [Step(frozenset({"shape", "scale"}) | POSE, all_, rgb=False)] * 4
        base += [Step(POSE | {"scale"}, (1, 2, 3, 4), rgb=False)] * 2
        rates = dict(_LR_BLINR)
    else:
        raise ValueError(f"unknown schedule preset {name!r} (choose from {', '.join(PRESETS)})")
    if name != "none" and steps is not None:
        raise ValueError("steps= only applies to the 'none' preset (use repeat= for the others)")
    if lr:
        rates.update(lr)
    out = [s for s in base for _ in range(repeat)]
    return Schedule(name=name, steps=out, lr=rates, final_lr_factor=0.2 if name == "blinr" else 1.0)
