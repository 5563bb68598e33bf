"""The MAVLink link: open it, lock onto the vehicle, send our 1 Hz HEARTBEAT, ask for the telemetry
streams, and notice when telemetry goes stale (and when a stream link must be reopened).

Our heartbeat keeps going while the vehicle is silent: a udpout link only learns its peer, and
mavlink-router only routes to us, once we have sent something.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

from pymavlink import mavutil

from mdk_mav import log
from mdk_mav.daemon.part import Part
from mdk_mav.daemon.watch import SigningWatch
from mdk_mav.errors import LinkError
from mdk_mav.sources.live import LiveSource

logger = log.get("mdk_mav.daemon")

TELEMETRY = ("ATTITUDE", "LOCAL_POSITION_NED", "SERVO_OUTPUT_RAW", "GLOBAL_POSITION_INT")
# Asked for with SET_MESSAGE_INTERVAL: the state's streams, then the autopilot's setpoints (the extra signals,
# state/assembly_inputs.py). ArduCopter sends ATTITUDE_TARGET (4.1+) only when asked like this - it is in no
# SRn_ stream group - and NAV_CONTROLLER_OUTPUT (the attitude controller's target angles) in EXTENDED_STATUS;
# PX4 streams ATTITUDE_TARGET by default. A firmware that cannot send one DENIES it: the REQUEST_DATA_STREAM
# fallback below then runs, which is what an older ArduCopter needs for NAV_CONTROLLER_OUTPUT anyway.
STREAMS = ("ATTITUDE", "LOCAL_POSITION_NED", "SERVO_OUTPUT_RAW", "ATTITUDE_TARGET", "NAV_CONTROLLER_OUTPUT")
# REQUEST_DATA_STREAM groups that carry those messages on ArduPilot (EXTRA1: ATTITUDE, POSITION:
# LOCAL_POSITION_NED, RC_CHANNELS: SERVO_OUTPUT_RAW, EXTENDED_STATUS: NAV_CONTROLLER_OUTPUT with SYS_STATUS
# and GPS_RAW_INT, which the health monitor reads too; ArduCopter GCS_Mavlink.cpp stream tables).
LEGACY_STREAMS = ("MAV_DATA_STREAM_EXTRA1", "MAV_DATA_STREAM_POSITION", "MAV_DATA_STREAM_RC_CHANNELS",
                  "MAV_DATA_STREAM_EXTENDED_STATUS")
# What the health monitor reads (state/health_mavlink.py), asked for at a low rate once the state's streams
# are settled (after the ACK wait, so their ACKs do not count for the state's): ArduCopter sends them in
# EXTRA3 / EXTENDED_STATUS at the GCS's rates, PX4 (no EKF_STATUS_REPORT) DENIES what it does not have.
HEALTH_STREAMS = ("EKF_STATUS_REPORT", "VIBRATION", "SYS_STATUS", "BATTERY_STATUS")
HEALTH_HZ = 1.0
# The vehicle's facts for state/identity.py (sources/vehicle_facts.py): AUTOPILOT_VERSION through
# MAV_CMD_REQUEST_MESSAGE, and the few parameters the identity reads (ArduPilot, then PX4 names; an
# autopilot answers the ones it has), one PARAM_REQUEST_READ each at link-up.
FACT_PARAMS = ("FRAME_CLASS", "FRAME_TYPE", "MOT_THST_HOVER", "MOT_PWM_MIN", "MOT_PWM_MAX", "RC3_MIN",
               "RC3_MAX", "BRD_TYPE", "BRD_SERIAL_NUM", "INS_ACCOFFS_X", "INS_ACCOFFS_Y", "INS_ACCOFFS_Z",
               "INS_ACCSCAL_X", "INS_ACCSCAL_Y", "INS_ACCSCAL_Z", "COMPASS_OFS_X", "COMPASS_OFS_Y",
               "COMPASS_OFS_Z", "CA_AIRFRAME", "SYS_AUTOSTART", "CA_ROTOR_COUNT", "MAV_TYPE", "MPC_THR_HOVER",
               "PWM_MAIN_MIN1", "PWM_MAIN_MAX1")
ACK_WAIT_S = 1.0
SPOOF_ALERT_EVERY_S = 30.0
STALE_REQUEST_EVERY_S = 5.0


def _mavlink():
    # Looked up at use time: process.configure() may re-select mavutil's dialect after this import.
    return mavutil.mavlink


@dataclass
class Backoff:
    """first, 2*first, 4*first ... capped at max; ``reset`` after a success."""

    first: float
    cap: float
    n: int = 0

    def next(self) -> float:
        d = min(self.cap, self.first * (2**self.n))
        self.n += 1
        return d

    def reset(self) -> None:
        self.n = 0


def describe_link_error(url: str, e: BaseException) -> str:
    """One line a user can act on, for failures outside LiveSource's own LinkError messages."""
    msg = getattr(e, "strerror", None) or str(e) or type(e).__name__
    return f"link: {url}: {msg}"


