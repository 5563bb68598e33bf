"""The generic twin's model: a kinematic prior in continuous time, for any vehicle, frame and stream rate.

No training on the vehicle: four physical constants (fitted once, bench/generic.py, and kept in PARAMS)
and the sample interval ``dt`` of the log's grid (:meth:`Generic.at_rate`) are all it has. Per step:

* position: the velocity ``v`` (the autopilot's NED velocity when the log has it - extras ``vn ve vd`` -,
  else the last difference / dt) decays with time constant ``tau_pos``: x(k+1) = x + v * g(dt, tau_pos),
  g(dt, tau) = tau (1 - exp(-dt / tau)) (the distance an exponentially slowing velocity covers);
* attitude, per axis: towards the autopilot's attitude setpoint where the log has it (extras ``roll_des
  pitch_des yaw_des``) as a second-order loop, e'' = -w^2 e - 2 zeta w e' on e = angle - setpoint,
  integrated exactly over dt (:func:`loop_matrix`); without a setpoint the angular rate (body rates
  ``p q r`` -> Euler rates, else the last difference) decays with ``tau_att``;
* motors: as they are (they are the autopilot's commands, fed as recorded in a rollout).

Because every constant is in seconds, the grid rate enters only through dt: one set of numbers serves 10 Hz
DataFlash logs and 50 Hz telemetry alike (bench/generic.py measures it at 10, 20, 30, 50 Hz).

The extras come as every model's do (model/forecaster.py): in the rows, the state and the 12 contract
extras side by side ((n, D + 12), ``layout.EXTRA_FIELDS`` order, NaN where missing: the Twin builds them from
x and e, ``model.batches.as_arrays`` from a Segment's X and E); states alone (n, D) read as rows without any,
and the model then uses the state's own differences. A rollout takes the recorded setpoints as it takes the
recorded motors (commands), never the recorded rates or velocities (measurements of what it predicts). The
history is the trim window (``trim_s`` at the rate, at least 2 rows), so that a window of ``history`` rows
(``predict_one``, live) gives what the batched ``predict`` gives (replay).

For the credibility meter it gives what any model gives: ``normalize`` with fixed physical scales per
channel (SCALES: the bundled model's spread on its simulated flights, 2026-12-23, yaw tighter so that a
heading error counts), and ``meta["val_error_level"]`` / ``meta["val_horizon_error_level"]`` at the log's
rate, interpolated in log(rate) from data/generic_levels.json (bench/generic.py --levels, simulated flights).
"""

from __future__ import annotations

import copy
import json
import math
from functools import cache
from pathlib import Path

import numpy as np
import torch

from mdk_mav import layout
from mdk_mav.model.forecaster import Forecaster
from mdk_mav.settings.model import ModelConfig

LABEL = "generic: not a twin of this vehicle"
# bench/generic.py --fit (2026-12-23): tau_pos, tau_att on simulated flights at 10/20/30/50 Hz; w_vel,
# w_rate, omega, zeta on the ArduPilot SITL logs before their motor stops; yaw_des off and trim_s 2 chosen
# on the real logs (CUAV, Erle, PX4: better one-step and 0.5 s pose than the SITL choice yaw_des on, trim 0)
PARAMS = {"tau_pos": 8.0, "tau_att": 1.0, "omega": 16.0, "zeta": 0.5, "w_vel": 1.0, "w_rate": 1.0,
          "yaw_des": 0.0, "trim_s": 2.0}
NAMES = tuple(PARAMS)
# fixed z-score scales: motors, x y z (m), roll pitch yaw (rad)
SCALES = {"motor": 0.05, "xy": 4.0, "z": 1.5, "tilt": 0.1, "yaw": 0.3}
# rate_hz -> {"one": one-step levels, "h": {H: H-step levels}} (bench/generic.py --levels, 2026-12-23)
LEVELS_FILE = Path(__file__).resolve().parents[1] / "data" / "generic_levels.json"
_MIN_COS = 0.1  # Euler rates are singular at 90 deg of pitch; beyond ~84 deg the rate is held


def glide(dt: float, tau: float) -> float:
    """g(dt, tau) = tau (1 - exp(-dt / tau)): how far a unit velocity decaying with ``tau`` carries in dt."""
    return tau * -math.expm1(-dt / tau)


def loop_matrix(dt: float, omega: float, zeta: float) -> np.ndarray:
    """exp(A dt) for A = [[0, 1], [-omega^2, -2 zeta omega]]: (e, e') -> (e, e') one step later."""
    A = np.array([[0.0, 1.0], [-omega * omega, -2.0 * zeta * omega]])
    # scaling and squaring of a short Taylor series: exact to float64 for |A dt| < ~2 after the squarings
    s = max(0, int(math.ceil(math.log2(max(1e-12, np.abs(A).sum(1).max() * dt)))) + 4)
    M = A * (dt / 2**s)
    P, term = np.eye(2), np.eye(2)
    for k in range(1, 12):
        term = term @ M / k
        P = P + term
    for _ in range(s):
        P = P @ P
    return P


def wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def euler_rates(att: np.ndarray, pqr: np.ndarray) -> np.ndarray:
    """Body rates p q r (FRD, rad/s) -> roll pitch yaw rates at attitude ``att`` (rows)."""
    r, p = att[:, 0], att[:, 1]
    sr, cr = np.sin(r), np.cos(r)
    cp = np.cos(p)
    cp = np.where(np.abs(cp) < _MIN_COS, np.copysign(_MIN_COS, cp), cp)
    qs = pqr[:, 1] * sr + pqr[:, 2] * cr
    return np.column_stack([pqr[:, 0] + qs * np.sin(p) / cp, pqr[:, 1] * cr - pqr[:, 2] * sr, qs / cp])


@cache
def levels_table() -> dict[float, dict]:
    """rate_hz -> {"one": one-step levels, "h": {"H": H-step levels}} from LEVELS_FILE ({} if absent)."""
    try:
        raw = json.loads(LEVELS_FILE.read_text())["levels"]
    except (OSError, ValueError, KeyError):
        return {}
    return {float(k): v for k, v in raw.items()}


def trim_offsets(att: np.ndarray, des: np.ndarray, L: int) -> np.ndarray:
    """(n, 3) mean of angle - setpoint over the last ``L`` rows with a setpoint (yaw wrapped; 0 where none):
    the steady offset a trimmed vehicle holds from its setpoint (a CG offset, wind), which the loop must
    not pull it across."""
    d = att - des
    d[:, 2] = wrap(d[:, 2])
    ok = np.isfinite(d)
    c = np.cumsum(np.where(ok, d, 0.0), axis=0)
    k = np.cumsum(ok, axis=0)
    c = np.vstack([np.zeros((1, 3)), c])
    k = np.vstack([np.zeros((1, 3)), k])
    hi = np.arange(1, len(d) + 1)
    lo = np.maximum(0, hi - int(L))
    cnt = k[hi] - k[lo]
    return np.where(cnt > 0, (c[hi] - c[lo]) / np.maximum(cnt, 1), 0.0)


def _interp_levels(rate: float, horizons) -> tuple[dict, dict]:
    """(one-step level dict, {str(H): H-step level dict}) at ``rate`` from LEVELS (log-rate interpolation,
    held beyond the table's ends; H not in the table: the nearest one, scaled by sqrt(H / H_table))."""
    LEVELS = levels_table()
    if not LEVELS:
        return {}, {}
    rates = sorted(LEVELS)
    lr = math.log(rate)
    if rate <= rates[0]:
        a = b = rates[0]
    elif rate >= rates[-1]:
        a = b = rates[-1]
    else:
        b = next(r for r in rates if r >= rate)
        a = rates[rates.index(b) - 1]
    w = 0.0 if a == b else (lr - math.log(a)) / (math.log(b) - math.log(a))

    def mix(da: dict, db: dict) -> dict:
        out = {}
        for k, va in da.items():
            vb = db[k]
            out[k] = {s: (1 - w) * va[s] + w * vb[s] for s in va} if isinstance(va, dict) else va
        return out

    one = mix(LEVELS[a]["one"], LEVELS[b]["one"])
    hs = {}
    for H in horizons:
        have = sorted(int(h) for h in LEVELS[a]["h"])
        near = min(have, key=lambda h: abs(h - int(H)))
        f = math.sqrt(int(H) / near)
        lv = mix(LEVELS[a]["h"][str(near)], LEVELS[b]["h"][str(near)])
        hs[str(int(H))] = {k: ({s: v * f for s, v in d.items()} if isinstance(d, dict) else d)
                           for k, d in lv.items()}
        hs[str(int(H))]["horizon"] = int(H)
    return one, hs


