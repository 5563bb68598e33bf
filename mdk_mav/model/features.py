"""Pure feature transforms shared by every forecaster: delay-embedding lags, yaw wrapping, heading frame.

State layout (mdk_mav.layout): N motors, then x y z (NED, m), roll, pitch, yaw (rad). The pose channels are
indexed from the end, so every transform here works for any N without knowing it.

The "relative" formulation rests on a symmetry of multirotor flight: the dynamics do not depend on
where the vehicle is (translation in x y z) nor on which way it faces (rotation about the down axis).
So a window is re-expressed relative to its newest sample: positions minus the current position, the
horizontal part rotated into the current heading frame, yaw minus the current yaw (wrapped, so a 2 pi
jump in the telemetry never looks like a huge error). Roll, pitch and motors are already invariant.

The "kinematic" formulation keeps that window and subtracts a constant-velocity prior from the target
(``kinematic_target``): the network learns a residual on what constant velocity predicts, so a zero
output is constant velocity, not persistence.

Heading frame: yaw psi is measured from north towards east about the down axis, so a displacement
(dn, de) in NED becomes (forward, right) = (cos psi dn + sin psi de, -sin psi dn + cos psi de).
"""

from __future__ import annotations

import math

import numpy as np
import torch

X, Y, Z, ROLL, PITCH, YAW = -6, -5, -4, -3, -2, -1  # from the end: motors come first, N of them


def history_for(taus: list[int], lengths: list[int]) -> int:
    """Past samples a set of delay embeddings needs: the longest span (N-1) tau, plus the current one."""
    return max((n - 1) * t for t, n in zip(taus, lengths, strict=True)) + 1


def embed_lags(tau: int, n: int) -> list[int]:
    """Lags (samples back from the current one) of a delay embedding, newest first: 0, tau, .., (N-1) tau."""
    return [j * tau for j in range(n)]


def wrap_angle(a):
    """Angle(s) mapped to (-pi, pi]; works on floats, numpy arrays and tensors."""
    if isinstance(a, torch.Tensor):
        return torch.atan2(torch.sin(a), torch.cos(a))
    return np.arctan2(np.sin(a), np.cos(a))


