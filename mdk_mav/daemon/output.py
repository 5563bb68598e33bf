"""What the daemon sends the GCS: where it goes (``Outputs``) and what and when (``Gcs``).

Every message leaves through both outputs: the link itself (mavlink-router routes it to the GCS) and
gcs.extra_output, if set. Both send as the vehicle's system id, component link.compid (191), signed when
link.signing_key_file is set. On a udpin link the only peer is the locked vehicle's address
(sources/live.py), so no sender of datagrams gets our output: what we send is paced by our own clocks
(1 Hz heartbeat, gcs.send_hz values, rate-limited texts), never by what arrives.
"""

from __future__ import annotations

import math

from pymavlink import mavutil

from mdk_mav import log
from mdk_mav.daemon.link import TELEMETRY, describe_link_error
from mdk_mav.daemon.part import Part
from mdk_mav.sinks import gcs

logger = log.get("mdk_mav.daemon")

STREAMS = ("ATTITUDE", "SERVO_OUTPUT_RAW")  # needed for every sample, and a position from either of
POSITION = ("LOCAL_POSITION_NED", "GLOBAL_POSITION_INT")


class Outputs:
    """Owns the connections we send on (the link's, while it is open, and the extra output) and the
    message builder carrying our ids."""

    def __init__(self, cfg, signing_key: bytes | None = None):
        self.cfg = cfg
        self.signing_key = signing_key
        self.compid = cfg.link.compid
        self.conn = None
        self.extra = None
        # An encoder of its own until a link is open, so alerts can be built (and dropped) without one.
        self.msgs = gcs.TwinMessages(mavutil.mavlink.MAVLink(None), cfg.link.sysid or 1, self.compid)

    def attach(self, conn, sysid: int) -> None:
        self.conn = conn
        self._open_extra(sysid)
        self.set_ids(sysid)

    def detach(self) -> None:
        self.conn = None

    def set_ids(self, sysid: int) -> None:
        if self.conn is not None:
            self.msgs = gcs.TwinMessages(self.conn.mav, sysid, self.compid)
        if self.extra is not None:
            self.extra.mav.srcSystem = sysid
            self.extra.mav.srcComponent = self.compid

    def _open_extra(self, sysid: int) -> None:
        url = self.cfg.gcs.extra_output
        if not url or self.extra is not None:
            return
        try:
            self.extra = mavutil.mavlink_connection(url, source_system=sysid, source_component=self.compid)
            if self.signing_key is not None:
                self.extra.setup_signing(self.signing_key, sign_outgoing=True,
                                         allow_unsigned_callback=lambda _mav, _msgid: False)
        except Exception as e:
            logger.warning("extra_output_error", url=url, error=describe_link_error(url, e))
            self.extra = None

    def send(self, msg) -> None:
        for c in (self.conn, self.extra):
            if c is None:
                continue
            try:
                c.mav.send(msg)
            except OSError as e:  # a GCS side that went away must not stop the twin
                logger.debug("send_failed", error=str(e))

    def close(self) -> None:
        self.conn = None
        if self.extra is not None:
            try:
                self.extra.close()
            except Exception:
                pass
            self.extra = None


class Gcs(Part):
    """The twin's NAMED_VALUE_FLOATs at gcs.send_hz (``sinks.gcs.SendSchedule``, monotonic clock) and the
    STATUSTEXTs the twin decides (``StepResult.alerts``; the link's start, stale, recovered and stall are
    asked of the twin's own ``alerts`` policy). Owns the schedule, the last result, the step latencies
    since the last send and the liveness watch.

    Liveness: values go out only while the twin steps. When the link is up but no step came for
    link.stale_s (SERVO_OUTPUT_RAW stopped while ATTITUDE goes on, the vehicle's clock jumped ahead),
    sending stops and a WARNING names the streams that stopped (or says none did)."""

    def __init__(self, cfg, outputs: Outputs, notifier, uptime, twin):
        self.cfg = cfg
        self.outputs = outputs
        self.notifier = notifier
        self.uptime = uptime
        self.twin = twin  # its alert policy decides what the link's events say
        self.stall_s = float(cfg.link.stale_s)
        self.stalls = 0
        self._fresh()

    def _fresh(self, now: float | None = None) -> None:
        self.schedule = gcs.SendSchedule(self.cfg.gcs.send_hz)
        self.last = None  # the last StepResult, None while there is nothing current to report
        self.sending = False
        self.stalled = False
        self._last_step = now  # monotonic; the link's start counts as a step for the stall clock
        self._seen: dict[str, float] = {}  # telemetry kind -> last receipt (monotonic)
        self._lat: list[float] = []

    def alert(self, alerts) -> None:
        for sev, text in alerts:
            self.outputs.send(self.outputs.msgs.statustext(sev, text))
            emit = logger.warning if sev <= gcs.WARNING else logger.info
            emit("alert", severity=sev, text=gcs.PREFIX + text)
            self.notifier.status(text)

    # --------------------------------------------------------------------------------------- hooks
    def on_link_up(self, now: float, first: bool) -> None:
        self._fresh(now)
        self.sending = True
        if first:
            self.alert(self.twin.alerts.on_start(self.uptime()))

    def on_stale(self, now: float) -> None:
        self.last = None
        self.sending = False
        self.alert(self.twin.alerts.on_link(self.uptime(), "stale"))

    def on_recovered(self, now: float) -> None:
        self.sending = True
        self._last_step = now
        self.alert(self.twin.alerts.on_link(self.uptime(), "recovered"))

    def on_reset(self, why: str) -> None:
        self.twin.alerts.reset_episode()

    def on_message(self, m, now: float) -> None:
        kind = m.get_type()
        if kind in TELEMETRY:
            self._seen[kind] = now

    def on_step(self, sample, r, lat_ms: float, now: float) -> None:
        self._last_step = now
        if self.stalled:
            self.stalled = False
            logger.info("twin_unstalled")
            self.alert(self.twin.alerts.on_unstall(self.uptime()))
        self._lat.append(lat_ms)
        self.last = r
        self.alert(r.alerts)

    def _check_stall(self, now: float) -> None:
        if not self.sending or self.stalled or self._last_step is None:
            return
        if now - self._last_step < self.stall_s:
            return
        if not any(now - t < self.stall_s / 2 for t in self._seen.values()):
            return  # nothing arrives at all: the link's "stale" (its own alert), not a stall
        self.stalled = True
        self.stalls += 1
        self.last = None

        def silent(k: str) -> bool:
            return now - self._seen.get(k, -math.inf) >= self.stall_s

        old = [k for k in STREAMS if silent(k)]
        pos = [k for k in POSITION if k in self._seen]
        if all(silent(k) for k in pos):  # the position comes from either message
            old += pos or [POSITION[0]]
        what = "no " + ", ".join(old) if old else "telemetry arrives but gives no samples (vehicle clock?)"
        logger.warning("twin_stalled", silent_s=round(now - self._last_step, 2), missing=old)
        self.alert(self.twin.alerts.on_stall(self.uptime(), what))

    def on_tick(self, now: float) -> None:
        self._check_stall(now)
        if not self.schedule.due(now):
            return
        r = self.last
        if r is None or not self.sending:
            return
        lat = max(self._lat) if self._lat else None
        self._lat = []
        for m in self.outputs.msgs.named_values(gcs.boot_ms(self.uptime()), gcs.values(r, lat_ms=lat)):
            self.outputs.send(m)