class Generic(Forecaster):
    kind = "generic"

    def __init__(self, mcfg: ModelConfig | None = None, n_motors: int = 4, rate_hz: float = 30.0,
                 params: dict | None = None):
        mcfg = copy.deepcopy(mcfg) if mcfg is not None else ModelConfig()
        mcfg.extras = list(layout.EXTRA_GROUPS)  # rows: the state + all 12 extras, whatever the config says
        super().__init__(mcfg, history=2, n_motors=n_motors)
        m = self.n_motors
        p = {**PARAMS, **(params or {})}
        self.register_buffer("constants", torch.tensor([float(p[k]) for k in NAMES], dtype=torch.float64))
        std = np.concatenate([np.full(m, SCALES["motor"]),
                              [SCALES["xy"], SCALES["xy"], SCALES["z"], SCALES["tilt"], SCALES["tilt"],
                               SCALES["yaw"]]])
        self.state_std.copy_(torch.from_numpy(std))
        self.at_rate(rate_hz)

    # ------------------------------------------------------------------ rate, constants, meta
    @property
    def params(self) -> dict:
        return dict(zip(NAMES, self.constants.tolist(), strict=True))

    def at_rate(self, rate_hz: float, horizons=(15,)) -> Generic:
        """Run on a grid of ``rate_hz``: dt, and the error levels the credibility scales read at that rate."""
        rate = float(rate_hz)
        if not (math.isfinite(rate) and rate > 0):
            raise ValueError(f"generic model: rate {rate_hz!r} Hz is not a positive number")
        self.dt = 1.0 / rate
        c = self.params
        self._g_pos, self._g_att = glide(self.dt, c["tau_pos"]), glide(self.dt, c["tau_att"])
        self._d_pos, self._d_att = math.exp(-self.dt / c["tau_pos"]), math.exp(-self.dt / c["tau_att"])
        self._loop = loop_matrix(self.dt, c["omega"], c["zeta"])
        self._w_vel, self._w_rate, self._yaw_des = c["w_vel"], c["w_rate"], c["yaw_des"] >= 0.5
        self._trim = int(round(c["trim_s"] * rate))
        self.history = max(2, self._trim)  # a window of history rows holds the trim's (module docstring)
        one, hs = _interp_levels(rate, horizons)
        self.meta.update({"rate_hz": rate, "generic": True, "label": LABEL, "constants": c})
        if one:
            self.meta["val_error_level"] = one
            self.meta["val_horizon_error_level"] = hs
        return self

    def levels_from(self, segments, horizons=(15,)) -> Generic:
        """The credibility's error levels measured on ``segments`` of this log (Segments with their extras,
        rows or states; ``model.batches.as_arrays``): the first minute of airborne flight, say, so that C
        judges the rest against this vehicle's own noise - what no table of simulated levels knows
        (2026-12-23: with the simulated levels C stayed below 0.9 on every healthy real flight). A fault
        present from take-off is then this vehicle's normal: the generic twin tells a change within the log,
        not a bad vehicle."""
        from mdk_mav.model.batches import as_arrays

        Xs = [X for X in as_arrays(segments, self.dim) if len(X) > self.history + 1]
        if not Xs:
            raise ValueError("levels_from: no segment longer than the model's history")
        self.meta["val_error_level"] = self.error_level(Xs)
        hs = {str(int(H)): lv for H in horizons if (lv := self._horizon_level(Xs, int(H)))}
        self.meta.setdefault("val_horizon_error_level", {}).update(hs)
        self.meta["levels_from"] = f"{sum(map(len, Xs))} samples of this log"
        return self

    def _horizon_level(self, Xs: list, H: int) -> dict | None:
        """credibility.scales.horizon_error_level's numbers (H-step ||z(y) - z(y_hat)|| mean/p95/p99 on the
        pose, all channels, the position) for this model; None when no segment is long enough."""
        from mdk_mav.model.metrics import norm_stats

        parts = []
        for X in Xs:
            if len(X) <= self.history + H:
                continue
            starts = np.arange(self.history - 1, len(X) - H)
            parts.append(self.normalize(X[starts + H]) - self.normalize(self.rollout(X, starts, H)[:, -1]))
        if not parts:
            return None
        D = np.concatenate(parts)
        m = self.n_motors
        size = lambda sl: norm_stats(np.linalg.norm(D[:, sl], axis=1))  # noqa: E731
        return {"pose": size(slice(m, m + 6)), "all": size(slice(None)), "position": size(slice(m, m + 3)),
                "n": len(D), "horizon": H}

    # ------------------------------------------------------------------ the step
    def _start(self, cur: np.ndarray, prev: np.ndarray, e: np.ndarray | None):
        """(velocity, Euler rates) at ``cur`` (rows): measured extras where finite, else differences."""
        pos, att = layout.position(self.n_motors), slice(self.n_motors + 3, self.n_motors + 6)
        v = (cur[:, pos] - prev[:, pos]) / self.dt
        d = cur[:, att] - prev[:, att]
        d[:, 2] = wrap(d[:, 2])
        w = d / self.dt
        if e is not None:  # blended with the measured ones: an instantaneous sample of a noisy rate at 10 Hz
            ev, er = e[:, 9:12], e[:, 3:6]  # is a worse guess of the next interval than the last one's mean
            if self._w_vel > 0:
                v = np.where(np.isfinite(ev), (1 - self._w_vel) * v + self._w_vel * ev, v)
            ok = np.isfinite(er).all(1)
            if self._w_rate > 0 and ok.any():
                w[ok] = (1 - self._w_rate) * w[ok] + self._w_rate * euler_rates(cur[ok, att], er[ok])
        return v, w

    def _advance(self, cur: np.ndarray, v: np.ndarray, w: np.ndarray, des: np.ndarray | None):
        """One step from ``cur`` with velocity ``v`` and Euler rates ``w``; ``des`` (rows, 3) the attitude
        setpoint (NaN where none). -> (next state, next v, next w)."""
        m = self.n_motors
        nxt = cur.copy()
        nxt[:, m : m + 3] = cur[:, m : m + 3] + v * self._g_pos
        att = cur[:, m + 3 : m + 6]
        a_new = att + w * self._g_att
        w_new = w * self._d_att
        if des is not None:
            has = np.isfinite(des)
            if not self._yaw_des:
                has[:, 2] = False
            if has.any():
                err = att - np.where(has, des, att)
                err[:, 2] = wrap(err[:, 2])
                P = self._loop
                e1 = P[0, 0] * err + P[0, 1] * w
                w1 = P[1, 0] * err + P[1, 1] * w
                a_new = np.where(has, att + (e1 - err), a_new)
                w_new = np.where(has, w1, w_new)
        nxt[:, m + 3 : m + 6] = a_new
        return nxt, v * self._d_pos, w_new

    def _setpoints(self, X: np.ndarray, E: np.ndarray) -> np.ndarray:
        """The setpoints the vehicle settles to: the recorded ones plus their trim offset (``trim_s``)."""
        des = E[:, 0:3]
        if self._trim <= 0:
            return des
        a = slice(self.n_motors + 3, self.n_motors + 6)
        return des + trim_offsets(X[:, a], des, self._trim)

    # ------------------------------------------------------------------ public API (physical units)
    def _split(self, X) -> tuple[np.ndarray, np.ndarray]:
        """Rows of any accepted width (``check_states``) -> (states (n, D), extras (n, 12), NaN: none)."""
        R = self.check_states(X)
        return R[:, : self.dim], R[:, self.dim :]

    def predict(self, X: np.ndarray) -> np.ndarray:
        """Y[k] = one-step prediction of X[k] from the rows up to k - 1; rows 0, 1 NaN."""
        S, E = self._split(X)
        Y = np.full(S.shape, np.nan)
        if len(S) <= 2:
            return Y
        v, w = self._start(S[1:-1], S[:-2], E[1:-1])
        Y[2:] = self._advance(S[1:-1], v, w, self._setpoints(S, E)[1:-1])[0]
        return Y

    def predict_one(self, window: np.ndarray) -> np.ndarray:
        """The next sample from the last ``history`` rows (the trim reads them all, the step the last two)."""
        S, E = self._split(np.asarray(window, dtype=np.float64)[-self.history :])
        if len(S) != self.history:
            raise ValueError(f"predict_one needs the last {self.history} samples, got {len(S)}")
        des = self._setpoints(S, E)[-1:]
        v, w = self._start(S[-1:], S[-2:-1], E[-1:])
        return self._advance(S[-1:], v, w, des)[0][0]

    def rollout(self, X: np.ndarray, starts, horizon: int) -> np.ndarray:
        """(len(starts), horizon, D): X[s+1 .. s+horizon] from the rows up to s, the recorded motors
        X[s .. s+j] and the recorded setpoints E[s .. s+j] (commands); the rates / velocities only at s."""
        S, E = self._split(X)
        starts = self._check_starts(S, starts, horizon)
        out = np.full((len(starts), horizon, self.dim), np.nan)
        if not len(starts):
            return out
        m = self.n_motors
        trim = self._setpoints(S, E) - E[:, 0:3]  # the offsets, held from s (0 where no setpoint)
        trim = np.nan_to_num(trim)
        cur = S[starts].copy()
        v, w = self._start(cur, S[starts - 1], E[starts])
        for j in range(horizon):
            cur, v, w = self._advance(cur, v, w, E[starts + j, 0:3] + trim[starts])
            out[:, j] = cur
            if j + 1 < horizon:
                cur = cur.copy()
                cur[:, :m] = S[starts + j + 1, :m]
        return out

    def _step(self, W: torch.Tensor, measured: bool = True) -> torch.Tensor:  # the torch path: no extras
        Wn = W.detach().numpy()[..., : self.dim]
        v, w = self._start(Wn[:, -1], Wn[:, -2], None)
        return torch.from_numpy(self._advance(Wn[:, -1], v, w, None)[0])

    def _core(self, F, u):
        raise NotImplementedError("the generic model has no network: it is not trained or fine-tuned")

    def solve(self, train, val, tcfg) -> dict:
        """Nothing to fit on the vehicle: the constants are physical (PARAMS)."""
        return {"epochs_run": 0}

    def fit_normalization(self, segments) -> None:  # fixed physical scales: nothing to fit
        return None
