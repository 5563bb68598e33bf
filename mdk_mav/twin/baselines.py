"""Baselines with the Forecaster interface (same formulation handling, same checkpoints).

* ``Persistence``: x_hat[k+1] = x[k].
* ``ConstVel``: x_hat[k+1] = 2 x[k] - x[k-1] on the pose channels (yaw difference wrapped), motors persist.
"""

from __future__ import annotations

import torch

from mdk_mav.config import ModelConfig
from mdk_mav.twin import features as ft
from mdk_mav.twin.forecaster import Forecaster


class _Fixed(Forecaster):
    """A parameter-free rule: ``_next(W)`` gives the physical next state; training only fits z-scores."""

    def _next(self, W: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def _predict_q(self, W):
        return self._target(W[:, -1], self._next(W))

    def _step(self, W):  # exact, not via the float32 target round trip
        return self._next(W)

    def _fit_params(self, train, val, tcfg, progress):
        return {"epochs_run": 0}


class Persistence(_Fixed):
    kind = "persistence"

    def __init__(self, mcfg: ModelConfig | None = None):
        super().__init__(mcfg, history=1)

    def _next(self, W):
        return W[:, -1].clone()


class ConstVel(_Fixed):
    kind = "constvel"

    def __init__(self, mcfg: ModelConfig | None = None):
        super().__init__(mcfg, history=2)

    def _next(self, W):
        cur, prev = W[:, -1], W[:, -2]
        d = cur - prev
        d[:, ft.YAW] = ft.wrap_angle(d[:, ft.YAW])
        d[:, :4] = 0.0
        return cur + d
