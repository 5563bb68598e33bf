"""Trajectory pieces and the flight plan that lays them end to end, each continuous with the next
(position, velocity, yaw).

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

from mdk_mav.sim.yaw import ForwardYaw, YawProfile, envelope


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


class FigureEight:
    """A figure-eight (Gerono lemniscate) about the origin: ``A sin(w t)`` along the axis at ENU heading
    ``heading``, ``B sin(2 w t)`` across it, and ``H sin(w t)`` up, so the vehicle climbs through one lobe
    and descends through the other. Same ``update(t)`` flat output as rotorpy's trajectories."""

    def __init__(self, A: float, B: float, H: float, w: float, heading: float):
        self.A, self.B, self.H, self.w = A, B, H, w
        c, s = math.cos(heading), math.sin(heading)
        self.R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    def update(self, t: float) -> dict:
        w, s1, c1 = self.w, math.sin(self.w * t), math.cos(self.w * t)
        s2, c2 = math.sin(2 * w * t), math.cos(2 * w * t)
        x = np.array([self.A * s1, self.B * s2, self.H * s1])
        v = np.array([self.A * w * c1, 2 * self.B * w * c2, self.H * w * c1])
        a = np.array([-self.A * w * w * s1, -4 * self.B * w * w * s2, -self.H * w * w * s1])
        return {"x": self.R @ x, "x_dot": self.R @ v, "x_ddot": self.R @ a}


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
