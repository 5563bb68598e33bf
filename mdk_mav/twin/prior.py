"""The twin's own kinematic prior, sample by sample (numpy): what credibility compares the twin with.

A residual formulation's network that outputs zero predicts its prior (model/forecaster.py): "relative" ->
persistence, "kinematic" -> constant velocity, "damped" -> constant velocity with the last step scaled per
channel by ``beta`` in the heading frame of the current sample. "absolute" has no prior of its own; its
kinematic reference is constant velocity. A twin that predicts worse than that reference has learned
nothing the vehicle does (issue 21): ``credibility.versus_prior`` bounds C there.

    p = Prior.of(model)
    p.next(x_prev, x_cur)              # the prior's one-step prediction of the sample after x_cur (D,)
    p.rollout(x_prev, x_cur, horizon)  # its horizon-step prediction (D,), the motors held

Pose channels only (the state's last six, mdk_mav.layout); the motors persist, as in every prior here.
Rows may carry the model's extras (x_prev, x_cur of its width): a damped model with ``model.prior
measured`` mixes the last step with the measured one (model/forecaster.py ``_prior_d``, through the model:
the torch path such models take anyway); a rollout's later steps have no measurement (the damped prior).
"""

from __future__ import annotations

from typing import Any

import numpy as np

_X, _Y, _YAW = -6, -5, -1


def _wrap(a):
    return np.arctan2(np.sin(a), np.cos(a))


class Prior:
    """One formulation's prior: ``beta`` (D,) per channel (None = persistence)."""

    def __init__(self, beta: np.ndarray | None, n_motors: int = 4, model: Any = None) -> None:
        self.beta = None if beta is None else np.asarray(beta, dtype=float).copy()
        self.n_motors = int(n_motors)
        self.dim = self.n_motors + 6
        self.model = model  # a measured prior: the model computes it from the rows' extras
        if self.beta is not None:
            self.beta[: self.n_motors] = 0.0  # the motors persist

    @classmethod
    def of(cls, model: Any) -> Prior:
        n = int(getattr(model, "n_motors", 4))
        form = getattr(getattr(model, "mcfg", None), "formulation", "relative")
        dim = n + 6
        if form == "relative":
            return cls(None, n)
        if form == "damped":
            beta = np.asarray(model.beta.detach().numpy(), dtype=float)[:dim]
            return cls(beta, n, model if getattr(model, "measured_prior", False) else None)
        return cls(np.ones(dim), n)  # kinematic, absolute: constant velocity

    @property
    def name(self) -> str:
        if self.beta is None:
            return "persistence"
        return "constant velocity" if np.allclose(self.beta[self.n_motors :], 1.0) else "damped prior"

    def step(self, x_prev: np.ndarray, x_cur: np.ndarray) -> np.ndarray:
        """The prior's increment from x_cur, in the world frame (D,): beta x (the last step in the heading
        frame of x_cur), rotated back; zero for persistence."""
        x_cur = np.asarray(x_cur, dtype=float)
        if self.beta is None:
            return np.zeros_like(x_cur)
        d = np.asarray(x_cur, dtype=float) - np.asarray(x_prev, dtype=float)
        d[: self.n_motors] = 0.0
        d[_YAW] = _wrap(d[_YAW])
        c, s = np.cos(x_cur[_YAW]), np.sin(x_cur[_YAW])
        f, r = c * d[_X] + s * d[_Y], -s * d[_X] + c * d[_Y]  # heading frame (features.to_heading)
        d = d * self.beta
        f, r = f * self.beta[_X], r * self.beta[_Y]
        d[_X], d[_Y] = c * f - s * r, s * f + c * r  # back to NED (features.from_heading)
        return d

    def next(self, x_prev: np.ndarray, x_cur: np.ndarray) -> np.ndarray:
        x_prev, x_cur = np.asarray(x_prev, dtype=float), np.asarray(x_cur, dtype=float)
        if self.model is not None and len(x_cur) > self.dim:
            import torch

            from mdk_mav.model import features as ft

            with torch.no_grad():
                a, b = torch.from_numpy(x_prev[None]), torch.from_numpy(x_cur[None])
                d = self.model._prior_d(a, b)
                return ft.apply_increment(b[:, : self.dim], d)[0].numpy()
        x_prev, x_cur = x_prev[: self.dim], x_cur[: self.dim]
        return x_cur + self.step(x_prev, x_cur)

    def rollout(self, x_prev: np.ndarray, x_cur: np.ndarray, horizon: int) -> np.ndarray:
        """The prior fed back on itself for ``horizon`` steps (what its ``Forecaster.rollout`` gives)."""
        a, b = np.asarray(x_prev, dtype=float), np.asarray(x_cur, dtype=float)
        for _ in range(int(horizon)):  # the first step may read the start's measurements, the rest cannot
            a, b = b[: self.dim], self.next(a, b)
        return b[: self.dim]
