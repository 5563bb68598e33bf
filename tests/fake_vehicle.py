"""A real MAVLink peer that plays a tlog as the vehicle, for end-to-end tests of `mdk-mav run`.

    python tests/fake_vehicle.py FLIGHT.tlog --connect udpout:127.0.0.1:14550 --speed 4 \
        [--pause-at 10 --pause-for 5] [--no-ack] [--forward udpout:127.0.0.1:14560 ...] [--sysid 1]
        [--signing-key FILE] [--servo-until S]

* streams the vehicle's frames (original bytes: sysid, compid, sequence numbers as recorded) at ``speed``
  times the recorded pace; other systems' frames (the recording GCS) are left out;
* sends its own HEARTBEAT (quadrotor, ArduPilot) at 1 Hz wall time, also while paused, so a pause is a
  telemetry drop, not a vanished vehicle;
* answers COMMAND_LONG MAV_CMD_SET_MESSAGE_INTERVAL with COMMAND_ACK (ACCEPTED), unless ``--no-ack``
  (an autopilot that ignores it; REQUEST_DATA_STREAM is then expected);
* ``--forward URL`` (repeatable) plays mavlink-router: every frame it sends and every frame it receives
  from the companion is copied to each URL (where a GCS listens);
* ``--signing-key FILE`` (mdk_mav's key file format) signs every frame it sends (re-encoded, so sequence
  numbers are its own) and counts the frames it receives with a good signature (``signed_in`` in ``done``);
* ``--servo-until S`` stops SERVO_OUTPUT_RAW from tlog second S on (a stream that dies, the rest goes on);
* prints one JSON line per event on stdout (``started``, ``command``, ``request_data_stream``, ``paused``,
  ``resumed``, ``done``) so a test can check what the companion asked for.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

mavlink = mavutil.mavlink


def emit(event: str, **kw) -> None:
    print(json.dumps({"event": event, **kw}), flush=True)


class Hooks:
    """In-process use (daemonkit.VehicleThread): where events go, when to stop, and a callback after each
    frame of the tlog is sent (an attacker that answers every real ATTITUDE)."""

    def __init__(self, events: list | None = None, on_frame=None):
        self.events = events
        self.on_frame = on_frame  # on_frame(msg, sent_bytes) after each recorded frame goes out
        self.send = None  # set by main(): send bytes through the vehicle's own socket
        self.stop = False

    def emit(self, event: str, **kw) -> None:
        if self.events is None:
            emit(event, **kw)
        else:
            self.events.append({"event": event, "wall": time.time(), **kw})


def load_frames(path: str, sysid: int) -> tuple[int, list[tuple[float, bytes, object]]]:
    """(vehicle sysid, [(tlog time, frame bytes, message)]) for the vehicle's own frames."""
    src = mavutil.mavlink_connection(path, dialect="ardupilotmega")
    frames = []
    while True:
        m = src.recv_match()
        if m is None:
            break
        if m.get_type() == "BAD_DATA":
            continue
        if sysid == 0 and m.get_type() == "HEARTBEAT" and m.autopilot != mavlink.MAV_AUTOPILOT_INVALID \
                and m.type != mavlink.MAV_TYPE_GCS:
            sysid = m.get_srcSystem()
        if sysid and m.get_srcSystem() == sysid:
            frames.append((m._timestamp, bytes(m.get_msgbuf()), m))
    src.close()
    if not frames:
        raise SystemExit(f"fake_vehicle: no vehicle frames in {path}")
    return sysid, frames


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser()
    p.add_argument("tlog")
    p.add_argument("--connect", required=True)
    p.add_argument("--speed", type=float, default=1.0)
    p.add_argument("--sysid", type=int, default=0)
    p.add_argument("--start-at", type=float, default=0.0, help="play from this tlog second (from its start)")
    p.add_argument("--end-at", type=float, default=None, help="stop at this tlog second")
    p.add_argument("--pause-at", type=float, default=None, help="tlog seconds from start")
    p.add_argument("--pause-for", type=float, default=0.0, help="wall seconds of silence")
    p.add_argument("--no-ack", action="store_true")
    p.add_argument("--mark-at", type=float, default=None,
                   help="print a 'mark' event with the wall time (time.time) when tlog second S is sent")
    p.add_argument("--forward", action="append", default=[])
    p.add_argument("--start-delay", type=float, default=0.0, help="heartbeats only, this long, first")
    p.add_argument("--linger", type=float, default=0.0, help="keep heartbeats going this long after the end")
    p.add_argument("--signing-key", default=None)
    p.add_argument("--servo-until", type=float, default=None)
    p.add_argument("--mav-type", type=int, default=mavlink.MAV_TYPE_QUADROTOR,
                   help="HEARTBEAT type of our own 1 Hz heartbeat (13 = hexarotor)")
    return p


