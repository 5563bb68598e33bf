"""Credibility-triggered self-evolution (paper section 3.3, Algorithm 1), with a rollback guard.

When C(t) < gamma (and the cooldown has passed) a COPY of the twin is fine-tuned on the recent window:

- learning rate  eta = min(lr_cap, lr0 * gamma / (C + eps))        (Algorithm 1, step E, capped)
- Adam for ``steps`` steps on the window (steps D/F): evolution.loss ``mse`` = the one-step MSE
  (``f.window_loss``, the paper), ``train`` = the model's training loss (``f.window_objective``)
- smoothing      theta = lambda theta_new + (1 - lambda) theta_old   (step G), applied once after the
  fine-tune against the weights the twin had at the trigger: applied after every Adam step against the
  previous iterate it would only rescale the learning rate by lambda.
- rollback guard (ours, not the paper's): the newest ``holdout_fraction`` of the window is held out; the
  smoothed weights are kept only if they are all finite, lower the one-step MSE on that slice by at least
  ``min_gain`` (a fraction), and - when the credibility has an H-step term - do not raise the H-step
  error on the held-out targets (``guard_horizon``). A fine-tune on one-step MSE can trade the twin's
  multi-step accuracy for a better next sample; the credibility's H-step term would then fall, trigger
  again, and the twin would spiral away from nominal flight (measured: docs/CREDIBILITY.md).

The fine-tune runs the copy in eval mode (dropout off): on 80 samples dropout noise only hurts, and it
keeps a replay deterministic. ``Evolver`` runs it inline (``trigger(sync=True)``: a replay, or
evolution.background off) or in one worker thread; meanwhile the twin keeps predicting with the old model,
and its ModelSwap (mdk_mav.twin.swap) swaps the new one in (one reference assignment) when ``poll()``
returns it. Every setting comes from the EvolutionConfig section (settings/evolution.py declares it and its
defaults).
The fine-tune itself (the formulas, Adam, the guard) is mdk_mav.twin.finetune.
"""

from __future__ import annotations

import os
import threading
from typing import Any

import numpy as np

from mdk_mav import log
from mdk_mav.settings.evolution import EvolutionConfig
from mdk_mav.twin.finetune import (  # noqa: F401  (re-exported: the fine-tune's public names)
    Adam,
    FinetuneResult,
    adaptive_lr,
    finetune,
    horizon_holdout_error,
    params_finite,
    smooth_params,
    split_window,
)

logger = log.get(__name__)


def limit_torch_threads() -> int:
    """One intra-op thread per calling thread.

    torch.set_num_threads is process-wide and each calling thread gets its own OpenMP team of that size,
    so a worker fine-tune plus the main loop's predictions would oversubscribe a 2-core board and the
    main loop's small forward passes would queue behind the fine-tune's. The twin's tensors are tiny:
    one thread each is also the fastest setting for them.
    """
    import torch

    if torch.get_num_threads() != 1:
        torch.set_num_threads(1)
    # The GIL hand-over between the loop and the fine-tune's thread is the other half of this (the switch
    # interval): process-wide, so the CLI sets it once for the daemon (mdk_mav.process.configure(live=True)).
    return torch.get_num_threads()


def _lower_thread_priority(increment: int = 10) -> None:
    """Nice the calling thread only (Linux: setpriority on a thread id affects that thread), so that on a
    loaded board the scheduler prefers the telemetry loop over the fine-tune. Best effort."""
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + increment))
    except (AttributeError, OSError):
        pass


# ------------------------------------------------------------------------------------------------ trigger


def _prepared(r: FinetuneResult, prepare, X: np.ndarray) -> FinetuneResult:
    if prepare is not None and r.accepted:
        r.prepared = prepare(r.model, X)
    return r


