"""Model maths and contracts: delay embedding, frames, predict/rollout/window_loss, Koopman on linear data."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mdk_mav.config import ModelConfig, TrainConfig
from mdk_mav.model import checkpoint
from mdk_mav.model import features as ft
from mdk_mav.model.baselines import ConstVel, DMDc, Persistence
from mdk_mav.model.mdk import MDK, KoopmanAE
from mdk_mav.training.fit import fit

torch.set_num_threads(1)

ALL_KINDS = ("mdk", "koopman", "lstm", "gru", "bilstm", "bigru", "dmdc", "persistence", "constvel")


def flight(n=400, seed=0, dt=0.02):
    """A smooth synthetic flight: circling, climbing, yawing past +-pi (unwrapped)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * dt
    X = np.zeros((n, 10))
    X[:, :4] = 0.5 + 0.05 * np.sin(t[:, None] * np.array([1.0, 1.1, 1.2, 1.3]))
    X[:, :4] += 0.01 * rng.normal(size=(n, 4))
    X[:, 4], X[:, 5], X[:, 6] = 10 * np.cos(0.3 * t), 10 * np.sin(0.3 * t), -5 + np.sin(0.5 * t)
    X[:, 7], X[:, 8] = 0.1 * np.sin(2 * t), 0.1 * np.cos(1.7 * t)
    X[:, 9] = 2.5 + 1.5 * t
    return X


def fitted(kind, X, **mc):
    torch.manual_seed(0)
    f = checkpoint.build(ModelConfig(kind=kind, **mc))
    f.fit_normalization([X])
    f.eval()
    return f


# ----------------------------------------------------------------------------- pure features
def test_embedding_lags_and_history():
    assert ft.history_for([1, 5, 20], [4, 4, 4]) == 61
    assert ft.embed_lags(5, 4) == [0, 5, 10, 15]
    assert ft.history_for([1], [1]) == 1


def test_heading_frame_hand_checked():
    T = lambda v: torch.tensor(v, dtype=torch.float64)  # noqa: E731
    yaw = T(math.pi / 2)  # facing east
    f, r = ft.to_heading(T(0.0), T(1.0), yaw)  # one metre east = straight ahead
    assert abs(float(f) - 1) < 1e-12 and abs(float(r)) < 1e-12
    f, r = ft.to_heading(T(1.0), T(0.0), yaw)  # north is on the left
    assert abs(float(f)) < 1e-12 and abs(float(r) + 1) < 1e-12
    n, e = ft.from_heading(T(0.3), T(-0.7), T(1.1))
    f, r = ft.to_heading(n, e, T(1.1))
    assert abs(float(f) - 0.3) < 1e-12 and abs(float(r) + 0.7) < 1e-12


def test_relative_window_and_yaw_wrap():
    W = torch.zeros(1, 2, 10, dtype=torch.float64)
    W[0, 0, 4:7] = torch.tensor([1.0, 2.0, -3.0])
    W[0, 1, 4:7] = torch.tensor([1.0, 3.0, -4.0])
    W[0, 0, 9], W[0, 1, 9] = -3.1, 3.1  # a raw 2 pi jump between the samples
    W[0, :, 7] = 0.2
    R = ft.relative_window(W)
    np.testing.assert_allclose(R[0, 1, 4:7].numpy(), 0.0, atol=1e-12)  # current sample at the origin
    assert abs(float(R[0, 0, 9]) - (2 * math.pi - 6.2)) < 1e-9  # -6.2 wrapped, not a 6.2 rad "error"
    # previous sample 1 m west (de = -1) and 1 m up (dz = +1 in NED) of the current one
    fwd, right = ft.to_heading(*torch.tensor([0.0, -1.0, 3.1], dtype=torch.float64))
    np.testing.assert_allclose(R[0, 0, 4:7].numpy(), [float(fwd), float(right), 1.0], atol=1e-12)
    assert float(R[0, 0, 7]) == pytest.approx(0.2)  # roll untouched


