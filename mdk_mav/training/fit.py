"""Fitting a forecaster: data preparation, normalization statistics, the gradient training loop.

``fit(model, train, val, tcfg)`` is what ``Forecaster.fit`` runs: seed, hold out validation data, fresh
weights, z-scores (``fit_normalization``), parameters (the model's ``_fit_params`` hook: ``train_gradient``
by default, least squares for DMDc, nothing for the fixed rules), then the metrics and error levels the
checkpoint carries in ``meta``.

``train_gradient``: Adam on the model's ``_train_loss`` over shuffled mini-batches, cosine learning-rate
decay, early stopping on the validation one-step MSE (or, with ``train.select_horizon``, the H-step rollout
pose MSE), best epoch restored; ``train.input_noise`` adds Gaussian noise to the batches' inputs. Network
inputs and targets are computed once per fit (``cache``: they do not depend on the weights), so an epoch
costs only the network.
"""

from __future__ import annotations

import copy
import sys
import time
from dataclasses import asdict
from typing import TYPE_CHECKING

import numpy as np
import torch

from mdk_mav import __version__, layout, log
from mdk_mav.config import TrainConfig
from mdk_mav.model import features as ft

if TYPE_CHECKING:
    from mdk_mav.model.forecaster import Forecaster

logger = log.get(__name__)

CHUNK = 4096  # windows per forward pass in predict/rollout/validation: bounds memory on long flights


# ------------------------------------------------------------------------------------------ data
def as_arrays(segments, dim: int | None = None) -> list[np.ndarray]:
    """Segments, StateSeries, (n, D) arrays or a list of either -> list of float64 (n, D) arrays.

    D = N + 6 for a frame of N motors (mdk_mav.layout): ``dim`` when given, else any valid D, the same
    for all."""
    if segments is None:
        return []
    if hasattr(segments, "segments"):  # a StateSeries
        segments = segments.segments
    if isinstance(segments, np.ndarray):
        segments = [segments]
    out = []
    for s in segments:
        X = np.asarray(getattr(s, "X", s), dtype=np.float64)
        want = dim if dim is not None else (out[0].shape[1] if out else None)
        ok_dim = X.ndim == 2 and (X.shape[1] == want if want is not None
                                  else layout.MIN_MOTORS <= X.shape[1] - layout.N_POSE <= layout.MAX_MOTORS)
        if not ok_dim:
            raise ValueError(f"expected (n, {want or 'N + 6'}) state arrays, got shape {X.shape}")
        out.append(X)
    return out


