"""Flight plans: a chain of trajectory pieces, each continuous with the next (position, velocity, yaw).

Everything here is in rotorpy's ENU world with ENU yaw (counter-clockwise from east, unwrapped).
Periodic rotorpy trajectories (Lissajous, circles) are wrapped in a smooth envelope around their centre,
so a piece starts and ends at rest at its centre; min-snap pieces (rotorpy MinSnap) move between centres
and fly waypoint tours. The SE3 controller uses x, x_dot, x_ddot, yaw and yaw_dot only, so higher
derivatives are passed as zeros.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

# The box the plans stay inside (ENU metres); altitude kept >= 1 m away from take-off and landing.
BOX_XY = 9.0
ALT_MIN = 1.0
ALT_MAX = 9.0

SPEED_LEVELS = {"slow": 0.7, "medium": 1.8, "fast": 3.0}
A_PERIODIC = 3.5  # m/s^2 cap on the centripetal acceleration of circles and Lissajous figures


def smoothstep(s: float) -> tuple[float, float, float]:
    """Quintic 0 -> 1 on s in [0, 1] with zero 1st/2nd derivative at both ends: (value, d/ds, d2/ds2)."""
    if s <= 0.0:
        return 0.0, 0.0, 0.0
    if s >= 1.0:
        return 1.0, 0.0, 0.0
    return (
        s**3 * (10 - 15 * s + 6 * s * s),
        30 * s * s * (1 - s) ** 2,
        60 * s * (1 - s) * (1 - 2 * s),
    )


def envelope(tau: float, T: float, ramp: float) -> tuple[float, float, float]:
    """Ramps 0 -> 1 over ``ramp`` seconds, holds, ramps back to 0 at T: (value, d/dt, d2/dt2)."""
    if tau < T / 2:
        v, d1, d2 = smoothstep(tau / ramp)
        return v, d1 / ramp, d2 / ramp**2
    v, d1, d2 = smoothstep((T - tau) / ramp)
    return v, -d1 / ramp, d2 / ramp**2


def trapezoid_angle(tau: float, T: float, rate: float, ramp: float) -> tuple[float, float]:
    """Angle and rate of a spin at ``rate`` with linear rate ramps of ``ramp`` s at both ends."""
    ramp = min(ramp, T / 2)
    if tau <= 0:
        return 0.0, 0.0
    if tau >= T:
        return rate * (T - ramp), 0.0
    if tau < ramp:
        return rate * tau * tau / (2 * ramp), rate * tau / ramp
    if tau <= T - ramp:
        return rate * (ramp / 2 + tau - ramp), rate
    rem = T - tau
    return rate * (T - ramp) - rate * rem * rem / (2 * ramp), rate * rem / ramp


class YawProfile:
    """Yaw offset from the piece's start yaw: update(tau, v_enu) -> (delta_yaw, yaw_rate)."""

    kind = "hold"

    def __init__(self, T: float):
        self.T = T

    def update(self, tau: float, vel: np.ndarray) -> tuple[float, float]:
        return 0.0, 0.0

    def params(self) -> dict:
        return {"mode": self.kind}


class SpinYaw(YawProfile):
    kind = "spin"

    def __init__(self, T: float, rate: float, ramp: float = 2.0):
        super().__init__(T)
        self.rate, self.ramp = rate, ramp

    def update(self, tau, vel):
        return trapezoid_angle(tau, self.T, self.rate, self.ramp)

    def params(self):
        return {"mode": self.kind, "rate_rad_s": round(self.rate, 4)}


class SineYaw(YawProfile):
    kind = "sine"

    def __init__(self, T: float, amp: float, freq_hz: float, ramp: float = 3.0):
        super().__init__(T)
        self.amp, self.w, self.ramp = amp, 2 * math.pi * freq_hz, min(ramp, T / 3)

    def update(self, tau, vel):
        e, de, _ = envelope(tau, self.T, self.ramp)
        s, c = math.sin(self.w * tau), math.cos(self.w * tau)
        return self.amp * e * s, self.amp * (de * s + e * self.w * c)

    def params(self):
        return {"mode": self.kind, "amp_rad": round(self.amp, 4), "freq_hz": round(self.w / (2 * math.pi), 4)}


