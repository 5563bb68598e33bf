"""The live companion daemon: MAVLink link -> state assembly -> twin -> GCS, until SIGTERM.

One thread runs the loop (the Twin's evolver fine-tunes in its own worker thread). The loop never blocks
for long: every wait is sliced so the systemd watchdog is fed, SIGTERM is honoured within ~0.1 s, and
our 1 Hz HEARTBEAT keeps going while the vehicle is silent (a udpout link only learns its peer, and
mavlink-router only routes to us, once we have sent something).

Time bases: the twin and the alert policy run on the *vehicle's* clock (time_boot_ms / time_usec of the
telemetry), so a flight streamed faster than real time (tests, bench) behaves exactly like the real
one; link staleness, heartbeats and GCS message rates run on the daemon's monotonic clock.
"""

from __future__ import annotations

import math
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

os.environ.setdefault("MAVLINK20", "1")  # ArduPilot/PX4 speak MAVLink 2; mavutil's default parser is v1

from pymavlink import mavutil  # noqa: E402

from mdk_mav import log  # noqa: E402
from mdk_mav.daemon.persist import CheckpointStore, fingerprint  # noqa: E402
from mdk_mav.daemon.sdnotify import Notifier  # noqa: E402
from mdk_mav.errors import LinkError, MdkError  # noqa: E402
from mdk_mav.sinks import gcs  # noqa: E402
from mdk_mav.sources.live import LiveSource, parse_url  # noqa: E402
from mdk_mav.state.checks import grid_rate, model_rate  # noqa: E402

logger = log.get("mdk_mav.daemon")

mavlink = mavutil.mavlink
TELEMETRY = ("ATTITUDE", "LOCAL_POSITION_NED", "SERVO_OUTPUT_RAW", "GLOBAL_POSITION_INT")
STREAM_IDS = {
    "ATTITUDE": mavlink.MAVLINK_MSG_ID_ATTITUDE,
    "LOCAL_POSITION_NED": mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    "SERVO_OUTPUT_RAW": mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW,
}
# REQUEST_DATA_STREAM groups that carry those messages on ArduPilot (EXTRA1: ATTITUDE, POSITION:
# LOCAL_POSITION_NED, RC_CHANNELS: SERVO_OUTPUT_RAW).
LEGACY_STREAMS = (mavlink.MAV_DATA_STREAM_EXTRA1, mavlink.MAV_DATA_STREAM_POSITION,
                  mavlink.MAV_DATA_STREAM_RC_CHANNELS)
ACK_WAIT_S = 1.0


# ------------------------------------------------------------------------------------------ pure helpers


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