def test_increment_roundtrip_across_wrap():
    a = torch.tensor([[0.5] * 4 + [1.0, 2.0, -3.0, 0.1, 0.0, 3.1]], dtype=torch.float64)
    b = a.clone()
    b[0, 4:7] += torch.tensor([0.2, -0.1, 0.05])
    b[0, 9] = -3.1 + 2 * math.pi * 0  # telemetry wrapped: a small turn shows as a -6.2 rad jump
    d = ft.increment(a, b)
    assert abs(float(d[0, 9]) - (2 * math.pi - 6.2)) < 1e-9
    back = ft.apply_increment(a, d)
    np.testing.assert_allclose(back[0, :9].numpy(), b[0, :9].numpy(), atol=1e-12)
    assert abs(float(ft.wrap_angle(back[0, 9] - b[0, 9]))) < 1e-9


# ----------------------------------------------------------------------------- contracts
@pytest.mark.parametrize("kind", ALL_KINDS)
def test_predict_rollout_contract(kind):
    X = flight(300)
    f = fitted(kind, X)
    Y = f.predict(X)
    assert Y.shape == (300, 10)
    assert np.isnan(Y[: f.history]).all() and not np.isnan(Y[f.history :]).any()
    starts = [f.history - 1, 150, 300 - 5]
    R = f.rollout(X, starts, 5)
    assert R.shape == (3, 5, 10) and np.isfinite(R).all()
    np.testing.assert_allclose(R[:, 0], Y[np.array(starts) + 1], rtol=1e-6, atol=1e-8)  # step 1 == predict
    np.testing.assert_allclose(f.predict_one(X[150 - f.history + 1 : 151]), Y[151], rtol=1e-6, atol=1e-8)
    with pytest.raises(ValueError):
        f.rollout(X, [f.history - 2], 3)  # not enough past
    with pytest.raises(ValueError):
        f.rollout(X, [298], 3)  # recorded motors run out
    assert np.isnan(f.predict(X[: f.history])).all()
    with pytest.raises(ValueError):
        f.predict(X[:, :9])


@pytest.mark.parametrize("kind", ["mdk", "lstm", "bigru", "dmdc", "koopman"])
def test_window_loss_differentiable(kind):
    X = flight(200)
    f = fitted(kind, X)
    loss = f.window_loss(X[: f.history + 20])
    assert loss.ndim == 0 and loss.requires_grad
    loss.backward()
    grads = [p.grad for p in f.parameters() if p.grad is not None]
    assert grads and any(float(g.abs().sum()) > 0 for g in grads)
    with pytest.raises(ValueError):
        f.window_loss(X[: f.history])


def test_persistence_and_constvel_hand_checked():
    X = np.zeros((4, 10))
    X[:, 4] = [0.0, 1.0, 3.0, 6.0]
    X[:, 0] = [0.1, 0.2, 0.3, 0.4]
    X[:, 9] = [3.0, 3.1, -3.1, -3.0]  # wrapped telemetry yaw: constvel must turn +0.083, not -6.2
    # the rule itself, on a one-sample history (the "relative" formulation this was written for)
    p = Persistence(ModelConfig(formulation="relative"))
    p.fit_normalization([X])
    np.testing.assert_array_equal(p.predict(X)[1:], X[:-1])
    # the default (damped) formulation's kinematic prior reads x[k-1]: every model, the baselines too, has
    # a history of 2, so persistence is scored on the same samples as the others (2026-12-23)
    p = Persistence()
    p.fit_normalization([X])
    assert p.history == 2 and p.n_extra == 0
    Y = p.predict(X)
    assert np.isnan(Y[:2]).all()
    np.testing.assert_array_equal(Y[2:], X[1:-1])
    c = ConstVel()
    c.fit_normalization([X])
    Y = c.predict(X)
    np.testing.assert_allclose(Y[2:, 4], [2.0, 5.0])
    np.testing.assert_allclose(Y[2:, 0], [0.2, 0.3])  # motors persist
    assert Y[3, 9] == pytest.approx(-3.1 + (2 * math.pi - 6.2))
    R = c.rollout(X, [1], 2)  # 1 -> 2 -> 3: velocity 1 m/step continues
    np.testing.assert_allclose(R[0, :, 4], [2.0, 3.0])


