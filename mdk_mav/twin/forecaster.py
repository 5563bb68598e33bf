"""The Forecaster base class: the one interface every twin model (MDK and the baselines) offers.

A forecaster predicts the next 10-D state from a window of the last ``history`` samples. The base class
owns everything that is not the network itself, so every model handles units, yaw and formulation the
same way:

* physical <-> model units. Windows are re-expressed (``formulation``):
  - "absolute" (paper-faithful): the window as is, z-scored; the target is the z-scored next state.
  - "relative" (default): the window relative to its newest sample (features.relative_window: positions
    and yaw minus the current ones, horizontal plane rotated into the current heading frame); the target
    is the increment x[k+1] - x[k] in the current heading frame (features.increment), z-scored with the
    increments' own mean/std. A multirotor's dynamics do not depend on where it is or which way it faces,
    and the increment is what actually has to be learned at 20-50 Hz: an absolute target makes the net
    re-learn the identity map to a precision finer than one step of motion.
  The window z-scores are per (lag, channel), fitted on training windows. All geometry is done in float64,
  only the network runs in float32 (absolute positions of hundreds of metres would lose cm in float32).
* buffers (saved in the checkpoint): ``state_mean/state_std`` (the z-scores of ``normalize``, used by
  credibility; yaw is scaled by its circular spread, not by the std of the unwrapped angle),
  ``in_mean/in_std`` (len(lags), 10) window z-scores, ``q_mean/q_std`` target z-scores.
* ``predict`` / ``rollout`` / ``window_loss`` / ``fit`` plumbing and validation metrics.

A subclass implements ``_core(F, u) -> q`` (normalized window (B, T, 10) and normalized current motors
(B, 4) -> normalized target (B, 10)) and may override ``_train_loss`` (MDK adds its L1/L2 terms),
``_fit_params`` (DMDc solves least squares) and ``rollout`` (MDK rolls out in latent space).
Models are kept in eval mode outside ``fit`` so ``predict`` and ``window_loss`` are deterministic
(dropout off); a fine-tune that wants dropout may call ``.train()`` itself.
"""

from __future__ import annotations

import copy
import sys
import time
from dataclasses import asdict

import numpy as np
import torch
from torch import nn

from mdk_mav import __version__, log
from mdk_mav.config import ModelConfig, TrainConfig
from mdk_mav.twin import features as ft

logger = log.get(__name__)

POSE = slice(4, 10)
_CHUNK = 4096  # windows per forward pass in predict/rollout: bounds memory on long flights


def _as_arrays(segments) -> list[np.ndarray]:
    """Segments, StateSeries, (n, 10) arrays or a list of either -> list of float64 (n, 10) arrays."""
    if segments is None:
        return []
    if hasattr(segments, "segments"):  # a StateSeries
        segments = segments.segments
    if isinstance(segments, np.ndarray):
        segments = [segments]
    out = []
    for s in segments:
        X = np.asarray(getattr(s, "X", s), dtype=np.float64)
        if X.ndim != 2 or X.shape[1] != 10:
            raise ValueError(f"expected (n, 10) state arrays, got shape {X.shape}")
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


def norm_stats(errors: np.ndarray) -> dict:
    """mean / p95 / p99 of a 1-D array of non-negative error magnitudes (NaN-free)."""
    if len(errors) == 0:
        return {"mean": float("nan"), "p95": float("nan"), "p99": float("nan")}
    return {
        "mean": float(np.mean(errors)),
        "p95": float(np.percentile(errors, 95)),
        "p99": float(np.percentile(errors, 99)),
    }


def _std(x: np.ndarray, axis=0) -> np.ndarray:
    s = np.std(x, axis=axis)
    return np.where(s < 1e-9, 1.0, s)  # constant channels (e.g. relative x at lag 0) keep unit scale


