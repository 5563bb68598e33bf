"""MAVLink messages -> 10-D state samples on a fixed-rate grid (streaming; the same code offline and live).

Fields: motors m1..m4 from SERVO_OUTPUT_RAW ``servo{motor_channels}_raw`` (port 0 only), PWM scaled to
[0, 1] by ``pwm_min``/``pwm_max`` and clipped; x y z from LOCAL_POSITION_NED, or - when the log has none
(``position_source: auto``) or on request (``global``) - from GLOBAL_POSITION_INT converted to NED metres
around the first valid fix (flat earth, z = -(alt - alt0), see :mod:`mdk_mav.state.geo`); roll pitch yaw
from ATTITUDE, yaw unwrapped (continuous within a segment; restarts from the raw value after a gap).

Choices, in the order a message meets them:

* **Bad values**: a message with NaN/inf in a used field is dropped and counted (``nonfinite``); X is always
  finite.
* **Time**: each message's time is the autopilot's own clock (``time_boot_ms``, or SERVO_OUTPUT_RAW's
  ``time_usec``, unwrapped past its 71.6-minute uint32 rollover) mapped onto the receive clock (tlog
  timestamp or live wall clock) by one offset fixed at the first timed message after start/reboot. The
  autopilot clock is free of link jitter and GCS clock steps; a message whose autopilot time is 0 uses the
  receive time directly.
* **Backwards time**: a message not newer than the last one of its own stream is dropped and counted
  (``out_of_order``); duplicates included. A jump back by more than ``gap_s`` is an autopilot **reboot**
  (time_boot resets): all held values are cleared, the clock offset is re-anchored and a new segment starts.
* **Gaps**: when nothing has arrived for more than ``gap_s``, held values are cleared, so zero-order hold
  never bridges a gap even when ``max_staleness_s`` is larger than ``gap_s``.
* **Plausibility**: a grid point whose held values fail :func:`mdk_mav.state.checks.sample_problem`
  (|roll| > pi, a 100 km position, motors far outside [0, 1]) is not emitted, counted (``implausible``, by
  reason in ``rejected``) and the next emitted sample starts a new segment; live and offline alike.
* **Grid**: points at integer multiples of 1/rate_hz. A point g is emitted once a message newer than g has
  arrived (so every message up to g is in), with the latest value of each field at or before g
  (zero-order hold), and only when all three fields are fresh (g - t_field <= ``max_staleness_s``).
* **Segments**: a segment is contiguous on the grid: any skipped grid point (stale field, gap), a reboot or a
  position-source switch starts a new one (``Sample.new_segment``). Models rely on rows being exactly
  1/rate_hz apart, so a segment never has holes.
* **Rate** ``auto`` (offline, :func:`assemble_log`): a headers-only pre-scan (:func:`mdk_mav.sources.tlog.
  prescan`) measures each stream's median interval on the autopilot clock; the grid rate is the rate of the
  slowest of the three streams, capped at ``max_rate_hz`` (see :func:`auto_rate`).
* **Position source** ``auto`` while streaming: LOCAL_POSITION_NED as soon as one arrives; GLOBAL_POSITION_INT
  only after ``gap_s`` of global fixes without any local one (it gives way to local if local appears later).
  Offline, the pre-scan decides once for the whole log.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np

from mdk_mav import log
from mdk_mav.settings.state import StateConfig
from mdk_mav.state import geo
from mdk_mav.state.assembly_inputs import AssemblerInputs, scale_pwm  # noqa: F401  (scale_pwm: re-exported)
from mdk_mav.state.checks import sample_problem
from mdk_mav.state.extras import ExtraHold
from mdk_mav.state.series import Sample

logger = log.get(__name__)

_TWO_PI = 2.0 * math.pi
_USEC_WRAP = 4294.967296  # SERVO_OUTPUT_RAW.time_usec is uint32 microseconds
_EPS = 1e-6  # a message exactly on a grid point belongs to it
MOT, POS, ATT = 0, 1, 2  # held-field slots


def unwrap_step(prev_raw: float, prev_unwrapped: float, raw: float) -> float:
    """Continue an unwrapped angle by the shortest turn from ``prev_raw`` to ``raw``."""
    d = (raw - prev_raw + math.pi) % _TWO_PI - math.pi
    return prev_unwrapped + d


def median_rate(boot_times: Iterable[float]) -> float | None:
    """Rate (Hz) from the median positive interval of a stream's autopilot times (seconds); None if < 2."""
    t = np.sort(np.asarray(boot_times, dtype=float))
    if len(t) < 2:
        return None
    d = np.diff(t)
    d = d[(d > 0) & (d < 60.0)]  # repeats and reboots are not intervals
    if len(d) == 0:
        return None
    return float(1.0 / np.median(d))