def split_by_time(segments: list[np.ndarray], fraction: float) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The last ``fraction`` of each segment (by time) held out; no window can straddle the cut."""
    train, val = [], []
    for X in segments:
        cut = int(round(len(X) * (1.0 - fraction)))
        if fraction > 0 and cut < len(X):
            val.append(X[cut:])
        train.append(X[:cut])
    return train, val


def slices(segs: list[np.ndarray], history: int, extra: int) -> tuple[np.ndarray, np.ndarray]:
    """All segments stacked + the indices k of samples that have ``history - 1`` past samples and
    ``extra`` future samples in their own segment (so nothing straddles a segment boundary)."""
    Xs = np.concatenate(segs)
    ends, off = [], 0
    for X in segs:
        ends.append(np.arange(off + history - 1, off + len(X) - extra))
        off += len(X)
    return Xs, np.concatenate(ends) if ends else np.zeros(0, dtype=np.int64)


def seed_everything(seed: int, threads: int = 0) -> None:
    """Seed torch and numpy. The CPU kernels used here (Linear, LSTM/GRU, Adam) are deterministic for a
    fixed thread count, so no torch.use_deterministic_algorithms (importing it costs ~5 s of inductor)."""
    torch.manual_seed(seed)
    np.random.seed(seed % (2**32))
    if threads:
        torch.set_num_threads(threads)


def _std(x: np.ndarray) -> np.ndarray:
    s = np.std(x, axis=0)
    return np.where(s < 1e-9, 1.0, s)  # constant channels (e.g. relative x at lag 0) keep unit scale


def fit_normalization(model: Forecaster, segments: list[np.ndarray]) -> None:
    """z-scores of states, windows and targets from training segments (windows subsampled)."""
    segs = [X for X in segments if len(X) > model.history]
    if not segs:
        raise ValueError(f"no training segment is longer than the model history ({model.history} samples)")
    allX = np.concatenate(segs)
    mean, std = allX.mean(0), _std(allX)
    # Unwrapped yaw drifts by whole turns over a flight (std of 30 rad on the sample flight), which
    # would make any yaw error invisible in normalize(); scale yaw by its spread on the circle instead.
    c = np.arctan2(np.mean(np.sin(allX[:, 9])), np.mean(np.cos(allX[:, 9])))
    std[9] = _std(ft.wrap_angle(allX[:, 9] - c))
    model.state_mean.copy_(torch.from_numpy(mean))
    model.state_std.copy_(torch.from_numpy(std))
    Xs, ends = slices(segs, model.history, extra=1)
    Xt = torch.from_numpy(Xs)
    if len(ends) > 20000:  # the statistics do not need every window
        ends = ends[np.linspace(0, len(ends) - 1, 20000).astype(np.int64)]
    W = model._windows(Xt, ends)
    model.beta.fill_(1.0)
    if model.mcfg.formulation == "damped":
        nxt = ft.increment(W[:, -1], Xt[torch.as_tensor(ends + 1)])
        model.beta.copy_(ft.fit_damping([(ft.step_prior(W[:, -2], W[:, -1], model.n_motors), nxt)]))
    q = model._q_raw(W[:, -1], Xt[torch.as_tensor(ends + 1)], model._prev(W)).numpy()
    model.q_mean.copy_(torch.from_numpy(q.mean(0)))
    model.q_std.copy_(torch.from_numpy(_std(q)))
    R = model._present(W).numpy()
    model.in_mean.copy_(torch.from_numpy(R.mean(0)))
    model.in_std.copy_(torch.from_numpy(_std(R)))


# ------------------------------------------------------------------------------------------ fit
def fit(model: Forecaster, train_segments, val_segments=None, tcfg: TrainConfig | None = None,
        progress: bool = True, rate_hz: float | None = None, level_horizons=None) -> dict:
    """See ``Forecaster.fit``."""
    from mdk_mav.credibility import scales as credibility

    tcfg = tcfg or TrainConfig()
    seed_everything(tcfg.seed, tcfg.threads)
    train = as_arrays(train_segments, model.dim)
    val = as_arrays(val_segments, model.dim)
    if not val:
        train, val = split_by_time(train, tcfg.val_fraction)
    train = [X for X in train if len(X) > model.history + 1]
    val = [X for X in val if len(X) > model.history + 1]
    if not train:
        raise ValueError(f"no training segment is longer than the model history ({model.history} samples)")
    t0 = time.perf_counter()
    model.reset_parameters()
    model.gate.fill_(1.0)
    model.fit_normalization(train)
    info = model._fit_params(train, val, tcfg, progress)
    model.eval()
    if tcfg.gate != "off" and val:
        info["gate"] = fit_gate(model, val, rate_hz)
    metrics = {"train": model.evaluate(train), "val": model.evaluate(val) if val else None}
    metrics.update(info)
    metrics["fit_seconds"] = time.perf_counter() - t0
    model.meta.update({
        "kind": model.kind,
        "mdk_mav_version": __version__,
        "model_config": asdict(model.mcfg),
        "train_config": asdict(tcfg),
        "metrics": metrics,
        "val_error_level": model.error_level(val if val else train),
        "n_train_samples": int(sum(len(X) for X in train)),
        "n_val_samples": int(sum(len(X) for X in val)),
    })
    if rate_hz is not None:
        model.meta["rate_hz"] = float(rate_hz)
    horizons = credibility.DEFAULT_LEVEL_HORIZONS if level_horizons is None else level_horizons
    for horizon in sorted({int(n) for n in horizons if int(n) > 1}):
        try:
            credibility.store_horizon_level(model, val if val else train, horizon)
        except ValueError:  # every segment shorter than history + horizon: the twin then runs one-step only
            logger.warning("no_horizon_level", horizon=horizon,
                           reason="segments shorter than history + horizon")
    return metrics


# ------------------------------------------------------------------------------------------ the gate
GATE_GRID = (0.0, 0.25, 0.5, 0.75, 1.0)
GATE_ROLLOUT_S = 0.5  # the horizon the gate also answers for (train.py's comparison horizon)


def pose_mse(model: Forecaster, segs: list[np.ndarray], horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """Per pose channel mean squared error in state z-scores (yaw wrapped): one step, and at the last step
    of ``horizon``-step rollouts from every sample with a full window."""
    e1, eh = [], []
    m = model.n_motors
    std = model.state_std.numpy()[m:]
    for X in segs:
        Y = model.predict(X)[model.history:]
        starts = np.arange(model.history - 1, len(X) - horizon)
        R = model.rollout(X, starts, horizon)[:, -1]
        for target, pred, out in ((X[model.history:], Y, e1), (X[starts + horizon], R, eh)):
            d = target[:, m:] - pred[:, m:]
            d[:, -1] = ft.wrap_angle(d[:, -1])
            out.append((d / std) ** 2)
    return np.concatenate(e1).mean(0), np.concatenate(eh).mean(0)


def fit_gate(model: Forecaster, val: list[np.ndarray], rate_hz: float | None) -> dict | None:
    """Per pose channel g in GATE_GRID: prediction = prior + g * learned residual (Forecaster.gate), chosen
    on the validation flights (never test data) to minimise, per channel, one-step MSE / the prior's plus
    0.5 s rollout MSE / the prior's. A residual that does not help on flights it was not trained on
    collapses to the prior (g = 0). Each g is tried on all channels at once (their coupling through the
    rollout is weak), then the per-channel choice is checked against all-ones and all-zeros as a whole.
    Returns what was chosen, or None for "absolute" (no prior) or validation too short."""
    if not model.relative:
        return None
    horizon = ft.horizon_samples(GATE_ROLLOUT_S, rate_hz or 10.0)
    segs = [X for X in val if len(X) > model.history + horizon]
    if not segs:
        return None
    pose = layout.pose(model.n_motors)
    scores = {}
    with torch.no_grad():
        for g in GATE_GRID:
            model.gate.fill_(1.0)
            model.gate[pose] = g
            scores[g] = pose_mse(model, segs, horizon)
        p1, ph = scores[0.0]

        def rel(e1, eh):  # per channel: one-step and 0.5 s MSE, each relative to the prior's
            return e1 / np.maximum(p1, 1e-12) + eh / np.maximum(ph, 1e-12)

        obj = {g: rel(e1, eh) for g, (e1, eh) in scores.items()}
        best = np.array([min(GATE_GRID, key=lambda g, c=c: obj[g][c]) for c in range(len(p1))])
        model.gate.fill_(1.0)
        model.gate[pose] = torch.from_numpy(best)
        e1, eh = pose_mse(model, segs, horizon)
        total = {"per_channel": float(np.sum(rel(e1, eh)))}
        total.update({g: float(np.sum(obj[g])) for g in (0.0, 1.0)})
        pick = min(total, key=total.get)
        if pick != "per_channel":
            model.gate.fill_(1.0)
            model.gate[pose] = float(pick)
    return {"gate": model.gate.numpy()[pose].tolist(), "objective": total, "horizon": horizon}


# ------------------------------------------------------------------------------------------ training loop
def cache(model: Forecaster, segs: list[np.ndarray], steps: int = 1) -> tuple[dict, np.ndarray]:
    """Network inputs/targets for every sample of the stacked segments, computed once per fit.

    F[j] = input of the window ending at j, u[j] = motors at j, q[j] = target of the step j-1 -> j
    (rows without enough in-segment past hold zeros and are never indexed). Returns the cache and the
    training indices k: samples with a full window, a previous sample (q0) and ``steps`` next ones.
    """
    history = model.history
    Xs = np.concatenate(segs)
    Xt = torch.from_numpy(Xs)
    n = len(Xs)
    F = torch.zeros(n, len(model.lags), model.dim)
    U = torch.zeros(n, model.n_motors)
    Q = torch.zeros(n, model.dim)
    ks, off = [], 0
    with torch.no_grad():
        for X in segs:
            ends = np.arange(off + history - 1, off + len(X))
            for a in range(0, len(ends), 8192):
                e = ends[a : a + 8192]
                W = model._windows(Xt, e)
                F[e] = model._prep(W)
                U[e] = model._u(W[:, -1])
            j = np.arange(off + 1, off + len(X))
            # the sample before j - 1 (row off + 1 has none; its target is never indexed when history >= 2)
            Q[j] = model._target(Xt[j - 1], Xt[j], Xt[np.maximum(j - 2, off)])
            ks.append(np.arange(off + history, off + len(X) - steps))
            off += len(X)
    return {"F": F, "u": U, "q": Q}, np.concatenate(ks)


def batch(c: dict, k: torch.Tensor, steps: int = 1) -> dict:
    """The ``_train_loss`` batch for samples k: F0/F1 = inputs at k and k+1, u0 = motors at k,
    q0/q1 = targets of the steps into k and k+1; with ``steps`` > 1 also U = motors u[k .. k+S-1] and
    Q = targets q[k+1 .. k+S] for a multi-step latent loss."""
    b = {"F0": c["F"][k], "F1": c["F"][k + 1], "u0": c["u"][k], "q0": c["q"][k], "q1": c["q"][k + 1]}
    if steps > 1:
        j = k[:, None] + torch.arange(steps)[None, :]
        b["U"], b["Q"] = c["u"][j], c["q"][j + 1]
    return b


def _val_loss(model: Forecaster, vcache: dict, vks: torch.Tensor) -> float:
    """Mean one-step squared error in target units over the validation samples."""
    with torch.no_grad():
        sq = 0.0
        for a in range(0, len(vks), CHUNK):
            k = vks[a : a + CHUNK]
            err = model._core(vcache["F"][k], vcache["u"][k]) - vcache["q"][k + 1]
            sq += model._sq(err).item() * len(k)
    return sq / len(vks)


def _val_rollout(model: Forecaster, val: list[np.ndarray], horizon: int) -> float:
    """train.select_horizon: the validation pose MSE (state z-scores, summed over the pose channels) at the
    last step of ``horizon``-step rollouts from every sample with a full window."""
    segs = [X for X in val if len(X) > model.history + horizon]
    with torch.no_grad():
        return float(np.sum(pose_mse(model, segs, horizon)[1]))


def optimizer(model: Forecaster, tcfg) -> torch.optim.Optimizer:
    """Adam at train.lr, AdamW with train.weight_decay > 0 (one place for the single-process and the fleet
    trainer)."""
    if tcfg.weight_decay > 0:
        return torch.optim.AdamW(model.parameters(), lr=tcfg.lr, weight_decay=tcfg.weight_decay)
    return torch.optim.Adam(model.parameters(), lr=tcfg.lr)


def add_input_noise(bt: dict, noise: float, gen: torch.Generator) -> dict:
    """train.input_noise: fresh Gaussian noise on the network inputs of both windows of a batch."""
    if noise > 0:
        for key in ("F0", "F1"):
            bt[key] = bt[key] + noise * torch.randn(bt[key].shape, generator=gen)
    return bt


def end_epoch(model, bar, loss_history: list, epochs_run: int, train_loss: float, val_loss: float, t0: float,
              best: float, bad: int, best_state):
    """An epoch's bookkeeping, the same on one process and in a fleet run: its losses into the history and
    the bar, and early stopping's state -> (best, epochs without improvement, best weights)."""
    loss_history.append({"epoch": epochs_run, "train_loss": train_loss, "val_loss": val_loss,
                         "seconds": time.perf_counter() - t0})
    bar.set_postfix(train=f"{train_loss:.4g}", val=f"{val_loss:.4g}")
    if val_loss < best - 1e-12:
        return val_loss, 0, copy.deepcopy(model.state_dict())
    return best, bad + 1, best_state


