"""Flight plans drawn from a seed: take-off, a shuffled cycle of hover / Lissajous / min-snap tour /
circle pieces at slow, medium and fast speeds, landing (the pieces live in ``pieces.py``, their yaw
profiles in ``yaw.py``). Everything is in rotorpy's ENU world with ENU yaw.

Modes: ``mixed`` cycles the four original kinds (its plans are the same as before figure-eights existed,
so old commands still write the same bytes); ``all`` adds figure-eights; the other modes fly one kind.
``speed_scale`` multiplies the slow / medium / fast speeds; the comfort caps stay (centripetal
acceleration of periodic pieces, min-snap peak speed and acceleration, transfer speeds), so a large scale
saturates at them.
"""

from __future__ import annotations

import math

import numpy as np

from mdk_mav.sim.pieces import EnvelopedPiece, FigureEight, FlightPlan, HoldPiece, MinSnapPiece, Piece
from mdk_mav.sim.yaw import ForwardYaw, SineYaw, SpinYaw, YawProfile

__all__ = ["ALT_MAX", "ALT_MIN", "BOX_XY", "SPEED_LEVELS", "TRAJECTORY_MODES", "FlightPlan", "build_plan"]

# The box the plans stay inside (ENU metres); altitude kept >= 1 m away from take-off and landing.
BOX_XY = 9.0
ALT_MIN = 1.0
ALT_MAX = 9.0

SPEED_LEVELS = {"slow": 0.7, "medium": 1.8, "fast": 3.0}
A_PERIODIC = 3.5  # m/s^2 cap on the centripetal acceleration of circles and Lissajous figures


# ---------------------------------------------------------------------------------------------------------
# Plan building

TRAJECTORY_MODES = ("mixed", "all", "hover", "lissajous", "minsnap", "circle", "figure8")
MIXED_KINDS = ["hover", "lissajous", "minsnap", "circle"]
SPEED_SCALE_RANGE = (0.25, 2.5)


class _Builder:
    def __init__(self, rng: np.random.Generator, speed_scale: float = 1.0):
        self.rng = rng
        self.speed_scale = speed_scale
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
        speed = max(0.8 * self.speed_scale, min(speed, 2.5 * self.speed_scale))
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

    def figure8(self, speed: float, T: float) -> tuple[np.ndarray, EnvelopedPiece]:
        A = float(self.rng.uniform(2.0, 4.0))
        B = A * float(self.rng.uniform(0.3, 0.6))
        H = float(self.rng.uniform(0.0, 0.8))
        heading = float(self.rng.uniform(-math.pi, math.pi))
        w = speed / math.hypot(A, 2 * B, H)  # the path's top speed is at the crossing
        w = min(w, math.sqrt(A_PERIODIC / math.hypot(A, 4 * B, H)))
        speed = w * math.hypot(A, 2 * B, H)
        centre = self.random_centre(math.hypot(A, B), H)
        params = {"A_m": A, "B_m": B, "H_m": H, "w_rad_s": w, "heading_rad": heading, "speed_mps": speed,
                  "centre_enu_m": centre}
        yp = self.yaw_profile(T, allow_forward=True)
        ramp = min(4.0, T / 4)
        return centre, EnvelopedPiece("figure8", T, FigureEight(A, B, H, w, heading), [0, 0, 0], centre,
                                      self.yaw, yp, ramp, params)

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


def build_plan(duration: float, seed: int, mode: str = "mixed", speed_scale: float = 1.0) -> FlightPlan:
    """A plan filling exactly ``duration`` s: idle (disarmed), take-off, pieces, landing, idle (disarmed).

    The pieces cycle through the kinds of ``mode`` in a shuffled order and through slow/medium/fast
    speeds, so a long flight covers every kind at several speeds and yaw behaviours.
    """
    if mode not in TRAJECTORY_MODES:
        raise ValueError(mode)
    if not SPEED_SCALE_RANGE[0] <= speed_scale <= SPEED_SCALE_RANGE[1]:
        raise ValueError(f"speed_scale {speed_scale}")
    rng = np.random.default_rng([seed, 7])
    b = _Builder(rng, speed_scale)
    short = duration < 30
    pre, post = (0.5, 0.5) if short else (2.0, 2.0)
    h0 = float(rng.uniform(1.8, 2.5)) if short else float(rng.uniform(2.0, 3.0))

    b.add(HoldPiece("ground", pre, [0, 0, 0], 0.0, armed=False))
    b.add(MinSnapPiece("takeoff", [[0, 0, 0], [0, 0, h0]], [0.0, 0.0], 0.9 if not short else 1.2))

    def landing_time(pos):
        return max(pos[2], 0.2) / 0.8 + 1.0

    end_flight = duration - post
    kinds = {"mixed": MIXED_KINDS, "all": [*MIXED_KINDS, "figure8"]}.get(mode, [mode])
    levels = list(SPEED_LEVELS)
    i = 0
    stop = False
    while not stop:
        for kind in rng.permutation(kinds):
            level = levels[i % len(levels)]
            i += 1
            speed = SPEED_LEVELS[level] * float(rng.uniform(0.85, 1.15)) * speed_scale
            cand: list[Piece] = []
            snap = (b.pos.copy(), b.yaw, b.t)
            try:
                if kind == "hover":
                    tr = b.transfer(b.random_centre(0.0), speed)
                    if tr is not None:
                        cand.append(tr)
                        b.pos, b.yaw = tr.end()
                    cand.append(b.hover(float(rng.uniform(8, 20))))
                elif kind in ("lissajous", "circle", "figure8"):
                    T = float(rng.uniform(25, 45))
                    centre, piece = getattr(b, kind)(speed, T)
                    tr = b.transfer(centre, 1.5 * speed_scale)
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
