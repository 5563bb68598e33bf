"""The ``evolution`` section: Algorithm 1's fine-tune, its guard and probation (mdk_mav/twin/evolution.py).

Declared here, beside the code that reads it; mdk_mav/config.py composes it into ``Config``.
"""

from __future__ import annotations

from dataclasses import dataclass

from mdk_mav.settings.base import _f


@dataclass
class EvolutionConfig:
    enabled: bool = _f(True)
    gamma: float = _f(0.9, min=0.0, max=1.0)
    cooldown_s: float = _f(5.0, min=0.0)
    trigger_after_s: float = _f(1.0, min=0.0)  # C must stay below gamma this long before a trigger
    lr0: float = _f(1e-3, min=0.0)
    lr_cap: float = _f(1e-2, min=0.0)
    eps: float = _f(1e-6, min=0.0)
    smoothing: float = _f(0.7, min=0.0, max=1.0)
    steps: int = _f(20, min=1)
    holdout_fraction: float = _f(0.25, min=0.05, max=0.9)
    min_gain: float = _f(0.0, min=0.0, max=0.99)  # accept only if the held-out MSE drops by this fraction
    # ... and the credibility's H-step error on it does not grow
    guard_horizon: bool = _f(True, research=True)
    # fine-tune objective: mse = the window's one-step MSE (paper) | train = the model's training loss on
    # the window (MDK: reconstruction + linearity + multi-step prediction, docs/CREDIBILITY.md)
    loss: str = _f("train", choices=("mse", "train"), research=True)
    # an accepted evolution runs against the old model for this long (sample time); the worse one goes
    probation_s: float = _f(5.0, min=0.0)
    background: bool = _f(True)
