"""An exponential moving average of a model's weights during training; needs the ``torch`` extra.

After every optimiser step the average moves towards the current weights:

    avg <- d * avg + (1 - d) * w,    d = min(decay, (1 + n) / (10 + n))

with ``n`` the number of steps averaged so far (the ramp keeps the random
start from lingering in the average: after 10 steps ``d`` is about 0.55,
after 1000 about 0.99). Batch-norm running statistics are averaged the same
way; integer buffers (batch norm's step counters) are copied.

How far back the average reaches: while the ramp is below ``decay`` (for
0.999, the first 8990 steps) the weight of step ``k`` after ``N`` steps goes
as ``(k / N) ** 8``, so the average's mean age is about ``N / 10`` steps,
whatever ``decay``; only past that does ``decay`` set it (``1 / (1 - decay)``
steps, 1000 for 0.999). In a run of 6820 steps any ``decay >= 0.9987`` gives
the same average.

The average only reads the model, so the trained weights (those in a
recipe's ``last.pt``) are the same with it or without it
(``tests/test_maskrcnn_train.py``).
"""

from __future__ import annotations

import copy
import numbers

import torch
from torch import nn


def check_decay(decay: float) -> float:
    """`decay` as a float, which must lie in [0, 1); 0 means no average."""
    if isinstance(decay, bool) or not isinstance(decay, numbers.Real) or not 0.0 <= float(decay) < 1.0:
        raise ValueError(f"`ema` must be a number in [0, 1) (0: off), got {decay!r}")
    return float(decay)


class WeightAverage:
    """The moving average of `model`'s state, kept in a copy of the model (`average`)."""

    def __init__(self, model: nn.Module, decay: float, steps: int = 0) -> None:
        self.decay = check_decay(decay)
        if self.decay == 0.0:
            raise ValueError("a WeightAverage needs `decay` > 0")
        self.average = copy.deepcopy(model).eval()
        for p in self.average.parameters():
            p.requires_grad_(False)
        self.steps = int(steps)

    def rate(self) -> float:
        """The share `d` of the old average kept at the next update."""
        return min(self.decay, (1.0 + self.steps) / (10.0 + self.steps))

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        d = self.rate()
        own = self.average.state_dict()
        for name, value in model.state_dict().items():
            mine = own[name]
            if mine.is_floating_point():
                mine.mul_(d).add_(value.detach(), alpha=1.0 - d)
            else:
                mine.copy_(value)
        self.steps += 1

    def state_dict(self) -> dict:
        """What a checkpoint keeps to resume the average: its weights and step count."""
        return {"decay": self.decay, "steps": self.steps, "state_dict": self.average.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.average.load_state_dict(state["state_dict"])
        self.steps = int(state["steps"])


def average_history(history: list[dict]) -> list[dict]:
    """A training history as the average's checkpoint keeps it: its own validation (``val_ema``) as ``val``.

    `pestloc.learn.export` reads the operating threshold from the latest
    ``val``; an epoch validated without the average keeps no ``val``.
    """
    return [{**{k: v for k, v in h.items() if k not in ("val", "val_ema")},
             **({"val": h["val_ema"]} if "val_ema" in h else {})} for h in history]