def test_mdk_structure_and_loss_bookkeeping():
    X = flight(300)
    # the paper's 10-D input (extras []) in the formulation this was written for: Table 1's sizes
    paper = dict(extras=[], formulation="relative")
    f = fitted("mdk", X, fusion="concat", **paper)
    assert len(f.layers) == 3 and f.history == 61
    assert f.layers[0].encoder.net[0].in_features == 40  # 10 * N
    assert f.decoder[0].in_features == 192  # Table 1: decoder 192 -> 64 -> 10
    assert f.decoder[-1].out_features == 10
    # the default extras (att_target, rates, velocity: 9 channels) widen the encoder's input per lag and
    # the roll / pitch setpoints join u (extras_in both); the decoder still predicts the 10-D state
    g = fitted("mdk", X, fusion="concat")
    assert g.width == 19 and g.layers[0].encoder.net[0].in_features == 76  # 19 * N
    assert g.n_u == 6 and g.decoder[-1].out_features == 10
    from mdk_mav.model.batches import batch, cache

    # the bookkeeping on the paper's input and on the default one (extras NaN here: read as their mean)
    for mc, width, n_u in ((paper, 10, 4), ({}, 19, 6)):
        f = fitted("mdk", X, **mc)
        assert f.decoder[0].in_features == 64
        assert float(f.weights().detach().sum()) == pytest.approx(1.0)
        Xw = f.check_states(X)  # the model's rows (the cache takes them, as fit passes them)
        c, ks = cache(f, [Xw])
        b = batch(c, torch.from_numpy(ks[:16]))
        assert b["F0"].shape == (16, len(f.lags), width) and b["u0"].shape == (16, n_u)
        # the cached inputs are exactly what predict computes from raw windows
        W = f._windows(torch.from_numpy(Xw), ks[:16])
        torch.testing.assert_close(b["F0"], f._prep(W))
        _, parts = f._train_loss(b)
        for w, key in (((1, 0, 0), "L1"), ((0, 1, 0), "L2"), ((0, 0, 1), "L3")):
            f.loss_weights = w
            loss, _ = f._train_loss(b)
            assert loss.item() == pytest.approx(parts[key], rel=1e-5)
        f.loss_weights = (1 / 3, 1 / 3, 1 / 3)
        loss, _ = f._train_loss(b)
        assert loss.item() == pytest.approx(sum(parts.values()) / 3, rel=1e-5)


def test_relative_formulation_is_translation_and_yaw_equivariant():
    """Same flight moved 100 m and turned 1 rad: the relative model's predictions move and turn with it."""
    X = flight(200)
    f = fitted("mdk", X)
    psi = 1.0
    X2 = X.copy()
    c, s = math.cos(psi), math.sin(psi)
    X2[:, 4], X2[:, 5] = c * X[:, 4] - s * X[:, 5] + 100, s * X[:, 4] + c * X[:, 5] - 50
    X2[:, 6] += 7
    X2[:, 9] += psi
    Y, Y2 = f.predict(X), f.predict(X2)
    k = slice(f.history, None)
    np.testing.assert_allclose(Y2[k, 4], c * Y[k, 4] - s * Y[k, 5] + 100, atol=1e-5)
    np.testing.assert_allclose(Y2[k, 5], s * Y[k, 4] + c * Y[k, 5] - 50, atol=1e-5)
    np.testing.assert_allclose(Y2[k, 6], Y[k, 6] + 7, atol=1e-5)
    np.testing.assert_allclose(Y2[k, 9], Y[k, 9] + psi, atol=1e-5)
    np.testing.assert_allclose(Y2[k, :4], Y[k, :4], atol=1e-6)
    # the absolute (paper) formulation has no such symmetry
    g = fitted("mdk", X, formulation="absolute")
    assert np.abs(g.predict(X2)[k, 4] - (c * g.predict(X)[k, 4] - s * g.predict(X)[k, 5] + 100)).max() > 1e-2


