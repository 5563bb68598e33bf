"""The twin stage: the vehicle's telemetry -> state assembly -> one twin step per grid sample.

The assembler puts samples on the autopilot's own clock (anchored to the receive time once, and again
after a reboot), so link jitter and a faster-than-real-time stream do not distort the dynamics; the twin
and the alert policy therefore run on the vehicle's clock, the rest of the daemon on its monotonic one.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from mdk_mav import log
from mdk_mav.daemon.link import TELEMETRY
from mdk_mav.daemon.part import Part
from mdk_mav.errors import CheckpointError
from mdk_mav.state.checks import grid_rate, model_rate

logger = log.get("mdk_mav.daemon")

MAX_ERRORS_LOGGED = 5


class FrameMismatch(CheckpointError):
    """The live link's states have another number of motors than the model was built for."""


def rate_hz(cfg, model) -> float:
    """The sample grid: state.rate_hz, else the model's own rate, else what we ask the autopilot for."""
    rate, _ = grid_rate(cfg.state.rate_hz, model_rate(model), None,
                        fallback=min(cfg.link.stream_hz, cfg.state.max_rate_hz))
    return float(rate)


class TwinStage(Part):
    """Owns the StateAssembler, the Twin and the count of failed steps; hands every step's result to the
    other parts through ``emit("on_step", sample, result, latency_ms, now)``."""

    def __init__(self, cfg, model, emit: Callable[..., None], model_name: str = ""):
        from mdk_mav.state.assembly import StateAssembler
        from mdk_mav.twin.runtime import Twin

        self.rate_hz = rate_hz(cfg, model)
        self.twin = Twin(model, cfg)
        self.asm = StateAssembler(cfg.state, self.rate_hz)
        self.emit = emit
        self.step_errors = 0
        self.model_name = str(model_name)  # the checkpoint's path, for the frame-mismatch line
        self.motor_channels = list(cfg.state.motor_channels)

    def on_message(self, m, now: float) -> None:
        if m.get_type() not in TELEMETRY:
            return
        for s in self.asm.push(time.time(), m):
            self.step(s, now)

    def check_frame(self, x) -> None:
        """The link's frame must be the model's: a model for 4 motors cannot score a hexa. Fatal, not a
        failed step (those are retried and then only counted): the error is logged once and raised, the
        CLI prints it and exits 2, and systemd's start limit ends the restarts - never a silent loop."""
        from mdk_mav.twin import checkpoint

        n = len(x) - 6  # mdk_mav.layout: N motors + the six pose channels
        if n == self.twin.n_motors:
            return
        ch = self.motor_channels if len(self.motor_channels) == n else None
        msg = checkpoint.frame_mismatch(self.twin.model, n, self.model_name, "the link", ch)
        logger.error("frame_mismatch", error=msg)
        raise FrameMismatch(msg)

    def step(self, s, now: float):
        """One twin step on sample ``s``; its StepResult, or None when the step failed."""
        if len(s.x) != self.twin.dim:
            self.check_frame(s.x)
        t0 = time.perf_counter()
        try:
            r = self.twin.step(s.t, s.x, s.new_segment)
        except Exception as e:  # e.g. a fine-tune that failed in the worker, re-raised here by poll()
            # The twin starts over on the next sample; the link, the GCS output and earlier
            # evolutions survive. Logged a few times, then counted only, so a persistent fault
            # cannot flood the journal.
            self.step_errors += 1
            if self.step_errors <= MAX_ERRORS_LOGGED:
                logger.error("twin_step_failed", error=f"{type(e).__name__}: {e}", count=self.step_errors)
            self.twin.reset()
            return None
        self.emit("on_step", s, r, (time.perf_counter() - t0) * 1e3, now)
        return r

    def on_reset(self, why: str) -> None:
        self.twin.reset()
        self.asm.reset()  # keeps its counters (nonfinite, out_of_order, ...) for the stats line
        logger.debug("stream_reset", reason=why)
