"""The state-level decisions that live and offline must take the same way, in one place each.

* :func:`sample_problem` - is an assembled sample physically plausible? The assembler applies it to every
  grid point it emits, so ``train``, ``replay``, ``export-state`` and the daemon reject the same samples
  (counted by reason in ``StateAssembler.counters``) and a rejected sample breaks the segment.
* :func:`grid_rate` - on which grid rate does a model run? Its own, or refused. ``replay`` (log streams
  measured by the pre-scan) and the daemon (streams not measured yet at start) both ask it.
"""

from __future__ import annotations

import math

import numpy as np

from mdk_mav.errors import InputError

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


RATE_TOLERANCE = 0.01  # a grid within 1 % of the model's is the model's (30.303 Hz vs a 30 Hz stream)


def grid_rate(cfg_rate: float | str, model_rate: float | None, stream_rate: float | None,
              fallback: float | None = None, force: bool = False,
              where: str = "the log") -> tuple[float | None, str | None]:
    """(grid rate in Hz, a warning or None) for running a model: a model runs on its own grid, never
    silently on another (its grid rate is part of the model: it predicts one step of that grid).

    * ``auto`` and streams at least as fast as the model's grid (or not measured yet: live, where the
      daemon asks the autopilot for at least the model's rate): the model's grid; faster streams are
      resampled onto it by the assembler's zero-order hold (the latest sample at or before each grid
      point, the same live and offline; docs/FORMATS.md "Grid rate" has the measurement);
    * streams slower than the model's grid: refused (InputError, one line naming the fix), because
      holding values to fake the faster grid shows the model frozen telemetry, and running it on the
      slower grid asks it for a longer step than it learnt;
    * an explicit ``state.rate_hz`` other than the model's: refused (ConfigError naming the key);
    * ``force`` (``replay --force-rate``) keeps the pre-refusal behaviour - the slower stream rate or the
      explicit rate - with a loud warning;
    * a model without a stored rate runs on ``state.rate_hz``, else the streams' rate, else ``fallback``.
    """
    from mdk_mav.errors import ConfigError, InputError

    if model_rate is None:
        if cfg_rate != "auto":
            return float(cfg_rate), None
        return (stream_rate if stream_rate is not None else fallback), None
    if cfg_rate != "auto":
        rate = float(cfg_rate)
        if abs(rate - model_rate) <= model_rate * RATE_TOLERANCE:
            return float(model_rate), None
        msg = (f"state.rate_hz is {rate:g} Hz but the model's grid is {model_rate:g} Hz: set state.rate_hz "
               "to auto (the model's own grid) or train a model at this rate")
        if not force:
            raise ConfigError(f"config: {msg}")
        return rate, f"RATE FORCED: {msg}; the model runs on a grid it was not trained on"
    if stream_rate is None or stream_rate >= model_rate * (1.0 - RATE_TOLERANCE):
        return float(model_rate), None
    msg = (f"{where}: streams run at {stream_rate:.4g} Hz, below the model's {model_rate:g} Hz grid: train a "
           f"model at this rate (mdk-mav train on logs like it) or record the telemetry at >= "
           f"{model_rate:g} Hz (SET_MESSAGE_INTERVAL / SRn_ parameters)")
    if not force:
        raise InputError(msg + "; --force-rate runs it anyway")
    return float(stream_rate), (f"RATE FORCED: {msg}; one-step predictions span a longer step than the "
                                "model was trained for")


def model_rate(model) -> float | None:
    """The grid rate a model was trained on (its meta), or None."""
    try:
        r = float((getattr(model, "meta", None) or {}).get("rate_hz"))
    except (TypeError, ValueError):
        return None
    return r if math.isfinite(r) and r > 0 else None


# ---- what an assembly's counters say about a log (every format) ----------------------------------------

def counter_warnings(path, asm) -> list[str]:
    """The assembler's own counts as warnings (every format)."""
    w = []
    c = asm.counters
    if c["nonfinite"]:
        w.append(f"{path.name}: {c['nonfinite']} messages with NaN/inf values dropped")
    if c["out_of_order"]:
        w.append(f"{path.name}: {c['out_of_order']} messages dropped for going back in time")
    if c["no_fix"]:
        w.append(f"{path.name}: {c['no_fix']} GLOBAL_POSITION_INT without GPS fix (lat=lon=0): "
                 "x, y held at 0, z from relative_alt")
    if c["implausible"]:
        why = ", ".join(f"{k} {v}" for k, v in sorted(asm.rejected.items()))
        w.append(f"{path.name}: {c['implausible']} implausible stretches of samples dropped ({why}); "
                 "segments split there")
    if c["reboots"]:
        w.append(f"{path.name}: {c['reboots']} autopilot reboot(s); segments split there")
    return w


def require_samples(path, series, asm, cfg) -> None:
    """InputError, one line saying why, when an assembled log has no sample at all (any format)."""
    if series.n_samples:
        return
    if asm.counters["implausible"]:
        why = ", ".join(f"{k} {v}" for k, v in sorted(asm.rejected.items()))
        raise InputError(f"{path}: every sample is physically implausible ({why}); nothing to assemble")
    raise InputError(f"{path}: no time where motors, position and attitude are all fresh "
                     f"(max_staleness_s={cfg.max_staleness_s}); nothing to assemble")