class Link(Part):
    """Owns the LiveSource, the locked vehicle's ids, the link state ("down", "connecting",
    "waiting_heartbeat", "up", "stale") and its clocks: last telemetry, last heartbeat sent, stream
    requests and their ACKs. ``emit(hook, now)`` tells the other parts about "on_stale"/"on_recovered"."""

    def __init__(self, cfg, outputs, notifier, emit: Callable[..., None],
                 stopping: Callable[[], bool], signing_key: bytes | None = None,
                 alert: Callable[[int, str], None] = lambda sev, text: None):
        self.cfg = cfg
        self.alert = alert
        self.signing_watch = SigningWatch()
        self.spoofed = False  # a same-id spoofer is active on the link
        self._spoof_alerted = -math.inf
        self._totals: dict[str, int] = {}  # counters of the links closed so far (a reopen keeps them)
        self.signing_key = signing_key
        self.url = cfg.link.connect
        self.outputs = outputs
        self.notifier = notifier
        self.emit = emit
        self.stopping = stopping
        self.src: LiveSource | None = None
        self.vsys: int | None = cfg.link.sysid or None
        self.vcomp = 1
        self.state = "down"
        self.stale_events = 0
        self.relocks = 0
        # what the streams are asked for: link.stream_hz, raised by the daemon to the model's grid rate
        self.request_hz = float(cfg.link.stream_hz)
        self._lock_changes = 0
        self._clear_clocks()

    def _clear_clocks(self) -> None:
        self._last_telemetry: float | None = None
        self._last_hb_sent = -math.inf
        self._last_request = -math.inf
        self._ack_deadline: float | None = None
        self._acks = 0

    @property
    def is_open(self) -> bool:
        return self.src is not None

    # ------------------------------------------------------------------------------------------ open
    def connect(self) -> bool:
        """Open the link and lock onto the autopilot; retried with backoff by the caller."""
        logger.info("link_connecting", url=self.url)
        self.state = "connecting"
        compid = self.cfg.link.compid
        try:
            # A re-opened link locks afresh (link.sysid or none): the vehicle we followed may be the
            # wrong one, and the lock rule finds the right one again from its telemetry.
            self.src = LiveSource(self.url, sysid=self.cfg.link.sysid,
                                  heartbeat_timeout_s=self.cfg.link.heartbeat_timeout_s,
                                  source_system=self.vsys or 1, source_component=compid,
                                  relock_s=self.cfg.link.relock_s, signing_key=self.signing_key,
                                  compid=self.cfg.link.vehicle_compid, peer=self.cfg.link.peer)
        except LinkError as e:  # serial device missing, UDP port in use, host unreachable ...
            self.close()
            logger.error("link_error", url=self.url, error=str(e))
            self.notifier.status(str(e))
            return False
        self.outputs.attach(self.src.conn, self.vsys or 1)
        self._clear_clocks()
        hb = self._wait_heartbeat()
        if hb is None:
            self.close()
            return False
        self.vsys, self.vcomp = hb
        self._lock_changes = self.src.lock.changes
        self.outputs.set_ids(self.vsys)
        self.state = "up"
        logger.info("link_up", url=self.url, sysid=self.vsys, compid=self.vcomp,
                    autopilot=self.src.autopilot, vehicle_type=self.src.vehicle_type)
        self._request_streams(time.monotonic())
        return True

    def _wait_heartbeat(self):
        self.state = "waiting_heartbeat"
        deadline = time.monotonic() + self.cfg.link.heartbeat_timeout_s
        while not self.stopping() and time.monotonic() < deadline:
            now = time.monotonic()
            self._heartbeat(now)
            self.notifier.watchdog(now)
            self._watch_signing(now)
            try:
                # Short slices: our heartbeat must go out while we wait (a udpout peer or mavlink-router
                # only learns where we are from it), and the watchdog must be fed.
                return self.src.wait_heartbeat(timeout=0.1)
            except LinkError:
                continue
        if not self.stopping():
            src = self.src
            refused = src.signature_rejected if src else 0
            why = {}
            if refused:
                ids = src.rejected_ids.most_common(1)
                who = f"{ids[0][0][0]}:{ids[0][0][1]}" if ids else "?"
                why = {"signature_rejected": refused,
                       "reason": f"{refused} frames refused by MAVLink signing (most from {who}): the "
                                 "vehicle signs with another key, or does not sign"}
            logger.warning("no_heartbeat", url=self.url, waited_s=self.cfg.link.heartbeat_timeout_s,
                           sysid=self.vsys or "any", **why)
            self.notifier.status(f"no autopilot heartbeat on {self.url}"
                                 + (" (signature rejected)" if refused else ""))
        return None

    def start_telemetry_clock(self) -> None:
        """A fresh link gets link.stale_s to deliver telemetry, from the end of its set-up."""
        self._last_telemetry = time.monotonic()

    def recv(self, timeout: float):
        """The locked vehicle's next ``(t, msg)`` or None; LinkError when the link broke."""
        r = self.src.recv(timeout=timeout)
        if self.src.lock.changes != self._lock_changes:
            self._relocked(time.monotonic())
        self._watch_same_id(time.monotonic())
        return r

    def _watch_same_id(self, now: float) -> None:
        """A same-id spoofer (sources/sameid.py): the other parts hear it once per change (``on_spoof``),
        the GCS a WARNING at its start and every SPOOF_ALERT_EVERY_S while it lasts."""
        w = self.src.sameid
        if w.active != self.spoofed:
            self.spoofed = w.active
            self.emit("on_spoof", now, w.active, w.reason)
            self._spoof_alerted = -math.inf
            if not w.active:
                from mdk_mav.sinks.gcs import INFO

                self.alert(INFO, "spoofer gone, evolution back on")
        if self.spoofed and now - self._spoof_alerted >= SPOOF_ALERT_EVERY_S:
            from mdk_mav.sinks.gcs import WARNING

            self._spoof_alerted = now
            what = "two addresses" if (w.reason or "").startswith("two addresses") else "two clocks"
            self.alert(WARNING, f"spoofer as {self.vsys}:{self.vcomp}: {what}, evolution off")

    def _relocked(self, now: float) -> None:
        """The lock moved to another vehicle (module lock.py): its stream starts over, under its ids."""
        self._lock_changes = self.src.lock.changes
        self.relocks += 1
        self.vsys, self.vcomp = self.src.sysid, self.src.compid
        self.outputs.set_ids(self.vsys)
        self.emit("on_reset", "vehicle relocked")
        self.notifier.status(f"following vehicle {self.vsys}:{self.vcomp}")
        self._last_telemetry = now
        if self.state == "stale":  # the vehicle we now follow streams: the parts resume (GCS output too)
            self.state = "up"
            self.emit("on_recovered", now)
        self._request_streams(now)

    def _source_counters(self) -> dict[str, int]:
        s = self.src
        if s is None:
            return {}
        return {"ignored": s.ignored, "bad_frames": s.bad_frames, "signature_rejected": s.signature_rejected,
                "same_id_events": s.sameid.events, "same_id_frames": s.sameid.frames}

    @property
    def counters(self) -> dict:
        """Since the daemon started: a reopened link adds to them (the journal showed signature_rejected 0
        for a vehicle with a wrong key, because the count was read after the link was reopened)."""
        now = self._source_counters()
        out = {"relocks": self.relocks}
        for k in ("ignored", "bad_frames", "signature_rejected", "same_id_events", "same_id_frames"):
            out[k] = self._totals.get(k, 0) + now.get(k, 0)
        return out

    def close(self) -> None:
        if self.src is not None:
            for k, v in self._source_counters().items():
                self._totals[k] = self._totals.get(k, 0) + v
            self.src.close()
        self.src = None
        self.outputs.detach()
        if self.spoofed:  # a new link starts without the evidence: evolution resumes with it
            self.spoofed = False
            self.emit("on_spoof", time.monotonic(), False, "link closed")

    # ------------------------------------------------------------------------------------- streams
    def _heartbeat(self, now: float) -> None:
        if now - self._last_hb_sent < 1.0 or self.src is None:
            return
        self._last_hb_sent = now
        mav = _mavlink()
        # Through the second output too: a GCS there sees component 191 alive even with no autopilot.
        self.outputs.send(self.src.conn.mav.heartbeat_encode(
            mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_ACTIVE))

    def _request_streams(self, now: float) -> None:
        """SET_MESSAGE_INTERVAL for each stream; REQUEST_DATA_STREAM follows unless all are ACKed in ~1 s."""
        mav = _mavlink()
        self._last_request = now
        self._acks = 0
        interval_us = 1e6 / self.request_hz
        for name in STREAMS:
            mid = getattr(mav, f"MAVLINK_MSG_ID_{name}")
            self.src.conn.mav.command_long_send(self.vsys, self.vcomp, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                mid, interval_us, 0, 0, 0, 0, 0)
        self._ack_deadline = now + ACK_WAIT_S

    def _check_acks(self, now: float) -> None:
        if self._ack_deadline is None or now < self._ack_deadline:
            return
        self._ack_deadline = None
        self._request_health_and_facts()
        why = ("link.stream_hz" if self.request_hz <= self.cfg.link.stream_hz
               else "the model's grid rate (above link.stream_hz)")
        if self._acks >= len(STREAMS):
            logger.info("streams_requested", method="SET_MESSAGE_INTERVAL", hz=round(self.request_hz, 3),
                        because=why)
            return
        mav = _mavlink()
        rate = max(1, math.ceil(self.request_hz - 1e-9))  # whole Hz, never below the model's rate
        for sid in LEGACY_STREAMS:
            self.src.conn.mav.request_data_stream_send(self.vsys, self.vcomp, getattr(mav, sid), rate, 1)
        logger.info("streams_requested", method="REQUEST_DATA_STREAM", hz=rate, acked=self._acks,
                    of=len(STREAMS), because=why)

    def _request_health_and_facts(self) -> None:
        """The health messages at HEALTH_HZ, AUTOPILOT_VERSION once, and the FACT_PARAMS."""
        mav = _mavlink()
        conn = self.src.conn.mav
        for name in HEALTH_STREAMS:
            mid = getattr(mav, f"MAVLINK_MSG_ID_{name}")
            conn.command_long_send(self.vsys, self.vcomp, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0, mid,
                                   1e6 / HEALTH_HZ, 0, 0, 0, 0, 0)
        conn.command_long_send(self.vsys, self.vcomp, mav.MAV_CMD_REQUEST_MESSAGE, 0,
                               mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)
        for name in FACT_PARAMS:
            conn.param_request_read_send(self.vsys, self.vcomp, name.encode("ascii"), -1)
        logger.debug("facts_requested", health=list(HEALTH_STREAMS), params=len(FACT_PARAMS))

    # --------------------------------------------------------------------------------------- hooks
    def on_message(self, m, now: float) -> None:
        kind = m.get_type()
        if kind == "COMMAND_ACK":
            mav = _mavlink()
            if getattr(m, "target_component", 0) not in (0, self.cfg.link.compid):
                return  # an ACK for another component's command (the GCS's, say)
            if m.command == mav.MAV_CMD_SET_MESSAGE_INTERVAL and m.result == mav.MAV_RESULT_ACCEPTED:
                self._acks += 1  # the ACK does not say which message it was for: count them
            return
        if kind not in TELEMETRY:
            return
        if self.state == "stale":
            self.state = "up"
            logger.info("link_recovered", sysid=self.vsys, stale_for_s=round(now - self._last_telemetry, 2))
            self.emit("on_recovered", now)
            self.notifier.status("telemetry back")
            self._request_streams(now)  # the autopilot may have rebooted and forgotten our intervals
        self._last_telemetry = now

    def _watch_signing(self, now: float) -> None:
        if self.src is None or self.src.signing is None:
            return
        vehicle = (self.vsys, self.vcomp) if self.state in ("up", "stale") else None
        text = self.signing_watch.update(now, self.src, vehicle, self.cfg.link.sysid,
                                         streaming=self.state == "up")
        if text is not None:
            from mdk_mav.sinks.gcs import WARNING

            self.alert(WARNING, text)

    def on_tick(self, now: float) -> None:
        if self.src is None:
            return
        self._watch_signing(now)
        self._heartbeat(now)
        self._check_acks(now)
        if self.state == "up" and self._last_telemetry is not None \
                and now - self._last_telemetry >= self.cfg.link.stale_s:
            self.state = "stale"
            self.stale_events += 1
            logger.warning("link_stale", sysid=self.vsys, silent_s=round(now - self._last_telemetry, 2))
            self.emit("on_stale", now)
            self.notifier.status("telemetry stale, twin paused")
        if self.state == "stale" and now - self._last_request > STALE_REQUEST_EVERY_S:
            self._request_streams(now)

    def reopen_due(self, now: float) -> bool:
        """A stream link (TCP, serial) silent for the heartbeat timeout is reopened; UDP just waits."""
        if (self.state == "stale" and not self.url.startswith("udp")
                and now - self._last_telemetry > self.cfg.link.heartbeat_timeout_s):
            logger.warning("link_reopen", url=self.url)
            return True
        return False
