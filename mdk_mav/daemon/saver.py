"""Background saves of the evolved twin, guarded against poisoning, and the audit log of each decision.

An evolution learns from whatever telemetry arrived; a spoofed or broken stream can teach the twin
nonsense, and a saved model outlives the attack (the next start loads it). So an evolved model is
persisted only when

* it has proven itself live: its probation ended "kept" (twin counter ``kept``; with
  evolution.probation_s 0 there is no probation and an accepted evolution counts);
* it still predicts nominal flight: its mean one-step error on the reference set is at most
  (1 + persist.max_drift) times the base model's. The reference is trusted data: the held-out samples of
  the base model's own training run, stored in its checkpoint (``checkpoint.store_reference``); an
  operator's ``export-state`` file (below) takes precedence. Only a checkpoint from before issue 23,
  without one, falls back to samples of this link that the twin scored credible (C >=
  evolution.gamma) before any evolution (reference.npz in the state dir), with one log line: that
  stream is unauthenticated, and a spoofer present from the start shapes it (issue 23: started under a
  0.12 rad bias, its mean roll was 0.0997 rad);
* a frozen twin with it has at most persist.max_below_increase more of the reference samples below
  evolution.gamma than with the base model: the one-step ratio alone does not bound what an evolution
  does to nominal flight (bench/poison_bound.py, 2026-12-23: an evolution kept under a spoofer's 0.24 rad
  bias had a ratio of 1.008 and put two clean flights 43 % below gamma; the twin check's rank correlation
  with that damage was +0.89, the ratio's +0.29);
* fewer than persist.max_saves_per_hour saves were made in the last hour (counted from the audit log,
  so a restart does not reset it).

The reference set may also be given: ``mdk-mav export-state NOMINAL.tlog -o STATE_DIR/reference.npz``
(a flight of this vehicle the operator trusts) replaces the collection.

Every save and every hold is a line in audit.jsonl (and the log): what was saved or why not, the drift
ratio, the evolution counters. ``mdk-mav run --reset`` moves checkpoints, reference and audit aside.

A failed save (a full disk) backs off: the next attempt waits persist.retry_s, doubling to 16 times it,
one log line per attempt, and leaves no temp file behind (persist.atomic_write).

Serializing and fsyncing a checkpoint takes 7-20 ms, a whole sample period at 50 Hz, so it runs in a
thread; the model object is never written after it is swapped in (evolutions make new ones), so the
thread can read it as it is.
"""

from __future__ import annotations

import json
import threading
import time

import numpy as np

from mdk_mav import log
from mdk_mav.daemon.part import Part
from mdk_mav.daemon.persist import AUDIT, AUDIT_MAX_BYTES, REFERENCE, atomic_write, read_tail, rotate_if_big
from mdk_mav.errors import MdkError

logger = log.get("mdk_mav.daemon")


def reference_error(model, segments: list[np.ndarray]) -> float:
    """Mean squared one-step error of ``model`` over the reference segments, in its normalized units."""
    total, n = 0.0, 0
    for X in segments:
        Y = model.predict(X)
        ok = np.isfinite(Y).all(axis=1)
        if not ok.any():
            continue
        d = model.normalize(Y[ok]) - model.normalize(X[ok])
        total += float(np.sum(d * d))
        n += int(ok.sum())
    return total / n if n else float("nan")


def reference_below_share(model, cfg, segments: list[np.ndarray], rate_hz: float) -> float:
    """The share of a frozen twin's scored samples with C below evolution.gamma over the reference segments
    (each its own stretch, on the model's grid): what an evolution does to the credibility of nominal
    flight. bench/poison_bound.py (2026-12-23): over 28 kept evolutions its rank correlation with the share
    below gamma on two clean flights was +0.95 (the one-step error ratio: +0.29)."""
    from mdk_mav.twin.runtime import Twin

    twin = Twin(model, cfg.replace("evolution", enabled=False))
    below = scored = 0
    for X in segments:
        out = twin.run_segment(np.arange(len(X)) / float(rate_hz), X)
        C = out["C"][~out["ground"]]
        C = C[np.isfinite(C)]
        scored += len(C)
        below += int((C < cfg.evolution.gamma).sum())
    return below / scored if scored else float("nan")


