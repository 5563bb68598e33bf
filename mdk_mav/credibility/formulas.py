"""Credibility's pure formulas (paper section 3.2) and channel selections; no model, no state.

The definitions (Error, R, S, C and the combined Error term) are in the package's docstring
(mdk_mav/credibility/__init__.py); the streaming form is ``CredibilityMeter`` (meter.py), the scales come
from the model (scales.py).
"""

from __future__ import annotations

import numpy as np

from mdk_mav import layout
from mdk_mav.errors import ConfigError
from mdk_mav.settings.credibility import CredibilityConfig

# The quad's channels (mdk_mav.layout); the functions below take the frame's n_motors.
POSE_CHANNELS = (4, 5, 6, 7, 8, 9)
ALL_CHANNELS = tuple(range(10))
POSITION_CHANNELS = (4, 5, 6)


def position_channels(n_motors: int = 4) -> tuple[int, ...]:
    p = layout.position(n_motors)
    return tuple(range(p.start, p.stop))
HORIZON_CHANNELS = ("same", "position")
SEQ_MODES = ("increment", "trend")


def horizon_error_channels(channels: str, horizon_channels: str, n_motors: int = 4) -> tuple[int, ...] | None:
    """Positions, within the ``channels`` selection, of the channels the H-step Error is taken over
    (None = all of them). "position": x y z only - wind shows as a position drift over H steps, while
    the H-step attitude error of agile nominal flight is large and would hide it."""
    if horizon_channels == "same":
        return None
    if horizon_channels == "position":
        sel = channel_indices(channels, n_motors)
        return tuple(sel.index(c) for c in position_channels(n_motors))
    raise ConfigError(f"config: credibility.horizon_channels: {horizon_channels!r} is not one of "
                      f"{', '.join(HORIZON_CHANNELS)}")


def channel_indices(channels: str, n_motors: int = 4) -> tuple[int, ...]:
    if channels == "pose":
        p = layout.pose(n_motors)
        return tuple(range(p.start, p.stop))
    if channels == "all":
        return tuple(range(layout.state_dim(n_motors)))
    raise ConfigError(f"config: credibility.channels: {channels!r} is not one of pose, all")


# ---------------------------------------------------------------------------------------------- pure maths


def prediction_error(y: np.ndarray, y_hat: np.ndarray) -> float:
    """Mean Euclidean norm of y - y_hat over the rows of a window (N, d), normalized units."""
    y = np.atleast_2d(np.asarray(y, dtype=float))
    y_hat = np.atleast_2d(np.asarray(y_hat, dtype=float))
    return float(np.mean(np.linalg.norm(y - y_hat, axis=1)))


def consistency_ratio(
    y: np.ndarray, y_hat: np.ndarray, *, mode: str = "increment", min_motion: float = 1e-3
) -> float:
    """R = sum ||dy - dy_hat|| / max(sum ||dy||, (N-1) min_motion) over the N-1 increments of a window."""
    y = np.atleast_2d(np.asarray(y, dtype=float))
    y_hat = np.atleast_2d(np.asarray(y_hat, dtype=float))
    if len(y) < 2:
        raise ValueError("sequence consistency needs at least 2 samples")
    dy = np.diff(y, axis=0)
    if mode == "increment":
        dy_hat = y_hat[1:] - y[:-1]
    elif mode == "trend":
        dy_hat = np.diff(y_hat, axis=0)
    else:
        raise ValueError(f"unknown consistency mode {mode!r}")
    num = float(np.sum(np.linalg.norm(dy - dy_hat, axis=1)))
    den = float(np.sum(np.linalg.norm(dy, axis=1)))
    return num / max(den, (len(y) - 1) * min_motion, 1e-12)


def sequence_consistency(
    y: np.ndarray,
    y_hat: np.ndarray,
    *,
    mode: str = "increment",
    min_motion: float = 1e-3,
    scale: float = 1.0,
) -> float:
    """S = clip(1 - R / scale, 0, 1); scale = 1 is the unscaled paper form (with the hover guard)."""
    return seq_from_ratio(consistency_ratio(y, y_hat, mode=mode, min_motion=min_motion), scale)


def seq_from_ratio(ratio: float, scale: float = 1.0) -> float:
    return min(1.0, max(0.0, 1.0 - ratio / scale))


def credibility(error: float, seq: float, alpha: float, error_scale: float = 1.0) -> float:
    """C = alpha (1 - min(1, Error / error_scale)) + (1 - alpha) S, clipped to [0, 1]."""
    e = min(1.0, max(0.0, error / error_scale))
    s = min(1.0, max(0.0, seq))
    return min(1.0, max(0.0, alpha * (1.0 - e) + (1.0 - alpha) * s))


def combined_error(error: float, error_scale: float, error_h: float, horizon_scale: float) -> float:
    """The Error term of C in combined mode, scaled: max(Error / error_scale, Error_H / horizon_scale).

    A max, not a sum: each term alone is calibrated to stay low in nominal flight, and a fault shows in
    whichever sees it first (a battery sag in the one-step roll error, wind in the H-step position drift)."""
    return max(error / error_scale, error_h / horizon_scale)


def horizon_state_channels(ccfg: CredibilityConfig, n_motors: int = 4) -> tuple[int, ...]:
    """State indices the H-step Error term is taken over (the evolution's rollback guard uses them)."""
    if ccfg.horizon_channels == "position":
        return position_channels(n_motors)
    return channel_indices(ccfg.channels, n_motors)
