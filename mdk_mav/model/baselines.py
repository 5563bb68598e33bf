"""Baselines with the Forecaster interface (same formulation handling, same checkpoints).

* ``Persistence``: x_hat[k+1] = x[k].
* ``ConstVel``: x_hat[k+1] = 2 x[k] - x[k-1] on the pose channels (yaw difference wrapped), motors persist.
* ``LSTM``, ``GRU``, ``BiLSTM``, ``BiGRU``: recurrent nets over the last ``rnn_window`` samples.
* ``DMDc``: linear DMD with control on delay-embedded states (ridge least squares).
The single-layer deep Koopman autoencoder ("koopman") lives in model.py next to MDK.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from mdk_mav.model import features as ft
from mdk_mav.model.batches import slices
from mdk_mav.model.forecaster import Forecaster
from mdk_mav.model.kernel import LinearKernel
from mdk_mav.settings.model import ModelConfig


class _Fixed(Forecaster):
    """A parameter-free rule: ``_next(W)`` gives the physical next state; training only fits z-scores."""

    def _next(self, W: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def _predict_q(self, W):
        return self._target(W[:, -1], self._next(W), self._prev(W))

    def _step(self, W, measured: bool = True):  # exact, not via the float32 target round trip
        return self._next(W)

    def solve(self, train, val, tcfg) -> dict:
        """Nothing to fit beyond the z-scores."""
        return {"epochs_run": 0}


class Persistence(_Fixed):
    kind = "persistence"

    def __init__(self, mcfg: ModelConfig | None = None, n_motors: int = 4):
        super().__init__(mcfg, history=1, n_motors=n_motors)

    def _next(self, W):
        return W[:, -1].clone()


class ConstVel(_Fixed):
    kind = "constvel"

    def __init__(self, mcfg: ModelConfig | None = None, n_motors: int = 4):
        super().__init__(mcfg, history=2, n_motors=n_motors)

    def _next(self, W):
        cur, prev = W[:, -1], W[:, -2]
        d = cur - prev
        d[:, ft.YAW] = ft.wrap_angle(d[:, ft.YAW])
        d[:, : self.n_motors] = 0.0
        return cur + d


class _RNN(Forecaster):
    """LSTM/GRU over the last ``rnn_window`` samples (formulation-transformed, z-scored) -> next target.

    Bidirectional variants read the *past* window in both directions (never the future): the final
    forward state and the final backward state (which has read the window newest-to-oldest) are joined.
    Rollout feeds back predictions with the recorded motors (Forecaster.rollout).
    """

    cell: type = nn.LSTM
    bidirectional = False

    def __init__(self, mcfg: ModelConfig | None = None, n_motors: int = 4):
        mcfg = mcfg or ModelConfig()
        super().__init__(mcfg, history=mcfg.rnn_window, n_motors=n_motors)
        self.rnn = self.cell(self.width, mcfg.hidden, batch_first=True, bidirectional=self.bidirectional)
        self.drop = nn.Dropout(mcfg.dropout)
        self.head = nn.Linear(mcfg.hidden * (2 if self.bidirectional else 1), self.dim)

    def _core(self, F, u):
        _, h = self.rnn(F)
        if isinstance(h, tuple):  # LSTM: (h_n, c_n)
            h = h[0]
        # h: (directions, B, hidden): [forward final, backward final]
        h = torch.cat(list(h), dim=-1)
        return self.head(self.drop(h))


class LSTM(_RNN):
    kind = "lstm"
    cell = nn.LSTM


class GRU(_RNN):
    kind = "gru"
    cell = nn.GRU


class BiLSTM(_RNN):
    kind = "bilstm"
    cell = nn.LSTM
    bidirectional = True


class BiGRU(_RNN):
    kind = "bigru"
    cell = nn.GRU
    bidirectional = True


class DMDc(Forecaster):
    """Linear DMD with control on delay-embedded states: q[k+1] = A E[k] + B u_k + c.

    E[k] = the MDK layers' delay embeddings (ModelConfig.taus/lengths) of the formulation-transformed,
    z-scored window, concatenated. Fitted in closed form by ridge-regularized least squares (numpy);
    A, B, c live in torch parameters so the evolution fine-tune adjusts them like any network.
    """

    kind = "dmdc"
    ridge = 1e-6  # relative to the mean diagonal of the normal equations

    def __init__(self, mcfg: ModelConfig | None = None, n_motors: int = 4):
        mcfg = mcfg or ModelConfig()
        embeds = list(zip(mcfg.taus, mcfg.lengths, strict=True))
        lags = [lag for t, n in embeds for lag in ft.embed_lags(t, n)]
        super().__init__(mcfg, history=ft.history_for(mcfg.taus, mcfg.lengths), lags=lags, n_motors=n_motors)
        self.phi_rows = torch.tensor([self.row(lag) for t, n in embeds for lag in ft.embed_lags(t, n)])
        d = self.width * len(self.phi_rows)
        self.A = nn.Parameter(torch.zeros(self.dim, d))
        self.B = nn.Parameter(torch.zeros(self.dim, self.n_u))
        self.c = nn.Parameter(torch.zeros(self.dim))

    def reset_parameters(self) -> None:
        with torch.no_grad():
            for p in (self.A, self.B, self.c):
                p.zero_()

    def _phi(self, F):
        return F[:, self.phi_rows].reshape(F.shape[0], -1)

    def _core(self, F, u):
        return self._phi(F) @ self.A.T + u @ self.B.T + self.c

    def _numpy_kernel(self) -> LinearKernel | None:
        if self.measured_prior:  # the measured prior's mix is torch-only
            return None
        return LinearKernel(self, self.phi_rows.numpy(), self.A, self.B, self.c)

    def solve(self, train, val, tcfg) -> dict:
        """Ridge-regularized least squares on every training window, in closed form."""
        Xs, ends = slices(train, self.history, extra=1)
        Xt = torch.from_numpy(Xs)
        G = R = None
        with torch.no_grad():
            for a in range(0, len(ends), 8192):
                e = ends[a : a + 8192]
                W = self._windows(Xt, e)
                ones = torch.ones(len(e), 1)
                P = torch.cat([self._phi(self._prep(W)), self._u(W[:, -1]), ones], -1).double()
                Q = self._target(W[:, -1], Xt[e + 1], self._prev(W)).double()
                g, r = P.T @ P, P.T @ Q
                G, R = (g, r) if G is None else (G + g, R + r)
        lam = self.ridge * float(torch.diagonal(G).mean()) + 1e-12
        theta = np.linalg.solve(G.numpy() + lam * np.eye(G.shape[0]), R.numpy())  # (d + N + 1, D)
        d, m = self.A.shape[1], self.n_u
        with torch.no_grad():
            self.A.copy_(torch.from_numpy(theta[:d].T))
            self.B.copy_(torch.from_numpy(theta[d : d + m].T))
            self.c.copy_(torch.from_numpy(theta[d + m]))
        return {"epochs_run": 0, "ridge": lam}
