"""A model's z-scores (and the damped prior's retention), fitted on its training segments.

Not training: the statistics every forecaster, the fixed rules included, needs before it can predict.
"""

from __future__ import annotations

import warnings

import numpy as np
import torch

from mdk_mav.model import features as ft
from mdk_mav.model.batches import slices


def _std(x: np.ndarray) -> np.ndarray:
    s = np.std(x, axis=0)
    return np.where(s < 1e-9, 1.0, s)  # constant channels (e.g. relative x at lag 0) keep unit scale


def fit_normalization(model, segments: list[np.ndarray]) -> None:
    """z-scores of states, windows and targets from training segments (windows subsampled)."""
    segs = [model.check_states(X) for X in segments if len(X) > model.history]
    if not segs:
        raise ValueError(f"no training segment is longer than the model history ({model.history} samples)")
    allX = np.concatenate(segs)[:, : model.dim]
    mean, std = allX.mean(0), _std(allX)
    # Unwrapped yaw drifts by whole turns over a flight (std of 30 rad on the sample flight), which
    # would make any yaw error invisible in normalize(); scale yaw by its spread on the circle instead.
    # (yaw is the last state channel: column 9 only for the quad; 2026-12-23 a hexa / octa model kept the
    # unwrapped std here and wrote the circular spread of roll / y over another channel's)
    yaw = model.dim - 1
    c = np.arctan2(np.mean(np.sin(allX[:, yaw])), np.mean(np.cos(allX[:, yaw])))
    std[yaw] = _std(ft.wrap_angle(allX[:, yaw] - c))
    model.state_mean.copy_(torch.from_numpy(mean))
    model.state_std.copy_(torch.from_numpy(std))
    Xs, ends = slices(segs, model.history, extra=1)
    Xt = torch.from_numpy(Xs)
    if len(ends) > 20000:  # the statistics do not need every window
        ends = ends[np.linspace(0, len(ends) - 1, 20000).astype(np.int64)]
    W = model._windows(Xt, ends)
    model.beta.fill_(1.0)
    model.beta_mix.fill_(1.0)
    model.kappa.zero_()
    if model.mcfg.formulation == "damped":
        d = model.dim
        nxt = ft.increment(W[:, -1, :d], Xt[torch.as_tensor(ends + 1), :d])
        last = ft.step_prior(W[:, -2, :d], W[:, -1, :d], model.n_motors)
        model.beta.copy_(ft.fit_damping([(last, nxt)]))
        if model.measured_prior:  # the mix with the measured step, on the rows that have it
            ms = ft.measured_step(W[:, -1], model.extras, d, float(model.sample_dt))
            bm, ka = ft.fit_mixed(last, ms, nxt, model.beta)
            model.beta_mix.copy_(bm)
            model.kappa.copy_(ka)
    q = model._q_raw(W[:, -1], Xt[torch.as_tensor(ends + 1)], model._prev(W)).numpy()
    model.q_mean.copy_(torch.from_numpy(q.mean(0)))
    model.q_std.copy_(torch.from_numpy(_std(q)))
    R = model._present(W).numpy()
    if model.n_extra:  # extras may be missing (NaN) in some rows: statistics over the rows that have them
        mu, sd = _nan_stats(R)
        model.in_mean.copy_(torch.from_numpy(mu))
        model.in_std.copy_(torch.from_numpy(sd))
        if model.u_extra:
            mu, sd = _nan_stats(model._u_commands(W[:, -1]).numpy())
            model.u_mean.copy_(torch.from_numpy(mu))
            model.u_std.copy_(torch.from_numpy(sd))
        return
    model.in_mean.copy_(torch.from_numpy(R.mean(0)))
    model.in_std.copy_(torch.from_numpy(_std(R)))


def _nan_stats(R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean / std over the first axis ignoring NaN; 0 / 1 where a column has nothing (or is constant)."""
    with warnings.catch_warnings():  # an all-NaN column (a group absent everywhere) is 0 / 1 below
        warnings.simplefilter("ignore", RuntimeWarning)
        mu, sd = np.nanmean(R, 0), np.nanstd(R, 0)
    return np.where(np.isfinite(mu), mu, 0.0), np.where(np.isfinite(sd) & (sd >= 1e-9), sd, 1.0)
