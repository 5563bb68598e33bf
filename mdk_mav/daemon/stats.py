"""The periodic ``stats`` line (and systemd STATUS) with the step latency percentiles."""

from __future__ import annotations

import numpy as np

from mdk_mav import log
from mdk_mav.daemon.part import Part

logger = log.get("mdk_mav.daemon")

LAT_KEEP = 20000  # step latencies kept (the line reports the last LAT_WINDOW)
LAT_WINDOW = 5000


def percentile_ms(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


class Stats(Part):
    """Owns the step count, the recent step latencies, the last C and the clock of the last line; reads
    the other parts' counters (link state and stale events, assembler and twin counters, step errors,
    saves) when it writes one."""

    def __init__(self, cfg, link, stage, saver, notifier, uptime):
        self.every = float(cfg.log.stats_every_s)
        self.link, self.stage, self.saver = link, stage, saver
        self.notifier = notifier
        self.uptime = uptime
        self.steps = 0
        self.lat_ms: list[float] = []
        self.last_C = None
        self._last_line: float | None = None

    def on_step(self, sample, r, lat_ms: float, now: float) -> None:
        self.steps += 1
        self.lat_ms.append(lat_ms)
        if len(self.lat_ms) > LAT_KEEP:
            del self.lat_ms[: LAT_KEEP // 2]
        self.last_C = r.C

    def on_reset(self, why: str) -> None:
        self.last_C = None

    def on_tick(self, now: float) -> None:
        if self._last_line is None:
            self._last_line = now  # the first line comes one period after the loop starts
        if self.every > 0 and now - self._last_line >= self.every:
            self.line(now)

    def line(self, now: float) -> None:
        self._last_line = now
        c = self.stage.twin.counters
        a = self.stage.asm.counters
        lat = self.lat_ms[-LAT_WINDOW:]
        C = self.last_C
        logger.info("stats", link=self.link.state, steps=self.steps, rejected=a.get("implausible", 0),
                    twin_rejected=c.get("rejected", 0), nonfinite_msgs=a.get("nonfinite", 0),
                    out_of_order_msgs=a.get("out_of_order", 0), segments=a.get("segments", 0),
                    reboots=a.get("reboots", 0), not_scoring_alerts=self.stage.scoring.alerts,
                    C=None if C is None else round(float(C), 4),
                    triggers=c.get("triggers", 0), accepted=c.get("accepted", 0),
                    rolled_back=c.get("rolled_back", 0), stale_events=self.link.stale_events,
                    saves=self.saver.saves, saves_held=self.saver.held,
                    save_failures=self.saver.save_failures, step_errors=self.stage.step_errors,
                    **self.link.counters,
                    p50_ms=percentile_ms(lat, 50), p99_ms=percentile_ms(lat, 99),
                    uptime_s=round(self.uptime(), 1))
        if C is not None:
            self.notifier.status(f"{self.link.state}: C={float(C):.3f} evolutions={c.get('accepted', 0)}")
