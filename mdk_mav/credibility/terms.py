"""The model's side of the credibility terms: its z-score (``inverse_std``) and its H-step predictions
(``horizon_predictions``), read through the model's public API. The scales (scales.py) and the sensor-noise
sensitivity (noise.py) are made of these.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from mdk_mav import layout
from mdk_mav.errors import CheckpointError

_ROLLOUT_CHUNK = 2048  # rollout targets per call: bounds the (chunk, H, D) array of a long flight


def inverse_std(model: Any) -> np.ndarray:
    """Per-channel 1/std of the model's z-scores, read back through ``model.normalize``.

    The z-score is affine per channel, so normalize(1) - normalize(0) is 1/std; a third point checks that
    the model's normalization really is affine (otherwise differences would not be meaningful).
    """
    d = layout.state_dim(getattr(model, "n_motors", 4))
    z0 = np.asarray(model.normalize(np.zeros((1, d))), dtype=float)[0]
    z1 = np.asarray(model.normalize(np.ones((1, d))), dtype=float)[0]
    z3 = np.asarray(model.normalize(np.full((1, d), 3.0)), dtype=float)[0]
    inv = z1 - z0
    if not (np.all(np.isfinite(inv)) and np.allclose(z3 - z0, 3 * inv, rtol=1e-5, atol=1e-9)):
        raise CheckpointError(
            "model: normalize() is not a per-channel affine z-score; cannot score credibility"
        )
    return inv


def horizon_predictions(model: Any, X: np.ndarray, horizon: int, first: int = 0) -> np.ndarray:
    """(n, D): row k = the H-step prediction of X[k] made at k-H, i.e. ``model.rollout`` from start k-H
    (history X[..k-H]) fed with the recorded motors X[k-H .. k-1]; nothing at or after k is used.

    Rows before ``first`` and rows k < history - 1 + H (no full history at k-H) are NaN.
    """
    X = np.asarray(X, dtype=float)
    horizon = int(horizon)
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    out = np.full((len(X), layout.state_dim(getattr(model, "n_motors", 4))), np.nan)  # rows may carry extras
    targets = np.arange(max(int(model.history) - 1 + horizon, int(first)), len(X))
    for a in range(0, len(targets), _ROLLOUT_CHUNK):
        tg = targets[a : a + _ROLLOUT_CHUNK]
        out[tg] = np.asarray(model.rollout(X, tg - horizon, horizon), dtype=float)[:, -1]
    return out
