"""The live companion daemon: MAVLink link -> state assembly -> twin -> GCS, until SIGTERM.

``Daemon`` wires the parts (link.py, stage.py, output.py, stats.py, saver.py; each owns its state, see
part.py) and runs the loop. One thread runs it (the Twin's evolver fine-tunes in its own worker thread,
a checkpoint save in another). The loop never blocks for long: every wait is sliced so the systemd
watchdog is fed, SIGTERM is honoured within ~0.1 s and our 1 Hz HEARTBEAT keeps going.

Process-wide settings (MAVLink 2, the GIL switch interval) are made by ``mdk_mav.process.configure``
(the CLI); the signal handlers (daemon/signals.py: SIGTERM, SIGINT, SIGHUP) by the CLI before any heavy
import, so a signal during start still ends in a clean stop (exit 0).
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

from mdk_mav import log
from mdk_mav.daemon.link import Backoff, Link
from mdk_mav.daemon.output import Gcs, Outputs
from mdk_mav.daemon.persist import CheckpointStore, StateLock, fingerprint
from mdk_mav.daemon.saver import Saver
from mdk_mav.daemon.sdnotify import Notifier
from mdk_mav.daemon.signals import Stop, installed
from mdk_mav.daemon.stage import TwinStage
from mdk_mav.daemon.stats import Stats
from mdk_mav.errors import LinkError
from mdk_mav.sources.live import parse_url, read_signing_key

logger = log.get("mdk_mav.daemon")

RECV_SLICE_S = 0.05


class Daemon:
    def __init__(self, cfg, *, model_path: str | None = None, reset: bool = False, env=None,
                 stop: Stop | None = None):
        self.cfg = cfg
        self.stop = stop or Stop()
        parse_url(cfg.link.connect)  # a malformed URL is a config error (exit 2), not a link to retry
        if cfg.gcs.extra_output:
            parse_url(cfg.gcs.extra_output)
        self.t0 = time.monotonic()
        self.notifier = Notifier(os.environ if env is None else env)
        self.state_lock = StateLock(cfg.persist.state_dir)  # a second daemon here: one line, exit 2
        try:
            self._build(cfg, model_path, reset)
        except BaseException:
            self.state_lock.release()
            raise

    def _build(self, cfg, model_path, reset) -> None:
        from mdk_mav.model import checkpoint

        base_path = Path(model_path) if model_path else checkpoint.default_model_path()
        base = checkpoint.load(base_path)  # CheckpointError: fatal, one line, exit 2
        store = CheckpointStore(cfg.persist.state_dir, cfg.persist.keep, fingerprint(base_path))
        if reset:
            aside = store.reset()
            logger.info("reset_to_base_model", moved_to=str(aside) if aside else None)
        model, loaded = store.load_latest(base)
        logger.info("model_loaded", base=str(base_path), evolved=str(loaded) if loaded else None,
                    kind=getattr(model, "kind", type(model).__name__))

        key = read_signing_key(cfg.link.signing_key_file) if cfg.link.signing_key_file else None
        logger.info("signing", enabled=key is not None)
        self.outputs = Outputs(cfg, key)
        self.link = Link(cfg, self.outputs, self.notifier, self.emit, lambda: self.stop.requested, key,
                         alert=lambda sev, text: self.gcs.alert([(sev, text)]))
        self.stage = TwinStage(cfg, model, self.emit, model_name=str(base_path),
                               vehicle_type=lambda: self.link.src.vehicle_type if self.link.src else None,
                               alert=lambda sev, text: self.gcs.alert([(sev, text)]),
                               fallback=model_path is None)  # no --model: the generic twin may take over
        # the autopilot is asked for at least the model's grid rate (state.checks.grid_rate)
        self.link.request_hz = max(float(cfg.link.stream_hz), self.stage.rate_hz)
        self.saver = Saver(cfg, store, self.stage.twin, base, rate_hz=self.stage.rate_hz)
        self.gcs = Gcs(cfg, self.outputs, self.notifier, self.uptime, self.stage.twin)
        self.stats = Stats(cfg, self.link, self.stage, self.saver, self.notifier, self.uptime)
        # Hook order matters twice: the link sees a message before the stage steps on it (so "recovered"
        # precedes the first step after a gap), and the GCS output takes a step before the stats do.
        self.parts = (self.link, self.stage, self.gcs, self.saver, self.stats)
        self.ready_sent = False

    @property
    def twin(self):
        return self.stage.twin

    def uptime(self) -> float:
        return time.monotonic() - self.t0

    def emit(self, hook: str, *args) -> None:
        for p in self.parts:
            getattr(p, hook)(*args)
        if hook == "on_stale":  # the gap breaks the stream: no credibility window may span it
            self.emit("on_reset", "telemetry stale")

    # -------------------------------------------------------------------------------------------- loop
    def _sleep(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while not self.stop.requested and time.monotonic() < end:
            self.notifier.watchdog()
            time.sleep(min(0.1, max(0.0, end - time.monotonic())))

    def _connect(self) -> bool:
        if not self.link.connect():
            return False
        first = not self.ready_sent
        if first:
            self.ready_sent = True
            self.notifier.ready(f"link up: vehicle {self.link.vsys}")
        else:
            self.notifier.status(f"link up: vehicle {self.link.vsys}")
        self.emit("on_link_up", time.monotonic(), first)
        self.link.start_telemetry_clock()
        return True

    def _loop_once(self) -> bool:
        """One receive + the parts' periodic work; False when the link must be reopened."""
        self.notifier.watchdog()
        try:
            r = self.link.recv(RECV_SLICE_S)  # the locked vehicle's messages only
        except LinkError as e:  # a serial device unplugged, a TCP peer gone
            logger.error("link_error", url=self.link.url, error=str(e))
            return False
        now = time.monotonic()
        if r is not None and r[1].get_srcSystem() == self.link.vsys:
            if self.stage.idle:  # the twin is off (frame mismatch): only the link keeps its clocks
                self.link.on_message(r[1], now)
            else:
                self.emit("on_message", r[1], now)
        self.emit("on_tick", now)
        return not self.link.reopen_due(now)

    def run(self) -> int:
        back = Backoff(*self.cfg.link.retry_backoff_s)
        try:
            while not self.stop.requested:
                if not self.link.is_open:
                    if not self._connect():
                        if self.stop.requested:
                            break
                        d = back.next()
                        logger.info("link_retry", in_s=d)
                        self._sleep(d)
                        continue
                    back.reset()
                if not self._loop_once():
                    was = self.link.state
                    self.link.close()
                    if was in ("up", "stale"):
                        self.emit("on_reset", "link reopened")
                    self.link.state = "down"
                    self._sleep(back.next())
        finally:
            self.shutdown()
        return 0

    def shutdown(self) -> None:
        self.notifier.stopping("stopping")
        try:
            self.twin.close(timeout=10.0)  # let a running fine-tune finish and swap in, so it is saved
        except Exception as e:  # a failed fine-tune must not cost the save of earlier evolutions
            logger.warning("evolution_wait_failed", error=str(e))
        self.saver.close()
        self.stats.line(time.monotonic())
        logger.info("stopped", uptime_s=round(self.uptime(), 1), signal=self.stop.signal)
        self.link.close()
        self.outputs.close()
        self.notifier.close()
        self.state_lock.release()


def main(cfg, *, model_path=None, reset=False) -> int:
    # The CLI installed the handlers before its heavy imports; a SIGTERM since then is in ``stop``.
    stop = installed() or Stop().install()
    rc = Daemon(cfg, model_path=model_path, reset=reset, stop=stop).run()
    sys.stderr.flush()
    return rc
