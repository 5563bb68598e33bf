"""The residual gate: how much of a trained model's learned correction to keep per pose channel.

Chosen after training on the validation flights (never test data): prediction = prior + g * learned
residual (``Forecaster.gate``), g on a small grid, per channel, minimising one-step MSE / the prior's plus
0.5 s rollout MSE / the prior's; a residual that does not help on flights it was not trained on collapses
to the prior (g = 0).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch

from mdk_mav import layout
from mdk_mav.model import features as ft

if TYPE_CHECKING:
    from mdk_mav.model.forecaster import Forecaster

GATE_GRID = (0.0, 0.25, 0.5, 0.75, 1.0)
GATE_ROLLOUT_S = 0.5  # the horizon the gate also answers for (train.py's comparison horizon)


def pose_mse(model: Forecaster, segs: list[np.ndarray], horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """Per pose channel mean squared error in state z-scores (yaw wrapped): one step, and at the last step
    of ``horizon``-step rollouts from every sample with a full window."""
    e1, eh = [], []
    m = model.n_motors
    std = model.state_std.numpy()[m:]
    for X in segs:
        Y = model.predict(X)[model.history:]
        starts = np.arange(model.history - 1, len(X) - horizon)
        R = model.rollout(X, starts, horizon)[:, -1]
        S = X[:, : model.dim]  # the state (the rows may carry extras)
        for target, pred, out in ((S[model.history:], Y, e1), (S[starts + horizon], R, eh)):
            d = target[:, m:] - pred[:, m:]
            d[:, -1] = ft.wrap_angle(d[:, -1])
            out.append((d / std) ** 2)
    return np.concatenate(e1).mean(0), np.concatenate(eh).mean(0)


def fit_gate(model: Forecaster, val: list[np.ndarray], rate_hz: float | None) -> dict | None:
    """Per pose channel g in GATE_GRID: prediction = prior + g * learned residual (Forecaster.gate), chosen
    on the validation flights (never test data) to minimise, per channel, one-step MSE / the prior's plus
    0.5 s rollout MSE / the prior's. A residual that does not help on flights it was not trained on
    collapses to the prior (g = 0). Each g is tried on all channels at once (their coupling through the
    rollout is weak), then the per-channel choice is checked against all-ones and all-zeros as a whole.
    Returns what was chosen, or None for "absolute" (no prior) or validation too short."""
    if not model.relative:
        return None
    horizon = ft.horizon_samples(GATE_ROLLOUT_S, rate_hz or 10.0)
    segs = [X for X in val if len(X) > model.history + horizon]
    if not segs:
        return None
    pose = layout.pose(model.n_motors)
    scores = {}
    with torch.no_grad():
        for g in GATE_GRID:
            model.gate.fill_(1.0)
            model.gate[pose] = g
            scores[g] = pose_mse(model, segs, horizon)
        p1, ph = scores[0.0]

        def rel(e1, eh):  # per channel: one-step and 0.5 s MSE, each relative to the prior's
            return e1 / np.maximum(p1, 1e-12) + eh / np.maximum(ph, 1e-12)

        obj = {g: rel(e1, eh) for g, (e1, eh) in scores.items()}
        best = np.array([min(GATE_GRID, key=lambda g, c=c: obj[g][c]) for c in range(len(p1))])
        model.gate.fill_(1.0)
        model.gate[pose] = torch.from_numpy(best)
        e1, eh = pose_mse(model, segs, horizon)
        total = {"per_channel": float(np.sum(rel(e1, eh)))}
        total.update({g: float(np.sum(obj[g])) for g in (0.0, 1.0)})
        pick = min(total, key=total.get)
        if pick != "per_channel":
            model.gate.fill_(1.0)
            model.gate[pose] = float(pick)
    return {"gate": model.gate.numpy()[pose].tolist(), "objective": total, "horizon": horizon}