# ----------------------------------------------------------------------------- Koopman on a linear system
def pose_dynamics():
    """A (6x6, stable, eigenvalues 0.6..0.95) and B (6x4): the same for every data set."""
    rng = np.random.default_rng(0)
    Q, _ = np.linalg.qr(rng.normal(size=(6, 6)))
    return Q @ np.diag([0.95, 0.9, 0.85, 0.8, 0.7, 0.6]) @ Q.T, rng.normal(size=(6, 4)) * 0.5


def linear_system(n, seed):
    """x' = A x + B u on a 6-D pose; the first 4 state dims are u (i.i.d. motor commands in [0, 1])."""
    A, B = pose_dynamics()
    urng = np.random.default_rng(seed)
    X = np.zeros((n, 10))
    y = np.zeros(6)
    for k in range(n):
        u = urng.uniform(0, 1, 4)
        X[k, :4], X[k, 4:] = u, y
        y = A @ y + B @ u
    return X


def pose_mse(f, X):
    Y = f.predict(X)
    ok = ~np.isnan(Y[:, 0])
    return float(np.mean((f.normalize(X[ok]) - f.normalize(Y[ok]))[:, 4:] ** 2))


def _zero_ku(f):
    with torch.no_grad():
        if isinstance(f, DMDc):
            f.B.zero_()
        else:
            for layer in f.layers:
                layer.Ku.weight.zero_()


def test_dmdc_learns_linear_system_exactly():
    X, Xv = linear_system(1500, 1), linear_system(500, 2)
    f = DMDc(ModelConfig(kind="dmdc", formulation="absolute", taus=[1, 2], lengths=[2, 2]))
    fit(f, [X], None, TrainConfig(), progress=False)
    assert pose_mse(f, Xv) < 1e-8
    _zero_ku(f)
    assert pose_mse(f, Xv) > 1e-3


def oscillator_system(n_segments, length, seed):
    """A fully linear 10-D system: the same x' = A x + B u pose as :func:`linear_system`, with the motors
    driven by a deterministic linear oscillator instead of i.i.d. noise - (m1, m2) and (m3, m4) rotate
    about 0.5 at two frequencies, u' - 0.5 = R (u - 0.5) - so the next 10-D state is an exact linear
    function of the current one (Markov in one sample: the single-layer Koopman AE sees only x_k).
    Many short flights from random poses and oscillator phases/amplitudes excite every direction of the
    state (one long flight would settle onto the 4-D steady-state response and let wrong K_x/K_u fit)."""
    A, B = pose_dynamics()
    R = np.zeros((4, 4))
    for i, w in enumerate((0.15, 0.4)):  # rad per sample
        R[2 * i : 2 * i + 2, 2 * i : 2 * i + 2] = [[math.cos(w), -math.sin(w)], [math.sin(w), math.cos(w)]]
    r = np.random.default_rng(seed)
    segs = []
    for _ in range(n_segments):
        amp, ph = r.uniform(0.05, 0.35, 2), r.uniform(0, 2 * math.pi, 2)
        v = np.array([amp[0] * math.cos(ph[0]), amp[0] * math.sin(ph[0]),
                      amp[1] * math.cos(ph[1]), amp[1] * math.sin(ph[1])])  # motors stay in [0.15, 0.85]
        y = r.normal(size=6)
        X = np.zeros((length, 10))
        for k in range(length):
            X[k, :4], X[k, 4:] = 0.5 + v, y
            y = A @ y + B @ (0.5 + v)
            v = R @ v
        segs.append(X)
    return segs


def segments_pose_mse(f, segs):
    return float(np.mean([pose_mse(f, X) for X in segs]))  # equal-length segments: the pooled MSE


