"""numpy float64 inference kernels: the daemon's per-sample fast path (``predict_one``, ``StreamingRollout``).

One sample through a few 64-wide layers is dominated by torch's per-op dispatch (~10 us per op); the same
arithmetic in numpy float64 on copies of the weights is several times faster. A kernel is a snapshot:
``Forecaster.numpy_kernel()`` builds one from the model's named parameters and buffers and hands out the
same object until a parameter or buffer changes in place (an optimizer step, ``copy_``,
``load_state_dict``: the evolution fine-tune), then builds a new one. Dropout is ignored (eval mode).

Interface (all arrays float64, physical = the state units of mdk_mav.layout; D = N + 6 channels for a
frame of N motors, 10 for the quad):

Rows are the model's: D state channels, then the extras it reads (``Forecaster.width`` channels in all;
features.relative_extras and next_extras written out here), so "D" below is that width where rows go in.

* ``Kernel``  (every kernel)
    ``inputs(W) -> (F, u)``     physical window (history, D) -> normalized network input (len(lags), D)
                                and normalized control (N motors + the setpoints in u) - the numpy twin of
                                Forecaster._prep/_u; ``inputs_many(R)`` the same for B windows' lag rows
    ``next_extras(rec, prev, cur)``  the extras of predicted rows (window-feedback rollouts)
    ``outputs(q, cur, prev) -> x``  normalized targets (B, D) + physical current states (B, D) -> physical
                                next states (B, D) - the twin of Forecaster._decode_q; ``prev`` (the
                                states before ``cur``, (B, D)) is read by the kinematic formulation only
    ``core(F, u) -> q``         the network: one sample's input -> its normalized target (D,)
    ``predict_one(W) -> x``     the three above: the next physical state (D,)
    ``latent``                  False (LatentKernel: True, or False for ``model.rollout: window``, whose live
                                H-step StreamingRollout re-embeds the predicted rows with the same pieces)
* ``LatentKernel`` (MDK, Koopman AE; ``latent`` True): the pieces ``StreamingRollout`` advances separately
    ``encode(F) -> [z_i]``      F (len(lags), D) -> per layer (latent,); a batch (B, len(lags), D)
                                -> per layer (B, latent)
    ``advance(zs, u) -> [z_i]`` one Koopman step z_i K_x,i^T + u K_u,i^T of B latents, u (B, N) or (1, N)
    ``decode(zs) -> q``         fusion + decoder -> normalized targets (B, D)
"""

from __future__ import annotations

import numpy as np


def as_numpy(t) -> np.ndarray:
    """A float64 copy of a tensor (the kernel must not alias weights an optimizer updates in place)."""
    return t.detach().double().numpy().copy()


Pair = tuple[np.ndarray, np.ndarray]  # (weight, bias) of one Linear


def linear_pairs(linears: list) -> list[Pair]:
    return [(as_numpy(m.weight), as_numpy(m.bias)) for m in linears]


def _wrap(a: np.ndarray) -> np.ndarray:
    return np.arctan2(np.sin(a), np.cos(a))


