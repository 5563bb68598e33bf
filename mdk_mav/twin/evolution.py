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
returns it. Every setting comes from the EvolutionConfig section (config.py holds the defaults).
"""

from __future__ import annotations

import contextlib
import copy
import os
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from mdk_mav import log
from mdk_mav.config import EvolutionConfig
from mdk_mav.layout import POSE_FIELDS

logger = log.get(__name__)


# ---------------------------------------------------------------------------------------------- pure maths


def adaptive_lr(lr0: float, gamma: float, c: float, eps: float, cap: float) -> float:
    """eta = min(cap, lr0 * gamma / (C + eps)): lower credibility, bigger step, never above the cap."""
    return min(cap, lr0 * gamma / (max(c, 0.0) + eps))


def smooth_params(new: dict, old: dict, lam: float) -> dict:
    """lam * new + (1 - lam) * old per floating-point tensor (others: taken from new)."""
    out = {}
    for k, v in new.items():
        o = old[k]
        if hasattr(v, "is_floating_point") and v.is_floating_point():
            out[k] = lam * v + (1.0 - lam) * o
        elif isinstance(v, np.ndarray) and np.issubdtype(v.dtype, np.floating):
            out[k] = lam * v + (1.0 - lam) * o
        else:
            out[k] = v
    return out


def split_window(X: np.ndarray, history: int, holdout_fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """(older part to fine-tune on, newest held-out slice with its history context).

    X holds n_targets = len(X) - history predicted samples; the last round(holdout_fraction * n_targets)
    (at least 1) are held out. The held-out slice starts ``history`` rows earlier so that each of its
    targets has its full input; those context rows are also targets of the older part, never the reverse.
    """
    n_targets = len(X) - history
    if n_targets < 2:
        raise ValueError(f"window of {len(X)} rows is too short for history {history}")
    n_hold = min(n_targets - 1, max(1, int(round(holdout_fraction * n_targets))))
    return X[: len(X) - n_hold], X[len(X) - n_hold - history :]


def params_finite(model: Any) -> bool:
    import torch

    return all(bool(torch.isfinite(p).all()) for p in model.parameters())


@dataclass
class FinetuneResult:
    outcome: str  # "accepted" | "rolled_back" | "nonfinite"
    model: Any  # the new model when accepted, else None
    lr: float
    c: float
    t: float
    loss_before: float  # held-out one-step MSE (normalized) of the old weights
    loss_after: float  # ... of the smoothed new weights (nan when non-finite)
    train_first: float
    train_last: float
    duration_s: float
    horizon_before: float = float("nan")  # guard_horizon: held-out mean H-step error of the old weights
    horizon_after: float = float("nan")  # ... of the new ones
    prepared: Any = None  # trigger(prepare=...): what it returned for an accepted model (in the worker)

    @property
    def accepted(self) -> bool:
        return self.outcome == "accepted"


def finetune(
    model: Any,
    X: np.ndarray,
    *,
    lr: float,
    steps: int,
    smoothing: float,
    holdout_fraction: float,
    c: float = float("nan"),
    t: float = float("nan"),
    min_gain: float = 0.0,
    horizon: int = 1,
    horizon_channels: tuple[int, ...] | None = None,
    objective: str,
) -> FinetuneResult:
    """Fine-tune a deep copy of ``model`` on window X (history context + targets); ``model`` is untouched.

    ``horizon`` > 1: the guard also requires the H-step error over ``horizon_channels`` (state indices,
    default the pose) on the held-out targets not to grow (``horizon_holdout_error``)."""
    with _one_thread():
        return _finetune(model, X, lr=lr, steps=steps, smoothing=smoothing, holdout_fraction=holdout_fraction,
                         c=c, t=t, min_gain=min_gain, horizon=horizon, horizon_channels=horizon_channels,
                         objective=objective)


def horizon_holdout_error(model: Any, X: np.ndarray, n_hold: int, horizon: int,
                          channels: tuple[int, ...] | None = None) -> float:
    """Mean ||normalize(x) - normalize(x_hat_H)|| over ``channels`` (state indices, default pose) for the
    last ``n_hold`` rows of X, each predicted by the H-step rollout from H rows earlier (targets whose
    start lacks a full history are skipped; nan when none is left)."""
    n = len(POSE_FIELDS)  # default: the pose, the last six channels of any frame's state
    ch = list(range(X.shape[1] - n, X.shape[1]) if channels is None else channels)
    targets = np.arange(len(X) - n_hold, len(X))
    starts = targets - horizon
    ok = starts >= model.history - 1
    if not ok.any():
        return float("nan")
    R = np.asarray(model.rollout(X, starts[ok], horizon), dtype=float)[:, -1]
    E = np.asarray(model.normalize(X[targets[ok]]), dtype=float) - np.asarray(model.normalize(R), dtype=float)
    return float(np.mean(np.linalg.norm(E[:, ch], axis=1)))


@contextlib.contextmanager
def _one_thread():
    """torch intra-op threads = 1 for the duration (restored after).

    Measured on the 2-core board with the default model: 20 Adam steps on an 80-sample window take
    0.25 s on one thread and 12-18 s on two when the other core is busy (OpenMP workers spin and get
    descheduled); the tensors are far too small to gain from a second thread. In the background mode the
    process is already at one thread (limit_torch_threads) and this is a no-op.
    """
    import torch

    prev = torch.get_num_threads()
    if prev != 1:
        torch.set_num_threads(1)
    try:
        yield
    finally:
        if prev != 1:
            torch.set_num_threads(prev)


class Adam:
    """Adam (Kingma & Ba), the same update as torch.optim.Adam with its defaults and no weight decay.

    Why not torch.optim: creating the first torch.optim optimizer in a process imports ~800 modules
    (+68 MB RSS measured with torch 2.13, and ~5 s on a loaded board) - the daemon would pay that at its
    first evolution, for ten lines of arithmetic. tests/test_evolution.py checks it step for step
    against torch.optim.Adam.
    """

    def __init__(self, params, lr: float, betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8):
        import torch

        self.params = list(params)
        self.lr, self.betas, self.eps = lr, betas, eps
        self.m = [torch.zeros_like(p) for p in self.params]
        self.v = [torch.zeros_like(p) for p in self.params]
        self.k = 0

    def zero_grad(self, set_to_none: bool = True) -> None:
        for p in self.params:
            p.grad = None

    def step(self) -> None:
        import torch

        self.k += 1
        b1, b2 = self.betas
        c1, c2 = 1 - b1**self.k, 1 - b2**self.k
        with torch.no_grad():
            for p, m, v in zip(self.params, self.m, self.v, strict=True):
                if p.grad is None:
                    continue
                g = p.grad
                m.mul_(b1).add_(g, alpha=1 - b1)
                v.mul_(b2).addcmul_(g, g, value=1 - b2)
                denom = (v / c2).sqrt_().add_(self.eps)
                p.addcdiv_(m, denom, value=-self.lr / c1)


def _finetune(model, X, *, lr, steps, smoothing, holdout_fraction, c, t, min_gain=0.0, horizon=1,
              horizon_channels=None, objective) -> FinetuneResult:
    import torch

    t0 = time.perf_counter()
    X = np.asarray(X, dtype=float)
    X_train, X_hold = split_window(X, model.history, holdout_fraction)
    n_hold = len(X_hold) - model.history
    horizon_before = horizon_after = float("nan")
    if horizon > 1:
        horizon_before = horizon_holdout_error(model, X, n_hold, horizon, horizon_channels)
    new = copy.deepcopy(model)
    new.eval()
    params = [p for p in new.parameters() if p.requires_grad]
    old_state = {n: p.detach().clone() for n, p in new.named_parameters()}
    with torch.no_grad():
        loss_before = float(new.window_loss(X_hold))
    if not params:  # a fixed rule (persistence, constant velocity): nothing to tune
        return FinetuneResult("rolled_back", None, lr, c, t, loss_before, loss_before, float("nan"),
                              float("nan"), time.perf_counter() - t0)
    obj = new.window_objective(X_train) if objective == "train" else (lambda: new.window_loss(X_train))
    opt = Adam(params, lr=lr)
    first = last = float("nan")
    finite = True
    for i in range(steps):
        opt.zero_grad(set_to_none=True)
        loss = obj()
        if not torch.isfinite(loss):
            finite = False
            break
        loss.backward()
        opt.step()
        v = float(loss.detach())
        if i == 0:
            first = v
        last = v
    loss_after = float("nan")
    if finite:
        with torch.no_grad():
            cur = {n: p.detach() for n, p in new.named_parameters()}
            sm = smooth_params(cur, old_state, smoothing)
            for n, p in new.named_parameters():
                p.copy_(sm[n])
        finite = params_finite(new)
    if finite:
        with torch.no_grad():
            loss_after = float(new.window_loss(X_hold))
        finite = np.isfinite(loss_after)
    if not finite:
        outcome = "nonfinite"
    elif np.isfinite(loss_before) and loss_after < loss_before * (1.0 - min_gain):
        outcome = "accepted"
        if np.isfinite(horizon_before):
            horizon_after = horizon_holdout_error(new, X, n_hold, horizon, horizon_channels)
            if not horizon_after <= horizon_before:  # nan counts as worse
                outcome = "rolled_back"
    else:
        outcome = "rolled_back"
    return FinetuneResult(
        outcome=outcome,
        model=new if outcome == "accepted" else None,
        lr=lr,
        c=c,
        t=t,
        loss_before=loss_before,
        loss_after=loss_after,
        train_first=first,
        train_last=last,
        duration_s=time.perf_counter() - t0,
        horizon_before=horizon_before,
        horizon_after=horizon_after,
    )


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
