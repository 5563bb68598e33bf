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


class ScoringWatch:
    """The twin steps but gives no credibility (no C, off the ground) for ``limit_s`` of sample time (the
    vehicle's clock: a history is so many samples, whatever the link's pace): a WARNING that names
    why - autopilot clock resets (a reboot storm), stream breaks, non-finite samples, no model prediction -
    instead of MDK_CRED that is absent while MDK_EVO / LAT / ENV keep coming and the stall watch (which
    only sees missing steps) says nothing. Again every ALERT_EVERY_S while it lasts; an INFO when C is back.
    ``limit_s`` is twice what a fresh history needs before its first C (history + window + horizon)."""

    ALERT_EVERY_S = 30.0
    # counter, what it means (the log line), its short name (the 45-character STATUSTEXT)
    REASONS = (("reboots", "autopilot clock resets", "clock resets"), ("gaps", "stream gaps", "stream gaps"),
               ("rejected", "non-finite samples", "bad samples"),
               ("implausible", "implausible samples", "implausible"),
               ("out_of_order", "out-of-order messages", "late msgs"))

    def __init__(self, limit_s: float):
        self.limit_s = float(limit_s)
        self._ok: float | None = None  # the last step that scored (or was not meant to: on the ground)
        self._base: dict = {}
        self._alerted: float | None = None
        self._no_pred = 0
        self.alerts = 0

    def update(self, now: float, r, counters: dict) -> tuple[str, str] | None:
        """One step; ``counters``: the assembler's and the twin's merged. ("warning" | "info", text)."""
        scored = r.C is not None or bool(r.ground)
        if self._ok is None or scored:
            back = self._alerted is not None and scored
            self._ok, self._base, self._no_pred, self._alerted = now, dict(counters), 0, None
            if back:
                logger.info("twin_scoring_again")
                return "info", "twin scoring again"
            return None
        if r.y_hat is None or not math.isfinite(float(sum(r.y_hat))):
            self._no_pred += 1
        silent = now - self._ok
        if silent < self.limit_s or (self._alerted is not None and now - self._alerted < self.ALERT_EVERY_S):
            return None
        self._alerted = now
        self.alerts += 1
        why, short = self.reason(counters, silent)
        logger.warning("twin_not_scoring", silent_s=round(silent, 1), reason=why)
        return "warning", f"twin not scoring: {short}"[:45]

    def reason(self, counters: dict, silent: float) -> tuple[str, str]:
        """(for the log, for the STATUSTEXT)."""
        for key, what, short in self.REASONS:
            n = counters.get(key, 0) - self._base.get(key, 0)
            if n > 0:
                return f"{n} {what} in {silent:.0f} s", f"{n} {short} in {silent:.0f} s"
        if self._no_pred:
            return "no model prediction", "no prediction"
        return f"no C for {silent:.0f} s", f"no C for {silent:.0f} s"
