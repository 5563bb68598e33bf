"""Background saves of the evolved twin, every persist.save_every accepted evolutions and at shutdown.

Serializing and fsyncing a checkpoint takes 7-20 ms, a whole sample period at 50 Hz, so it runs in a
thread; the model object is never written after it is swapped in (evolutions make new ones), so the
thread can read it as it is.
"""

from __future__ import annotations

import threading

from mdk_mav import log
from mdk_mav.daemon.part import Part
from mdk_mav.errors import MdkError

logger = log.get("mdk_mav.daemon")


class Saver(Part):
    """Owns the CheckpointStore, the save thread, how many accepted evolutions are saved and the save
    count."""

    def __init__(self, cfg, store, twin):
        self.every = int(cfg.persist.save_every)
        self.store = store
        self.twin = twin
        self.saves = 0
        self._saved_accepted = 0
        self._thread: threading.Thread | None = None

    def on_step(self, sample, r, lat_ms: float, now: float) -> None:
        self.maybe_save()

    def maybe_save(self, force: bool = False) -> None:
        """``force`` (shutdown) waits for a running save and saves in the caller."""
        th = self._thread
        if th is not None:
            if not force and th.is_alive():
                return
            th.join()
            self._thread = None
        acc = self.twin.counters.get("accepted", 0)
        new = acc - self._saved_accepted
        if new <= 0 or (not force and new < self.every):
            return
        model, prev = self.twin.model, self._saved_accepted
        self._saved_accepted = acc
        if force:
            self._save(model, acc, prev)
            return
        self._thread = threading.Thread(target=self._save, args=(model, acc, prev), name="mdk-save",
                                        daemon=True)
        self._thread.start()

    def _save(self, model, acc: int, prev: int) -> None:
        try:
            p = self.store.save(model, {"evolved_accepted": acc})
        except (OSError, MdkError) as e:
            logger.error("checkpoint_save_failed", error=str(e))
            self._saved_accepted = min(self._saved_accepted, prev)  # try again at the next check
            return
        if p is not None:
            self.saves += 1
            logger.info("checkpoint_saved", path=str(p), accepted=acc)

    def close(self) -> None:
        self.maybe_save(force=True)
