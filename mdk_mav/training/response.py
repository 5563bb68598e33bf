"""Does the trained twin respond to its motors as a vehicle does? (issue 21: "the twin must use its inputs")

A roll-right output differential (the frame's mixer factors: more on the left motors, less on the right)
must raise the predicted roll acceleration, a nose-up one the pitch acceleration. In closed-loop data the
setpoint error and the body rates already tell what the motors will do, and a network trained long enough
can learn the motors with the wrong sign: the bundled model of 2026-12-23 trained 20 epochs predicted a
roll *left* on 98 % of the validation windows (8 epochs: right on 100 %). Such a twin predicts the flights
it saw, not the vehicle, and a motor fault seen through its motors points the wrong way. ``train`` measures
it on the validation rows and says so in one line (meta["motor_response"]).
"""

from __future__ import annotations

import numpy as np

from mdk_mav.geometry import FrameGeometry

MIN_SHARE = 0.9  # below: the response is not the vehicle's (the right sign on fewer windows than this)


def directions(geom: FrameGeometry) -> dict[str, np.ndarray]:
    """The output differentials that roll the vehicle right and pitch its nose up (mixer factors, max 1)."""
    out = {}
    for axis, f in (("roll", [m.roll for m in geom.motors]), ("pitch", [m.pitch for m in geom.motors])):
        v = np.asarray(f, dtype=float)
        out[axis] = v / np.max(np.abs(v))
    return out


def accelerations(model, X: np.ndarray, rate: float, delta: float, direction: np.ndarray, axis: int,
                  ends: np.ndarray | None = None) -> np.ndarray:
    """The change of the predicted angular acceleration (rad/s^2, axis 0 roll / 1 pitch) when the newest
    row's motor outputs move by ``delta`` along ``direction``, per window ending at ``ends`` (default: every
    sample with a full history). bench/motor_response.py compares it with the simulator's physics."""
    import torch

    Xa = model.check_states(X)
    if ends is None:
        ends = np.arange(model.history - 1, len(Xa) - 1)
    with torch.no_grad():
        W = model._windows(torch.from_numpy(Xa), ends)
        Wp = W.clone()
        Wp[:, -1, : model.n_motors] += delta * torch.from_numpy(np.asarray(direction, dtype=float))
        col = model.n_motors + 3 + axis
        d = model._step(Wp).numpy()[:, col] - model._step(W).numpy()[:, col]
    return 2.0 * d * float(rate) ** 2


def motor_response(model, X: np.ndarray, geom: FrameGeometry, delta: float = 0.01,
                   max_windows: int = 2000) -> dict | None:
    """Per axis (roll, pitch): the share of windows whose predicted angular acceleration rises under the
    differential ``delta`` (output units) on the newest row, and the median implied acceleration (rad/s^2).
    None for a model without a network window (the kinematic baselines)."""
    if not hasattr(model, "_windows") or getattr(model, "kind", "") in ("persistence", "constvel", "generic"):
        return None
    Xa = model.check_states(X)
    ends = np.arange(model.history - 1, len(Xa) - 1)
    ends = ends[np.isfinite(Xa[ends, : model.dim]).all(axis=1)][:max_windows]
    if not len(ends) or geom.n_motors != model.n_motors:
        return None
    rate = float(model.meta.get("rate_hz") or 0.0) or 1.0
    out = {}
    for i, (axis, d) in enumerate(directions(geom).items()):
        acc = accelerations(model, Xa, rate, delta, d, i, ends)
        out[axis] = {"right_sign": float(np.mean(acc > 0)), "median_rad_s2": float(np.median(acc))}
    out["windows"] = int(len(ends))
    out["ok"] = all(out[a]["right_sign"] >= MIN_SHARE for a in ("roll", "pitch"))
    return out


def response_line(r: dict | None) -> str | None:
    """One line for the training report."""
    if not r:
        return None
    shares = f"roll {100 * r['roll']['right_sign']:.0f} %, pitch {100 * r['pitch']['right_sign']:.0f} %"
    if r["ok"]:
        return f"motor response: a roll-right / nose-up output differential moves the prediction the " \
               f"vehicle's way on {shares} of {r['windows']} validation windows"
    return f"warning: motor response: the prediction moves the vehicle's way on only {shares} of " \
           f"{r['windows']} validation windows: the twin learned the closed loop, not the vehicle (a motor " \
           f"fault is seen through this); train fewer epochs or on more varied flights"
