"""The state-level decisions that live and offline must take the same way, in one place each.

* :func:`sample_problem` - is an assembled sample physically plausible? The assembler applies it to every
  grid point it emits, so ``train``, ``replay``, ``export-state`` and the daemon reject the same samples
  (counted by reason in ``StateAssembler.counters``) and a rejected sample breaks the segment.
* :func:`grid_rate` - on which grid rate does a model run? ``replay`` (log streams measured by the pre-scan)
  and the daemon (streams not measured yet at start) both ask it.
"""

from __future__ import annotations

import math

import numpy as np

# Physical, not statistical limits: motors a little outside [0, 1] are PWM calibration; a 100 km position
# or |roll| > pi is a broken sensor or a hostile frame, never a flight.
MOTOR_RANGE = (-0.5, 1.5)
POSITION_LIMIT_M = 1e5
ANGLE_LIMIT = math.pi + 1e-3
YAW_LIMIT = 1e4  # yaw is unwrapped: ~1600 turns within one segment is not a multirotor

def sample_problem(x, n_motors: int = 4) -> str | None:
    """Why an assembled state sample (motors then x y z roll pitch yaw) is unusable, or None.

    Plain float arithmetic, not numpy: it runs once per grid sample, and on ten numbers numpy's per-call
    overhead made it ~10 % of a tlog's assembly time (profiled 2026-12-16)."""
    v = x.tolist() if isinstance(x, np.ndarray) else list(x)
    if isinstance(x, np.ndarray) and x.ndim != 1 or len(v) != n_motors + 6:
        return f"shape {np.shape(x)}"
    if not all(map(math.isfinite, v)):
        return "non-finite"
    lo, hi = MOTOR_RANGE
    if min(v[:n_motors]) < lo or max(v[:n_motors]) > hi:
        return "motor out of range"
    px, py, pz, roll, pitch, yaw = v[n_motors:]
    if max(abs(px), abs(py), abs(pz)) > POSITION_LIMIT_M:
        return "position out of range"
    if abs(roll) > ANGLE_LIMIT or abs(pitch) > ANGLE_LIMIT or abs(yaw) > YAW_LIMIT:
        return "attitude out of range"
    return None


def grid_rate(cfg_rate: float | str, model_rate: float | None, stream_rate: float | None,
              fallback: float | None = None) -> tuple[float | None, str | None]:
    """(grid rate in Hz, a warning or None) for running a model.

    * an explicit ``state.rate_hz`` is the user's call and is kept;
    * with ``auto`` the model runs on its own training grid (it predicts one step of that grid) when the
      streams are at least that fast, or not measured yet (live: the daemon asks the autopilot for its
      streams at ``link.stream_hz``);
    * streams slower than the model's grid stay at their own rate with a warning: holding values to fake a
      faster grid would show the model frozen telemetry;
    * a model without a stored rate runs on the streams' rate, else on ``fallback``.
    """
    if cfg_rate != "auto":
        return float(cfg_rate), None
    if model_rate is None:
        return (stream_rate if stream_rate is not None else fallback), None
    if stream_rate is None or stream_rate >= model_rate * 0.99:
        return float(model_rate), None
    warn = (f"log streams run at {stream_rate:g} Hz, below the model's {model_rate:g} Hz grid: "
            "one-step predictions span a longer step than the model was trained for")
    return float(stream_rate), warn


def model_rate(model) -> float | None:
    """The grid rate a model was trained on (its meta), or None."""
    try:
        r = float((getattr(model, "meta", None) or {}).get("rate_hz"))
    except (TypeError, ValueError):
        return None
    return r if math.isfinite(r) and r > 0 else None