class Kernel:
    """The formulation's frame and z-scores in numpy, plus a network given by ``core``.

    Rows are the model's (``Forecaster.width``): the state, then the extras it reads (model.extras, in the
    contract's order; NaN where a signal is missing: it reads its training mean, as on the torch path)."""

    latent = False

    def __init__(self, model) -> None:
        self.history = int(model.history)
        self.n_motors = m = int(model.n_motors)
        self.dim = d = m + 6
        self.width = int(getattr(model, "width", d))
        self._pos = slice(m, m + 3)
        self.relative = bool(model.relative)
        self.kinematic = bool(model.kinematic)
        self.rows = model.input_rows.numpy()
        self.in_mean, self.in_std = as_numpy(model.in_mean), as_numpy(model.in_std)
        self.state_mean, self.state_std = as_numpy(model.state_mean), as_numpy(model.state_std)
        self.q_mean, self.q_std = as_numpy(model.q_mean), as_numpy(model.q_std)
        self.gate, self.beta = as_numpy(model.gate), as_numpy(model.beta)
        # the extras (features.relative_extras): column offsets of the setpoint and velocity groups
        groups = tuple(getattr(model, "extras", ()) or ())
        self.groups = groups
        self.n_extra = self.width - d
        at = {g: d + 3 * i for i, g in enumerate(groups)}
        self._att, self._vel, self._rates = at.get("att_target"), at.get("velocity"), at.get("rates")
        self.f_mask = [d + c for c in getattr(model, "f_mask", [])]
        self.u_cols = [d + c for c in getattr(model, "u_extra", [])]
        if self.u_cols:
            self.u_mean, self.u_std = as_numpy(model.u_mean), as_numpy(model.u_std)
        self.dt = float(model.sample_dt) if hasattr(model, "sample_dt") else 0.05

    def inputs(self, W: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One physical window (history, width) -> (F (len(lags), width), u (n_u,))."""
        F, u = self.inputs_many(W[self.rows][None])
        return F[0], u[0]

    def inputs_many(self, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The network inputs of B windows given as their lag rows R (B, len(lags), width), newest row last
        (Forecaster._present / _prep / _u, batched): F (B, len(lags), width), u (B, n_u)."""
        R = R.copy()
        cur = R[:, -1].copy()  # the newest rows as they are (R is moved into the relative frame in place)
        d = self.dim
        if self.n_extra:  # features.relative_extras (before the state rows move into the relative frame)
            if self._att is not None and self.relative:
                a = self._att
                R[..., a : a + 3] -= R[..., d - 3 : d]
                R[..., a + 2] = _wrap(R[..., a + 2])
            if self._vel is not None and self.relative:
                v = self._vel
                co, si = np.cos(cur[:, None, d - 1]), np.sin(cur[:, None, d - 1])  # the newest row's heading
                vn, ve = R[..., v].copy(), R[..., v + 1].copy()
                R[..., v], R[..., v + 1] = co * vn + si * ve, -si * vn + co * ve
        if self.relative:  # features.relative_window
            p, x, y = self._pos, d - 6, d - 5
            R[..., p] -= cur[:, None, p]
            R[..., d - 1] = _wrap(R[..., d - 1] - cur[:, None, d - 1])
            co, si = np.cos(cur[:, None, d - 1]), np.sin(cur[:, None, d - 1])
            R[..., x], R[..., y] = co * R[..., x] + si * R[..., y], -si * R[..., x] + co * R[..., y]
        m = self.n_motors
        F = (R - self.in_mean) / self.in_std
        u = (cur[:, :m] - self.state_mean[:m]) / self.state_std[:m]
        if self.n_extra:  # a missing extra reads its training mean (0); extras_in control: no setpoints
            F = np.nan_to_num(F, nan=0.0)
            if self.f_mask:
                F[..., self.f_mask] = 0.0
            if self.u_cols:
                z = np.nan_to_num((cur[:, self.u_cols] - self.u_mean) / self.u_std, nan=0.0)
                u = np.concatenate([u, z], axis=1)
        return F, u

    def next_extras(self, recorded: np.ndarray, prev: np.ndarray, cur: np.ndarray) -> np.ndarray:
        """features.next_extras in numpy: the extras (B, n_extra) of predicted rows - the setpoints as
        recorded, the body rates and velocity of the predicted step prev -> cur (states (B, >= D))."""
        d, dt = self.dim, self.dt
        out = recorded.copy()
        if self._rates is not None:
            r = self._rates - d
            dr = (cur[:, d - 3 : d] - prev[:, d - 3 : d]) / dt
            dr[:, 2] = _wrap(cur[:, d - 1] - prev[:, d - 1]) / dt
            phi, th = 0.5 * (cur[:, d - 3] + prev[:, d - 3]), 0.5 * (cur[:, d - 2] + prev[:, d - 2])
            out[:, r] = dr[:, 0] - np.sin(th) * dr[:, 2]
            out[:, r + 1] = np.cos(phi) * dr[:, 1] + np.sin(phi) * np.cos(th) * dr[:, 2]
            out[:, r + 2] = -np.sin(phi) * dr[:, 1] + np.cos(phi) * np.cos(th) * dr[:, 2]
        if self._vel is not None:
            v = self._vel - d
            out[:, v : v + 3] = (cur[:, d - 6 : d - 3] - prev[:, d - 6 : d - 3]) / dt
        return out

    def outputs(self, q: np.ndarray, cur: np.ndarray, prev: np.ndarray | None = None) -> np.ndarray:
        d = self.dim
        cur = cur[:, :d]
        raw = q * self.q_std + self.q_mean
        if not self.relative:
            return raw
        raw *= self.gate
        co, si = np.cos(cur[:, -1]), np.sin(cur[:, -1])
        if self.kinematic:  # + the (damped) constant-velocity step in the heading frame (features.step_prior)
            d = cur - prev[:, : self.dim]
            d[:, : self.n_motors] = 0.0
            d[:, -1] = np.arctan2(np.sin(d[:, -1]), np.cos(d[:, -1]))
            d[:, -6], d[:, -5] = co * d[:, -6] + si * d[:, -5], -si * d[:, -6] + co * d[:, -5]
            raw += d * self.beta
        raw[:, -6], raw[:, -5] = co * raw[:, -6] - si * raw[:, -5], si * raw[:, -6] + co * raw[:, -5]
        return cur + raw  # features.apply_increment

    def core(self, F: np.ndarray, u: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def predict_one(self, W: np.ndarray) -> np.ndarray:
        F, u = self.inputs(W)
        return self.outputs(self.core(F, u)[None], W[-1][None], W[-2:-1] if len(W) > 1 else None)[0]


class LinearKernel(Kernel):
    """DMDc: q = A phi(F) + B u + c, phi = the delay embeddings' rows of F, flattened."""

    def __init__(self, model, phi_rows: np.ndarray, A, B, c) -> None:
        super().__init__(model)
        self.phi_rows = np.asarray(phi_rows)
        self.A, self.B, self.c = as_numpy(A), as_numpy(B), as_numpy(c)

    def core(self, F: np.ndarray, u: np.ndarray) -> np.ndarray:
        return self.A @ F[self.phi_rows].reshape(-1) + self.B @ u + self.c


class LatentKernel(Kernel):
    """MDK / Koopman AE: per layer an encoder MLP and (K_x, K_u); fusion weights (None = concatenate);
    a decoder MLP. ``encoders[i]`` = (rows of F the layer reads, [(W, b) per Linear]); ReLU between the
    Linears of an MLP, none after the last."""

    latent = True

    def __init__(self, model, encoders: list[tuple[list[int], list[Pair]]], Kx: list[np.ndarray],
                 Ku: list[np.ndarray], weights: np.ndarray | None, decoder: list[Pair]) -> None:
        super().__init__(model)
        self.encoders, self.Kx, self.Ku = encoders, Kx, Ku
        self.weights, self.decoder = weights, decoder
        # layers of one shape (the default: 3 x 4 lags) run stacked: one matmul per Linear for all layers
        # (and all B windows), instead of one per layer - these products are small enough that the calls,
        # not the flops, set the cost (2026-12-24: 15 windows 380 -> 260 us per encode on a loaded box)
        shapes = {(len(r), tuple(W.shape for W, _ in mlp)) for r, mlp in encoders}
        self.stacked = len(shapes) == 1
        if self.stacked:
            self._rows = np.array([r for r, _ in encoders])
            self._W = [np.stack([mlp[j][0] for _, mlp in encoders]) for j in range(len(encoders[0][1]))]
            self._b = [np.stack([mlp[j][1] for _, mlp in encoders])[:, :, None] for j in range(len(self._W))]
            self._KxT = np.stack([k.T for k in Kx])
            self._KuT = np.stack([k.T for k in Ku])

    def encode(self, F: np.ndarray):
        """Per layer the latent of F (len(lags), D) -> (latent,), or of B windows (B, len(lags), D) ->
        (B, latent); a sequence over the layers (an (M, ...) array when they are stacked)."""
        one = F.ndim == 2
        if self.stacked:
            M = len(self._rows)
            h = F[self._rows].reshape(M, -1, 1) if one else \
                F[:, self._rows].reshape(len(F), M, -1).transpose(1, 2, 0)  # (M, in, B)
            for j, (Wt, b) in enumerate(zip(self._W, self._b, strict=True)):
                h = np.matmul(Wt, h) + b
                if j + 1 < len(self._W):
                    np.maximum(h, 0.0, out=h)
            return h[:, :, 0] if one else h.transpose(0, 2, 1)
        zs = []
        for rows, mlp in self.encoders:
            h = F[rows].reshape(-1) if one else F[:, rows].reshape(len(F), -1).T  # (in,) or (in, B)
            for j, (Wt, b) in enumerate(mlp):
                # W @ h: a matrix-vector product on the stored layout (h @ W.T is slower)
                h = Wt @ h + (b if one else b[:, None])
                if j + 1 < len(mlp):
                    h = np.maximum(h, 0.0)
            zs.append(h if one else h.T)
        return zs

    def advance(self, zs, u: np.ndarray):
        """One Koopman step of B latents per layer (zs: per layer (B, latent)), u (B, n_u) or (1, n_u)."""
        if self.stacked:
            return np.matmul(np.asarray(zs), self._KxT) + np.matmul(u[None], self._KuT)
        return [z @ Kx.T + u @ Ku.T for z, Kx, Ku in zip(zs, self.Kx, self.Ku, strict=True)]

    def decode(self, zs) -> np.ndarray:
        w = self.weights
        if w is None:
            h = np.concatenate(list(zs), axis=1)
        elif self.stacked:
            h = np.tensordot(w, np.asarray(zs), axes=1)
        else:
            h = sum(w[i] * z for i, z in enumerate(zs))
        for j, (Wt, b) in enumerate(self.decoder):
            h = h @ Wt.T + b
            if j + 1 < len(self.decoder):
                h = np.maximum(h, 0.0)
        return h

    def core(self, F: np.ndarray, u: np.ndarray) -> np.ndarray:
        zs = [z[None] for z in self.encode(F)]
        return self.decode(self.advance(zs, u[None]))[0]
