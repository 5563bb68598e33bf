"""The extra signals on the state's grid: the latest value of each group at or before a grid point.

Groups (:data:`mdk_mav.layout.EXTRA_GROUPS`): the autopilot's attitude setpoint, body rates, rate setpoint
and NED velocity. :class:`ExtraHold` keeps, per group, the values that arrived (on the assembler's clock) and
answers :meth:`ExtraHold.at` for one grid point with the same zero-order hold and staleness rule as the state
fields (the newest value at or before the point, at most ``max_staleness_s`` old). It never decides whether a
sample exists: a group that is missing or stale is NaN in that sample, and adding a value never emits or
moves a grid point, so the state X of a log is the same with or without extras.

Values are kept in arrival order per group (older ones are dropped as they pass), so a value that arrives
after the grid point it belongs to was emitted is not used for that point - as live, where the point has
already gone to the twin.
"""

from __future__ import annotations

import math

import numpy as np

from mdk_mav.layout import EXTRA_GROUPS, N_EXTRA

GROUPS = tuple(EXTRA_GROUPS)
ATT_TARGET, RATES, RATES_TARGET, VELOCITY = range(len(GROUPS))
_EPS = 1e-6  # as the assembler: a value exactly on a grid point belongs to it
_TWO_PI = 2.0 * math.pi
_NAN12 = (math.nan,) * N_EXTRA


def wrap_pi(a: float) -> float:
    """An angle into [-pi, pi)."""
    return (a + math.pi) % _TWO_PI - math.pi


def near(ref: float, angle: float) -> float:
    """``angle`` on the branch of the unwrapped ``ref``: ref + wrap(angle - ref) (yaw_des next to yaw)."""
    return ref + wrap_pi(angle - ref)


def quat_euler(w: float, x: float, y: float, z: float) -> tuple[float, float, float]:
    """Hamilton quaternion w x y z (body to NED: ATTITUDE_TARGET.q, PX4 q_d) -> roll pitch yaw (ZYX)."""
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    s = 2.0 * (w * y - z * x)
    pitch = math.asin(-1.0 if s < -1.0 else (1.0 if s > 1.0 else s))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


class ExtraHold:
    """Per-group values ``(T, a, b, c)`` and their zero-order hold at grid points (module docstring)."""

    def __init__(self, max_staleness_s: float):
        self._stale = float(max_staleness_s) + _EPS
        self.seen = [False] * len(GROUPS)  # group ever had a value (this log / link)
        self.counters = {"extra_nonfinite": 0, "extra_out_of_order": 0}
        self.reset()

    def reset(self) -> None:
        """Start / reboot: the clock starts over."""
        self._last = [-math.inf] * len(GROUPS)
        self.clear()

    def clear(self) -> None:
        """A gap: nothing held bridges it."""
        self._buf: list[list[tuple[float, float, float, float]]] = [[] for _ in GROUPS]
        self._ptr = [0] * len(GROUPS)

    def add(self, g: int, T: float, a: float, b: float, c: float) -> None:
        s = a + b + c
        if s - s != 0.0:  # NaN or inf in any of them
            self.counters["extra_nonfinite"] += 1
            return
        if not T > self._last[g]:
            self.counters["extra_out_of_order"] += 1
            return
        self._last[g] = T
        self._buf[g].append((T, a, b, c))
        self.seen[g] = True

    def at(self, t: float, yaw: float) -> np.ndarray:
        """The 12 extras at grid point ``t`` (NaN where a group has nothing fresh); ``yaw`` is the state's
        unwrapped yaw there, next to which yaw_des is put."""
        out = list(_NAN12)
        limit = t + _EPS
        for g in range(len(GROUPS)):
            buf = self._buf[g]
            if not buf:
                continue
            p = self._ptr[g]
            n = len(buf)
            while p + 1 < n and buf[p + 1][0] <= limit:
                p += 1
            if p > 512:  # passed values are never needed again
                del buf[:p]
                p = 0
            self._ptr[g] = p
            T, a, b, c = buf[p]
            if T <= limit and t - T <= self._stale:
                k = 3 * g
                out[k], out[k + 1], out[k + 2] = a, b, (near(yaw, c) if g == ATT_TARGET else c)
        return np.array(out)

    @property
    def groups(self) -> tuple[str, ...]:
        return tuple(name for name, s in zip(GROUPS, self.seen, strict=True) if s)