def auto_rate(stream_rates: Iterable[float | None], max_rate_hz: float) -> float | None:
    """The slowest stream's rate, capped at ``max_rate_hz``, rounded to 0.001 Hz (None if any is unknown)."""
    rates = list(stream_rates)
    if not rates or any(r is None for r in rates):
        return None
    return round(min(min(rates), max_rate_hz), 3)


class StateAssembler(AssemblerInputs):
    """Streaming assembler: ``push(t, msg) -> list[Sample]`` (see the module docstring for the rules; the
    inputs - neutral methods, MAVLink messages - are :mod:`mdk_mav.state.assembly_inputs`, the extra signals
    :mod:`mdk_mav.state.extras`)."""

    def __init__(self, cfg: StateConfig, rate_hz: float, position_source: str | None = None):
        if not (isinstance(rate_hz, (int, float)) and rate_hz > 0 and math.isfinite(rate_hz)):
            raise ValueError(f"rate_hz must be a positive number, got {rate_hz!r}")
        self.cfg = cfg
        self.rate_hz = float(rate_hz)
        self.dt = 1.0 / self.rate_hz
        self._pos_mode = position_source or cfg.position_source
        self.position_source: str | None = self._pos_mode if self._pos_mode != "auto" else None
        # motor_channels "auto" is decided per log / link before assembly (sources/frame.py); undecided: quad
        chans = cfg.motor_channels if not isinstance(cfg.motor_channels, str) else (1, 2, 3, 4)
        self._chans = [f"servo{c}_raw" for c in chans]
        self._pmin, self._pmax = float(cfg.pwm_min), float(cfg.pwm_max)
        self._stale = float(cfg.max_staleness_s)
        self._gap = float(cfg.gap_s)
        self.counters = {"nonfinite": 0, "out_of_order": 0, "reboots": 0, "gaps": 0, "segments": 0,
                         "samples": 0, "used": 0, "no_fix": 0, "implausible": 0}
        self.rejected: dict[str, int] = {}  # implausible grid stretches by reason (state.checks)
        self._origin: tuple[float, float, float, bool] | None = None  # first fix (lat, lon, alt, no_fix)
        self._first_global_t: float | None = None
        self._local_seen = False
        self._handlers = self._mavlink_handlers()
        self._xh = ExtraHold(self._stale)  # the extra signals: sampled at the grid points, never gate them
        self.extras_from: dict[str, str] = {}  # group -> the message / record it came from
        self._target_src: str | None = None  # "ATTITUDE_TARGET" once it streams
        self._new_session()

    # -- state ---------------------------------------------------------------------------------------

    def _new_session(self) -> None:
        """Start or reboot: forget the clock mapping and everything held."""
        self._offset: float | None = None
        self._boot_last: float | None = None
        self._last_t = [-math.inf, -math.inf, -math.inf, -math.inf]  # per stream: att, local, global, servo
        self._tmax: float | None = None
        self._next_k: int | None = None
        self._last_k: int | None = None
        self._xh.reset()
        self._clear_held()

    def _clear_held(self) -> None:
        self._held_t = [-math.inf, -math.inf, -math.inf]
        self._motors: list[float] | None = None
        self._pos: tuple[float, float, float] | None = None
        self._att: tuple[float, float, float] | None = None
        self._yaw_raw: float | None = None
        self._yaw_u = 0.0
        self._force_new = True
        self._xh.clear()

    def reset(self) -> None:
        """Drop everything held (e.g. after the live link reconnects)."""
        self._new_session()

    @property
    def xy_missing(self) -> bool:
        """The position is global and never had a fix: x, y are held at 0 (only the height is measured)."""
        return self.position_source == "global" and self._origin is not None and self._origin[3]

    # -- time ----------------------------------------------------------------------------------------

    def _time(self, t: float, boot_s: float, stream: int) -> float | None:
        """Autopilot time mapped onto the receive clock; None = drop the message. May emit nothing."""
        if boot_s > 0.0:
            last = self._boot_last
            if last is not None and boot_s < last - self._gap:
                self.counters["reboots"] += 1
                logger.info("autopilot_reboot", boot_s=boot_s, previous_boot_s=last)
                self._new_session()
                last = None
            if self._offset is None:
                self._offset = t - boot_s
            if last is None or boot_s > last:
                self._boot_last = boot_s
            T = boot_s + self._offset
        else:
            T = t
        if not T > self._last_t[stream]:
            self.counters["out_of_order"] += 1
            return None
        self._last_t[stream] = T
        return T

    def _advance(self, T: float, out: list[Sample]) -> None:
        """Emit every grid point before T, then make T the newest time seen."""
        tmax = self._tmax
        if tmax is not None and T - tmax > self._gap:
            self.counters["gaps"] += 1
            self._clear_held()
            self._next_k = None
        rate = self.rate_hz
        if self._next_k is None:
            self._next_k = math.ceil((T - _EPS) * rate)
        if tmax is None or T > tmax:
            self._tmax = T
        motors, pos, att = self._motors, self._pos, self._att
        if motors is None or pos is None or att is None:
            self._next_k = max(self._next_k, math.ceil((T - _EPS) * rate))
            return
        h0, h1, h2 = ht = self._held_t
        newest = h0 if h0 >= h1 else h1  # max(ht), min(ht) without the builtins' call cost (per message)
        if h2 > newest:
            newest = h2
        k = math.ceil((newest - _EPS) * rate)
        if self._next_k > k:
            k = self._next_k
        limit = T - _EPS
        if k / rate >= limit:  # no grid point due (most messages): what the loop below would conclude
            self._next_k = k
            return
        oldest = min(ht)
        fresh_until = oldest + self._stale + _EPS
        x = None
        while True:
            g = k / rate
            if g >= limit:
                break
            if g > fresh_until:
                k = math.ceil((T - _EPS) * rate)  # stale until a field updates: skip ahead
                break
            if x is None:
                vals = (*motors, *pos, att[0], att[1], self._yaw_u)
                x = np.array(vals)
                why = sample_problem(vals, len(motors))  # the same floats; a tuple is quicker to check
                if why is not None:  # implausible held values: no sample until a field changes
                    self.counters["implausible"] += 1
                    self.rejected[why] = self.rejected.get(why, 0) + 1
                    self._force_new = True
                    k = math.ceil((T - _EPS) * rate)
                    break
            new = self._force_new or self._last_k is None or k != self._last_k + 1
            out.append(Sample(g, x, new, self._xh.at(g, vals[-1])))
            if new:
                self.counters["segments"] += 1
            self._force_new = False
            self._last_k = k
            self.counters["samples"] += 1
            k += 1
        self._next_k = k

    # -- messages ------------------------------------------------------------------------------------

    def flush(self) -> list[Sample]:
        """At the end of a log: emit the grid points up to and including the newest message."""
        out: list[Sample] = []
        if self._tmax is not None:
            self._advance(self._tmax + 2 * _EPS, out)
        return out

    # -- field updates ---------------------------------------------------------------------------------

    def _attitude(self, t: float, boot_s: float, r: float, p: float, y: float,
                  out: list[Sample]) -> float | None:
        s = r + p + y
        if s - s != 0.0:  # NaN or inf in any of them (float32 values cannot overflow the double sum)
            self.counters["nonfinite"] += 1
            return
        T = self._time(t, boot_s, 0)
        if T is None:
            return
        self._advance(T, out)
        if self._yaw_raw is None:
            self._yaw_u = y
        else:
            self._yaw_u = unwrap_step(self._yaw_raw, self._yaw_u, y)
        self._yaw_raw = y
        self._att = (r, p, y)
        self._held_t[ATT] = T
        self.counters["used"] += 1
        return T

    def _local(self, t: float, boot_s: float, x: float, y: float, z: float,
               out: list[Sample]) -> float | None:
        if self._pos_mode == "global":
            return
        s = x + y + z
        if s - s != 0.0:
            self.counters["nonfinite"] += 1
            return
        T = self._time(t, boot_s, 1)
        if T is None:
            return
        if self.position_source != "local":
            if self.position_source == "global":  # auto: local wins as soon as it exists
                logger.info("position_source_switch", to="local")
                self._pos = None
                self._force_new = True
            self.position_source = "local"
        self._local_seen = True
        self._advance(T, out)
        self._pos = (x, y, z)
        self._held_t[POS] = T
        self.counters["used"] += 1
        return T

    def _global(self, t: float, boot_s: float, lat: float, lon: float, alt_amsl: float, alt_rel: float,
                out: list[Sample]) -> float | None:
        if self._pos_mode == "local" or self._local_seen:
            return
        if not geo.on_globe(lat, lon):
            self.counters["nonfinite"] += 1
            return
        nofix = geo.no_fix(lat, lon)
        # Without a GPS fix only the baro height is real: use relative_alt then (same deltas as alt).
        alt = alt_rel if nofix else alt_amsl
        if alt - alt != 0.0:
            self.counters["nonfinite"] += 1
            return
        origin = self._origin
        if origin is not None and origin[3] and not nofix:
            origin = None  # first real fix: re-anchor there; the jump starts a new segment
            self._pos = None
            self._force_new = True
        elif origin is not None and nofix and not origin[3]:
            self.counters["no_fix"] += 1  # fix lost: no position until it is back
            return
        T = self._time(t, boot_s, 2)
        if T is None:
            return
        if self.position_source is None:
            if self._first_global_t is None:
                self._first_global_t = T
            if T - self._first_global_t < self._gap:  # give LOCAL_POSITION_NED a chance to show up
                self._advance(T, out)
                return
            self.position_source = "global"
        if origin is None:
            origin = self._origin = (lat, lon, alt, nofix)
        if nofix:
            self.counters["no_fix"] += 1
        self._advance(T, out)
        self._pos = geo.global_to_ned(lat, lon, alt, origin[0], origin[1], origin[2])
        self._held_t[POS] = T
        self.counters["used"] += 1
        return T

    def _on_servo(self, t: float, msg, out: list[Sample]) -> None:
        if msg.port != 0:
            return
        pmin, pmax = self._pmin, self._pmax
        m = [scale_pwm(getattr(msg, c), pmin, pmax) for c in self._chans]
        self._servo(t, msg.time_usec * 1e-6, m, out)

    def _servo(self, t: float, b: float, m: list[float], out: list[Sample]) -> None:
        """Port-0 motor outputs, already scaled; ``b`` is time_usec in seconds, unwrapped here."""
        if b > 0.0 and self._boot_last is not None and self._boot_last > _USEC_WRAP / 2:
            b += round((self._boot_last - b) / _USEC_WRAP) * _USEC_WRAP
        self._motors_in(t, b, m, out)

    def _motors_in(self, t: float, boot_s: float, m: list[float], out: list[Sample]) -> None:
        s = sum(m)
        if s - s != 0.0:
            self.counters["nonfinite"] += 1
            return
        T = self._time(t, boot_s, 3)
        if T is None:
            return
        self._advance(T, out)
        self._motors = m
        self._held_t[MOT] = T
        self.counters["used"] += 1