class Evolver:
    """Trigger (C < gamma, cooldown in sample time), fine-tune inline or in one worker thread, counters.

    ``counters`` (shared with the runtime when passed in): triggers (every trigger, including skipped
    ones), accepted, rolled_back (every reverted fine-tune, non-finite ones included), nonfinite,
    skipped_busy, last_lr. A trigger also restarts the cooldown
    when it is skipped because a fine-tune is still running, so a busy worker costs one count per cooldown.
    """

    def __init__(self, ecfg: EvolutionConfig, counters: dict | None = None, background: bool | None = None,
                 horizon: int = 1, horizon_channels: tuple[int, ...] | None = None) -> None:
        self.cfg = ecfg
        # the credibility's H-step term, for the rollback guard (1 or guard_horizon off = one-step guard)
        self.horizon = int(horizon) if ecfg.guard_horizon else 1
        self.horizon_channels = horizon_channels
        self.background = ecfg.background if background is None else background
        self.counters = counters if counters is not None else {}
        for k in ("triggers", "accepted", "rolled_back", "nonfinite", "skipped_busy"):
            self.counters.setdefault(k, 0)
        self.counters.setdefault("last_lr", None)
        self._last_trigger_t: float | None = None
        self._below_since: float | None = None  # sample time C went below gamma (trigger_after_s)
        self._thread: threading.Thread | None = None
        self._done: FinetuneResult | None = None
        self._error: BaseException | None = None
        self.last_result: FinetuneResult | None = None

    @property
    def busy(self) -> bool:
        return self._thread is not None

    def due(self, t: float, c: float | None) -> bool:
        """C < gamma for at least ``trigger_after_s`` (0 = at once, the paper) and the cooldown since the
        last trigger has passed. Called once per scored sample: it also tracks how long C has been low."""
        if c is None or not c < self.cfg.gamma:
            self._below_since = None
            return False
        if self._below_since is None:
            self._below_since = t
        if t - self._below_since < self.cfg.trigger_after_s:
            return False
        return self._last_trigger_t is None or t - self._last_trigger_t >= self.cfg.cooldown_s

    def lr_for(self, c: float) -> float:
        e = self.cfg
        return adaptive_lr(e.lr0, e.gamma, c, e.eps, e.lr_cap)

    def trigger(self, t: float, c: float, model: Any, X: np.ndarray, sync: bool = False, prepare=None):
        """Start a fine-tune of ``model`` on window X. Inline (sync or not background): the FinetuneResult;
        background: None (the result comes from ``poll``); also None when skipped because busy.

        ``prepare(new_model, X)``: called on an accepted model where the fine-tune ran (the worker), its
        return value kept in ``FinetuneResult.prepared`` - work the caller would otherwise do in the loop
        when it swaps the model in (the twin's in-flight rollouts)."""
        self.counters["triggers"] += 1
        self._last_trigger_t = t
        if self.busy:
            self.counters["skipped_busy"] += 1
            logger.info("evolution_skipped", reason="busy", t=round(float(t), 3), C=round(float(c), 4))
            return None
        lr = self.lr_for(c)
        self.counters["last_lr"] = lr
        kw = dict(lr=lr, steps=self.cfg.steps, smoothing=self.cfg.smoothing,
                  holdout_fraction=self.cfg.holdout_fraction, c=c, t=t,
                  min_gain=self.cfg.min_gain, horizon=self.horizon,
                  horizon_channels=self.horizon_channels, objective=self.cfg.loss)
        if sync or not self.background:
            return self._finish(_prepared(finetune(model, X, **kw), prepare, X))
        # finetune() deep-copies the model in the worker: the live model is only ever read (the runtime
        # swaps references, it never writes weights), so the copy needs no lock and costs the loop nothing.
        Xc = np.array(X, dtype=float, copy=True)
        limit_torch_threads()  # only once a worker really runs: a replay keeps its intra-op threads

        def work() -> None:
            _lower_thread_priority()
            try:
                self._done = _prepared(finetune(model, Xc, **kw), prepare, Xc)
            except BaseException as e:  # surfaced by poll() in the caller's thread
                self._error = e

        self._thread = threading.Thread(target=work, name="mdk-evolve", daemon=True)
        self._thread.start()
        return None

    def poll(self) -> FinetuneResult | None:
        """A finished background fine-tune's result (once), else None.

        A worker exception is logged and counted (``failed``), never raised into the live loop: the old
        model simply stays."""
        th = self._thread
        if th is None or th.is_alive():
            return None
        th.join()
        self._thread = None
        if self._error is not None:
            err, self._error = self._error, None
            self.counters["failed"] = self.counters.get("failed", 0) + 1
            logger.error("evolution_failed", error=f"{type(err).__name__}: {err}")
            return None
        r, self._done = self._done, None
        return None if r is None else self._finish(r)

    def wait(self, timeout: float | None = None) -> FinetuneResult | None:
        """Block until a running fine-tune ends; its result (as poll)."""
        th = self._thread
        if th is not None:
            th.join(timeout)
        return self.poll()

    def _finish(self, r: FinetuneResult) -> FinetuneResult:
        self.counters[r.outcome] += 1
        if r.outcome == "nonfinite":  # reverted like a rollback; counted under both names
            self.counters["rolled_back"] += 1
        self.last_result = r
        logger.info(
            "evolution",
            outcome=r.outcome,
            t=round(float(r.t), 3),
            C=round(float(r.c), 4),
            lr=float(r.lr),
            holdout_before=r.loss_before,
            holdout_after=r.loss_after,
            train_first=r.train_first,
            train_last=r.train_last,
            holdout_h_before=r.horizon_before,
            holdout_h_after=r.horizon_after,
            duration_ms=round(r.duration_s * 1000, 1),
        )
        return r