def to_heading(dn: torch.Tensor, de: torch.Tensor, yaw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """NED horizontal displacement -> (forward, right) in the frame of heading ``yaw``."""
    c, s = torch.cos(yaw), torch.sin(yaw)
    return c * dn + s * de, -s * dn + c * de


def from_heading(fwd: torch.Tensor, right: torch.Tensor, yaw: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Inverse of :func:`to_heading`."""
    c, s = torch.cos(yaw), torch.sin(yaw)
    return c * fwd - s * right, s * fwd + c * right


def relative_window(W: torch.Tensor, heading: bool = True) -> torch.Tensor:
    """Window W (B, T, N + 6) re-expressed relative to its last row (see module docstring)."""
    cur = W[:, -1:, :]
    R = W.clone()
    R[..., X : Z + 1] = W[..., X : Z + 1] - cur[..., X : Z + 1]
    R[..., YAW] = wrap_angle(W[..., YAW] - cur[..., YAW])
    if heading:
        R[..., X], R[..., Y] = to_heading(R[..., X], R[..., Y], cur[..., YAW])
    return R


def increment(x_cur: torch.Tensor, x_next: torch.Tensor, heading: bool = True) -> torch.Tensor:
    """Step x_cur -> x_next (B, N + 6) as an increment in the frame of x_cur (yaw change wrapped)."""
    d = x_next - x_cur
    d[..., YAW] = wrap_angle(d[..., YAW])
    if heading:
        d[..., X], d[..., Y] = to_heading(d[..., X], d[..., Y], x_cur[..., YAW])
    return d


def apply_increment(x_cur: torch.Tensor, d: torch.Tensor, heading: bool = True) -> torch.Tensor:
    """Inverse of :func:`increment`: the next state from the current one and an increment in its frame."""
    if heading:
        dn, de = from_heading(d[..., X], d[..., Y], x_cur[..., YAW])
        d = torch.cat([d[..., :X], dn[..., None], de[..., None], d[..., Y + 1 :]], dim=-1)
    return x_cur + d


def step_prior(x_prev: torch.Tensor, x_cur: torch.Tensor, n_motors: int,
               beta: torch.Tensor | None = None) -> torch.Tensor:
    """The constant-velocity prior for the next increment, in the heading frame of x_cur: the last step
    x_prev -> x_cur on the pose (yaw wrapped), zero on the motors (they persist, like ConstVel); times
    ``beta`` per channel when given (the damped prior: 1 = constant velocity, 0 = persistence)."""
    d = increment(x_prev, x_cur, heading=False)
    d[..., :n_motors] = 0.0
    d[..., X], d[..., Y] = to_heading(d[..., X], d[..., Y], x_cur[..., YAW])
    return d if beta is None else d * beta


def kinematic_target(x_prev: torch.Tensor, x_cur: torch.Tensor, x_next: torch.Tensor, n_motors: int,
                     beta: torch.Tensor | None = None) -> torch.Tensor:
    """The "kinematic" target: the increment x_cur -> x_next minus the (damped) constant-velocity prior,
    both in the heading frame of x_cur (a second difference on the pose, the first on the motors)."""
    return increment(x_cur, x_next) - step_prior(x_prev, x_cur, n_motors, beta)


def apply_kinematic(x_prev: torch.Tensor, x_cur: torch.Tensor, r: torch.Tensor, n_motors: int,
                    beta: torch.Tensor | None = None) -> torch.Tensor:
    """Inverse of :func:`kinematic_target`: the next state from the last two and the residual r."""
    return apply_increment(x_cur, r + step_prior(x_prev, x_cur, n_motors, beta))


def fit_damping(steps: list[tuple[torch.Tensor, torch.Tensor]]) -> torch.Tensor:
    """Per channel least-squares beta of the next increment on the last one (both in the current heading
    frame: pairs (prior step, next increment), each (B, D)), clipped to [0, 1]: how much of its velocity
    a channel keeps from one sample to the next."""
    num = sum(torch.sum(p * q, 0) for p, q in steps)
    den = sum(torch.sum(p * p, 0) for p, _ in steps)
    return torch.where(den > 0, num / torch.clamp(den, min=1e-300), torch.ones_like(den)).clamp(0.0, 1.0)


def horizon_samples(seconds: float, rate_hz: float) -> int:
    """Rollout horizon in samples for a duration at a grid rate (at least one step)."""
    return max(1, int(math.floor(seconds * rate_hz + 0.5)))


# ------------------------------------------------------------------ the control loop's signals (issue 21)
# A model that reads extras (layout.EXTRA_GROUPS; ModelConfig.extras) sees windows of state + its extras'
# columns: (B, T, D + n_extra), the extras in the contract's order. ``groups`` = the model's groups.


def relative_extras(WE: torch.Tensor, W: torch.Tensor, groups) -> torch.Tensor:
    """Extras of windows (B, T, n_extra) in the "relative" frame of the state windows W (B, T, D): the
    attitude setpoint as the setpoint error des - actual of each row (yaw wrapped: heading-invariant),
    velocity with its horizontal part in the heading frame of the newest row (as the positions are);
    body rates and rate setpoints are body-frame already."""
    R = WE.clone()
    c = 0
    for g in ("att_target", "rates", "rates_target", "velocity"):
        if g not in groups:
            continue
        if g == "att_target":
            R[..., c : c + 3] = WE[..., c : c + 3] - W[..., ROLL:]
            R[..., c + 2] = wrap_angle(R[..., c + 2])
        elif g == "velocity":
            R[..., c], R[..., c + 1] = to_heading(WE[..., c], WE[..., c + 1], W[:, -1:, YAW])
        c += 3
    return R


def body_rates_from_euler(prev: torch.Tensor, cur: torch.Tensor, dt: float) -> torch.Tensor:
    """FRD body rates (B, 3) from two attitudes (B, >= 3: ... roll pitch yaw last) dt apart: the Euler angle
    rates of the step, mapped at its midpoint (p = phi' - sin(theta) psi', q = cos(phi) theta' + sin(phi)
    cos(theta) psi', r = -sin(phi) theta' + cos(phi) cos(theta) psi')."""
    d = (cur[..., ROLL:] - prev[..., ROLL:]) / dt
    d[..., 2] = wrap_angle(cur[..., YAW] - prev[..., YAW]) / dt
    phi = 0.5 * (cur[..., ROLL] + prev[..., ROLL])
    th = 0.5 * (cur[..., PITCH] + prev[..., PITCH])
    p = d[..., 0] - torch.sin(th) * d[..., 2]
    q = torch.cos(phi) * d[..., 1] + torch.sin(phi) * torch.cos(th) * d[..., 2]
    r = -torch.sin(phi) * d[..., 1] + torch.cos(phi) * torch.cos(th) * d[..., 2]
    return torch.stack([p, q, r], dim=-1)


def next_extras(recorded: torch.Tensor, prev: torch.Tensor, cur: torch.Tensor, groups,
                dt: float) -> torch.Tensor:
    """The extras of a *predicted* row (window-feedback rollouts): the setpoints as recorded (the
    autopilot's commands are known inputs, like the recorded motors), the body rates and the velocity
    derived from the predicted step prev -> cur (states (B, D)): what the vehicle would be doing, not what it
    was measured doing (no measurement after the rollout's start is read)."""
    out = recorded.clone()
    c = 0
    for g in ("att_target", "rates", "rates_target", "velocity"):
        if g not in groups:
            continue
        if g == "rates":
            out[:, c : c + 3] = body_rates_from_euler(prev, cur, dt)
        elif g == "velocity":
            out[:, c : c + 3] = (cur[:, X : Z + 1] - prev[:, X : Z + 1]) / dt
        c += 3
    return out


def measured_step(x_cur: torch.Tensor, groups, dim: int, dt: float) -> torch.Tensor:
    """The one-step increment the measured rates give at samples x_cur (B, D + n_extra): velocity x dt in
    the heading frame on x y z, the Euler angle rates of the body rates x dt on roll pitch yaw; NaN on the
    channels whose group the model does not read or the sample lacks, 0 on the motors (B, D)."""
    out = torch.full((x_cur.shape[0], dim), float("nan"), dtype=x_cur.dtype)
    out[:, : dim - 6] = 0.0
    c = dim
    yaw = x_cur[:, dim - 1]
    for g in ("att_target", "rates", "rates_target", "velocity"):
        if g not in groups:
            continue
        e = x_cur[:, c : c + 3]
        if g == "velocity":
            f, r = to_heading(e[:, 0], e[:, 1], yaw)
            out[:, dim - 6], out[:, dim - 5], out[:, dim - 4] = f * dt, r * dt, e[:, 2] * dt
        elif g == "rates":
            roll, pitch = x_cur[:, dim - 3], x_cur[:, dim - 2]
            sr, cr, cp = torch.sin(roll), torch.cos(roll), torch.cos(pitch)
            out[:, dim - 3] = (e[:, 0] + (e[:, 1] * sr + e[:, 2] * cr) * torch.tan(pitch)) * dt
            out[:, dim - 2] = (e[:, 1] * cr - e[:, 2] * sr) * dt
            out[:, dim - 1] = (e[:, 1] * sr + e[:, 2] * cr) / cp * dt
        c += 3
    return out


def mixed_step(last: torch.Tensor, measured: torch.Tensor, beta: torch.Tensor, beta_mix: torch.Tensor,
               kappa: torch.Tensor) -> torch.Tensor:
    """The "measured" prior's increment per channel: beta_mix x the last step + kappa x the measured one
    where the measurement exists, else the damped prior beta x the last step (a predicted row: no
    measurement after a rollout's start)."""
    ok = torch.isfinite(measured)
    return torch.where(ok, beta_mix * last + kappa * torch.nan_to_num(measured, nan=0.0), beta * last)


def fit_mixed(last: torch.Tensor, measured: torch.Tensor, nxt: torch.Tensor,
              beta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per channel least squares of the next increment on (last step, measured step) over the rows with a
    measurement: (beta_mix, kappa); a channel with too few rows or collinear regressors keeps the damped
    prior (beta, 0)."""
    d = last.shape[1]
    bm, ka = beta.clone(), torch.zeros(d, dtype=last.dtype)
    for c in range(d):
        ok = torch.isfinite(measured[:, c])
        if int(ok.sum()) < 10:
            continue
        A = torch.stack([last[ok, c], measured[ok, c]], 1)
        if float(torch.linalg.matrix_rank(A)) < 2:
            continue
        sol = torch.linalg.lstsq(A, nxt[ok, c][:, None]).solution[:, 0]
        bm[c], ka[c] = sol[0], sol[1]
    return bm, ka
