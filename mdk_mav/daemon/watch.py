"""Watches that turn a silent failure into a line the operator sees (issue 23): MAVLink signing refusing
frames (``SigningWatch``), and more below. Each owns its clocks and counters and returns the STATUSTEXT
to send, if any; the part that holds it sends it (daemon/link.py, stage.py)."""

from __future__ import annotations

import math

from mdk_mav import log

logger = log.get("mdk_mav.daemon")


class SigningWatch:
    """Says when MAVLink signing refuses frames: a log line and a WARNING STATUSTEXT naming "signature
    rejected", at most every ALERT_EVERY_S while it goes on. Whose frames: those that claim the vehicle's
    ids (or link.sysid's) while its telemetry does not arrive are the vehicle's own (a wrong or missing key
    on the vehicle); otherwise a sender is forging or replaying frames."""

    ALERT_EVERY_S = 30.0
    LOG_EVERY_S = 10.0

    def __init__(self) -> None:
        self._seen = 0  # rejections already reported (of the current LiveSource)
        self._src = None
        self._alerted = -math.inf
        self._logged = -math.inf
        self.alerts = 0

    def update(self, now: float, src, vehicle: tuple[int, int] | None, want_sysid: int,
               streaming: bool) -> str | None:
        """The STATUSTEXT to send now, if any."""
        if src is not self._src:
            self._src, self._seen = src, 0
        n = src.signature_rejected
        if n <= self._seen or now - self._logged < min(self.LOG_EVERY_S, self.ALERT_EVERY_S):
            return None
        new, self._seen = n - self._seen, n
        self._logged = now
        top = src.rejected_ids.most_common(1)
        ids = top[0][0] if top else None
        own = ids is not None and (ids == vehicle or (want_sysid and ids[0] == want_sysid)
                                   or (vehicle is None and not want_sysid))
        whose = "the vehicle's own frames (wrong or no key on the vehicle?)" if own and not streaming else \
            "forged or replayed frames"
        logger.warning("signature_rejected", frames=new, total=n, claimed=list(ids) if ids else None,
                       reasons=dict(src.signing.reasons), what=whose)
        if now - self._alerted < self.ALERT_EVERY_S:
            return None
        self._alerted = now
        self.alerts += 1
        who = f" as {ids[0]}:{ids[1]}" if ids else ""
        return (f"signature rejected: vehicle{who}, key?" if own and not streaming
                else f"signature rejected: {new} frames{who}")