class Forecaster(nn.Module):
    kind = "base"
    multistep = False  # True: _train_loss uses the multi-step batch (U, Q) of train.rollout_steps

    def __init__(self, mcfg: ModelConfig | None = None, history: int = 1, lags: list[int] | None = None):
        super().__init__()
        self.mcfg = copy.deepcopy(mcfg) if mcfg is not None else ModelConfig()
        self.mcfg.kind = self.kind
        self.history = int(history)
        self.meta: dict = {}
        # The lags (samples back) the network reads; the window rows it sees are these, oldest first.
        # A sparse set (MDK: 0..3, 5, 10, 15, 20, 40, 60) keeps the cached training inputs small.
        lags = sorted(set(range(self.history) if lags is None else lags) | {0}, reverse=True)
        self.lags = lags
        self._rows = torch.tensor([self.history - 1 - lag for lag in lags])
        H = len(lags)
        self.register_buffer("state_mean", torch.zeros(10, dtype=torch.float64))
        self.register_buffer("state_std", torch.ones(10, dtype=torch.float64))
        self.register_buffer("in_mean", torch.zeros(H, 10, dtype=torch.float64))
        self.register_buffer("in_std", torch.ones(H, 10, dtype=torch.float64))
        self.register_buffer("q_mean", torch.zeros(10, dtype=torch.float64))
        self.register_buffer("q_std", torch.ones(10, dtype=torch.float64))

    # ------------------------------------------------------------------ formulation
    @property
    def relative(self) -> bool:
        return self.mcfg.formulation == "relative"

    def row(self, lag: int) -> int:
        """Index, in the network input F, of the sample ``lag`` steps back."""
        return self.lags.index(lag)

    def _present(self, W: torch.Tensor) -> torch.Tensor:
        """Physical windows (B, history, 10) -> the rows the network reads, in the formulation's frame."""
        W = W[:, self._rows]
        return ft.relative_window(W) if self.relative else W

    def _prep(self, W: torch.Tensor) -> torch.Tensor:
        """Physical float64 windows (B, history, 10) -> normalized float32 input (B, len(lags), 10)."""
        return ((self._present(W) - self.in_mean) / self.in_std).float()

    def _u(self, x: torch.Tensor) -> torch.Tensor:
        """Current motors (B, 10) physical -> normalized control input (B, 4)."""
        return ((x[:, :4] - self.state_mean[:4]) / self.state_std[:4]).float()

    def _q_raw(self, x_cur: torch.Tensor, x_next: torch.Tensor) -> torch.Tensor:
        return ft.increment(x_cur, x_next) if self.relative else x_next.clone()

    def _target(self, x_cur: torch.Tensor, x_next: torch.Tensor) -> torch.Tensor:
        """Normalized float32 target for the step x_cur -> x_next (both physical float64, (B, 10))."""
        return ((self._q_raw(x_cur, x_next) - self.q_mean) / self.q_std).float()

    def _decode_q(self, q: torch.Tensor, x_cur: torch.Tensor) -> torch.Tensor:
        """Normalized target (float32) -> next physical state (float64), given the current state."""
        raw = q.double() * self.q_std + self.q_mean
        return ft.apply_increment(x_cur, raw) if self.relative else raw

    # ------------------------------------------------------------------ model hooks
    def _core(self, F: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def _predict_q(self, W: torch.Tensor) -> torch.Tensor:
        """Physical windows (B, history, 10) float64 -> normalized next-step target (B, 10)."""
        return self._core(self._prep(W), self._u(W[:, -1]))

    def _step(self, W: torch.Tensor) -> torch.Tensor:
        """Physical windows -> physical one-step predictions (float64)."""
        return self._decode_q(self._predict_q(W), W[:, -1])

    def _train_loss(self, b: dict) -> tuple[torch.Tensor, dict]:
        """Training loss on a batch of cached inputs for samples k (see ``train_gradient``):
        F0/F1 = network inputs at k and k+1, u0 = motors at k, q0/q1 = targets of the steps into k and k+1.

        The default is the one-step prediction MSE in target units.
        """
        loss = torch.mean((self._core(b["F0"], b["u0"]) - b["q1"]) ** 2)
        return loss, {"pred": float(loss.detach())}

    def reset_parameters(self) -> None:
        """Fresh random weights (drawn from torch's seeded generator): ``fit`` always trains from scratch."""
        def reset(mod: nn.Module) -> None:
            for c in mod.children():  # the outermost module that knows how to reset itself does it
                if hasattr(c, "reset_parameters"):
                    c.reset_parameters()
                else:
                    reset(c)

        reset(self)

    @property
    def trainable(self) -> bool:
        return any(p.requires_grad for p in self.parameters())

    # ------------------------------------------------------------------ public API (physical units)
    def normalize(self, X: np.ndarray) -> np.ndarray:
        """z-scores of states with the stored training mean/std (float64, same shape as X)."""
        X = np.asarray(X, dtype=np.float64)
        return (X - self.state_mean.numpy()) / self.state_std.numpy()

    def _windows(self, X: torch.Tensor, ends: np.ndarray) -> torch.Tensor:
        """Windows of ``history`` rows ending at the given sample indices -> (len(ends), history, 10)."""
        idx = torch.as_tensor(ends)[:, None] + torch.arange(-self.history + 1, 1)[None, :]
        return X[idx]

    def predict(self, X: np.ndarray) -> np.ndarray:
        """Y[k] = one-step prediction of X[k] from X[:k]; rows k < history are NaN."""
        X = _check_X(X)
        n, H = len(X), self.history
        Y = np.full((n, 10), np.nan)
        if n <= H:
            return Y
        Xt = torch.from_numpy(X)
        with torch.inference_mode():
            for a in range(H - 1, n - 1, _CHUNK):
                ends = np.arange(a, min(a + _CHUNK, n - 1))
                Y[ends + 1] = self._step(self._windows(Xt, ends)).numpy()
        return Y

    def predict_one(self, window: np.ndarray) -> np.ndarray:
        """Prediction of the next sample from the last ``history`` samples (history, 10) -> (10,).

        The daemon's per-sample path. Models with a numpy ``_core_np`` (MDK, Koopman, DMDc) skip torch
        entirely: one sample through a few 64-wide layers is dominated by torch's per-op dispatch
        (~10 us/op), numpy float64 on cached weight copies is several times faster. The cache is keyed
        on the parameters' in-place version counters, so an optimizer step or a load_state_dict (the
        evolution fine-tune) invalidates it.
        """
        W = np.asarray(window, dtype=np.float64)[-self.history :]
        if W.shape != (self.history, 10):
            raise ValueError(f"predict_one needs the last {self.history} samples, got shape {W.shape}")
        core = getattr(self, "_core_np", None)
        if core is None:
            with torch.inference_mode():
                return self._step(torch.from_numpy(W[None]))[0].numpy()
        c = self._np_cache()
        F, u = self._input_np(W, c)
        return self._decode_q_np(core(F, u, c)[None], W[-1][None], c)[0]

    def _input_np(self, W: np.ndarray, c: dict) -> tuple[np.ndarray, np.ndarray]:
        """numpy twin of ``_prep`` / ``_u`` for one physical window (history, 10) -> (F, u)."""
        R = W[c["rows"]].copy()
        cur = W[-1]
        if self.relative:
            R[:, 4:7] -= cur[4:7]
            R[:, 9] = np.arctan2(np.sin(R[:, 9] - cur[9]), np.cos(R[:, 9] - cur[9]))
            co, si = np.cos(cur[9]), np.sin(cur[9])
            R[:, 4], R[:, 5] = co * R[:, 4] + si * R[:, 5], -si * R[:, 4] + co * R[:, 5]
        F = (R - c["in_mean"]) / c["in_std"]
        u = (cur[:4] - c["state_mean"][:4]) / c["state_std"][:4]
        return F, u

    def _decode_q_np(self, q: np.ndarray, cur: np.ndarray, c: dict) -> np.ndarray:
        """numpy twin of ``_decode_q`` for B rows: normalized targets q (B, 10), states cur (B, 10)."""
        raw = q * c["q_std"] + c["q_mean"]
        if not self.relative:
            return raw
        co, si = np.cos(cur[:, 9]), np.sin(cur[:, 9])
        raw[:, 4], raw[:, 5] = co * raw[:, 4] - si * raw[:, 5], si * raw[:, 4] + co * raw[:, 5]
        return cur + raw

    def _np_cache(self) -> dict:
        # Walking the module tree for the tensors costs more than the whole numpy forward pass; the list
        # is taken once (parameters are only ever updated in place: optimizer steps, copy_, load_state_dict).
        tensors = self.__dict__.get("_np_tensors")
        if tensors is None:
            tensors = self._np_tensors = list(self.parameters()) + list(self.buffers())
        # a copied model has a new list (deepcopy), so its versions are never mistaken for the original's
        key = (id(tensors), [t._version for t in tensors])
        c = getattr(self, "_np", None)
        if c is None or c["key"] != key:
            c = {name: t.detach().double().numpy().copy() for name, t in self.named_parameters()}
            c.update({name: t.detach().double().numpy().copy() for name, t in self.named_buffers()})
            c["rows"] = self._rows.numpy()
            c["key"] = key
            self._np = c
        return c

    def _check_starts(self, X: np.ndarray, starts, H: int) -> np.ndarray:
        starts = np.asarray(starts, dtype=np.int64).reshape(-1)
        if H < 1:
            raise ValueError(f"rollout horizon must be >= 1, got {H}")
        if len(starts) and (starts.min() < self.history - 1 or starts.max() + H > len(X)):
            raise ValueError(
                f"rollout starts must lie in [{self.history - 1}, {len(X) - H}] for n={len(X)}, H={H}"
            )
        return starts

    def rollout(self, X: np.ndarray, starts, H: int) -> np.ndarray:
        """(len(starts), H, 10): predictions of X[s+1 .. s+H] from X[..s], feeding back predictions and
        the recorded motors X[s .. s+H-1, :4] as control input (the predicted motors are reported but
        the window always carries the recorded ones)."""
        X = _check_X(X)
        starts = self._check_starts(X, starts, H)
        out = np.full((len(starts), H, 10), np.nan)
        Xt = torch.from_numpy(X)
        with torch.inference_mode():
            for a in range(0, len(starts), _CHUNK):
                s = starts[a : a + _CHUNK]
                out[a : a + len(s)] = self._rollout_batch(Xt, s, H).numpy()
        return out

    def _rollout_batch(self, Xt: torch.Tensor, s: np.ndarray, H: int) -> torch.Tensor:
        W = self._windows(Xt, s).clone()
        preds = []
        for h in range(H):
            y = self._step(W)
            preds.append(y)
            if h + 1 < H:
                nxt = y.clone()
                nxt[:, :4] = Xt[torch.as_tensor(s + h + 1), :4]  # recorded motors = control input
                W = torch.cat([W[:, 1:], nxt[:, None]], dim=1)
        return torch.stack(preds, dim=1)

    def window_loss(self, X) -> torch.Tensor:
        """Differentiable mean one-step MSE over a window X (n, 10), n > history.

        Units: the model's normalized target units (z-scored increments for "relative", z-scored states
        for "absolute"); both are the same error y - y_hat up to a fixed per-channel scale. For models
        without parameters (persistence, constant velocity) the result carries no gradient.
        """
        Xt = torch.as_tensor(np.asarray(X, dtype=np.float64) if not isinstance(X, torch.Tensor) else X)
        Xt = Xt.double()
        n = Xt.shape[0]
        if Xt.ndim != 2 or Xt.shape[1] != 10 or n <= self.history:
            raise ValueError(f"window_loss needs X of shape (n > {self.history}, 10), got {tuple(Xt.shape)}")
        ends = np.arange(self.history - 1, n - 1)
        W = self._windows(Xt, ends)
        q = self._predict_q(W)
        return torch.mean((q - self._target(W[:, -1], Xt[ends + 1])) ** 2)

    def window_objective(self, X, steps: int | None = None):
        """A zero-argument callable: the model's own training loss (``_train_loss``: for MDK the paper's
        reconstruction + linearity + multi-step prediction losses) on the samples of window X (n, 10).

        The evolution's ``evolution.loss: train``. Inputs and targets are computed once here (they do not
        depend on the weights); ``steps`` = the multi-step length (default: the model's
        train.rollout_steps, fewer on a short window), 1 for models without a multi-step loss.
        """
        X = _check_X(X)
        if not self.multistep:
            steps = 1
        elif steps is None:
            steps = int((self.meta.get("train_config") or {}).get("rollout_steps", 1) or 1)
        steps = max(1, min(int(steps), len(X) - self.history - 2))
        if len(X) < self.history + steps + 2:
            raise ValueError(f"window of {len(X)} rows is too short for history {self.history}")
        cache, ks = _cache(self, [X], steps)
        batch = _batch(cache, torch.from_numpy(ks), steps)
        return lambda: self._train_loss(batch)[0]

    # ------------------------------------------------------------------ fitting
    def fit_normalization(self, segments: list[np.ndarray]) -> None:
        """z-scores of states, windows and targets from training segments (windows subsampled)."""
        segs = [X for X in segments if len(X) > self.history]
        if not segs:
            raise ValueError(f"no training segment is longer than the model history ({self.history} samples)")
        allX = np.concatenate(segs)
        mean, std = allX.mean(0), _std(allX)
        # Unwrapped yaw drifts by whole turns over a flight (std of 30 rad on the sample flight), which
        # would make any yaw error invisible in normalize(); scale yaw by its spread on the circle instead.
        c = np.arctan2(np.mean(np.sin(allX[:, 9])), np.mean(np.cos(allX[:, 9])))
        std[9] = _std(ft.wrap_angle(allX[:, 9] - c))
        self.state_mean.copy_(torch.from_numpy(mean))
        self.state_std.copy_(torch.from_numpy(std))
        Xs, ends = _slices(segs, self.history, extra=1)
        Xt = torch.from_numpy(Xs)
        if len(ends) > 20000:  # the statistics do not need every window
            ends = ends[np.linspace(0, len(ends) - 1, 20000).astype(np.int64)]
        W = self._windows(Xt, ends)
        q = self._q_raw(W[:, -1], Xt[torch.as_tensor(ends + 1)]).numpy()
        self.q_mean.copy_(torch.from_numpy(q.mean(0)))
        self.q_std.copy_(torch.from_numpy(_std(q)))
        R = self._present(W).numpy()
        self.in_mean.copy_(torch.from_numpy(R.mean(0)))
        self.in_std.copy_(torch.from_numpy(_std(R)))

    def _fit_params(self, train: list[np.ndarray], val: list[np.ndarray], tcfg: TrainConfig,
                    progress: bool) -> dict:
        """Gradient training with Adam on the model's ``_train_loss``, early stopping on validation."""
        return train_gradient(self, train, val, tcfg, progress)

    def fit(self, train_segments, val_segments=None, tcfg: TrainConfig | None = None, progress: bool = True,
            rate_hz: float | None = None, level_horizons=None) -> dict:
        """Fit normalization and parameters; returns metrics (also stored in ``meta``).

        Without ``val_segments`` the last ``tcfg.val_fraction`` of each training segment is held out.
        The validation error levels credibility scales by are stored in meta: one-step, and H-step for
        each H in ``level_horizons`` (default credibility.DEFAULT_LEVEL_HORIZONS, the default
        credibility.horizon).
        """
        tcfg = tcfg or TrainConfig()
        seed_everything(tcfg.seed, tcfg.threads)
        train = _as_arrays(train_segments)
        val = _as_arrays(val_segments)
        if not val:
            train, val = split_by_time(train, tcfg.val_fraction)
        train = [X for X in train if len(X) > self.history + 1]
        val = [X for X in val if len(X) > self.history + 1]
        if not train:
            raise ValueError(f"no training segment is longer than the model history ({self.history} samples)")
        t0 = time.perf_counter()
        self.reset_parameters()
        self.fit_normalization(train)
        info = self._fit_params(train, val, tcfg, progress)
        self.eval()
        metrics = {"train": self.evaluate(train), "val": self.evaluate(val) if val else None}
        metrics.update(info)
        metrics["fit_seconds"] = time.perf_counter() - t0
        self.meta.update({
            "kind": self.kind,
            "mdk_mav_version": __version__,
            "model_config": asdict(self.mcfg),
            "train_config": asdict(tcfg),
            "metrics": metrics,
            "val_error_level": self.error_level(val if val else train),
            "n_train_samples": int(sum(len(X) for X in train)),
            "n_val_samples": int(sum(len(X) for X in val)),
        })
        if rate_hz is not None:
            self.meta["rate_hz"] = float(rate_hz)
        from mdk_mav.twin import credibility  # credibility's scales come from here; it imports no model code

        for H in sorted({int(h) for h in (credibility.DEFAULT_LEVEL_HORIZONS if level_horizons is None
                                          else level_horizons) if int(h) > 1}):
            try:
                credibility.store_horizon_level(self, val if val else train, H)
            except ValueError:  # every segment shorter than history + H: the twin then runs one-step only
                logger.warning("no_horizon_level", horizon=H, reason="segments shorter than history + H")
        return metrics

    # ------------------------------------------------------------------ metrics
    def evaluate(self, segments, horizon: int | None = None) -> dict:
        """Normalized (state z-score) RMSE of one-step predictions on pose and all channels, and of an
        H-step rollout started at every valid sample when ``horizon`` is given."""
        segs = _as_arrays(segments)
        err = []
        roll = []
        for X in segs:
            if len(X) <= self.history:
                continue
            Y = self.predict(X)
            ok = ~np.isnan(Y[:, 0])
            err.append(self.normalize(X[ok]) - self.normalize(Y[ok]))
            if horizon and len(X) > self.history + horizon:
                starts = np.arange(self.history - 1, len(X) - horizon)
                R = self.rollout(X, starts, horizon)[:, -1]
                roll.append(self.normalize(X[starts + horizon]) - self.normalize(R))
        out = {"n": int(sum(len(e) for e in err))}
        if err:
            E = np.concatenate(err)
            out.update(rmse_pose=float(np.sqrt(np.mean(E[:, POSE] ** 2))),
                       rmse_all=float(np.sqrt(np.mean(E**2))))
        if roll:
            E = np.concatenate(roll)
            out.update(horizon=int(horizon), roll_rmse_pose=float(np.sqrt(np.mean(E[:, POSE] ** 2))),
                       roll_rmse_all=float(np.sqrt(np.mean(E**2))))
        return out

    def error_level(self, segments) -> dict:
        """One-step error level for credibility scaling: mean/p95/p99 over samples of ||y - y_hat|| and of
        ||y(t) - y(t-1)|| (Euclidean, state z-score units), over the 6 pose channels and over all 10."""
        e_pose, e_all, d_pose, d_all = [], [], [], []
        for X in _as_arrays(segments):
            if len(X) <= self.history:
                continue
            Y = self.predict(X)
            ok = ~np.isnan(Y[:, 0])
            E = self.normalize(X[ok]) - self.normalize(Y[ok])
            D = np.diff(self.normalize(X), axis=0)[ok[1:]]
            e_pose.append(np.linalg.norm(E[:, POSE], axis=1))
            e_all.append(np.linalg.norm(E, axis=1))
            d_pose.append(np.linalg.norm(D[:, POSE], axis=1))
            d_all.append(np.linalg.norm(D, axis=1))
        cat = lambda xs: np.concatenate(xs) if xs else np.zeros(0)  # noqa: E731
        return {
            "pose": norm_stats(cat(e_pose)), "all": norm_stats(cat(e_all)),
            "dy_pose": norm_stats(cat(d_pose)), "dy_all": norm_stats(cat(d_all)),
            "n": int(len(cat(e_all))), "units": "state z-score (Forecaster.normalize), Euclidean norm",
        }


def _check_X(X) -> np.ndarray:
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != 10:
        raise ValueError(f"expected states of shape (n, 10), got {X.shape}")
    return X


def _slices(segs: list[np.ndarray], history: int, extra: int) -> tuple[np.ndarray, np.ndarray]:
    """All segments stacked + the indices k of samples that have ``history - 1 + before`` past samples and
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


def _cache(model: Forecaster, segs: list[np.ndarray], steps: int = 1) -> tuple[dict, np.ndarray]:
    """Network inputs/targets for every sample of the stacked segments, computed once per fit.

    F[j] = input of the window ending at j, u[j] = motors at j, q[j] = target of the step j-1 -> j
    (rows without enough in-segment past hold zeros and are never indexed). Returns the cache and the
    training indices k: samples with a full window, a previous sample (q0) and ``steps`` next ones.
    """
    H = model.history
    Xs = np.concatenate(segs)
    Xt = torch.from_numpy(Xs)
    n = len(Xs)
    F = torch.zeros(n, len(model.lags), 10)
    U = torch.zeros(n, 4)
    Q = torch.zeros(n, 10)
    ks, off = [], 0
    with torch.no_grad():
        for X in segs:
            ends = np.arange(off + H - 1, off + len(X))
            for a in range(0, len(ends), 8192):
                e = ends[a : a + 8192]
                W = model._windows(Xt, e)
                F[e] = model._prep(W)
                U[e] = model._u(W[:, -1])
            j = np.arange(off + 1, off + len(X))
            Q[j] = model._target(Xt[j - 1], Xt[j])
            ks.append(np.arange(off + H, off + len(X) - steps))
            off += len(X)
    return {"F": F, "u": U, "q": Q}, np.concatenate(ks)


def _batch(c: dict, k: torch.Tensor, steps: int = 1) -> dict:
    b = {"F0": c["F"][k], "F1": c["F"][k + 1], "u0": c["u"][k], "q0": c["q"][k], "q1": c["q"][k + 1]}
    if steps > 1:  # motors u[k .. k+S-1] and targets q[k+1 .. k+S] for a multi-step latent loss
        j = k[:, None] + torch.arange(steps)[None, :]
        b["U"], b["Q"] = c["u"][j], c["q"][j + 1]
    return b


def train_gradient(model: Forecaster, train: list[np.ndarray], val: list[np.ndarray], tcfg: TrainConfig,
                   progress: bool) -> dict:
    """Adam on ``model._train_loss`` over shuffled mini-batches; early stopping on validation one-step MSE.

    Inputs and targets are computed once (they do not depend on the weights), so an epoch costs only
    the network passes.
    """
    from tqdm import tqdm

    steps = tcfg.rollout_steps if model.multistep else 1
    steps = max(1, min(steps, max(len(X) for X in train) - model.history - 1))  # short flights: fewer steps
    cache, ks = _cache(model, train, steps)
    if val:
        vcache, vks = _cache(model, val)
        vks = torch.from_numpy(vks - 1)  # validation may also use the first full window (no q0 needed)
    gen = torch.Generator().manual_seed(tcfg.seed)
    opt = torch.optim.Adam(model.parameters(), lr=tcfg.lr)
    # cosine decay to 5 % of lr over the epoch budget: the last epochs polish instead of jittering
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(tcfg.epochs, 1), eta_min=0.05 * tcfg.lr)
    best, best_state, bad, history = float("inf"), None, 0, []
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
            loss, _ = model._train_loss(_batch(cache, perm[b : b + tcfg.batch_size], steps))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            tot += float(loss.detach())
            nb += 1
        sched.step()
        model.eval()
        train_loss = tot / max(nb, 1)
        if val and len(vks):
            with torch.no_grad():
                sq = 0.0
                for a in range(0, len(vks), _CHUNK):
                    k = vks[a : a + _CHUNK]
                    err = model._core(vcache["F"][k], vcache["u"][k]) - vcache["q"][k + 1]
                    sq += torch.sum(err**2).item()
                val_loss = sq / (len(vks) * 10)
        else:
            val_loss = train_loss
        epochs_run = epoch + 1
        history.append({"epoch": epochs_run, "train_loss": train_loss, "val_loss": val_loss,
                        "seconds": time.perf_counter() - t0})
        bar.set_postfix(train=f"{train_loss:.4g}", val=f"{val_loss:.4g}")
        if val_loss < best - 1e-12:
            best, bad = val_loss, 0
            best_state = copy.deepcopy(model.state_dict())
        else:
            bad += 1
            if bad >= tcfg.patience:
                break
    bar.close()
    if best_state is not None:
        model.load_state_dict(best_state)
    model.eval()
    return {"epochs_run": epochs_run, "best_val_loss": best, "loss_history": history}