@pytest.mark.parametrize(("cls", "flights", "epochs"), [(MDK, 120, 15), (KoopmanAE, 160, 20)])
def test_deep_koopman_learns_linear_system(cls, flights, epochs):
    """Pose prediction (normalized MSE) on fresh flights of a fully linear system with control must be
    < 1e-3, and the Koopman structure must carry it: persistence is > 20x worse and zeroing K_u
    destroys the fit. One-step L3 (rollout_steps 1, the paper's loss): the metric is one-step error.
    Epochs cut from 30 for the suite's time (2026-12-23, 1 thread, loaded 2-core box, train.seed 0..3):
    MDK at 15 epochs 3.5e-4..4.8e-4, Koopman AE at 20 epochs 3.6e-4 (seed 0) / 4.4e-4 (seed 3), at 15
    5.0e-4..5.3e-4 (too close to the bar to keep); persistence 3.4e-2, K_u zeroed 4.3e-2..5.7e-2: each
    bound still has a 2x or wider margin and each fails for a model that does not learn the system
    (30 epochs: MDK 2.1e-4, AE 2.4e-4, docs/MODEL.md). Data size matters more than epochs - the gap is
    generalization to fresh initial states - and the single-layer AE is the one that needs more flights
    (120: 4.4e-4..7.7e-4); MDK's epochs cost more, so it gets fewer to stay fast."""
    train, fresh = oscillator_system(flights, 40, 1), oscillator_system(24, 40, 2)
    mc = ModelConfig(kind=cls.kind, formulation="absolute", dropout=0.0, taus=[1, 2], lengths=[2, 2])
    torch.manual_seed(0)
    f = cls(mc)
    fit(f, train, None, TrainConfig(epochs=epochs, lr=3e-3, patience=50, rollout_steps=1), progress=False)
    mse = segments_pose_mse(f, fresh)
    p = Persistence()
    p.fit_normalization(train)
    assert mse < 1e-3
    assert segments_pose_mse(p, fresh) > 20 * mse
    _zero_ku(f)
    assert segments_pose_mse(f, fresh) > 10 * mse


@pytest.mark.parametrize("kind", ["mdk", "dmdc"])
def test_predict_one_fast_path_follows_weight_changes(kind):
    """The numpy fast path caches weights; an in-place update (what a fine-tune does) must reach it."""
    X = flight(200)
    f = fitted(kind, X)
    w = X[-f.history :]
    before = f.predict_one(w)
    with torch.no_grad():
        list(f.parameters())[-1].add_(0.05)  # the output bias: must move the prediction
    after = f.predict_one(w)
    assert not np.allclose(before, after)
    np.testing.assert_allclose(after, f.predict(np.vstack([w, w[-1:]]))[-1], rtol=1e-6, atol=1e-8)
    g = fitted(kind, X)
    g.load_state_dict(f.state_dict())
    np.testing.assert_allclose(g.predict_one(w), after, rtol=1e-9, atol=1e-12)
    with pytest.raises(ValueError):
        f.predict_one(w[1:])


def test_yaw_is_scaled_by_its_circular_spread():
    X = flight(100)
    X[:, 9] = np.where(np.arange(100) % 2 == 0, 0.1, -0.1) + 2 * math.pi * (np.arange(100) // 10)
    f = Persistence()
    f.fit_normalization([X])
    assert float(f.state_std[9]) == pytest.approx(0.1)  # not the ~18 rad std of the unwrapped angle
    assert float(f.state_std[4]) == pytest.approx(np.std(X[:, 4]))


def test_mdk_rollout_anchors_motors_on_the_recorded_control():
    X = flight(200)
    f = fitted("mdk", X)
    with torch.no_grad():  # decoder says "motor increment 0" whatever the latent
        f.decoder[2].weight[:4] = 0.0
        f.decoder[2].bias[:4] = (-f.q_mean[:4] / f.q_std[:4]).float()
    s, horizon = 100, 6
    R = f.rollout(X, [s], horizon)[0]
    np.testing.assert_allclose(R[:, :4], X[s : s + horizon, :4], atol=1e-6)  # x_hat[s+j+1] motors = u[s+j]
