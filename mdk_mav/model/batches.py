"""A model's training data in network units: windows of states -> cached inputs, motors and targets.

``cache(model, segments, steps)`` computes, once, every window's normalized input F, the motors u and the
step targets q (they do not depend on the weights); ``batch(cache, k, steps)`` picks the rows a loss needs
for samples k. The model's own loss (``Forecaster._train_loss``) and the evolution's window objective read
these; the training loop (mdk_mav/training/loop.py) only draws the k.
"""

from __future__ import annotations

import numpy as np
import torch

from mdk_mav import layout

CHUNK = 4096  # windows per forward pass in predict/rollout/validation: bounds memory on long flights


def as_arrays(segments, dim: int | None = None) -> list[np.ndarray]:
    """Segments, StateSeries, (n, D) arrays or a list of either -> list of float64 (n, D) arrays.

    D = N + 6 for a frame of N motors (mdk_mav.layout): ``dim`` when given, else any valid D, the same
    for all. Arrays of D + 12 columns (the state and the contract's extras, layout.EXTRA_FIELDS) pass as
    they are, and a Segment with extras (``.E``, (n, 12)) gives that; a list mixing the two pads the
    state-only ones with NaN extras."""
    if segments is None:
        return []
    if hasattr(segments, "segments"):  # a StateSeries
        segments = segments.segments
    if isinstance(segments, np.ndarray):
        segments = [segments]
    out = []
    for s in segments:
        X = np.asarray(getattr(s, "X", s), dtype=np.float64)
        E = getattr(s, "E", None)
        if E is not None and X.ndim == 2:
            X = np.hstack([X, np.asarray(E, dtype=np.float64)])
        want = dim if dim is not None else (state_width(out[0]) if out else None)
        lo, hi = layout.MIN_MOTORS + layout.N_POSE, layout.MAX_MOTORS + layout.N_POSE
        if X.ndim != 2:
            ok_dim = False
        elif want is not None:  # the state, then up to the 12 extras (all of them, or a model's selection)
            ok_dim = want <= X.shape[1] <= want + layout.N_EXTRA
        else:
            ok_dim = lo <= state_width(X) <= hi
        if not ok_dim:
            raise ValueError(f"expected (n, {want or 'N + 6'}) state arrays, got shape {X.shape}")
        out.append(X)
    if {X.shape[1] - state_width(X) for X in out} == {0, layout.N_EXTRA}:  # with and without extras: NaN
        pad = layout.N_EXTRA
        out = [X if X.shape[1] > state_width(X) else np.hstack([X, np.full((len(X), pad), np.nan)])
               for X in out]
    return out


def state_width(X: np.ndarray) -> int:
    """The state's columns of an (n, D) or (n, D + 12) array (a frame has at most 14 state channels)."""
    w = X.shape[1]
    return w - layout.N_EXTRA if w - layout.N_EXTRA >= layout.MIN_MOTORS + layout.N_POSE else w


def slices(segs: list[np.ndarray], history: int, extra: int) -> tuple[np.ndarray, np.ndarray]:
    """All segments stacked + the indices k of samples that have ``history - 1`` past samples and
    ``extra`` future samples in their own segment (so nothing straddles a segment boundary)."""
    Xs = np.concatenate(segs)
    ends, off = [], 0
    for X in segs:
        ends.append(np.arange(off + history - 1, off + len(X) - extra))
        off += len(X)
    return Xs, np.concatenate(ends) if ends else np.zeros(0, dtype=np.int64)


def cache(model, segs: list[np.ndarray], steps: int = 1) -> tuple[dict, np.ndarray]:
    """Network inputs/targets for every sample of the stacked segments, computed once per fit.

    F[j] = input of the window ending at j, u[j] = motors at j, q[j] = target of the step j-1 -> j
    (rows without enough in-segment past hold zeros and are never indexed). Returns the cache and the
    training indices k: samples with a full window, a previous sample (q0) and ``steps`` next ones.
    """
    history = model.history
    Xs = np.concatenate(segs)
    Xt = torch.from_numpy(Xs)
    n = len(Xs)
    F = torch.zeros(n, len(model.lags), model.width)
    U = torch.zeros(n, model.n_u)
    Q = torch.zeros(n, model.dim)
    ks, off = [], 0
    with torch.no_grad():
        for X in segs:
            ends = np.arange(off + history - 1, off + len(X))
            for a in range(0, len(ends), 8192):
                e = ends[a : a + 8192]
                W = model._windows(Xt, e)
                F[e] = model._prep(W)
                U[e] = model._u(W[:, -1])
            j = np.arange(off + 1, off + len(X))
            # the sample before j - 1 (row off + 1 has none; its target is never indexed when history >= 2)
            Q[j] = model._target(Xt[j - 1], Xt[j], Xt[np.maximum(j - 2, off)])
            ks.append(np.arange(off + history, off + len(X) - steps))
            off += len(X)
    return {"F": F, "u": U, "q": Q}, np.concatenate(ks)


def batch(c: dict, k: torch.Tensor, steps: int = 1) -> dict:
    """The ``_train_loss`` batch for samples k: F0/F1 = inputs at k and k+1, u0 = motors at k,
    q0/q1 = targets of the steps into k and k+1; with ``steps`` > 1 also U = motors u[k .. k+S-1] and
    Q = targets q[k+1 .. k+S] for a multi-step latent loss."""
    b = {"F0": c["F"][k], "F1": c["F"][k + 1], "u0": c["u"][k], "q0": c["q"][k], "q1": c["q"][k + 1]}
    if steps > 1:
        j = k[:, None] + torch.arange(steps)[None, :]
        b["U"], b["Q"] = c["u"][j], c["q"][j + 1]
    return b