class Saver(Part):
    """Owns the CheckpointStore, the save thread, the reference set being collected, the proven
    evolutions not yet saved, the save backoff and the save count."""

    def __init__(self, cfg, store, twin, base=None, rate_hz: float | None = None):
        p = cfg.persist
        self.cfg = cfg
        self.max_below = float(p.max_below_increase)
        self.every = int(p.save_every)
        self.max_per_hour = int(p.max_saves_per_hour)
        self.max_drift = float(p.max_drift)
        self.ref_samples = int(p.reference_samples)
        self.retry_s = float(p.retry_s)
        self.threshold = float(cfg.evolution.gamma)
        self.proof = "kept" if cfg.evolution.probation_s > 0 else "accepted"
        self.store = store
        self.twin = twin
        self.base = base if base is not None else twin.model
        self.rate_hz = float(rate_hz or (getattr(self.base, "meta", {}) or {}).get("rate_hz") or 50.0)
        self._ref_base_below: float | None = None
        self.saves = 0
        self.held = 0
        self.save_failures = 0
        self._seen = 0  # proven evolutions seen
        self._pending = 0  # ... not saved yet
        self._candidate = None  # the newest proven model
        self._thread: threading.Thread | None = None
        self._next_try = 0.0  # monotonic: after a failure or a full hour
        self._fail_streak = 0
        self.reference_source = "none"  # "operator" (export-state file), "checkpoint" or "live"
        self._ref: list[np.ndarray] | None = self._load_reference()
        self._ref_base_err: float | None = None
        self._collect: list[list[np.ndarray]] = [[]]
        self._collected = 0
        self._saves_unix = self._load_saves()
        self.suspended = False  # a same-id spoofer is active (on_spoof)

    # --------------------------------------------------------------------------------- reference
    def _load_reference(self) -> list[np.ndarray] | None:
        """The operator's export-state file, else the base checkpoint's held-out samples, else (an older
        checkpoint) a set collected from the link, loaded or still to collect."""
        from mdk_mav.model.checkpoint import stored_reference

        path = self.store.dir / REFERENCE
        given = self._read_reference(path)
        if given is not None and given[1]:
            self.reference_source = "operator"
            return given[0]
        stored = stored_reference(self.base)
        if stored is not None:
            self.reference_source = "checkpoint"
            logger.info("reference_loaded", source="checkpoint", samples=sum(len(x) for x in stored))
            return stored
        logger.warning("reference_from_live_telemetry",
                       reason="the base model's checkpoint has no held-out reference (trained before issue "
                              "23): the poisoning guard scores on samples of this link, which a spoofer "
                              "present from the start shapes; retrain, or add one with "
                              "scripts/add_reference.py")
        self.reference_source = "live"
        return given[0] if given is not None else None

    def _read_reference(self, path) -> tuple[list[np.ndarray], bool] | None:
        """(segments, given by the operator) from reference.npz, None when absent or unreadable."""
        if not path.exists():
            return None
        try:
            with np.load(path) as z:
                given = "X" in z.files  # an `mdk-mav export-state nominal.tlog -o reference.npz` file
                if given:
                    X, seg = np.asarray(z["X"], dtype=np.float64), np.asarray(z["segment"])
                    segs = [X[seg == k] for k in np.unique(seg)]
                else:
                    segs = [np.asarray(z[k], dtype=np.float64) for k in sorted(z.files)]
            width = int(getattr(self.base, "n_motors", 4)) + 6
            if not segs or any(x.ndim != 2 or x.shape[1] != width for x in segs):
                raise ValueError(f"not (n, {width}) state segments")
        except Exception as e:  # a damaged file is collected again, not trusted
            logger.warning("reference_unreadable", path=str(path), error=f"{type(e).__name__}: {e}")
            return None
        logger.info("reference_loaded", path=str(path), samples=sum(len(x) for x in segs),
                    source="operator" if given else "collected")
        return segs, given

    def _gather(self, sample, r) -> None:
        if self._ref is not None:
            return
        nominal = (r.C is not None and r.C >= self.threshold and not r.ground
                   and self.twin.counters.get("accepted", 0) == 0)
        cur = self._collect[-1]
        if not nominal or sample.new_segment:
            if cur:
                self._collect.append([])
            if not nominal:
                return
            cur = self._collect[-1]
        cur.append(np.array(sample.x, dtype=np.float64))
        self._collected += 1
        if self._collected >= self.ref_samples:
            segs = [np.stack(c) for c in self._collect if len(c) > getattr(self.base, "history", 1) + 1]
            self._collect = [[]]
            self._collected = 0
            if not segs:
                return
            try:
                atomic_write(self.store.dir / REFERENCE,
                             lambda tmp: _savez(tmp, {f"seg{i:04d}": x for i, x in enumerate(segs)}))
            except OSError as e:
                logger.error("reference_save_failed", error=e.strerror or str(e))
            self._ref = segs
            logger.info("reference_stored", samples=sum(len(x) for x in segs), segments=len(segs))

    # ------------------------------------------------------------------------------------ saving
    def on_spoof(self, now: float, active: bool, why: str | None) -> None:
        """While a same-id spoofer is active nothing is saved or collected, and an evolution proven meanwhile
        never counts (it was proven on the spoofer's frames)."""
        if active != self.suspended:
            self.suspended = active
            (logger.warning if active else logger.info)("saving_suspended" if active else "saving_resumed",
                                                        reason=why)

    def on_step(self, sample, r, lat_ms: float, now: float) -> None:
        proven = self.twin.counters.get(self.proof, 0)
        if self.suspended:
            self._seen = proven
            return
        self._gather(sample, r)
        if proven > self._seen:
            self._pending += proven - self._seen
            self._seen = proven
            self._candidate = self.twin.model
        self.maybe_save()

    def maybe_save(self, force: bool = False) -> None:
        """``force`` (shutdown) waits for a running save and saves in the caller."""
        th = self._thread
        if th is not None:
            if not force and th.is_alive():
                return
            th.join()
            self._thread = None
        if self.suspended:
            return
        if self._candidate is None or self._pending <= 0 or (not force and self._pending < self.every):
            return
        if not force and time.monotonic() < self._next_try:
            return
        if force:
            self._save()
            return
        self._thread = threading.Thread(target=self._save, name="mdk-save", daemon=True)
        self._thread.start()

    def _hold(self, why: str, **kw) -> None:
        self.held += 1
        logger.warning("checkpoint_held", reason=why, **kw)
        self._audit({"event": "held", "reason": why, **kw})

    def _save(self) -> None:
        model, pending = self._candidate, self._pending
        counters = {k: self.twin.counters.get(k, 0) for k in ("accepted", "kept", "reverted", "rolled_back")}
        recent = self._recent_saves()
        if len(recent) >= self.max_per_hour:
            self._next_try = time.monotonic() + max(1.0, 3600.0 - (time.time() - min(recent)))
            self._hold("hourly save limit", limit=self.max_per_hour, retry_in_s=round(self._next_try
                                                                                      - time.monotonic()))
            return
        if self._ref is None:
            self._next_try = time.monotonic() + self.retry_s
            self._hold("no reference set yet", needed=self.ref_samples, have=self._collected)
            return
        drift = self._drift(model)
        if not drift <= 1.0 + self.max_drift:  # NaN too
            self._pending = 0
            self._candidate = None
            self._hold("drift bound", drift=_round(drift), bound=1.0 + self.max_drift, **counters)
            return
        below, base_below = self._below(model)
        if not below <= base_below + self.max_below:  # NaN too
            self._pending = 0
            self._candidate = None
            self._hold("credibility bound", below_gamma=_round(below), base_below_gamma=_round(base_below),
                       bound=self.max_below, drift=_round(drift), **counters)
            return
        try:
            p = self.store.save(model, {"evolved_accepted": counters["accepted"], "reference_drift": drift})
        except (OSError, MdkError) as e:
            self.save_failures += 1
            self._fail_streak += 1
            wait = self.retry_s * 2 ** min(4, self._fail_streak - 1)
            self._next_try = time.monotonic() + wait
            logger.error("checkpoint_save_failed", error=str(e), retry_in_s=wait, failures=self.save_failures)
            return
        self._fail_streak = 0
        self._pending = max(0, self._pending - pending)
        if p is not None:
            self.saves += 1
            logger.info("checkpoint_saved", path=str(p), drift=_round(drift), below_gamma=_round(below),
                        **counters)
            self._audit({"event": "saved", "path": p.name, "drift": _round(drift),
                         "below_gamma": _round(below), **counters})

    def _below(self, model) -> tuple[float, float]:
        """(candidate, base): a frozen twin's share of reference samples below gamma."""
        if self._ref_base_below is None:
            self._ref_base_below = reference_below_share(self.base, self.cfg, self._ref, self.rate_hz)
        return reference_below_share(model, self.cfg, self._ref, self.rate_hz), self._ref_base_below

    def _drift(self, model) -> float:
        if self._ref_base_err is None:
            self._ref_base_err = reference_error(self.base, self._ref)
        err = reference_error(model, self._ref)
        base = self._ref_base_err
        return err / base if base > 0 else (1.0 if err <= base else float("inf"))

    # ------------------------------------------------------------------------------------- audit
    def _load_saves(self) -> list[float]:
        """The save times of the last hour, from the audit log's tail - once, at start: the log is bounded
        (rotated at AUDIT_MAX_BYTES) and never read whole on a save; the saves since are kept here."""
        now = time.time()
        out = []
        path = self.store.dir / AUDIT
        for p in (path.with_name(path.name + ".1"), path):
            for line in read_tail(p, AUDIT_MAX_BYTES):
                try:
                    e = json.loads(line)
                    if e.get("event") == "saved" and now - float(e.get("unix", 0)) < 3600.0:
                        out.append(float(e["unix"]))
                except (ValueError, TypeError, AttributeError):
                    continue
        return sorted(out)

    def _recent_saves(self) -> list[float]:
        now = time.time()
        self._saves_unix = [u for u in self._saves_unix if now - u < 3600.0]
        return list(self._saves_unix)

    def _audit(self, entry: dict) -> None:
        entry = {"unix": round(time.time(), 3), **entry}
        if entry.get("event") == "saved":
            self._saves_unix.append(entry["unix"])
        path = self.store.dir / AUDIT
        try:
            rotate_if_big(path)
            with open(path, "a") as f:
                f.write(json.dumps(entry) + "\n")
        except OSError as e:  # a full disk: the log line above is the record
            logger.debug("audit_write_failed", error=e.strerror or str(e))

    def close(self) -> None:
        self.maybe_save(force=True)


def _savez(path, arrays: dict) -> None:
    with open(path, "wb") as f:  # an open file keeps numpy from appending .npz to the name
        np.savez(f, **arrays)


def _round(x: float) -> float | None:
    return round(float(x), 4) if np.isfinite(x) else None