def train_gradient(model: Forecaster, train: list[np.ndarray], val: list[np.ndarray], tcfg: TrainConfig,
                   progress: bool) -> dict:
    """Adam on ``model._train_loss``; early stopping on validation one-step MSE (see module docstring)."""
    from tqdm import tqdm

    from mdk_mav.training import stream as fleet

    model.set_loss_weights(tcfg.motor_loss_weight, tcfg.huber_delta, tcfg.attitude_loss_weight)
    if fleet.active() is not None:  # a fleet run: every window streamed from the cache, maybe on N ranks
        return fleet.active()(model, tcfg, progress)
    steps = tcfg.rollout_steps if model.multistep else 1
    steps = max(1, min(steps, max(len(X) for X in train) - model.history - 1))  # short flights: fewer steps
    tcache, ks = cache(model, train, steps)
    if val:
        vcache, vks = cache(model, val)
        vks = torch.from_numpy(vks - 1)  # validation may also use the first full window (no q0 needed)
    gen = torch.Generator().manual_seed(tcfg.seed)
    noise = float(tcfg.input_noise)
    select = int(tcfg.select_horizon)
    if select and not any(len(X) > model.history + select for X in val):
        select = 0  # validation too short for that rollout: the one-step loss
    opt = optimizer(model, tcfg)
    # cosine decay to 5 % of lr over the epoch budget: the last epochs polish instead of jittering
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(tcfg.epochs, 1), eta_min=0.05 * tcfg.lr)
    best, best_state, bad, loss_history = float("inf"), None, 0, []
    show = progress and sys.stderr.isatty()
    bar = tqdm(range(tcfg.epochs), desc=f"train {model.kind}", unit="epoch", disable=not show, leave=False)
    ks_t = torch.from_numpy(ks)
    epochs_run = 0
    for epoch in bar:
        model.train()
        t0 = time.perf_counter()
        perm = ks_t[torch.randperm(len(ks_t), generator=gen)]
        tot, nb = 0.0, 0
        for b in range(0, len(perm), tcfg.batch_size):
            bt = add_input_noise(batch(tcache, perm[b : b + tcfg.batch_size], steps), noise, gen)
            loss, _ = model._train_loss(bt)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            tot += float(loss.detach())
            nb += 1
        sched.step()
        model.eval()
        train_loss = tot / max(nb, 1)
        if val and len(vks):
            val_loss = _val_rollout(model, val, select) if select else _val_loss(model, vcache, vks)
        else:
            val_loss = train_loss
        epochs_run = epoch + 1
        best, bad, best_state = end_epoch(model, bar, loss_history, epochs_run, train_loss, val_loss, t0,
                                          best, bad, best_state)
        if bad >= tcfg.patience:
            break
    bar.close()
    if best_state is not None:
        model.load_state_dict(best_state)
    model.eval()
    return {"epochs_run": epochs_run, "best_val_loss": best, "loss_history": loss_history}
