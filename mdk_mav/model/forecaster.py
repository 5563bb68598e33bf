"""The Forecaster base class: the one interface every twin model (MDK and the baselines) offers.

A forecaster predicts the next state (N motors + 6 pose channels, mdk_mav.layout; the paper's 10-D state
is the quad case) from a window of the last ``history`` samples. The base class
owns everything that is not the network itself, so every model handles units, yaw and formulation the
same way:

* physical <-> model units. Windows are re-expressed (``formulation``):
  - "absolute" (paper-faithful): the window as is, z-scored; the target is the z-scored next state.
  - "relative" (default): the window relative to its newest sample (features.relative_window: positions
    and yaw minus the current ones, horizontal plane rotated into the current heading frame); the target
    is the increment x[k+1] - x[k] in the current heading frame (features.increment), z-scored with the
    increments' own mean/std: a residual on persistence.
  - "kinematic": the "relative" window; the target is the increment minus the constant-velocity prior
    x[k] - x[k-1] (features.kinematic_target: a residual on constant velocity; motors persist). Needs
    two samples, so every model's history is at least 2.
  - "damped": "kinematic" with the prior's step scaled per channel by ``beta`` (fitted on the training
    data with the z-scores, features.fit_damping): between persistence (0) and constant velocity (1).
  A multirotor's dynamics do not depend on where it is or which way it faces, and the increment is what
  actually has to be learned at 20-50 Hz: an absolute target makes the net re-learn the identity map to
  a precision finer than one step of motion.
  The window z-scores are per (lag, channel), fitted on training windows. All geometry is done in float64,
  only the network runs in float32 (absolute positions of hundreds of metres would lose cm in float32).
* buffers (saved in the checkpoint): ``state_mean/state_std`` (the z-scores of ``normalize``, used by
  credibility; yaw is scaled by its circular spread, not by the std of the unwrapped angle),
  ``in_mean/in_std`` (len(lags), D) window z-scores, ``q_mean/q_std`` target z-scores.
* the public API in physical units: ``predict`` / ``predict_one`` / ``rollout`` / ``window_loss`` /
  ``window_objective`` / ``evaluate`` / ``error_level`` / ``numpy_kernel``; ``_train_loss`` on a batch
  (batches.py) is the loss the training loop and the evolution minimise.

A model knows no trainer: ``mdk_mav.training.fit.fit(model, ...)`` fits it. Elsewhere here: the training
batches in ``batches.py``, the z-scores in ``normalize.py``, metrics in ``metrics.py``, the numpy fast path
in ``kernel.py``.

Extras (issue 21, ``model.extras``): a model may read the control loop's signals beside the state
(layout.EXTRA_GROUPS). Its arrays are then the state and its extras' columns side by side, (n, D +
n_extra) (``check_states`` takes states (n, D), the state + the 12 contract extras (n, D + 12), or that
selection; missing extras are NaN and read as their training mean: the model falls back to the state).
The extras enter the network input F next to the state at every lag (setpoints as the setpoint error
des - actual, velocity in the heading frame: ``features.relative_extras``), and the setpoint groups also
enter the control ``u`` next to the motors (``model.extras_in``: both | embedding | control). The target,
the predictions and every score stay the D-channel state.

A subclass implements ``_core(F, u) -> q`` (normalized window (B, T, D) and normalized current motors
(B, N) -> normalized target (B, D), D = N + 6) and may override ``_train_loss`` (MDK adds its L1/L2
terms), ``solve`` (a model fitted in closed form: DMDc's least squares), ``_rollout_batch`` (MDK rolls out
in latent space) and ``_numpy_kernel`` (a kernel.Kernel for the numpy fast path; default None = torch path).
Models are kept in eval mode outside training so ``predict`` and ``window_loss`` are deterministic
(dropout off); a fine-tune that wants dropout may call ``.train()`` itself.
"""

from __future__ import annotations

import copy

import numpy as np
import torch
from torch import nn