class ForwardYaw(YawProfile):
    """Turns the nose towards the direction of travel, rate limited (ArduPilot's 'face next waypoint').

    Stateful: relies on tau increasing, which the physics loop guarantees.
    """

    kind = "forward"

    def __init__(self, T: float, start_yaw: float, rate_max: float = 1.2, gain: float = 1.5):
        super().__init__(T)
        self.start_yaw, self.rate_max, self.gain = start_yaw, rate_max, gain
        self._tau = 0.0
        self._delta = 0.0

    def update(self, tau, vel):
        dt = tau - self._tau
        if dt < 0:  # re-evaluated from the start: restart the integrator
            self._tau, self._delta, dt = 0.0, 0.0, tau
        rate = 0.0
        if math.hypot(vel[0], vel[1]) > 0.3:
            heading = math.atan2(vel[1], vel[0])
            err = (heading - (self.start_yaw + self._delta) + math.pi) % (2 * math.pi) - math.pi
            rate = max(-self.rate_max, min(self.rate_max, self.gain * err))
        self._delta += rate * dt
        self._tau = tau
        return self._delta, rate

    def params(self):
        return {"mode": self.kind, "rate_max_rad_s": self.rate_max}


@dataclass
class Piece:
    kind: str
    T: float
    start: np.ndarray
    start_yaw: float
    params: dict = field(default_factory=dict)
    armed: bool = True
    t0: float = 0.0  # set by the plan

    def pose(self, tau: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        raise NotImplementedError

    def yaw(self, tau: float, vel: np.ndarray) -> tuple[float, float]:
        raise NotImplementedError

    def end(self) -> tuple[np.ndarray, float]:
        raise NotImplementedError


class HoldPiece(Piece):
    """Stay at a point (hover, or sitting on the ground while disarmed), with a yaw profile."""

    def __init__(self, kind, T, point, start_yaw, yaw_profile: YawProfile | None = None, armed=True,
                 params=None):
        super().__init__(kind, T, np.asarray(point, float), start_yaw, dict(params or {}), armed)
        self.yp = yaw_profile or YawProfile(T)
        self.params.setdefault("yaw", self.yp.params())

    def pose(self, tau):
        return self.start.copy(), np.zeros(3), np.zeros(3)

    def yaw(self, tau, vel):
        d, r = self.yp.update(tau, vel)
        return self.start_yaw + d, r

    def end(self):
        return self.start.copy(), self.yaw(self.T, np.zeros(3))[0]


class EnvelopedPiece(Piece):
    """A periodic rotorpy trajectory ``traj`` about ``centre``, faded in and out by a smooth envelope."""

    def __init__(self, kind, T, traj, traj_centre, centre, start_yaw, yaw_profile, ramp, params):
        super().__init__(kind, T, np.asarray(centre, float), start_yaw, dict(params))
        self.traj, self.traj_centre = traj, np.asarray(traj_centre, float)
        self.ramp, self.yp = ramp, yaw_profile
        self.params["yaw"] = yaw_profile.params()
        self.params["ramp_s"] = ramp

    def pose(self, tau):
        f = self.traj.update(tau)
        g = np.asarray(f["x"], float) - self.traj_centre
        dg, ddg = np.asarray(f["x_dot"], float), np.asarray(f["x_ddot"], float)
        e, de, dde = envelope(tau, self.T, self.ramp)
        return self.start + e * g, de * g + e * dg, dde * g + 2 * de * dg + e * ddg

    def yaw(self, tau, vel):
        d, r = self.yp.update(tau, vel)
        return self.start_yaw + d, r

    def end(self):
        if isinstance(self.yp, ForwardYaw):
            return self.start.copy(), self.start_yaw + self.yp._delta
        return self.start.copy(), self.start_yaw + self.yp.update(self.T, np.zeros(3))[0]


class MinSnapPiece(Piece):
    """rotorpy MinSnap through waypoints (first = start), at rest at both ends, yaw through keyframes."""

    YAW_RATE_MAX = 1.5
    V_MAX = 5.0
    A_MAX = 5.0

    def _segment(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Segment index and local time, chosen exactly as rotorpy's MinSnap.update does."""
        kf = self.ms.t_keyframes
        t = np.clip(np.asarray(t, float), kf[0], kf[-1])
        ends = kf[:-1] + self.ms.delta_t
        i = np.minimum(np.searchsorted(ends, t, side="left"), len(ends) - 1)
        return i, t - kf[i]

    def _eval(self, polys: np.ndarray, t) -> np.ndarray:
        """Horner evaluation like np.polyval (same operations, same bits), all axes and times at once."""
        i, tl = self._segment(np.atleast_1d(t))
        P = polys[i]  # (n, axes, k), highest power first
        y = np.zeros(P.shape[:2])
        for m in range(P.shape[2]):
            y = y * tl[:, None] + P[:, :, m]
        return y

    def _grid(self) -> np.ndarray:
        T = float(self.ms.t_keyframes[-1])
        return np.linspace(0.0, T, max(20, int(T * 20)))

    def _peaks(self) -> tuple[float, float]:
        ts = self._grid()
        # Row by row on purpose: 1-D norms use a dot product whose rounding the generated flights depend on.
        vpk = max(float(np.linalg.norm(r)) for r in self._eval(self.ms.x_dot_poly, ts))
        apk = max(float(np.linalg.norm(r)) for r in self._eval(self.ms.x_ddot_poly, ts))
        return max(vpk, 0.0), max(apk, 0.0)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        T = float(self.ms.t_keyframes[-1])
        P = self._eval(self.ms.x_poly, np.linspace(0.0, T, max(20, int(T * 10))))
        return P.min(axis=0), P.max(axis=0)

    def __init__(self, kind, points, yaw_angles, v_avg, params=None):
        from rotorpy.trajectories.minsnap import MinSnap

        points = np.asarray(points, float)
        yaw_angles = np.asarray(yaw_angles, float)
        seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
        if len(points) < 2 or np.any(seg < 0.15):
            raise ValueError("min-snap piece needs distinct waypoints")
        for _attempt in range(12):
            # Keep each yaw change within what the segment's time allows, or the QP is infeasible.
            dyaw = np.diff(yaw_angles)
            lim = 0.5 * self.YAW_RATE_MAX * seg / v_avg
            yaw_angles = yaw_angles[0] + np.concatenate([[0.0], np.cumsum(np.clip(dyaw, -lim, lim))])
            try:
                self.ms = MinSnap(points, yaw_angles=yaw_angles, v_avg=v_avg, v_max=max(3.0, 2 * v_avg),
                                  yaw_rate_max=self.YAW_RATE_MAX, verbose=False)
            except TypeError:  # rotorpy's QP helper returned None (infeasible)
                self.ms = None
            if self.ms is None or not np.all(np.isfinite(self.ms.x_poly)):
                v_avg *= 0.75
                continue
            # rotorpy allocates time as distance / v_avg; peaks are ~2x v_avg and short hops get violent,
            # so stretch time until the peaks are within what a small quad flies comfortably.
            vpk, apk = self._peaks()
            scale = max(vpk / self.V_MAX, math.sqrt(apk / self.A_MAX))
            if scale <= 1.0:
                break
            v_avg /= scale * 1.05
        else:
            raise ValueError("min-snap QP found no solution")
        T = float(self.ms.t_keyframes[-1])
        p = {"waypoints": np.round(self.ms.points, 3).tolist(), "v_avg_mps": round(v_avg, 3),
             "peak_speed_mps": round(self._peaks()[0], 3),
             "yaw_keyframes_rad": np.round(self.ms.yaw, 3).tolist()}
        p.update(params or {})
        super().__init__(kind, T, points[0], float(yaw_angles[0]), p)
        self._end = self.ms.points[-1].copy()

    def pose(self, tau):
        t = min(max(tau, 0.0), self.T)
        return (self._eval(self.ms.x_poly, t)[0], self._eval(self.ms.x_dot_poly, t)[0],
                self._eval(self.ms.x_ddot_poly, t)[0])

    def yaw(self, tau, vel):
        t = min(max(tau, 0.0), self.T)
        return float(self._eval(self.ms.yaw_poly, t)[0, 0]), float(self._eval(self.ms.yaw_dot_poly, t)[0, 0])

    def end(self):
        return self._end.copy(), float(self.ms.yaw[-1])


class FlightPlan:
    """Pieces laid end to end in time; update(t) gives the controller's flat output."""

    def __init__(self, pieces: list[Piece]):
        t = 0.0
        for p in pieces:
            p.t0 = t
            t += p.T
        self.pieces = pieces
        self.duration = t
        self._starts = np.array([p.t0 for p in pieces])
        self._current: Piece | None = None
        self._yaw_offset = 0.0
        self._last_yaw = 0.0

    def piece_at(self, t: float) -> Piece:
        i = int(np.searchsorted(self._starts, t, side="right")) - 1
        return self.pieces[max(0, min(i, len(self.pieces) - 1))]

    def armed(self, t: float) -> bool:
        return self.piece_at(t).armed

    def update(self, t: float) -> dict:
        """Flat output at t; t must not decrease between calls (the forward-yaw profile integrates)."""
        p = self.piece_at(t)
        tau = min(max(t - p.t0, 0.0), p.T)
        x, v, a = p.pose(tau)
        yaw, yaw_dot = p.yaw(tau, v)
        if p is not self._current:
            # A forward-yaw piece ends wherever the heading took it: shift later pieces' yaw to match.
            if self._current is not None:
                self._yaw_offset = self._last_yaw - yaw
            self._current = p
        yaw += self._yaw_offset
        self._last_yaw = yaw
        z3 = np.zeros(3)
        return {"x": x, "x_dot": v, "x_ddot": a, "x_dddot": z3, "x_ddddot": z3,
                "yaw": yaw, "yaw_dot": yaw_dot, "yaw_ddot": 0.0}

    def describe(self) -> list[dict]:
        return [{"kind": p.kind, "start_s": round(p.t0, 3), "end_s": round(p.t0 + p.T, 3), "armed": p.armed,
                 **_jsonable(p.params)} for p in self.pieces]


def _jsonable(d):
    if isinstance(d, dict):
        return {k: _jsonable(v) for k, v in d.items()}
    if isinstance(d, (list, tuple)):
        return [_jsonable(v) for v in d]
    if isinstance(d, np.ndarray):
        return _jsonable(d.tolist())
    if isinstance(d, (np.floating, float)):
        return round(float(d), 4)
    if isinstance(d, np.integer):
        return int(d)
    return d


# ---------------------------------------------------------------------------------------------------------
# Plan building

TRAJECTORY_MODES = ("mixed", "hover", "lissajous", "minsnap", "circle")


class _Builder:
    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.pieces: list[Piece] = []
        self.pos = np.zeros(3)
        self.yaw = 0.0
        self.t = 0.0

    def add(self, piece: Piece) -> None:
        self.pieces.append(piece)
        self.t += piece.T
        self.pos, self.yaw = piece.end()

    def yaw_profile(self, T: float, allow_forward: bool) -> YawProfile:
        modes = ["hold", "spin", "sine"] + (["forward"] if allow_forward else [])
        mode = modes[self.rng.integers(len(modes))]
        if mode == "spin":
            rate = float(self.rng.choice([-1, 1]) * self.rng.uniform(0.2, 0.9))
            return SpinYaw(T, rate, ramp=min(2.0, T / 4))
        if mode == "sine":
            return SineYaw(T, float(self.rng.uniform(0.4, 1.2)), float(self.rng.uniform(0.08, 0.3)))
        if mode == "forward":
            return ForwardYaw(T, self.yaw)
        return YawProfile(T)

    def random_centre(self, extent_xy: float, extent_z: float = 0.0) -> np.ndarray:
        lim = BOX_XY - extent_xy - 0.5
        zlo, zhi = ALT_MIN + 1.0 + extent_z, min(6.5, ALT_MAX - extent_z - 1.0)
        return np.array([self.rng.uniform(-lim, lim), self.rng.uniform(-lim, lim),
                         self.rng.uniform(zlo, zhi)])

    def transfer(self, target: np.ndarray, speed: float) -> MinSnapPiece | None:
        if np.linalg.norm(target - self.pos) < 0.3:
            return None
        dyaw = float(self.rng.uniform(-1.2, 1.2)) if self.rng.random() < 0.5 else 0.0
        speed = max(0.8, min(speed, 2.5))
        return MinSnapPiece("transfer", [self.pos, target], [self.yaw, self.yaw + dyaw], speed)

    def hover(self, T: float) -> HoldPiece:
        return HoldPiece("hover", T, self.pos, self.yaw, self.yaw_profile(T, allow_forward=False))

    def lissajous(self, speed: float, T: float) -> tuple[np.ndarray, EnvelopedPiece]:
        from rotorpy.trajectories.lissajous_traj import TwoDLissajous

        A, B = self.rng.uniform(1.5, 4.0, size=2)
        a, b, delta = [(1, 2, 0.0), (2, 1, 0.0), (1, 1, math.pi / 2), (3, 2, math.pi / 4), (1, 3, 0.0)][
            self.rng.integers(5)]
        w = speed / math.hypot(a * A, b * B)
        w = min(w, math.sqrt(A_PERIODIC / math.hypot(a * a * A, b * b * B)))
        speed = w * math.hypot(a * A, b * B)
        centre = self.random_centre(max(A, B))
        traj = TwoDLissajous(A=A, B=B, a=a * w, b=b * w, delta=delta, height=0.0)
        params = {"A_m": A, "B_m": B, "a_rad_s": a * w, "b_rad_s": b * w, "delta_rad": delta,
                  "speed_mps": speed, "centre_enu_m": centre}
        yp = self.yaw_profile(T, allow_forward=True)
        ramp = min(4.0, T / 4)
        return centre, EnvelopedPiece("lissajous", T, traj, [0, 0, 0], centre, self.yaw, yp, ramp, params)

    def circle(self, speed: float, T: float) -> tuple[np.ndarray, EnvelopedPiece]:
        from rotorpy.trajectories.circular_traj import ThreeDCircularTraj

        r = float(self.rng.uniform(1.5, 3.5))
        speed = min(speed, math.sqrt(A_PERIODIC * r))
        rz = float(self.rng.uniform(0.0, 1.0))
        f = speed / (2 * math.pi * r) * float(self.rng.choice([-1, 1]))
        fz = abs(f) * float(self.rng.choice([0.5, 1.0, 2.0]))
        centre = self.random_centre(r, rz)
        traj = ThreeDCircularTraj(center=np.zeros(3), radius=np.array([r, r, rz]), freq=np.array([f, f, fz]))
        params = {"radius_m": r, "radius_z_m": rz, "freq_hz": f, "freq_z_hz": fz, "speed_mps": speed,
                  "centre_enu_m": centre}
        yp = self.yaw_profile(T, allow_forward=True)
        ramp = min(4.0, T / 4)
        return centre, EnvelopedPiece("circle", T, traj, [0, 0, 0], centre, self.yaw, yp, ramp, params)

    def tour(self, speed: float, n: int) -> MinSnapPiece | None:
        lim = BOX_XY - 2.0
        for _attempt in range(10):
            pts = [self.pos]
            for _ in range(n):
                for _try in range(20):
                    p = np.array([self.rng.uniform(-lim, lim), self.rng.uniform(-lim, lim),
                                  self.rng.uniform(ALT_MIN + 1.5, ALT_MAX - 2.0)])
                    if np.linalg.norm(p - pts[-1]) > 2.5:
                        break
                pts.append(p)
            yaws = self.yaw + np.concatenate([[0.0], np.cumsum(self.rng.uniform(-1.5, 1.5, size=n))])
            try:
                piece = MinSnapPiece("minsnap", pts, yaws, speed, {"speed_mps": speed})
            except ValueError:
                continue
            lo, hi = piece.bounds()
            if lo[2] >= ALT_MIN and hi[2] <= ALT_MAX and max(-lo[0], -lo[1], hi[0], hi[1]) <= BOX_XY:
                return piece
        return None


def build_plan(duration: float, seed: int, mode: str = "mixed") -> FlightPlan:
    """A plan filling exactly ``duration`` s: idle (disarmed), take-off, pieces, landing, idle (disarmed).

    The pieces cycle through the kinds of ``mode`` in a shuffled order and through slow/medium/fast
    speeds, so a long flight covers every kind at several speeds and yaw behaviours.
    """
    if mode not in TRAJECTORY_MODES:
        raise ValueError(mode)
    rng = np.random.default_rng([seed, 7])
    b = _Builder(rng)
    short = duration < 30
    pre, post = (0.5, 0.5) if short else (2.0, 2.0)
    h0 = float(rng.uniform(1.8, 2.5)) if short else float(rng.uniform(2.0, 3.0))

    b.add(HoldPiece("ground", pre, [0, 0, 0], 0.0, armed=False))
    b.add(MinSnapPiece("takeoff", [[0, 0, 0], [0, 0, h0]], [0.0, 0.0], 0.9 if not short else 1.2))

    def landing_time(pos):
        return max(pos[2], 0.2) / 0.8 + 1.0

    end_flight = duration - post
    kinds = ["hover", "lissajous", "minsnap", "circle"] if mode == "mixed" else [mode]
    levels = list(SPEED_LEVELS)
    i = 0
    stop = False
    while not stop:
        for kind in rng.permutation(kinds):
            level = levels[i % len(levels)]
            i += 1
            speed = SPEED_LEVELS[level] * float(rng.uniform(0.85, 1.15))
            cand: list[Piece] = []
            snap = (b.pos.copy(), b.yaw, b.t)
            try:
                if kind == "hover":
                    tr = b.transfer(b.random_centre(0.0), speed)
                    if tr is not None:
                        cand.append(tr)
                        b.pos, b.yaw = tr.end()
                    cand.append(b.hover(float(rng.uniform(8, 20))))
                elif kind in ("lissajous", "circle"):
                    T = float(rng.uniform(25, 45))
                    centre, piece = (b.lissajous if kind == "lissajous" else b.circle)(speed, T)
                    tr = b.transfer(centre, 1.5)
                    if tr is not None:
                        cand.append(tr)
                        b.pos, b.yaw = tr.end()
                        piece.start_yaw = b.yaw
                        if isinstance(piece.yp, ForwardYaw):
                            piece.yp.start_yaw = b.yaw
                    cand.append(piece)
                else:
                    tour = b.tour(speed, int(rng.integers(3, 6)))
                    if tour is not None:
                        cand.append(tour)
            finally:
                b.pos, b.yaw, b.t = snap
            for c in cand:
                c.params.setdefault("speed_level", level)
            if not cand:
                continue
            need = sum(c.T for c in cand)
            end_pos = cand[-1].end()[0] if cand else b.pos
            if b.t + need + landing_time(end_pos) > end_flight:
                stop = True
                break
            for c in cand:
                b.add(c)
    # Fill the remainder with a hover, then land where we are.
    land_T = landing_time(b.pos)
    rest = end_flight - b.t - land_T
    if rest > 0.05:
        b.add(b.hover(rest) if rest > 4 else HoldPiece("hover", rest, b.pos, b.yaw))
    target = np.array([b.pos[0], b.pos[1], 0.0])
    land = MinSnapPiece("landing", [b.pos, target], [b.yaw, b.yaw], 0.8)
    # MinSnap's own time allocation is distance / v_avg; stretch the ground idle to hit the duration exactly.
    b.add(land)
    b.add(HoldPiece("ground", max(duration - b.t, 0.05), b.pos, b.yaw, armed=False))
    return FlightPlan(b.pieces)