def percentile_ms(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


# ------------------------------------------------------------------------------------------------ daemon


@dataclass
class Stats:
    steps: int = 0
    rejected: int = 0
    stale_events: int = 0
    reconnects: int = 0
    saves: int = 0
    step_errors: int = 0
    lat_ms: list = field(default_factory=list)


class Daemon:
    def __init__(self, cfg, *, model_path: str | None = None, reset: bool = False, env=None):
        from mdk_mav.twin import checkpoint

        self.cfg = cfg
        self.env = os.environ if env is None else env
        self.stop_requested = False
        # Installed first: a SIGTERM while the model loads must still end in a clean stop (exit 0).
        signal.signal(signal.SIGTERM, self.request_stop)
        signal.signal(signal.SIGINT, self.request_stop)
        parse_url(cfg.link.connect)  # a malformed URL is a config error (exit 2), not a link to retry
        if cfg.gcs.extra_output:
            parse_url(cfg.gcs.extra_output)
        # The evolver's worker thread holds the GIL between torch ops; with CPython's default 5 ms switch
        # interval each hand-back to this loop can cost up to 5 ms, several times per step. 0.2 ms keeps
        # a step's wait for the GIL well under the 2 ms budget at a few percent of fine-tune speed.
        sys.setswitchinterval(2e-4)
        self.t0 = time.monotonic()
        self.stats = Stats()
        self.notifier = Notifier(self.env)
        self.policy = gcs.AlertPolicy(cfg.gcs)

        base_path = Path(model_path) if model_path else checkpoint.default_model_path()
        self.base = checkpoint.load(base_path)  # CheckpointError: fatal, one line, exit 2
        self.store = CheckpointStore(cfg.persist.state_dir, cfg.persist.keep, fingerprint(base_path))
        if reset:
            aside = self.store.reset()
            logger.info("reset_to_base_model", moved_to=str(aside) if aside else None)
        model, loaded = self.store.load_latest(self.base)
        logger.info("model_loaded", base=str(base_path), evolved=str(loaded) if loaded else None,
                    kind=getattr(model, "kind", type(model).__name__))
        self.rate_hz = self._rate_hz(model)
        self._make_twin(model)
        self._saved_accepted = 0
        self._saver = None  # the background checkpoint save, if one runs

        self.conn = None
        self.src: LiveSource | None = None
        self.extra = None
        self.vsys: int | None = cfg.link.sysid or None
        self.vcomp = 1
        self.link_state = "down"
        self.ready_sent = False
        self._reset_link_clocks()

    # ---------------------------------------------------------------------------------------- set-up

    def _rate_hz(self, model) -> float:
        rate, _ = grid_rate(self.cfg.state.rate_hz, model_rate(model), None,
                            fallback=min(self.cfg.link.stream_hz, self.cfg.state.max_rate_hz))
        return float(rate)

    def _make_twin(self, model) -> None:
        from mdk_mav.state.assembly import StateAssembler
        from mdk_mav.twin.runtime import Twin

        self.twin = Twin(model, self.cfg)
        self.asm = StateAssembler(self.cfg.state, self.rate_hz)
        self._counted = {"accepted": 0, "rolled_back": 0, "reverted": 0}

    def _reset_stream(self, why: str) -> None:
        """A gap or reboot: nothing on either side of it may share a credibility window."""
        self.twin.reset()
        self.asm.reset()  # keeps its counters (nonfinite, out_of_order, ...) for the stats line
        self.policy.reset_episode()
        self._last_C = None
        logger.debug("stream_reset", reason=why)

    def _reset_link_clocks(self) -> None:
        now = time.monotonic()
        self._last_telemetry = None
        self._last_hb_sent = -math.inf
        self._gcs_schedule = gcs.SendSchedule(self.cfg.gcs.send_hz)
        self._last_stats = now
        self._last_stream_req = -math.inf
        self._ack_deadline = None
        self._acks = 0
        self._last_C = None
        self._last_r = None
        self._lat_since_send: list[float] = []

    def uptime(self) -> float:
        return time.monotonic() - self.t0

    # ------------------------------------------------------------------------------------------ output

    def _send(self, msg) -> None:
        for c in (self.conn, self.extra):
            if c is None:
                continue
            try:
                c.mav.send(msg)
            except OSError as e:  # a GCS side that went away must not stop the twin
                logger.debug("send_failed", error=str(e))

    def _statustexts(self, alerts) -> None:
        for sev, text in alerts:
            self._send(self.msgs.statustext(sev, text))
            emit = logger.warning if sev <= gcs.WARNING else logger.info
            emit("alert", severity=sev, text=gcs.PREFIX + text)
            self.notifier.status(text)

    def _heartbeat(self, now: float) -> None:
        if now - self._last_hb_sent < 1.0 or self.conn is None:
            return
        self._last_hb_sent = now
        # The second output gets it too: a GCS there sees component 191 alive even with no autopilot.
        hb = self.conn.mav.heartbeat_encode(mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                                            mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE)
        self._send(hb)

    def _set_ids(self, sysid: int) -> None:
        compid = self.cfg.link.compid
        self.msgs = gcs.TwinMessages(self.conn.mav, sysid, compid)
        if self.extra is not None:
            self.extra.mav.srcSystem = sysid
            self.extra.mav.srcComponent = compid

    # -------------------------------------------------------------------------------------------- link

    def _sleep(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while not self.stop_requested and time.monotonic() < end:
            self.notifier.watchdog()
            time.sleep(min(0.1, max(0.0, end - time.monotonic())))

    def _close(self) -> None:
        if self.src is not None:
            self.src.close()
        self.src = None
        self.conn = None

    def _open_extra(self) -> None:
        url = self.cfg.gcs.extra_output
        if not url or self.extra is not None:
            return
        try:
            self.extra = mavutil.mavlink_connection(url, source_system=self.vsys or 1,
                                                    source_component=self.cfg.link.compid)
        except Exception as e:
            logger.warning("extra_output_error", url=url, error=describe_link_error(url, e))
            self.extra = None

    def connect(self) -> bool:
        """Open the link and lock onto the autopilot; retried with backoff by the caller."""
        url = self.cfg.link.connect
        logger.info("link_connecting", url=url)
        self.link_state = "connecting"
        try:
            self.src = LiveSource(url, sysid=self.vsys or 0,
                                  heartbeat_timeout_s=self.cfg.link.heartbeat_timeout_s,
                                  source_system=self.vsys or 1,
                                  source_component=self.cfg.link.compid)
        except LinkError as e:  # serial device missing, UDP port in use, host unreachable ...
            self._close()
            logger.error("link_error", url=url, error=str(e))
            self.notifier.status(str(e))
            return False
        self.conn = self.src.conn
        self._open_extra()
        self._set_ids(self.vsys or 1)
        self._reset_link_clocks()
        hb = self._wait_heartbeat()
        if hb is None:
            self._close()
            return False
        self.vsys, self.vcomp = hb
        self._set_ids(self.vsys)
        self.link_state = "up"
        logger.info("link_up", url=url, sysid=self.vsys, compid=self.vcomp,
                    autopilot=self.src.autopilot, vehicle_type=self.src.vehicle_type)
        self._request_streams(time.monotonic())
        if not self.ready_sent:
            self.ready_sent = True
            self.notifier.ready(f"link up: vehicle {self.vsys}")
            self._statustexts(self.policy.on_start(self.uptime()))
        else:
            self.notifier.status(f"link up: vehicle {self.vsys}")
        self._last_telemetry = time.monotonic()  # a fresh link gets stale_s to deliver telemetry
        return True

    def _wait_heartbeat(self):
        self.link_state = "waiting_heartbeat"
        deadline = time.monotonic() + self.cfg.link.heartbeat_timeout_s
        while not self.stop_requested and time.monotonic() < deadline:
            now = time.monotonic()
            self._heartbeat(now)
            self.notifier.watchdog(now)
            try:
                # Short slices: our heartbeat must go out while we wait (a udpout peer or mavlink-router
                # only learns where we are from it), and the watchdog must be fed.
                return self.src.wait_heartbeat(timeout=0.1)
            except LinkError:
                continue
        if not self.stop_requested:
            logger.warning("no_heartbeat", url=self.cfg.link.connect,
                           waited_s=self.cfg.link.heartbeat_timeout_s, sysid=self.vsys or "any")
            self.notifier.status(f"no autopilot heartbeat on {self.cfg.link.connect}")
        return None

    def _request_streams(self, now: float) -> None:
        """SET_MESSAGE_INTERVAL for each stream; REQUEST_DATA_STREAM follows unless all are ACKed in ~1 s."""
        self._last_stream_req = now
        self._acks = 0
        interval_us = 1e6 / self.cfg.link.stream_hz
        for mid in STREAM_IDS.values():
            self.conn.mav.command_long_send(self.vsys, self.vcomp, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                            mid, interval_us, 0, 0, 0, 0, 0)
        self._ack_deadline = now + ACK_WAIT_S

    def _check_ack_deadline(self, now: float) -> None:
        if self._ack_deadline is None or now < self._ack_deadline:
            return
        self._ack_deadline = None
        if self._acks >= len(STREAM_IDS):
            logger.info("streams_requested", method="SET_MESSAGE_INTERVAL", hz=self.cfg.link.stream_hz)
            return
        rate = max(1, int(round(self.cfg.link.stream_hz)))
        for sid in LEGACY_STREAMS:
            self.conn.mav.request_data_stream_send(self.vsys, self.vcomp, sid, rate, 1)
        logger.info("streams_requested", method="REQUEST_DATA_STREAM", hz=rate,
                    acked=self._acks, of=len(STREAM_IDS))

    # -------------------------------------------------------------------------------------------- loop

    def _handle(self, m, now: float) -> None:
        if m.get_srcSystem() != self.vsys:
            return
        kind = m.get_type()
        if kind == "COMMAND_ACK":
            if getattr(m, "target_component", 0) not in (0, self.cfg.link.compid):
                return  # an ACK for another component's command (the GCS's, say)
            if m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL and m.result == mavlink.MAV_RESULT_ACCEPTED:
                self._acks += 1  # the ACK does not say which message it was for: count them
            return
        if kind not in TELEMETRY:
            return
        if self.link_state == "stale":
            self.link_state = "up"
            logger.info("link_recovered", sysid=self.vsys, stale_for_s=round(now - self._last_telemetry, 2))
            self._statustexts(self.policy.on_link(self.uptime(), "recovered"))
            self.notifier.status("telemetry back")
            self._request_streams(now)  # the autopilot may have rebooted and forgotten our intervals
        self._last_telemetry = now
        # The assembler puts samples on the autopilot's own clock (anchored to this receive time once, and
        # again after a reboot), so link jitter and a faster-than-real-time stream do not distort dynamics.
        for s in self.asm.push(time.time(), m):
            self._step(s)

    def _step(self, s) -> None:
        t0 = time.perf_counter()
        try:
            r = self.twin.step(s.t, s.x, s.new_segment)
        except Exception as e:  # e.g. a fine-tune that failed in the worker, re-raised here by poll()
            # The twin starts over on the next sample; the link, the GCS output and earlier
            # evolutions survive. Logged a few times, then counted only, so a persistent fault
            # cannot flood the journal.
            self.stats.step_errors += 1
            if self.stats.step_errors <= 5:
                logger.error("twin_step_failed", error=f"{type(e).__name__}: {e}",
                             count=self.stats.step_errors)
            self.twin.reset()
            return
        lat = (time.perf_counter() - t0) * 1e3
        self.stats.steps += 1
        self.stats.lat_ms.append(lat)
        if len(self.stats.lat_ms) > 20000:
            del self.stats.lat_ms[:10000]
        self._lat_since_send.append(lat)
        self._last_r = r
        self._last_C = r.C
        event = self._evolution_event()
        self._statustexts(self.policy.update(s.t, r.C, event))
        self._maybe_save()

    def _evolution_event(self) -> str | None:
        c = self.twin.counters
        event = None
        for k in ("accepted", "rolled_back", "reverted"):
            if c.get(k, 0) > self._counted[k]:
                self._counted[k] = c.get(k, 0)
                event = k
        return event

    def _maybe_save(self, force: bool = False) -> None:
        """Save the evolved twin every persist.save_every accepted evolutions, in a thread: serializing and
        fsyncing a checkpoint takes 7-20 ms, a whole sample period at 50 Hz, and the model object is never
        written after it is swapped in (evolutions make new ones), so the thread can read it as it is.
        ``force`` (shutdown) waits for a running save and saves in the caller."""
        saver = self._saver
        if saver is not None:
            if not force and saver.is_alive():
                return
            saver.join()
            self._saver = None
        acc = self.twin.counters.get("accepted", 0)
        new = acc - self._saved_accepted
        if new <= 0 or (not force and new < self.cfg.persist.save_every):
            return
        model, prev = self.twin.model, self._saved_accepted
        self._saved_accepted = acc
        if force:
            self._save(model, acc, prev)
            return
        self._saver = threading.Thread(target=self._save, args=(model, acc, prev), name="mdk-save",
                                       daemon=True)
        self._saver.start()

    def _save(self, model, acc: int, prev: int) -> None:
        try:
            p = self.store.save(model, {"evolved_accepted": acc})
        except (OSError, MdkError) as e:
            logger.error("checkpoint_save_failed", error=str(e))
            self._saved_accepted = min(self._saved_accepted, prev)  # try again at the next check
            return
        if p is not None:
            self.stats.saves += 1
            logger.info("checkpoint_saved", path=str(p), accepted=acc)

    def _send_gcs(self, now: float) -> None:
        if not self._gcs_schedule.due(now):
            return
        r = self._last_r
        if r is None or self.link_state != "up":
            return
        lat = max(self._lat_since_send) if self._lat_since_send else None
        self._lat_since_send = []
        for m in self.msgs.named_values(gcs.boot_ms(self.uptime()), r.C, r.error, r.seq,
                                        self.twin.counters.get("accepted", 0), lat, r.error_h):
            self._send(m)

    def _check_stale(self, now: float) -> None:
        if self.link_state != "up" or self._last_telemetry is None:
            return
        if now - self._last_telemetry < self.cfg.link.stale_s:
            return
        self.link_state = "stale"
        self.stats.stale_events += 1
        logger.warning("link_stale", sysid=self.vsys, silent_s=round(now - self._last_telemetry, 2))
        self._reset_stream("telemetry stale")
        self._last_r = None
        self._statustexts(self.policy.on_link(self.uptime(), "stale"))
        self.notifier.status("telemetry stale, twin paused")

    def _log_stats(self, now: float, final: bool = False) -> None:
        every = self.cfg.log.stats_every_s
        if not final and (every <= 0 or now - self._last_stats < every):
            return
        self._last_stats = now
        c = self.twin.counters
        lat = self.stats.lat_ms[-5000:]
        C = self._last_C
        a = self.asm.counters
        logger.info("stats", link=self.link_state, steps=self.stats.steps, rejected=a.get("implausible", 0),
                    twin_rejected=c.get("rejected", 0), nonfinite_msgs=a.get("nonfinite", 0),
                    out_of_order_msgs=a.get("out_of_order", 0), segments=a.get("segments", 0),
                    C=None if C is None else round(float(C), 4),
                    triggers=c.get("triggers", 0), accepted=c.get("accepted", 0),
                    rolled_back=c.get("rolled_back", 0), stale_events=self.stats.stale_events,
                    saves=self.stats.saves, step_errors=self.stats.step_errors,
                    p50_ms=percentile_ms(lat, 50), p99_ms=percentile_ms(lat, 99),
                    uptime_s=round(self.uptime(), 1))
        if C is not None:
            self.notifier.status(f"{self.link_state}: C={float(C):.3f} evolutions={c.get('accepted', 0)}")

    def _loop_once(self) -> bool:
        """One receive + periodic work; False when the link must be reopened."""
        now = time.monotonic()
        self._heartbeat(now)
        self.notifier.watchdog(now)
        self._check_ack_deadline(now)
        try:
            r = self.src.recv(timeout=0.05)  # the locked vehicle's messages only
        except LinkError as e:  # a serial device unplugged, a TCP peer gone
            logger.error("link_error", url=self.cfg.link.connect, error=str(e))
            return False
        now = time.monotonic()
        if r is not None:
            self._handle(r[1], now)
        self._check_stale(now)
        self._send_gcs(now)
        self._log_stats(now)
        if (self.link_state == "stale" and now - self._last_stream_req > 5.0):
            self._request_streams(now)
        # A stream link (TCP, serial) silent for the heartbeat timeout is reopened; UDP just waits.
        url = self.cfg.link.connect
        if (self.link_state == "stale" and not url.startswith("udp")
                and now - self._last_telemetry > self.cfg.link.heartbeat_timeout_s):
            logger.warning("link_reopen", url=url)
            return False
        return True

    def request_stop(self, *_args) -> None:
        self.stop_requested = True

    def run(self) -> int:
        back = Backoff(*self.cfg.link.retry_backoff_s)
        try:
            while not self.stop_requested:
                if self.conn is None:
                    if not self.connect():
                        if self.stop_requested:
                            break
                        self.stats.reconnects += 1
                        d = back.next()
                        logger.info("link_retry", in_s=d)
                        self._sleep(d)
                        continue
                    back.reset()
                if not self._loop_once():
                    self._close()
                    if self.link_state in ("up", "stale"):
                        self._reset_stream("link reopened")
                    self.link_state = "down"
                    self._sleep(back.next())
        finally:
            self.shutdown()
        return 0

    def shutdown(self) -> None:
        self.notifier.stopping("stopping")
        try:
            self.twin.close(timeout=10.0)  # let a running fine-tune finish and swap in, so it is saved
            self._evolution_event()
        except Exception as e:  # a failed fine-tune must not cost the save of earlier evolutions
            logger.warning("evolution_wait_failed", error=str(e))
        self._maybe_save(force=True)
        self._log_stats(time.monotonic(), final=True)
        logger.info("stopped", uptime_s=round(self.uptime(), 1))
        self._close()
        if self.extra is not None:
            try:
                self.extra.close()
            except Exception:
                pass
        self.notifier.close()


def main(cfg, *, model_path=None, reset=False) -> int:
    d = Daemon(cfg, model_path=model_path, reset=reset)
    rc = d.run()
    sys.stderr.flush()
    return rc
