"""MAVLink 2 signature check that changes no stream state before the signature is verified.

pymavlink 2.4.50's ``MAVLink.check_signature`` stores a frame's timestamp as its stream's newest *before*
it compares the signature. One frame claiming the vehicle's ids, signed with any wrong key and timestamp
2^48 - 2, therefore made every later frame of the real vehicle look replayed ("old timestamp"): 11,787
frames rejected until a restart in the 2026-12-23 probe, and sending it on all 256 link ids removed the need
to know the vehicle's. ``verify`` does the same checks in the safe order (MAVLink 2 signing spec:
signature, then timestamp) and ``install`` puts it in place of pymavlink's method on one connection.

Every rejection is counted by reason (``unsigned``, ``bad_signature``, ``old_timestamp``,
``stale_new_stream``) and by the (sysid, compid) the frame claims, so the daemon can tell "the vehicle's
own frames are refused (a wrong key?)" from "someone sends forged frames".
"""

from __future__ import annotations

import hashlib
import hmac
import struct
from collections import Counter

SIGNATURE_LEN = 6
NEW_STREAM_SLACK = 6000 * 1000  # a new stream may lag our timestamp by one minute (10 us units), as pymavlink
MAX_SOURCES = 64  # distinct claimed ids counted (a flood of ids must not grow the counter)


class SigningCounters:
    """Rejections since the connection opened: by reason and by claimed (sysid, compid)."""

    def __init__(self) -> None:
        self.reasons: Counter = Counter()
        self.sources: Counter = Counter()
        self.accepted = 0

    @property
    def rejected(self) -> int:
        return sum(self.reasons.values())

    def reject(self, reason: str, src: tuple[int, int] | None) -> None:
        self.reasons[reason] += 1
        if src is not None and (src in self.sources or len(self.sources) < MAX_SOURCES):
            self.sources[src] += 1


def signature_ok(secret_key: bytes, msgbuf: bytes) -> bool:
    """The frame's 6-byte signature is the first 6 bytes of sha256(key + frame up to the signature)."""
    h = hashlib.sha256()
    h.update(secret_key)
    h.update(bytes(msgbuf[:-SIGNATURE_LEN]))
    return hmac.compare_digest(h.digest()[:SIGNATURE_LEN], bytes(msgbuf[-SIGNATURE_LEN:]))


def timestamp_of(msgbuf: bytes) -> tuple[int, int]:
    """(link id, 48-bit timestamp in 10 us units) of a signed frame's signature block."""
    link_id = msgbuf[-13]
    lo, hi = struct.unpack("<IH", bytes(msgbuf[-12:-6]))
    return link_id, lo | (hi << 32)


def verify(signing, msgbuf, src_sys: int, src_comp: int) -> str | None:
    """None when the signed frame is accepted (then, and only then, its stream timestamp and our own
    timestamp move forward), else the reason it is refused. ``signing`` is pymavlink's MAVLinkSigning."""
    if not signature_ok(signing.secret_key, msgbuf):
        return "bad_signature"
    link_id, ts = timestamp_of(msgbuf)
    key = (link_id, src_sys, src_comp)
    last = signing.stream_timestamps.get(key)
    if last is not None:
        if ts <= last:
            return "old_timestamp"  # a replayed frame
    elif ts + NEW_STREAM_SLACK < signing.timestamp:
        return "stale_new_stream"
    signing.stream_timestamps[key] = ts
    signing.timestamp = max(signing.timestamp, ts)
    return None


def install(mav) -> SigningCounters:
    """Replace ``mav.check_signature`` (a pymavlink MAVLink object with signing set up) by ``verify``;
    unsigned frames are refused. Returns the counters of what is refused, by reason (the claimed ids are
    counted by the caller, from the BAD_DATA frame pymavlink returns)."""
    counters = SigningCounters()
    failed = [False]

    def check_signature(msgbuf, src_sys, src_comp) -> bool:
        why = verify(mav.signing, msgbuf, src_sys, src_comp)
        failed[0] = why is not None
        if why is None:
            counters.accepted += 1
            return True
        counters.reject(why, (src_sys, src_comp))
        return False

    def unsigned(_mav, _msgid) -> bool:
        # pymavlink asks this after a failed signature too: only a frame without one is "unsigned"
        if failed[0]:
            failed[0] = False
        else:
            counters.reject("unsigned", None)
        return False

    mav.check_signature = check_signature
    mav.signing.allow_unsigned_callback = unsigned
    return counters
