"""A model's z-scores (and the damped prior's retention), fitted on its training segments.

Not training: the statistics every forecaster, the fixed rules included, needs before it can predict.
"""

from __future__ import annotations

import numpy as np
import torch

from mdk_mav.model import features as ft
from mdk_mav.model.batches import slices


def _std(x: np.ndarray) -> np.ndarray:
    s = np.std(x, axis=0)
    return np.where(s < 1e-9, 1.0, s)  # constant channels (e.g. relative x at lag 0) keep unit scale


def fit_normalization(model, segments: list[np.ndarray]) -> None:
    """z-scores of states, windows and targets from training segments (windows subsampled)."""
    segs = [X for X in segments if len(X) > model.history]
    if not segs:
        raise ValueError(f"no training segment is longer than the model history ({model.history} samples)")
    allX = np.concatenate(segs)
    mean, std = allX.mean(0), _std(allX)
    # Unwrapped yaw drifts by whole turns over a flight (std of 30 rad on the sample flight), which
    # would make any yaw error invisible in normalize(); scale yaw by its spread on the circle instead.
    c = np.arctan2(np.mean(np.sin(allX[:, 9])), np.mean(np.cos(allX[:, 9])))
    std[9] = _std(ft.wrap_angle(allX[:, 9] - c))
    model.state_mean.copy_(torch.from_numpy(mean))
    model.state_std.copy_(torch.from_numpy(std))
    Xs, ends = slices(segs, model.history, extra=1)
    Xt = torch.from_numpy(Xs)
    if len(ends) > 20000:  # the statistics do not need every window
        ends = ends[np.linspace(0, len(ends) - 1, 20000).astype(np.int64)]
    W = model._windows(Xt, ends)
    model.beta.fill_(1.0)
    if model.mcfg.formulation == "damped":
        nxt = ft.increment(W[:, -1], Xt[torch.as_tensor(ends + 1)])
        model.beta.copy_(ft.fit_damping([(ft.step_prior(W[:, -2], W[:, -1], model.n_motors), nxt)]))
    q = model._q_raw(W[:, -1], Xt[torch.as_tensor(ends + 1)], model._prev(W)).numpy()
    model.q_mean.copy_(torch.from_numpy(q.mean(0)))
    model.q_std.copy_(torch.from_numpy(_std(q)))
    R = model._present(W).numpy()
    model.in_mean.copy_(torch.from_numpy(R.mean(0)))
    model.in_std.copy_(torch.from_numpy(_std(R)))
