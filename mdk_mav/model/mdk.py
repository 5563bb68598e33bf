"""The multi-layer deep Koopman (MDK) model, paper section 3.1 and Table 1, in one file.

    layer i (i = 1..M, default M = 3, tau = 1, 5, 20, N = 4):
        E_i[k] = [x_k, x_{k-tau_i}, .., x_{k-(N_i-1) tau_i}]            delay embedding (paper eq. 1)
        z_i[k] = phi_i(E_i[k])            encoder MLP 10 N_i -> 64 -> 64 -> 64 (ReLU, dropout 0.2)
        z_i[k+1] = K_x,i z_i[k] + K_u,i u_k                             linear Koopman step with control
    fusion:   z[k] = sum_i w_i z_i[k]   (or the concatenation [z_1 .. z_M])
    decoder:  q[k] = psi(z[k])          64 (or 192) -> 64 -> 10 (ReLU)
    loss:     a1 L1 + a2 L2 + a3 L3 (TrainConfig.loss_weights: the paper's 1/3 each; default 0.1 0.1 0.8)
        L1 = ||q[k] - psi(z[k])||^2                               reconstruction
        L2 = mean_i ||phi_i(E_i[k+1]) - (K_x,i z_i[k] + K_u,i u_k)||^2   linearity, per layer
        L3 = ||q[k+1] - psi(fuse_i(K_x,i z_i[k] + K_u,i u_k))||^2        one-step prediction

Other frames: a model for N motors reads states of N + 6 channels (mdk_mav.layout), so "10" below is N + 6
and "four motor commands" is N; the quad's sizes are the paper's.

Choices where the paper is silent or ambiguous (each one is a line of code below):

* What the encoder sees: the delay embedding of the full 10-D state *as the model's formulation presents
  it* (Forecaster._prep: z-scored per lag and channel; for "relative", positions/yaw relative to the
  current sample and the horizontal plane in the current heading frame). The motors m1..m4 are part of
  the state (paper 4.1: inputs = attitude + the four motor controls), so the current motors reach the
  model twice: inside E_i[k] and as the Koopman control u_k (DKAC, paper 3.1.3: phi_u(x, u) = u).
  The linearity loss discourages the encoder from relying on u_k (phi_i(E_i[k+1]) would then carry the
  unpredictable u_{k+1}), which is what makes K_u carry the control (tests/test_model.py checks that
  zeroing K_u breaks a linear system with control).
* u_k = the four motor commands at sample k, z-scored with the state statistics.
* Encoder: Linear-ReLU-Dropout, Linear-ReLU-Dropout, Linear. The last layer is linear: Koopman
  observables must be able to go negative. Dropout only in the encoder (Table 1 gives one rate).
* Fusion weights w_i (ModelConfig.fusion): "softmax" (default) w = softmax(theta), so w_i >= 0 and
  sum to 1: the layers stay on a common scale and a fine-tune cannot blow one layer up; "free" w_i
  unconstrained (init 1/M); "concat" ignores w and feeds [z_1 .. z_M] (3 x 64 = 192) to the decoder,
  as Table 1's "Decoder 192 -> 64 -> 10" reads. softmax is the default because eq. 2 is a weighted sum
  ("combined linearly") into one 64-D observable, and the measured accuracy of the three is close
  (docs/MODEL.md).
* What the decoder reconstructs when the input is a delay embedding: the 10-D target quantity of the
  *newest* sample in the embedding, q[k] (the Forecaster target: the z-scored state x_k for "absolute",
  the z-scored increment x_k - x_{k-1} in the heading frame of x_{k-1} for "relative"), never the
  whole embedding. L1 and L3 then train the same map: psi(z[k]) = q[k], psi(z[k+1]) = q[k+1].
* L2 for the next embedding: E_i[k+1] is built exactly like E_i[k] but ending at k+1 (for "relative",
  relative to sample k+1 - the relative embedding is a function of the symmetry-reduced state, whose
  dynamics are autonomous, so a Koopman operator on it is well defined). The gradient flows through
  both sides (no stop-gradient), averaged over layers and latent dimensions.
* Multi-step rollout (``rollout``): encode once at the start, then z_i <- K_x,i z_i + K_u,i u for every
  layer with the recorded motors, decoding each step. The delay layers are *not* re-embedded from
  predicted states: the latent recursion is the Koopman model's own multi-step prediction. For
  "relative", each decoded increment is applied in the heading frame of the previous predicted state,
  and the motor increment to the recorded motors of that sample (they are the known control input,
  exactly as the window-feedback rollout of the other models does). ``model.rollout: window`` instead
  re-embeds each predicted state (the other models' window-feedback rollout; training is unchanged).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

from mdk_mav.model import features as ft
from mdk_mav.model.forecaster import Forecaster
from mdk_mav.model.kernel import LatentKernel, as_numpy, linear_pairs
from mdk_mav.settings.model import ModelConfig


@dataclass
class MDKConfig:
    taus: list[int] = field(default_factory=lambda: [1, 5, 20])
    lengths: list[int] = field(default_factory=lambda: [4, 4, 4])
    latent: int = 64
    hidden: int = 64
    dropout: float = 0.2
    fusion: str = "softmax"  # softmax | free | concat

    @classmethod
    def from_model_config(cls, m: ModelConfig) -> MDKConfig:
        return cls(taus=list(m.taus), lengths=list(m.lengths), latent=m.latent, hidden=m.hidden,
                   dropout=m.dropout, fusion=m.fusion)


class Encoder(nn.Module):
    def __init__(self, n_in: int, hidden: int, latent: int, dropout: float):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(n_in, hidden), nn.ReLU(), nn.Dropout(dropout),
            nn.Linear(hidden, hidden), nn.ReLU(), nn.Dropout(dropout),
            nn.Linear(hidden, latent),
        )

    def forward(self, e: torch.Tensor) -> torch.Tensor:
        return self.net(e)

    def linears(self) -> list[nn.Linear]:
        """The Linear layers in order (ReLU between them, none after the last; dropout aside)."""
        return [m for m in self.net if isinstance(m, nn.Linear)]


class KoopmanLayer(nn.Module):
    """One embedding layer: its delay embedding, encoder phi_i and linear operators K_x,i, K_u,i."""

    def __init__(self, tau: int, n: int, cfg: MDKConfig, rows: list[int], n_motors: int = 4,
                 width: int | None = None, n_u: int | None = None):
        super().__init__()
        self.tau, self.n = tau, n
        self.rows = rows  # where x_k, x_{k-tau}, .. sit in the network input (Forecaster.row)
        # width: channels per lag (the state, plus the extras a model reads); n_u: the control's size
        self.encoder = Encoder((width or n_motors + 6) * n, cfg.hidden, cfg.latent, cfg.dropout)
        self.Kx = nn.Linear(cfg.latent, cfg.latent, bias=False)
        self.Ku = nn.Linear(n_u or n_motors, cfg.latent, bias=False)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        for m in self.encoder.linears():
            m.reset_parameters()
        self.Ku.reset_parameters()
        n = self.Kx.weight.shape[0]
        with torch.no_grad():  # start near the identity: the latent state persists unless driven
            self.Kx.weight.copy_(torch.eye(n) + 0.01 * torch.randn(n, n))

    def encode(self, F: torch.Tensor) -> torch.Tensor:
        return self.encoder(F[:, self.rows].reshape(F.shape[0], -1))

    def step(self, z: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return self.Kx(z) + self.Ku(u)


class MDK(Forecaster):
    kind = "mdk"
    multistep = True

    def __init__(self, mcfg: ModelConfig | None = None, n_motors: int = 4):
        mcfg = mcfg or ModelConfig()
        cfg = self._config(mcfg)
        lags = [lag for t, n in zip(cfg.taus, cfg.lengths, strict=True) for lag in ft.embed_lags(t, n)]
        super().__init__(mcfg, history=ft.history_for(cfg.taus, cfg.lengths), lags=lags, n_motors=n_motors)
        self.cfg = cfg
        self.mcfg.taus, self.mcfg.lengths = list(cfg.taus), list(cfg.lengths)
        pairs = zip(cfg.taus, cfg.lengths, strict=True)
        self.layers = nn.ModuleList(
            KoopmanLayer(t, n, cfg, [self.row(lag) for lag in ft.embed_lags(t, n)], self.n_motors, self.width,
                         self.n_u)
            for t, n in pairs
        )
        M = len(self.layers)
        if cfg.fusion == "softmax":
            self.fusion_logits = nn.Parameter(torch.zeros(M))
        elif cfg.fusion == "free":
            self.fusion_w = nn.Parameter(torch.full((M,), 1.0 / M))
        d_in = cfg.latent * (M if cfg.fusion == "concat" else 1)
        self.decoder = nn.Sequential(nn.Linear(d_in, cfg.hidden), nn.ReLU(), nn.Linear(cfg.hidden, self.dim))

    def _config(self, mcfg: ModelConfig) -> MDKConfig:
        return MDKConfig.from_model_config(mcfg)

    def reset_parameters(self) -> None:
        super().reset_parameters()
        with torch.no_grad():
            if self.cfg.fusion == "softmax":
                self.fusion_logits.zero_()
            elif self.cfg.fusion == "free":
                self.fusion_w.fill_(1.0 / len(self.layers))

    # --- the model, piece by piece
    def encode(self, F: torch.Tensor) -> list[torch.Tensor]:
        return [layer.encode(F) for layer in self.layers]

    def advance(self, zs: list[torch.Tensor], u: torch.Tensor) -> list[torch.Tensor]:
        return [layer.step(z, u) for layer, z in zip(self.layers, zs, strict=True)]

    def weights(self) -> torch.Tensor | None:
        if self.cfg.fusion == "softmax":
            return torch.softmax(self.fusion_logits, dim=0)
        if self.cfg.fusion == "free":
            return self.fusion_w
        return None

    def fuse(self, zs: list[torch.Tensor]) -> torch.Tensor:
        w = self.weights()
        if w is None:
            return torch.cat(zs, dim=-1)
        return sum(w[i] * z for i, z in enumerate(zs))

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        return self.decoder(z)

    def _core(self, F: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return self.decode(self.fuse(self.advance(self.encode(F), u)))

    # --- training: the three paper losses on the batch of samples k (fit.batch)
    @property
    def loss_weights(self) -> tuple[float, float, float]:
        """a1, a2, a3: train.loss_weights as configured (``configure_loss``), else - a loaded model's
        fine-tune - the ones it was trained with (its meta's train config; the paper's 1/3 each for a
        checkpoint from before the key changed its default)."""
        w = self.__dict__.get("_loss_a")
        if w is None:
            tc = self.meta.get("train_config") or {}
            w = tuple(float(a) for a in tc.get("loss_weights", (1 / 3, 1 / 3, 1 / 3)))
        return w

    @loss_weights.setter
    def loss_weights(self, value) -> None:
        self.__dict__["_loss_a"] = tuple(float(a) for a in value)

    def _train_loss(self, b: dict) -> tuple[torch.Tensor, dict]:
        zk = self.encode(b["F0"])
        zk1 = self.encode(b["F1"])
        zp = self.advance(zk, b["u0"])
        l1 = self._sq(self.decode(self.fuse(zk)) - b["q0"])
        l2 = sum(torch.mean((a - c) ** 2) for a, c in zip(zk1, zp, strict=True)) / len(zp)
        if "Q" in b:  # L3 over S latent steps: z <- K_x z + K_u u_{k+j}, decoded against q[k+1+j]
            z, preds = zk, []
            for j in range(b["Q"].shape[1]):
                z = self.advance(z, b["U"][:, j]) if j else zp
                preds.append(self.fuse(z))
            l3 = self._sq(self.decode(torch.stack(preds, dim=1)) - b["Q"])
        else:
            l3 = self._sq(self.decode(self.fuse(zp)) - b["q1"])
        a1, a2, a3 = self.loss_weights
        loss = a1 * l1 + a2 * l2 + a3 * l3
        return loss, {"L1": float(l1.detach()), "L2": float(l2.detach()), "L3": float(l3.detach())}

    def configure_loss(self, tcfg) -> None:
        super().configure_loss(tcfg)
        self.loss_weights = tuple(float(a) for a in tcfg.loss_weights)

    # --- the numpy fast path (kernel.py): the same maths on float64 copies of the named weights
    def _numpy_kernel(self) -> LatentKernel | None:
        if self.measured_prior:  # the measured prior's mix is torch-only: such a model takes the torch path
            return None
        w = None  # concat
        if self.cfg.fusion == "softmax":  # in float64 like the rest of the kernel
            e = np.exp(as_numpy(self.fusion_logits) - as_numpy(self.fusion_logits).max())
            w = e / e.sum()
        elif self.cfg.fusion == "free":
            w = as_numpy(self.fusion_w)
        encoders = [(layer.rows, linear_pairs(layer.encoder.linears())) for layer in self.layers]
        kernel = LatentKernel(self, encoders, [as_numpy(layer.Kx.weight) for layer in self.layers],
                              [as_numpy(layer.Ku.weight) for layer in self.layers], w,
                              linear_pairs([m for m in self.decoder if isinstance(m, nn.Linear)]))
        if getattr(self.mcfg, "rollout", "latent") == "window":  # the live H-step re-embeds (rollout.py)
            kernel.latent = False
        return kernel

    # --- multi-step: latent recursion with the recorded motors
    def _rollout_batch(self, Xt: torch.Tensor, s, horizon: int) -> torch.Tensor:
        if getattr(self.mcfg, "rollout", "latent") == "window":  # model.rollout: re-embed predicted states
            return Forecaster._rollout_batch(self, Xt, s, horizon)
        W = self._windows(Xt, s)
        zs = self.encode(self._prep(W))
        x, x_prev = W[:, -1], self._prev(W)
        st = torch.as_tensor(s)
        preds = []
        for step in range(horizon):
            m = Xt[st + step, : self.n_motors]
            u = self._u(Xt[st + step])
            zs = self.advance(zs, u)
            if self.relative:  # the current motors are known (recorded): anchor the motor increment there
                x = torch.cat([m, x[:, self.n_motors :]], dim=1)
            # kinematic: the prior is the last *predicted* step, so constant velocity carries through
            x, x_prev = self._decode_q(self.decode(self.fuse(zs)), x, x_prev), x
            preds.append(x)
        return torch.stack(preds, dim=1)


class KoopmanAE(MDK):
    """The "traditional" single-layer deep Koopman autoencoder: MDK with one layer, tau = 1, N = 1."""

    kind = "koopman"

    def _config(self, mcfg: ModelConfig) -> MDKConfig:
        cfg = MDKConfig.from_model_config(mcfg)
        cfg.taus, cfg.lengths = [1], [1]
        return cfg
