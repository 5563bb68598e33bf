"""One fine-tune of Algorithm 1 (paper section 3.3): the maths, the step loop and the rollback guard.

``finetune(model, X, ...)`` fine-tunes a COPY of the twin on the window ``X`` and says whether the new
weights are kept (``FinetuneResult.outcome``); mdk_mav.twin.evolution decides when it runs and in which
thread. The formulas (adaptive learning rate, weight smoothing, the held-out split) are small pure
functions that tests call with hand-checked numbers.
"""

from __future__ import annotations

import contextlib
import copy
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from mdk_mav import log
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
    n = len(POSE_FIELDS)  # default: the pose, the last six channels of the state (rows may carry extras)
    d = int(getattr(model, "dim", X.shape[1]))
    ch = list(range(d - n, d) if channels is None else channels)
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
