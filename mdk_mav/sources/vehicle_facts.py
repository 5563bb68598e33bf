"""What a MAVLink stream says about the vehicle itself (tlog or live link), for ``state.identity``.

An onboard log keeps its parameters and messages in :class:`~mdk_mav.sources.onboard.OnboardLog`
(``params``, ``vehicle``, ``health["msg"]``); a MAVLink stream carries the same facts in four messages of
the locked autopilot, which :class:`VehicleFacts` collects:

* HEARTBEAT: ``type`` (MAV_TYPE) and ``autopilot`` (MAV_AUTOPILOT);
* AUTOPILOT_VERSION: firmware version and git hash, board version, vendor / product id and the board's
  unique id (``uid``, or ``uid2`` on newer firmware) - sent when a GCS asks for it (MAV_CMD_REQUEST_MESSAGE
  148), which Mission Planner and QGroundControl do at connection;
* PARAM_VALUE: the parameters a GCS downloaded (all of them, on connection, in the shared tlogs);
* STATUSTEXT: the firmware's boot lines ("ArduCopter V4.5.5 (142aece2)", "Frame: QUAD/PLUS", the board
  line "CUAVv5Nano 001A002F 30395113 33333539").

Live, the daemon pushes every message of the locked vehicle (``push``); for a tlog :func:`tlog_facts`
reads only those four message types (the fast walk of :mod:`.tlog_scan` when it can promise pymavlink's
frames, else pymavlink itself). Nothing here interprets the facts: :mod:`mdk_mav.state.identity` does.
"""

from __future__ import annotations

from pathlib import Path

HEARTBEAT, PARAM_VALUE, AUTOPILOT_VERSION, STATUSTEXT = 0, 22, 148, 253
MAV_AUTOPILOT = {3: "ARDUPILOTMEGA", 12: "PX4"}
_INVALID = 8  # MAV_AUTOPILOT_INVALID: a GCS, gimbal or companion heartbeat says nothing about the vehicle


def firmware_version(word: int) -> str | None:
    """AUTOPILOT_VERSION.flight_sw_version (major << 24 | minor << 16 | patch << 8 | type) -> "4.5.5"."""
    word = int(word)
    if not word:
        return None
    return f"{(word >> 24) & 0xFF}.{(word >> 16) & 0xFF}.{(word >> 8) & 0xFF}"


def _chars(values) -> str:
    """A uint8 array of ASCII (flight_custom_version, uid2) -> text, NULs dropped."""
    return "".join(chr(int(v)) for v in values if 32 <= int(v) < 127)


class VehicleFacts:
    """Parameters, heartbeat, version and status texts of one vehicle, as OnboardLog keeps them."""

    def __init__(self, sysid: int = 0) -> None:
        self.sysid = int(sysid)  # 0: the first autopilot heartbeat's system
        self.params: dict[str, float] = {}
        self.vehicle: dict = {}
        self.msgs: list[str] = []

    def push(self, msg) -> None:
        """One pymavlink message (any type; the four above are kept, from the locked system only)."""
        mid = msg.get_msgId()
        if mid not in (HEARTBEAT, PARAM_VALUE, AUTOPILOT_VERSION, STATUSTEXT):
            return
        src = msg.get_srcSystem()
        if mid == HEARTBEAT:
            if msg.autopilot == _INVALID or (self.sysid and src != self.sysid):
                return
            self.sysid = self.sysid or src
            self.heartbeat(msg.type, msg.autopilot)
        elif self.sysid and src == self.sysid:
            if mid == PARAM_VALUE:
                self.param(msg.param_id, msg.param_value)
            elif mid == STATUSTEXT:
                self.text(msg.text)
            else:
                self.version(msg.flight_sw_version, msg.flight_custom_version, msg.board_version,
                             msg.vendor_id, msg.product_id, msg.uid, getattr(msg, "uid2", ()))

    def heartbeat(self, mav_type: int, autopilot: int) -> None:
        self.vehicle.setdefault("mav_type", int(mav_type))
        self.vehicle.setdefault("autopilot", MAV_AUTOPILOT.get(int(autopilot), f"MAV_AUTOPILOT {autopilot}"))
        self.vehicle.setdefault("sysid", self.sysid)

    def param(self, name, value) -> None:
        name = name.decode("ascii", "replace") if isinstance(name, bytes) else str(name)
        self.params[name.rstrip("\x00")] = float(value)

    def text(self, text) -> None:
        text = text.decode("ascii", "replace") if isinstance(text, bytes) else str(text)
        text = text.rstrip("\x00").strip()
        if text and text not in self.msgs:  # firmware repeats its boot lines on each GCS connection
            self.msgs.append(text)

    def version(self, sw: int, custom, board: int, vendor: int, product: int, uid: int, uid2=()) -> None:
        v = self.vehicle
        v["version"] = firmware_version(sw)
        v["git"] = _chars(custom) or None
        v["board_version"] = int(board) or None
        v["vendor_product"] = f"{int(vendor):04x}:{int(product):04x}" if vendor or product else None
        u2 = _chars(uid2)
        v["uid"] = u2 or (f"{int(uid):016x}" if int(uid) else None)


def tlog_facts(path: str | Path, sysid: int = 0) -> VehicleFacts:
    """The facts of the vehicle ``sysid`` (0: the first autopilot) in a tlog."""
    from mdk_mav.sources import tlog_scan, tlog_tiled

    facts = VehicleFacts(sysid)
    try:
        w = tlog_tiled.walk_file(path)  # kept by the assembly's walk: no second read of the file
    except tlog_scan.Unsupported:
        w = None
    if w is None:
        from pymavlink import mavutil

        conn = mavutil.mavlink_connection(str(path))
        try:
            while (m := conn.recv_match(type=["HEARTBEAT", "PARAM_VALUE", "AUTOPILOT_VERSION",
                                             "STATUSTEXT"])) is not None:
                facts.push(m)
        finally:
            conn.close()
        return facts
    import numpy as np

    names = {HEARTBEAT: ["type", "autopilot"], PARAM_VALUE: ["param_id", "param_value"],
             STATUSTEXT: ["text"],
             AUTOPILOT_VERSION: ["flight_sw_version", "flight_custom_version", "board_version", "vendor_id",
                                 "product_id", "uid", "uid2"]}
    rows = np.flatnonzero(np.isin(w.mid, list(names)))
    cols = {}
    for mid, fl in names.items():
        r = rows[w.mid[rows] == mid]
        if len(r):
            cols[mid] = (r, tlog_scan.fields(w, mid, fl, r))
    order = sorted((int(i), mid, j) for mid, (r, _) in cols.items() for j, i in enumerate(r.tolist()))
    for i, mid, j in order:
        src = int(w.src[i]) >> 8
        c = cols[mid][1]
        if mid == HEARTBEAT:
            if int(c["autopilot"][j]) == _INVALID or (facts.sysid and src != facts.sysid):
                continue
            facts.sysid = facts.sysid or src
            facts.heartbeat(int(c["type"][j]), int(c["autopilot"][j]))
        elif facts.sysid and src == facts.sysid:
            if mid == PARAM_VALUE:
                facts.param(c["param_id"][j], c["param_value"][j])
            elif mid == STATUSTEXT:
                facts.text(c["text"][j])
            else:
                facts.version(*(c[k][j] for k in names[AUTOPILOT_VERSION]))
    return facts