from mdk_mav import POSE, layout  # noqa: F401  (POSE: old import path)
from mdk_mav.model import batches, metrics
from mdk_mav.model import features as ft
from mdk_mav.model.batches import CHUNK
from mdk_mav.model.extras import note_missing
from mdk_mav.model.kernel import Kernel
from mdk_mav.settings.model import ModelConfig
from mdk_mav.settings.train import TrainConfig


def check_states(X, dim: int = 10) -> np.ndarray:
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != dim:
        raise ValueError(f"expected states of shape (n, {dim}), got {X.shape}")
    return X


class Forecaster(nn.Module):
    kind = "base"
    multistep = False  # True: _train_loss uses the multi-step batch (U, Q) of train.rollout_steps

    def __init__(self, mcfg: ModelConfig | None = None, history: int = 1, lags: list[int] | None = None,
                 n_motors: int = 4):
        super().__init__()
        # The frame the model is built for: its state is n_motors motors + the six pose channels.
        self.n_motors = layout.check_n_motors(n_motors)
        self.dim = d = layout.state_dim(self.n_motors)
        self.mcfg = copy.deepcopy(mcfg) if mcfg is not None else ModelConfig()
        self.mcfg.kind = self.kind
        if self.kind in ("persistence", "constvel"):
            self.mcfg.extras = []  # the kinematic baselines read the state only, whatever the config says
        # the extra signal groups this model reads, in the contract's order, and their layout
        self.extras = tuple(g for g in layout.EXTRA_GROUPS if g in (self.mcfg.extras or []))
        self.extra_cols = layout.extra_columns(self.mcfg.extras or [])
        self.n_extra = len(self.extra_cols)
        self.width = d + self.n_extra  # the network input's channels per lag
        ctrl = [3 * i + j for i, g in enumerate(self.extras) if g in layout.CONTROL_GROUPS for j in range(3)]
        where = getattr(self.mcfg, "extras_in", "both")
        # the commands that join u: the roll / pitch setpoints as they are (body angles: heading-invariant)
        # and the rate setpoints; never a measured quantity, so a rollout's u at a future step reads only
        # the recorded commands (the setpoint *error* des - actual would read the measured attitude)
        cmds = [3 * i + j for i, g in enumerate(self.extras) if g in layout.CONTROL_GROUPS
                for j in ((0, 1) if g == "att_target" else (0, 1, 2))]
        self.u_extra = cmds if where in ("both", "control") else []
        self.f_mask = ctrl if where == "control" else []  # setpoint channels kept out of the embedding
        self.n_u = self.n_motors + len(self.u_extra)
        # the kinematic prior reads x[k-1]: every model of that formulation sees at least two samples
        self.history = max(int(history), 2 if self.mcfg.formulation in ("kinematic", "damped") else 1)
        self.meta: dict = {}
        # The lags (samples back) the network reads; the window rows it sees are these, oldest first.
        # A sparse set (MDK: 0..3, 5, 10, 15, 20, 40, 60) keeps the cached training inputs small.
        lags = sorted(set(range(self.history) if lags is None else lags) | {0}, reverse=True)
        self.lags = lags
        self.input_rows = torch.tensor([self.history - 1 - lag for lag in lags])  # window rows -> F rows
        n_lags = len(lags)
        self.register_buffer("state_mean", torch.zeros(d, dtype=torch.float64))
        self.register_buffer("state_std", torch.ones(d, dtype=torch.float64))
        self.register_buffer("in_mean", torch.zeros(n_lags, self.width, dtype=torch.float64))
        self.register_buffer("in_std", torch.ones(n_lags, self.width, dtype=torch.float64))
        self.register_buffer("q_mean", torch.zeros(d, dtype=torch.float64))
        self.register_buffer("q_std", torch.ones(d, dtype=torch.float64))
        # per-channel shrinkage of the learned residual towards the formulation's prior (persistence for
        # "relative", constant velocity for "kinematic"); 1 = as trained, 0 = the prior alone. Fitted on
        # the validation flights after training (train.gate, training/gate.py); unused for "absolute".
        self.register_buffer("gate", torch.ones(d, dtype=torch.float64))
        # the damped prior's per-channel velocity retention ("damped": fitted with the z-scores; else 1)
        self.register_buffer("beta", torch.ones(d, dtype=torch.float64))
        # model.prior measured: the mix of the last step and the measured one (fitted in fit_normalization)
        self.register_buffer("beta_mix", torch.ones(d, dtype=torch.float64))
        self.register_buffer("kappa", torch.zeros(d, dtype=torch.float64))
        # z-scores of the commands in u beyond the motors (fitted with the others; model.extras)
        self.register_buffer("u_mean", torch.zeros(len(self.u_extra), dtype=torch.float64))
        self.register_buffer("u_std", torch.ones(len(self.u_extra), dtype=torch.float64))
        # the grid step (s) the model was fitted at: window-feedback rollouts derive a predicted row's body
        # rates and velocity from the predicted step (features.next_extras)
        self.register_buffer("sample_dt", torch.tensor(0.05, dtype=torch.float64))

    def check_states(self, X) -> np.ndarray:
        """X as float64 (n, width) for this model: states (n, D) (extras NaN), states + the 12 contract
        extras (n, D + 12, layout.EXTRA_FIELDS) or already this model's (n, width); else a ValueError."""
        X = np.asarray(X, dtype=np.float64)
        if X.ndim == 2 and X.shape[1] == self.width:
            pass
        elif X.ndim == 2 and X.shape[1] == self.dim + layout.N_EXTRA:
            X = np.ascontiguousarray(X[:, list(range(self.dim)) + [self.dim + c for c in self.extra_cols]])
        else:
            X = check_states(X, self.dim)
            if self.n_extra:  # no extras in this data: NaN, read as the training mean (the state alone)
                X = np.hstack([X, np.full((len(X), self.n_extra), np.nan)])
        if self.n_extra and not self.__dict__.get("_extras_noted"):
            note_missing(self, X)  # once: the one line when this log / link lacks a group the model reads
        return X

    # ------------------------------------------------------------------ formulation: frames and units
    @property
    def relative(self) -> bool:
        """Windows relative to the newest sample, targets increments ("relative" and "kinematic")."""
        return self.mcfg.formulation in ("relative", "kinematic", "damped")

    @property
    def kinematic(self) -> bool:
        """Targets are residuals on (damped) constant velocity (needs the previous sample, see _prev)."""
        return self.mcfg.formulation in ("kinematic", "damped")

    @staticmethod
    def _prev(W: torch.Tensor) -> torch.Tensor | None:
        """The sample before the newest of windows (B, T, D), None for one-sample windows."""
        return W[:, -2] if W.shape[1] >= 2 else None

    def row(self, lag: int) -> int:
        """Index, in the network input F, of the sample ``lag`` steps back."""
        return self.lags.index(lag)

    def _present(self, W: torch.Tensor) -> torch.Tensor:
        """Physical windows (B, history, width) -> the rows the network reads, in the formulation's frame."""
        W = W[:, self.input_rows]
        S = W[..., : self.dim]
        R = ft.relative_window(S) if self.relative else S
        if not self.n_extra:
            return R
        E = W[..., self.dim :]
        E = ft.relative_extras(E, S, self.extras) if self.relative else E
        return torch.cat([R, E], dim=-1)

    def _prep(self, W: torch.Tensor) -> torch.Tensor:
        """Physical float64 windows (B, history, width) -> normalized float32 input (B, len(lags), width);
        a missing extra (NaN) reads as its training mean (0), setpoints kept out with extras_in control."""
        F = (self._present(W) - self.in_mean) / self.in_std
        if self.n_extra:
            F = torch.nan_to_num(F, nan=0.0)
            if self.f_mask:
                F[..., [self.dim + c for c in self.f_mask]] = 0.0
        return F.float()

    def _u_commands(self, x: torch.Tensor) -> torch.Tensor:
        """The recorded commands of samples (B, width) that join u, physical (B, n_u - N)."""
        return x[:, [self.dim + c for c in self.u_extra]]

    def _u(self, x: torch.Tensor) -> torch.Tensor:
        """Current sample (B, width) physical -> normalized control input (B, n_u): the N motors, then the
        roll / pitch and rate setpoints when they enter u (model.extras_in); a missing one reads 0 (its
        training mean)."""
        m = self.n_motors
        u = (x[:, :m] - self.state_mean[:m]) / self.state_std[:m]
        if self.u_extra:
            z = (self._u_commands(x) - self.u_mean) / self.u_std
            u = torch.cat([u, torch.nan_to_num(z, nan=0.0)], dim=1)
        return u.float()

    @property
    def measured_prior(self) -> bool:
        """model.prior measured on a damped model that reads rates or velocity."""
        return (getattr(self.mcfg, "prior", "last_step") == "measured" and self.mcfg.formulation == "damped"
                and bool({"rates", "velocity"} & set(self.extras)))

    def _prior_d(self, x_prev: torch.Tensor, x_cur: torch.Tensor, measured: bool = True) -> torch.Tensor:
        """The kinematic prior's increment from x_cur in its heading frame (B, D), from rows of any width:
        the (damped) last step, or with the measured prior its mix with the measured step (``measured``
        False: x_cur is a predicted row, whose rates were derived, not measured: the damped prior)."""
        d = self.dim
        last = ft.step_prior(x_prev[..., :d], x_cur[..., :d], self.n_motors)
        if not (self.measured_prior and measured) or x_cur.shape[-1] == d:
            return last * self.beta
        ms = ft.measured_step(x_cur, self.extras, d, float(self.sample_dt))
        return ft.mixed_step(last, ms, self.beta, self.beta_mix, self.kappa)

    def _q_raw(self, x_cur: torch.Tensor, x_next: torch.Tensor,
               x_prev: torch.Tensor | None = None) -> torch.Tensor:
        d = self.dim  # the target is the state's, whatever extras the rows carry
        if self.kinematic:
            return ft.increment(x_cur[..., :d], x_next[..., :d]) - self._prior_d(x_prev, x_cur)
        x_cur, x_next = x_cur[..., :d], x_next[..., :d]
        return ft.increment(x_cur, x_next) if self.relative else x_next.clone()

    def _target(self, x_cur: torch.Tensor, x_next: torch.Tensor,
                x_prev: torch.Tensor | None = None) -> torch.Tensor:
        """Normalized float32 target for the step x_cur -> x_next (both physical float64, (B, D));
        ``x_prev`` (the sample before x_cur) is needed by the kinematic formulation only."""
        return ((self._q_raw(x_cur, x_next, x_prev) - self.q_mean) / self.q_std).float()

    def _decode_q(self, q: torch.Tensor, x_cur: torch.Tensor,
                  x_prev: torch.Tensor | None = None, measured: bool = True) -> torch.Tensor:
        """Normalized target (float32) -> next physical state (float64), given the current state (and the
        previous one for "kinematic")."""
        raw = q.double() * self.q_std + self.q_mean
        if self.relative:
            raw = raw * self.gate
        if self.kinematic:
            return ft.apply_increment(x_cur[..., : self.dim], raw + self._prior_d(x_prev, x_cur, measured))
        x_cur = x_cur[..., : self.dim]
        return ft.apply_increment(x_cur, raw) if self.relative else raw

    def _windows(self, X: torch.Tensor, ends: np.ndarray) -> torch.Tensor:
        """Windows of ``history`` rows ending at the given sample indices -> (len(ends), history, D)."""
        idx = torch.as_tensor(ends)[:, None] + torch.arange(-self.history + 1, 1)[None, :]
        return X[idx]

    # ------------------------------------------------------------------ model hooks
    def _core(self, F: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def _predict_q(self, W: torch.Tensor) -> torch.Tensor:
        """Physical windows (B, history, D) float64 -> normalized next-step target (B, D)."""
        return self._core(self._prep(W), self._u(W[:, -1]))

    def _step(self, W: torch.Tensor, measured: bool = True) -> torch.Tensor:
        """Physical windows -> physical one-step predictions (float64)."""
        return self._decode_q(self._predict_q(W), W[:, -1], self._prev(W), measured)

    def configure_loss(self, tcfg: TrainConfig) -> None:
        """The loss as train.* defines it (the training loop calls this before its first step; a loaded
        model's fine-tune gets it from the train config stored in its meta, ``_sq``)."""
        self.set_loss_weights(tcfg.motor_loss_weight, tcfg.huber_delta, tcfg.attitude_loss_weight)

    def set_loss_weights(self, motor_weight: float, huber: float = 0.0, attitude_weight: float = 1.0) -> None:
        """Per-channel weights of the squared target errors in training (train.motor_loss_weight on the
        motor channels, train.attitude_loss_weight on roll pitch yaw, 1 on the position), scaled to mean 1
        so the loss keeps its size; ``huber`` > 0: errors beyond that many target stds count linearly
        (train.huber_delta)."""
        w = torch.ones(self.dim)
        w[: self.n_motors] = float(motor_weight)
        w[-3:] *= float(attitude_weight)
        self._loss_w = w / w.mean() if float(w.mean()) > 0 else torch.ones(self.dim)
        self._huber = float(huber)

    def _sq(self, err: torch.Tensor) -> torch.Tensor:
        """Mean of the channel-weighted squared errors (err (..., D) in target units)."""
        w = self.__dict__.get("_loss_w")
        if w is None:  # a loaded model (the evolution's fine-tune): the weights it was trained with
            tc = self.meta.get("train_config") or {}
            self.set_loss_weights(tc.get("motor_loss_weight", 1.0), tc.get("huber_delta", 0.0),
                                  tc.get("attitude_loss_weight", 1.0))
            w = self._loss_w
        d = self._huber
        if d > 0:  # Huber, scaled like the squared error below delta (a GPS glitch is one bad sample)
            a = err.abs()
            return torch.mean(torch.where(a <= d, err**2, 2 * d * a - d * d) * w)
        return torch.mean(err**2 * w)

    def _train_loss(self, b: dict) -> tuple[torch.Tensor, dict]:
        """Training loss on a batch of cached inputs (batches.batch); default: one-step MSE in target
        units."""
        loss = self._sq(self._core(b["F0"], b["u0"]) - b["q1"])
        return loss, {"pred": float(loss.detach())}

    def _numpy_kernel(self) -> Kernel | None:
        """A fresh kernel.Kernel for the current weights, or None: this model has no numpy fast path."""
        return None

    def reset_parameters(self) -> None:
        """Fresh random weights (drawn from torch's seeded generator): a fit always trains from scratch."""
        def reset(mod: nn.Module) -> None:
            for c in mod.children():  # the outermost module that knows how to reset itself does it
                if hasattr(c, "reset_parameters"):
                    c.reset_parameters()
                else:
                    reset(c)

        reset(self)

    # ------------------------------------------------------------------ public API (physical units)
    def normalize(self, X: np.ndarray) -> np.ndarray:
        """z-scores of states with the stored training mean/std (float64, (..., D): extras dropped)."""
        X = np.asarray(X, dtype=np.float64)[..., : self.dim]
        return (X - self.state_mean.numpy()) / self.state_std.numpy()

    def predict(self, X: np.ndarray) -> np.ndarray:
        """Y[k] = one-step prediction of X[k] from X[:k]; rows k < history are NaN."""
        X = self.check_states(X)
        n, history = len(X), self.history
        Y = np.full((n, self.dim), np.nan)
        if n <= history:
            return Y
        Xt = torch.from_numpy(X)
        with torch.inference_mode():
            for a in range(history - 1, n - 1, CHUNK):
                ends = np.arange(a, min(a + CHUNK, n - 1))
                Y[ends + 1] = self._step(self._windows(Xt, ends)).numpy()
        return Y

    def numpy_kernel(self) -> Kernel | None:
        """The numpy float64 fast path for the current weights (kernel.py), or None for models without one
        (LSTM/GRU, persistence, constant velocity: they take the torch path).

        The same kernel object is returned until a parameter or buffer changes in place (their version
        counters: an optimizer step, ``copy_``, ``load_state_dict``), then a new one is built.
        """
        # Walking the module tree for the tensors costs more than a whole numpy forward pass; the list is
        # taken once (parameters are only ever updated in place). Copies never inherit it (__getstate__).
        tensors = self.__dict__.get("_kernel_tensors")
        if tensors is None:
            tensors = self._kernel_tensors = list(self.parameters()) + list(self.buffers())
        versions = [t._version for t in tensors]
        cached = self.__dict__.get("_kernel_cache")
        if cached is None or cached[0] is not tensors or cached[1] != versions:
            cached = self._kernel_cache = (tensors, versions, self._numpy_kernel())
        return cached[2]

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # checkpoints from before the gate existed: no shrinkage (what those models did)
        state_dict.setdefault(prefix + "gate", torch.ones_like(self.gate))
        state_dict.setdefault(prefix + "beta", torch.ones_like(self.beta))
        state_dict.setdefault(prefix + "sample_dt", torch.tensor(0.05, dtype=torch.float64))
        state_dict.setdefault(prefix + "u_mean", torch.zeros_like(self.u_mean))
        state_dict.setdefault(prefix + "beta_mix", torch.ones_like(self.beta_mix))
        state_dict.setdefault(prefix + "kappa", torch.zeros_like(self.kappa))
        state_dict.setdefault(prefix + "u_std", torch.ones_like(self.u_std))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def __getstate__(self) -> dict:
        # A deepcopy (the evolution's working copy) restarts its tensors' version counters near 0, so an
        # inherited kernel cache could match the copy's versions after a few fine-tune steps and hand out
        # the original's weights: copies and pickles start without one.
        state = dict(super().__getstate__())
        state.pop("_kernel_cache", None)
        state.pop("_kernel_tensors", None)
        return state

    def predict_one(self, window: np.ndarray) -> np.ndarray:
        """Prediction of the next sample from the last ``history`` samples (history, D) -> (D,).

        The daemon's per-sample path: the numpy kernel when the model has one, else torch.
        """
        W = self.check_states(np.asarray(window, dtype=np.float64)[-self.history :])
        if W.shape != (self.history, self.width):
            raise ValueError(f"predict_one needs the last {self.history} samples, got shape {W.shape}")
        kernel = self.numpy_kernel()
        if kernel is not None:
            return kernel.predict_one(W)
        with torch.inference_mode():
            return self._step(torch.from_numpy(W[None]))[0].numpy()

    def _check_starts(self, X: np.ndarray, starts, horizon: int) -> np.ndarray:
        starts = np.asarray(starts, dtype=np.int64).reshape(-1)
        if horizon < 1:
            raise ValueError(f"rollout horizon must be >= 1, got {horizon}")
        if len(starts) and (starts.min() < self.history - 1 or starts.max() + horizon > len(X)):
            raise ValueError(
                f"rollout starts must lie in [{self.history - 1}, {len(X) - horizon}] "
                f"for n={len(X)}, horizon={horizon}"
            )
        return starts

    def rollout(self, X: np.ndarray, starts, horizon: int) -> np.ndarray:
        """(len(starts), horizon, D): predictions of X[s+1 .. s+horizon] from X[..s], feeding back
        predictions and the recorded motors X[s .. s+horizon-1, :N] as control input (the predicted motors
        are reported but the window always carries the recorded ones)."""
        X = self.check_states(X)
        starts = self._check_starts(X, starts, horizon)
        out = np.full((len(starts), horizon, self.dim), np.nan)
        Xt = torch.from_numpy(X)
        with torch.inference_mode():
            for a in range(0, len(starts), CHUNK):
                s = starts[a : a + CHUNK]
                out[a : a + len(s)] = self._rollout_batch(Xt, s, horizon).numpy()
        return out

    def _rollout_batch(self, Xt: torch.Tensor, s: np.ndarray, horizon: int) -> torch.Tensor:
        W = self._windows(Xt, s).clone()
        preds = []
        for step in range(horizon):
            y = self._step(W) if step == 0 else self._step(W, measured=False)  # later rows: predicted
            preds.append(y)
            if step + 1 < horizon:
                nxt = y.clone()
                m = self.n_motors
                rec = Xt[torch.as_tensor(s + step + 1)]
                nxt[:, :m] = rec[:, :m]  # recorded motors = control input
                if self.n_extra:  # setpoints as recorded; rates and velocity from the predicted step
                    e = ft.next_extras(rec[:, self.dim :], W[:, -1, : self.dim], nxt, self.extras,
                                       float(self.sample_dt))
                    nxt = torch.cat([nxt, e], dim=1)
                W = torch.cat([W[:, 1:], nxt[:, None]], dim=1)
        return torch.stack(preds, dim=1)

    def window_loss(self, X) -> torch.Tensor:
        """Differentiable mean one-step MSE over a window X (n, D), n > history.

        Units: the model's normalized target units (z-scored increments for "relative", z-scored states
        for "absolute"); both are the same error y - y_hat up to a fixed per-channel scale. For models
        without parameters (persistence, constant velocity) the result carries no gradient.
        """
        Xt = torch.as_tensor(self.check_states(X) if not isinstance(X, torch.Tensor) else X)
        Xt = Xt.double()
        n = Xt.shape[0]
        if Xt.ndim != 2 or Xt.shape[1] != self.width or n <= self.history:
            raise ValueError(
                f"window_loss needs X of shape (n > {self.history}, {self.dim}), got {tuple(Xt.shape)}")
        ends = np.arange(self.history - 1, n - 1)
        W = self._windows(Xt, ends)
        q = self._predict_q(W)
        return torch.mean((q - self._target(W[:, -1], Xt[ends + 1], self._prev(W))) ** 2)

    def window_objective(self, X, steps: int | None = None):
        """A zero-argument callable: the model's own training loss (``_train_loss``: for MDK the paper's
        reconstruction + linearity + multi-step prediction losses) on the samples of window X (n, D).

        The evolution's ``evolution.loss: train``. Inputs and targets are computed once here (they do not
        depend on the weights); ``steps`` = the multi-step length (default: the model's
        train.rollout_steps, fewer on a short window), 1 for models without a multi-step loss.
        """
        X = self.check_states(X)
        if not self.multistep:
            steps = 1
        elif steps is None:
            steps = int((self.meta.get("train_config") or {}).get("rollout_steps", 1) or 1)
        steps = max(1, min(int(steps), len(X) - self.history - 2))
        if len(X) < self.history + steps + 2:
            raise ValueError(f"window of {len(X)} rows is too short for history {self.history}")
        cache, ks = batches.cache(self, [X], steps)
        batch = batches.batch(cache, torch.from_numpy(ks), steps)
        return lambda: self._train_loss(batch)[0]

    def fit_normalization(self, segments: list[np.ndarray]) -> None:
        """z-scores of states, windows and targets from training segments (windows subsampled)."""
        from mdk_mav.model.normalize import fit_normalization

        fit_normalization(self, segments)

    def evaluate(self, segments, horizon: int | None = None) -> dict:
        """Normalized (state z-score) RMSE of one-step predictions on pose and all channels, and of a
        ``horizon``-step rollout started at every valid sample when ``horizon`` is given."""
        return metrics.evaluate(self, segments, horizon)

    def error_level(self, segments) -> dict:
        """One-step error level for credibility scaling (metrics.error_level)."""
        return metrics.error_level(self, segments)