def main(argv=None, hooks: Hooks | None = None) -> int:
    a = parser().parse_args(argv)
    hooks = hooks or Hooks()
    emit = hooks.emit  # this run's events go where the hooks say (printed, or a list)

    sysid, frames = load_frames(a.tlog, a.sysid)
    t_log0 = frames[0][0]
    end = float("inf") if a.end_at is None else a.end_at
    frames = [(t, b, m) for t, b, m in frames if a.start_at <= t - t_log0 <= end
              and not (a.servo_until is not None and t - t_log0 >= a.servo_until
                       and m.get_type() == "SERVO_OUTPUT_RAW")]
    if not frames:
        raise SystemExit("fake_vehicle: nothing between --start-at and --end-at")
    conn = mavutil.mavlink_connection(a.connect, source_system=sysid, source_component=1)
    fwd = [mavutil.mavlink_connection(url, source_system=sysid, source_component=1) for url in a.forward]
    signed_in = [0]
    if a.signing_key:
        from mdk_mav.sources.live import read_signing_key

        conn.setup_signing(read_signing_key(a.signing_key), sign_outgoing=True,
                           allow_unsigned_callback=lambda _mav, _msgid: False)
    emit("started", sysid=sysid, frames=len(frames), duration_s=frames[-1][0] - frames[0][0])

    def write(buf: bytes) -> None:
        conn.write(buf)
        for f in fwd:
            f.write(buf)

    hooks.send = write  # an in-process attacker behind the same socket (one address: mavlink-router)

    last_hb = [-1e9]

    def service(now: float) -> None:
        if now - last_hb[0] >= 1.0:
            last_hb[0] = now
            hb = conn.mav.heartbeat_encode(a.mav_type, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                           mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0,
                                           mavlink.MAV_STATE_ACTIVE)
            write(hb.pack(conn.mav))
        while True:
            m = conn.recv_match(blocking=False)
            if m is None:
                return
            if m.get_type() == "BAD_DATA":
                continue
            if getattr(m, "_signed", False):
                signed_in[0] += 1
            for f in fwd:
                f.write(bytes(m.get_msgbuf()))
            if m.get_type() == "COMMAND_LONG" and m.target_system == sysid:
                emit("command", command=int(m.command), param1=m.param1, param2=m.param2,
                     src=[m.get_srcSystem(), m.get_srcComponent()])
                if not a.no_ack:
                    ack = conn.mav.command_ack_encode(m.command, mavlink.MAV_RESULT_ACCEPTED, 0, 0,
                                                      m.get_srcSystem(), m.get_srcComponent())
                    write(ack.pack(conn.mav))
            elif m.get_type() == "REQUEST_DATA_STREAM":
                emit("request_data_stream", stream=int(m.req_stream_id), rate=int(m.req_message_rate))

    def idle(seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end and not hooks.stop:
            service(time.monotonic())
            time.sleep(0.01)

    if a.start_delay:
        idle(a.start_delay)
    t_first = t_log0  # --pause-at / --mark-at count from the start of the log, like --start-at
    wall0 = time.monotonic() - (frames[0][0] - t_first) / a.speed
    paused = False
    marked = False
    for t, buf, msg in frames:
        if hooks.stop:
            break
        if a.signing_key:
            buf = msg.pack(conn.mav)  # re-encoded with our sequence numbers, signed
        rel = t - t_first
        if a.mark_at is not None and not marked and rel >= a.mark_at:
            marked = True
            emit("mark", at_s=rel, wall=time.time())
        if a.pause_at is not None and not paused and rel >= a.pause_at:
            paused = True
            emit("paused", at_s=rel, for_s=a.pause_for)
            idle(a.pause_for)
            emit("resumed")
            wall0 += a.pause_for
        due = wall0 + rel / a.speed
        while True:
            now = time.monotonic()
            service(now)
            if now >= due:
                break
            time.sleep(min(0.005, due - now))
        write(buf)
        if hooks.on_frame is not None:
            hooks.on_frame(msg, buf)
    emit("done", signed_in=signed_in[0])
    if a.linger:
        idle(a.linger)
    conn.close()
    for f in fwd:
        f.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
