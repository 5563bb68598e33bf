"""A signed test per channel for persistent changes (issue 21 item 4): a bias in a residual.

The twin's CUSUM (credibility.detector) accumulates the SIZE of the H-step error. A damaged propeller, a
bent arm or a shifted payload is a constant torque the autopilot holds against: the residual's mean moves
by a fraction of its spread and its size barely changes, so a test on the size dilutes it. Here each
channel c (roll, pitch, yaw or vertical residual of the twin, or a motor-output differential) gets a
two-sided CUSUM on its residual in units of its healthy std, the healthy mean removed, accumulated over
time rather than samples (a threshold in std x seconds means the same at 10 Hz as at 50 Hz):

    z_c  = (r_c - mean_c) / std_c
    S+_c = max(0, S+_c + (z_c - k) dt)        S-_c = max(0, S-_c + (-z_c - k) dt)
    alarm on when S >= h_c, off again when S is back to 0; while on, S = min(S, h_c)

A shift of d std alarms after about h / (d - k) s; shifts below k are never found (k = 0.5: half a healthy
std). The cap makes an episode end within h / k s of the residual coming back (as credibility.detector
does). ``choose_bias`` takes mean, std and h per channel from healthy flights the twin did not train on:
the smallest h on a 2^(1/8) grid with at most the budget's alarm episodes there and at every larger h,
times ``margin`` (the rule of ``choose_cusum``). A non-finite residual (not scored: ground, gap) restarts
the sums and ends the alarm.

    cal = choose_bias([(t1, R1), (t2, R2)], ("roll", "pitch", "yaw"))   # R: (n, 3) held-out residuals
    det = BiasDetector(cal)
    on = det.update(t, r)          # r: (3,) this sample's residual, None = not scored
    det.finding()                  # {"kind": "persistent_change", "text": "roll bias +0.31 deg", ...}
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from mdk_mav.credibility.finding import make_finding

DEFAULT_K = 0.5  # std: the smallest shift the test is for
DT_MAX_S = 0.5  # a longer step between samples (a gap the caller did not mark) counts as this long
H_GRID = tuple(2.0 ** (i / 8.0) for i in range(-24, 97))  # 0.125 .. 4096 std x s
# how a residual channel is shown to a person: (scale from its units, unit)
DISPLAY = {"roll": (180.0 / math.pi, "deg"), "pitch": (180.0 / math.pi, "deg"),
           "yaw": (180.0 / math.pi, "deg"), "z": (1.0, "m"),
           "roll_mix": (100.0, "%"), "pitch_mix": (100.0, "%"), "yaw_mix": (100.0, "%")}


@dataclass(frozen=True)
class BiasCalibration:
    channels: tuple[str, ...]
    mean: tuple[float, ...]  # healthy mean per channel (removed), the residual's units
    std: tuple[float, ...]  # healthy per-sample std
    h: tuple[float, ...]  # threshold per channel, std x s
    k: tuple[float, ...] | float = DEFAULT_K  # reference per channel (one number: all of them), std
    smooth_s: tuple[float, ...] | float = 0.0  # per channel: the test reads the mean z of the last smooth_s

    def to_meta(self) -> dict:
        return {"channels": list(self.channels), "mean": list(self.mean), "std": list(self.std),
                "h": list(self.h), "k": list(self.ks), "smooth_s": list(self.smooths)}

    @property
    def ks(self) -> tuple[float, ...]:
        return _per_channel(self.k, len(self.channels))

    @property
    def smooths(self) -> tuple[float, ...]:
        return _per_channel(self.smooth_s, len(self.channels))

    @classmethod
    def from_meta(cls, d: dict) -> BiasCalibration:
        c = tuple(str(x) for x in d["channels"])
        vals = [tuple(float(x) for x in d[key]) for key in ("mean", "std", "h")]
        if any(len(v) != len(c) for v in vals) or not all(s > 0 for s in vals[1]) or not all(
                h > 0 for h in vals[2]):
            raise ValueError("bias calibration: mean, std and h need one value per channel, std and h > 0")
        return cls(c, *vals, k=_per_channel(d.get("k", DEFAULT_K), len(c)),
                   smooth_s=_per_channel(d.get("smooth_s", 0.0), len(c)))


def _per_channel(v, n: int) -> tuple[float, ...]:
    vals = (float(v),) * n if np.isscalar(v) else tuple(float(x) for x in v)
    if len(vals) != n:
        raise ValueError(f"bias calibration: {len(vals)} values for {n} channels")
    return vals


class Boxcar:
    """Per channel, the time-weighted mean of the last ``window_s`` seconds of samples (0: the sample
    itself), the part of the window before the first sample counted as 0 (the healthy mean): a restart
    does not let one sample stand for a whole window. A motor output's roll or pitch demand is mostly the
    angular acceleration the autopilot asks for, whose mean over a window is the change of rate across it
    divided by its length: a manoeuvre's demand averages out within a second or two, a weak motor's does
    not."""

    def __init__(self, windows, dt_max: float = DT_MAX_S) -> None:
        self.w = np.asarray(windows, dtype=float)
        self.dt_max = float(dt_max)
        # channels sharing a window share one ring of d * z and its running sum: O(1) a sample
        self.groups = [(float(w), np.flatnonzero(self.w == w)) for w in sorted(set(self.w.tolist())) if w > 0]
        self.reset()

    def reset(self) -> None:
        self.rings = [deque() for _ in self.groups]  # (t, d * z[channels])
        self.sums = [np.zeros(len(idx)) for _, idx in self.groups]
        self.t_prev: float | None = None

    def update(self, t: float, z: np.ndarray) -> np.ndarray:
        if not self.groups:
            return z
        dt = 0.0 if self.t_prev is None else min(max(t - self.t_prev, 0.0), self.dt_max)
        self.t_prev = t
        out = np.array(z, dtype=float)
        eps = 1e-9  # a sample exactly one window back is out, whatever the float rounding of t
        for g, (w, idx) in enumerate(self.groups):
            ring = self.rings[g]
            v = dt * out[idx]
            ring.append((t, v))
            self.sums[g] = self.sums[g] + v
            while ring and ring[0][0] <= t - w + eps:
                self.sums[g] = self.sums[g] - ring.popleft()[1]
            out[idx] = self.sums[g] / w
        return out


def smoothed(t: np.ndarray, Z: np.ndarray, windows) -> np.ndarray:
    """``Boxcar`` over a series (n, c) as the detector runs it: restarted at every non-finite row."""
    box = Boxcar(windows)
    out = np.full(Z.shape, np.nan)
    for i, (ti, z) in enumerate(zip(np.asarray(t, dtype=float).tolist(), Z, strict=True)):
        if not np.all(np.isfinite(z)):
            box.reset()
            continue
        out[i] = box.update(ti, z)
    return out


class BiasDetector:
    """The two-sided CUSUM above on every channel, one sample at a time (``update(t, r) -> bool``). Plain
    floats per channel (a handful of channels: numpy's per-call cost would dominate the twin's step);
    while the alarm is on the finding is refreshed every ``REFRESH_S``."""

    REFRESH_S = 0.5

    def __init__(self, cal: BiasCalibration, dt_max: float = DT_MAX_S) -> None:
        self.cal = cal
        self.n = len(cal.channels)
        self._mean, self._std = [float(v) for v in cal.mean], [float(v) for v in cal.std]
        self._h, self._k = [float(v) for v in cal.h], [float(v) for v in cal.ks]
        self.h = np.asarray(self._h)
        self.smooth = Boxcar(cal.smooths)
        self.dt_max = float(dt_max)
        self.reset()

    def reset(self) -> None:
        c = self.n
        self._s = [[0.0] * c, [0.0] * c]  # [side][channel]: side 0 = positive shift, 1 = negative
        self._free = [[0.0] * c, [0.0] * c]  # the same sums without the cap (``evidence_uncapped``)
        self._on = [[False] * c, [False] * c]
        self.t_prev: float | None = None
        self.smooth.reset()
        self.integral = [0.0] * c  # int z dt since the reset (all channels)
        self.t_run = [[math.nan] * c, [math.nan] * c]  # when each side's run left 0
        self.run_from: list[list[list[float] | None]] = [[None] * c, [None] * c]  # ``integral`` then
        self._alarm: tuple[int, int] | None = None  # (side, channel) of the current / last episode
        self._finding: dict | None = None
        self._refreshed = -math.inf

    @property
    def s(self) -> np.ndarray:
        return np.asarray(self._s)

    @property
    def on(self) -> np.ndarray:
        return np.asarray(self._on)

    @property
    def evidence(self) -> float:
        return max((self._s[side][c] / self._h[c] for side in (0, 1) for c in range(self.n)), default=0.0)

    @property
    def evidence_uncapped(self) -> float:
        """The largest S / h of the sums without the cap: how far past its threshold the evidence went
        while the alarm was on (what a flight's verdict compares; the cap only shortens the episode)."""
        return max((self._free[side][c] / self._h[c] for side in (0, 1) for c in range(self.n)), default=0.0)

    @property
    def alarm(self) -> bool:
        return any(self._on[0]) or any(self._on[1])

    def update(self, t: float, r) -> bool:
        """``r``: this sample's residual per channel (the calibration's units); None / non-finite = not
        scored: the sums restart and the alarm ends (the finding of the last episode is kept)."""
        if r is None:
            self._restart()
            return False
        r = [float(v) for v in r]
        if not all(math.isfinite(v) for v in r):
            self._restart()
            return False
        t = float(t)
        z = [(v - m) / sd for v, m, sd in zip(r, self._mean, self._std, strict=True)]
        if self.smooth.groups:
            z = self.smooth.update(t, np.asarray(z)).tolist()
        dt = 0.0 if self.t_prev is None else min(max(t - self.t_prev, 0.0), self.dt_max)
        self.t_prev = t
        before = list(self.integral)
        for c in range(self.n):
            self.integral[c] += z[c] * dt
        rising = None
        for side, sign in ((0, 1.0), (1, -1.0)):
            S, on, t_run, free = self._s[side], self._on[side], self.t_run[side], self._free[side]
            for c in range(self.n):
                free[c] = max(0.0, free[c] + (sign * z[c] - self._k[c]) * dt)
                was_zero = S[c] == 0.0
                v = max(0.0, S[c] + (sign * z[c] - self._k[c]) * dt)
                if v == 0.0:
                    t_run[c] = math.nan
                elif was_zero:
                    t_run[c] = t - dt
                    self.run_from[side][c] = before
                h = self._h[c]
                if on[c]:
                    on[c] = v > 0.0
                elif v >= h:
                    on[c] = True
                    if rising is None or v / h > rising[0]:
                        rising = (v / h, side, c)
                S[c] = min(v, h) if on[c] else v
        if rising is not None:
            self._alarm = (rising[1], rising[2])
            self._finding, self._refreshed = self._make_finding(t), t
        elif self._alarm is not None and self._on[self._alarm[0]][self._alarm[1]] and \
                t - self._refreshed >= self.REFRESH_S:
            self._finding, self._refreshed = self._make_finding(t), t
        return self.alarm

    def _restart(self) -> None:
        self.smooth.reset()
        c = self.n
        self._s = [[0.0] * c, [0.0] * c]
        self._free = [[0.0] * c, [0.0] * c]
        self._on = [[False] * c, [False] * c]
        self.t_prev = None
        self.t_run = [[math.nan] * c, [math.nan] * c]

    def run_mean_z(self, t: float, side: int, ch: int) -> np.ndarray | None:
        """Every channel's mean z since (side, ch)'s run left 0 (the episode's start), None outside a run."""
        t0 = self.t_run[side][ch]
        start = self.run_from[side][ch]
        if not math.isfinite(t0) or t <= t0 or start is None:
            return None
        return (np.asarray(self.integral) - np.asarray(start)) / (t - t0)

    def _make_finding(self, t: float) -> dict:
        side, ch = self._alarm
        mz = self.run_mean_z(t, side, ch)
        mz = np.zeros(self.n) if mz is None else mz
        name = self.cal.channels[ch]
        mean_raw = mz * np.asarray(self._std)  # residual minus its healthy mean, the channel's units
        scale, unit = DISPLAY.get(name, (1.0, ""))
        text = f"{name} bias {mean_raw[ch] * scale:+.2g}{'' if unit in ('', '%') else ' '}{unit}"
        return make_finding("persistent_change", text, self.t_run[side][ch], {
            "channel": name, "sign": 1 if side == 0 else -1, "s_over_h": self._s[side][ch] / self._h[ch],
            "mean_z": [float(v) for v in mz], "mean": [float(v) for v in mean_raw],
            "channels": list(self.cal.channels), "k": self._k[ch], "h": self._h[ch]})

    def finding(self) -> dict | None:
        return self._finding


# ------------------------------------------------------------------------------ series and calibration


def episodes(t: np.ndarray, R: np.ndarray, cal: BiasCalibration) -> tuple[np.ndarray, np.ndarray]:
    """(S / h, on) per sample and channel of ``BiasDetector(cal)`` over a series (n,) / (n, c); NaN rows =
    not scored. S / h is the larger side's."""
    det = BiasDetector(cal)
    R = np.asarray(R, dtype=float).reshape(len(t), -1)
    ratio = np.full(R.shape, np.nan)
    on = np.zeros(R.shape, dtype=bool)
    for i, (ti, r) in enumerate(zip(np.asarray(t, dtype=float).tolist(), R, strict=True)):
        det.update(ti, r)
        if np.all(np.isfinite(r)):
            ratio[i] = np.max(det.s, axis=0) / det.h
            on[i] = det.on.any(axis=0)
    return ratio, on


def _grid_episodes(t: np.ndarray, z: np.ndarray, k: float, grid: np.ndarray) -> np.ndarray:
    """Alarm episodes of one channel's two-sided capped CUSUM at every grid h at once: (n_grid,)."""
    g = len(grid)
    s = np.zeros((2, g))
    on = np.zeros((2, g), dtype=bool)
    count = np.zeros(g, dtype=int)
    prev = None
    for ti, zi in zip(t.tolist(), z.tolist(), strict=True):
        if not math.isfinite(zi):
            s[:] = 0.0
            on[:] = False
            prev = None
            continue
        dt = 0.0 if prev is None else min(max(ti - prev, 0.0), DT_MAX_S)
        prev = ti
        s[0] = np.maximum(0.0, s[0] + (zi - k) * dt)
        s[1] = np.maximum(0.0, s[1] + (-zi - k) * dt)
        before = on.any(axis=0)
        on = np.where(on, s > 0.0, s >= grid)
        s = np.where(on, np.minimum(s, grid), s)
        count += on.any(axis=0) & ~before
    return count


def window_means(t: np.ndarray, R: np.ndarray, window_s: float) -> np.ndarray:
    """Means of ``R`` (n, c) over consecutive non-overlapping ``window_s`` windows of scored rows (NaN rows
    not scored; a window is kept only when it is full and unbroken): (m, c)."""
    R = np.asarray(R, dtype=float).reshape(len(t), -1)
    out, start, acc = [], None, []
    for ti, r in zip(np.asarray(t, dtype=float).tolist(), R, strict=True):
        if not np.all(np.isfinite(r)):
            start, acc = None, []
            continue
        if start is None:
            start = ti
        acc.append(r)
        if ti - start >= window_s - 1e-9:
            out.append(np.mean(acc, axis=0))
            start, acc = None, []
    return np.asarray(out).reshape(-1, R.shape[1])


def choose_bias(series: list[tuple[np.ndarray, np.ndarray]], channels: tuple[str, ...], k=DEFAULT_K,
                budget_per_h: float = 1.0, margin=1.2, smooth_s=0.0, scale_window_s: float | None = None,
                grid: tuple[float, ...] = H_GRID) -> dict:
    """The calibration from healthy held-out series [(t, R), ...] (R (n, c), NaN rows not scored): the mean
    pooled over their finite samples; the std of their ``scale_window_s`` means around it (None: of the
    samples); per channel (``smooth_s``: the test's boxcar) the smallest grid h with at most the allowed
    alarm episodes (floor(budget x airborne hours), split evenly over the channels) there and at every
    larger grid h, times ``margin``. ``k``, ``margin``, ``smooth_s``: one number or one per channel.
    Returns {"calibration": BiasCalibration, "hours", "allowed_per_channel", "alarms", "notes"};
    ValueError without enough finite samples."""
    rows = [np.asarray(R, dtype=float).reshape(len(t), -1) for t, R in series]
    pooled = np.concatenate(rows) if rows else np.zeros((0, len(channels)))
    pooled = pooled[np.all(np.isfinite(pooled), axis=1)]
    if pooled.shape[1] != len(channels) or len(pooled) < 2:
        raise ValueError("bias calibration needs healthy residuals with one column per channel")
    mean = pooled.mean(axis=0)
    std = pooled.std(axis=0)
    if scale_window_s is not None:
        wm = np.concatenate([window_means(t, R, scale_window_s)
                             for (t, _), R in zip(series, rows, strict=True)])
        if len(wm) >= 2:
            std = np.sqrt(np.mean((wm - mean) ** 2, axis=0))
    std = np.where(std > 0, std, 1e-12)
    ks, margins = _per_channel(k, len(channels)), _per_channel(margin, len(channels))
    smooths = _per_channel(smooth_s, len(channels))
    hours = sum(_scored_hours(t, R) for t, R in zip((s[0] for s in series), rows, strict=True))
    allowed = int(math.floor(float(budget_per_h) * hours + 1e-9)) // len(channels)
    g = np.asarray(sorted(grid), dtype=float)
    counts = np.zeros((len(channels), len(g)), dtype=int)
    for (t, _), R in zip(series, rows, strict=True):
        Z = smoothed(t, (R - mean) / std, smooths)
        for c in range(len(channels)):
            counts[c] += _grid_episodes(np.asarray(t, dtype=float), Z[:, c], ks[c], g)
    h, notes = [], []
    for c, name in enumerate(channels):
        bad = np.flatnonzero(counts[c] > allowed)
        i = 0 if not len(bad) else int(bad[-1]) + 1
        if i >= len(g):
            notes.append(f"{name}: no threshold up to {g[-1]:g} std x s keeps these flights within budget")
            i = len(g) - 1
        h.append(float(g[i]) * margins[c])
    cal = BiasCalibration(tuple(channels), tuple(float(v) for v in mean), tuple(float(v) for v in std),
                          tuple(h), ks, smooths)
    alarms = [int(np.count_nonzero(np.diff(np.concatenate([[0], episodes(t, R, cal)[1].any(axis=1)])) > 0))
              for (t, _), R in zip(series, rows, strict=True)]
    return {"calibration": cal, "hours": float(hours), "allowed_per_channel": allowed, "alarms": alarms,
            "notes": notes}


def _scored_hours(t, R) -> float:
    t = np.asarray(t, dtype=float)
    d = np.diff(t)
    d = d[d > 0]
    dt = float(np.median(d)) if len(d) else 0.0
    return float(np.all(np.isfinite(R), axis=1).sum()) * dt / 3600.0
