"""StreamingRollout (live horizon-step predictions) == Forecaster.rollout, for the fast latent path and
the generic one; rebuild after a weight change; it is fed only the past; the numpy kernel == torch."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mdk_mav.config import ModelConfig, TrainConfig
from mdk_mav.model.checkpoint import build
from mdk_mav.model.rollout import StreamingRollout
from mdk_mav.training.fit import fit
from tests.test_evolution import synth_flight

torch.set_num_threads(1)


def _model(kind, formulation="relative", fusion="softmax", rollout="latent", extras=()):
    """A small trained model; the 10-D state and the latent rollout unless asked (the extras and the
    window rollout of the defaults have their own tests below)."""
    torch.manual_seed(0)
    mc = ModelConfig(kind=kind, taus=[1, 3], lengths=[2, 3], latent=8, hidden=16, dropout=0.0,
                     formulation=formulation, fusion=fusion, rollout=rollout, extras=list(extras))
    f = build(mc)
    fit(f, [synth_flight(400, seed=s) for s in range(2)], None,
          TrainConfig(epochs=1, batch_size=64, lr=3e-3, threads=1, rollout_steps=3), progress=False,
          level_horizons=())
    return f


def _stream(f, X, horizon):
    r = StreamingRollout(f, horizon)
    history = f.history
    Y1 = np.full((len(X), 10), np.nan)
    YH = np.full((len(X), 10), np.nan)
    for k in range(history - 1, len(X) - 1):
        y1, yh = r.push(X[k - history + 1 : k + 1])
        Y1[k + 1] = y1
        if yh is not None:
            YH[k + 1] = yh
    return r, Y1, YH


def _reference(f, X, horizon):
    """Row k = rollout from s = k - horizon (history up to s, recorded motors s .. k - 1), last step."""
    Y = np.full((len(X), 10), np.nan)
    starts = np.arange(f.history - 1, len(X) - horizon)
    Y[starts + horizon] = f.rollout(X, starts, horizon)[:, -1]
    return Y


@pytest.mark.parametrize("kind,formulation,fusion", [
    ("mdk", "relative", "softmax"), ("mdk", "absolute", "concat"), ("mdk", "relative", "free"),
    ("koopman", "relative", "softmax"), ("gru", "relative", "softmax"),
    ("persistence", "relative", "softmax"),
])
def test_streaming_equals_batched_rollout(kind, formulation, fusion):
    f = _model(kind, formulation, fusion)
    X = synth_flight(160, seed=9)
    horizon = 6
    r, Y1, YH = _stream(f, X, horizon)
    assert r.fast == (kind in ("mdk", "koopman"))
    assert np.allclose(Y1, f.predict(X), rtol=1e-5, atol=1e-6, equal_nan=True)  # step 1 = predict_one
    ref = _reference(f, X, horizon)
    assert np.array_equal(np.isnan(YH[:, 0]), np.isnan(ref[:, 0]))
    assert np.allclose(YH, ref, rtol=1e-5, atol=1e-5, equal_nan=True)


def test_rebuild_after_weight_change_and_only_the_past():
    f = _model("mdk")
    X = synth_flight(120, seed=4)
    horizon, history = 5, f.history
    r, _, YH = _stream(f, X, horizon)
    with torch.no_grad():  # an evolution changed the weights: the in-flight latents are stale
        for p in f.parameters():
            p.mul_(1.05)
    k = 100
    y1, yh = r.rebuild(X[: k + 1])
    assert np.allclose(yh, _reference(f, X[: k + 2], horizon)[k + 1], rtol=1e-5, atol=1e-5)
    assert np.allclose(y1, f.predict_one(X[k - history + 1 : k + 1]), rtol=1e-9, atol=1e-12)
    # the horizon-step prediction of x[k+1] depends on no pose after k + 1 - horizon, nothing after k
    Z = X.copy()
    Z[k + 2 - horizon :, 4:] += 10.0
    Z[k + 1 :] += 3.0
    r2 = StreamingRollout(f, horizon)
    _, yh2 = r2.rebuild(np.vstack([X[: k + 2 - horizon], Z[k + 2 - horizon : k + 1]]))
    Zm = X[: k + 1].copy()
    Zm[k + 2 - horizon :, :4] = Z[k + 2 - horizon : k + 1, :4]  # same motors, other poses: same prediction
    _, yh3 = StreamingRollout(f, horizon).rebuild(Zm)
    assert np.allclose(yh2, yh3, rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError):
        r.push(X[:3])
    with pytest.raises(ValueError):
        StreamingRollout(f, 0)


# ----------------------------------------------------------------------------- the numpy kernel
@pytest.mark.parametrize("kind,formulation,fusion", [
    ("mdk", "relative", "softmax"), ("mdk", "absolute", "concat"), ("mdk", "relative", "free"),
    ("koopman", "relative", "softmax"), ("koopman", "absolute", "softmax"),
])
def test_latent_kernel_equals_the_torch_model(kind, formulation, fusion):
    """Every piece of the numpy kernel against its torch original, batched and one sample at a time."""
    f = _model(kind, formulation, fusion)
    X = synth_flight(120, seed=3)
    k = f.numpy_kernel()
    assert k.latent and k is f.numpy_kernel()  # cached while the weights stand still
    ends = np.arange(f.history - 1, 110)
    W = f._windows(torch.from_numpy(X), ends)
    with torch.no_grad():
        F, u = f._prep(W), f._u(W[:, -1])
        zs = f.encode(F)
        zs1 = f.advance(zs, u)
        q = f.decode(f.fuse(zs1))
        x = f._decode_q(q, W[:, -1])
    FU = [k.inputs(w) for w in W.numpy()]
    Fn, un = np.stack([a for a, _ in FU]), np.stack([b for _, b in FU])
    np.testing.assert_allclose(Fn, F.numpy(), rtol=1e-6, atol=1e-6)  # torch rounds its input to float32
    np.testing.assert_allclose(un, u.numpy(), rtol=1e-6, atol=1e-6)
    Z = k.encode(Fn)
    for z_np, z in zip(Z, zs, strict=True):
        np.testing.assert_allclose(z_np, z.numpy(), rtol=1e-4, atol=1e-5)
    for z_one, z_batch in zip(k.encode(Fn[7]), Z, strict=True):  # one sample == its row of the batch
        np.testing.assert_allclose(z_one, z_batch[7], rtol=1e-12, atol=1e-12)
    Z1 = k.advance(Z, un)
    for z_np, z in zip(Z1, zs1, strict=True):
        np.testing.assert_allclose(z_np, z.numpy(), rtol=1e-4, atol=1e-5)
    qn = k.decode(Z1)
    np.testing.assert_allclose(qn, q.numpy(), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(k.outputs(qn, W[:, -1].numpy()), x.numpy(), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(f.predict_one(W[7].numpy()), x[7].numpy(), rtol=1e-5, atol=1e-6)


def test_kernel_capability_and_cache():
    X = synth_flight(120, seed=3)
    for kind in ("gru", "lstm", "persistence", "constvel"):
        f = _model(kind)
        assert f.numpy_kernel() is None and not StreamingRollout(f, 3).fast  # the torch path
    d = _model("dmdc")
    kd = d.numpy_kernel()
    assert kd is not None and not kd.latent and not StreamingRollout(d, 3).fast  # one-step kernel only
    w = X[50 - d.history : 50]
    np.testing.assert_allclose(kd.predict_one(w), d.predict(np.vstack([w, w[-1:]]))[-1], rtol=1e-6, atol=1e-8)
    f = _model("mdk")
    k = f.numpy_kernel()
    with torch.no_grad():
        f.decoder[-1].bias.add_(0.1)  # what an optimizer step does: in place
    k2 = f.numpy_kernel()
    assert k2 is not k and not np.array_equal(k2.decoder[-1][1], k.decoder[-1][1])
    g = _model("mdk", fusion="free")
    g.load_state_dict(_model("mdk", fusion="free").state_dict())
    assert g.numpy_kernel() is not None


def test_a_copy_never_uses_the_originals_kernel():
    """deepcopy restarts version counters: a copy of a copy, fine-tuned as often as its parent, would have
    the same versions as the kernel it inherited - so copies start without one."""
    import copy

    f = _model("mdk")
    w = synth_flight(120, seed=3)[-f.history :]
    g = copy.deepcopy(f)
    with torch.no_grad():
        for p in g.parameters():
            p.mul_(1.1)
    g.predict_one(w)
    c = copy.deepcopy(g)
    with torch.no_grad():
        for p in c.parameters():
            p.mul_(0.9)
    with torch.inference_mode():
        want = c._step(torch.from_numpy(w[None]))[0].numpy()
    np.testing.assert_allclose(c.predict_one(w), want, rtol=1e-5, atol=1e-6)
    assert not np.allclose(g.predict_one(w), want, rtol=1e-5, atol=1e-6)


# ------------------------------------------------------- the defaults: extras and the window rollout
def _with_extras(X: np.ndarray, dt: float = 0.02) -> np.ndarray:
    """States + the 12 contract extras: a setpoint leading the attitude, rates and velocity of the flight,
    a stretch without the setpoint (a log that lost ATTITUDE_TARGET for a while)."""
    n = len(X)
    E = np.full((n, 12), np.nan)
    E[:-3, 0:3] = X[3:, -3:]
    E[1:, 3:6] = np.diff(X[:, -3:], axis=0) / dt
    E[1:, 9:12] = np.diff(X[:, -6:-3], axis=0) / dt
    E[40:60, 0:3] = np.nan
    return np.hstack([X, E])


@pytest.mark.parametrize("kind,formulation,rollout,extras_in", [
    ("mdk", "damped", "window", "both"), ("mdk", "damped", "latent", "both"),
    ("mdk", "relative", "window", "control"), ("koopman", "kinematic", "window", "embedding"),
])
def test_streaming_with_extras_equals_batched_rollout(kind, formulation, rollout, extras_in):
    """The live H-step predictions of a model that reads the extras (the default: setpoints, rates,
    velocity; window rollout) take the numpy kernel, and equal Forecaster.rollout - a predicted row's rates
    and velocity are the predicted step's, its setpoints the recorded ones; the one-step = predict."""
    torch.manual_seed(0)
    f = build(ModelConfig(kind=kind, formulation=formulation, taus=[1, 3], lengths=[2, 3], latent=8,
                          hidden=16, dropout=0.0, rollout=rollout, extras=["att_target", "rates", "velocity"],
                          extras_in=extras_in))
    X = _with_extras(synth_flight(200, seed=9))
    f.fit_normalization([X])
    f.sample_dt.fill_(0.02)
    f.eval()
    Xa = f.check_states(X)
    assert f.numpy_kernel() is not None
    for horizon in (1, 6):
        r, Y1, YH = _stream(f, Xa, horizon)
        assert r.fast == (rollout == "latent") and r.windowed == (rollout == "window")
        assert np.allclose(Y1, f.predict(Xa), rtol=1e-5, atol=1e-6, equal_nan=True)
        ref = _reference(f, Xa, horizon)
        assert np.array_equal(np.isnan(YH[:, 0]), np.isnan(ref[:, 0]))
        assert np.allclose(YH, ref, rtol=1e-5, atol=1e-5, equal_nan=True)
    # a rebuild (a swap) gives what the pushes gave; state-only windows read the extras as missing
    k = 150
    _, yh = StreamingRollout(f, 6).rebuild(Xa[: k + 1])
    assert np.allclose(yh, _reference(f, Xa[: k + 2], 6)[k + 1], rtol=1e-5, atol=1e-5)
    y0, _ = StreamingRollout(f, 1).push(X[k - f.history + 1 : k + 1, :10])
    assert np.allclose(y0, f.predict_one(X[k - f.history + 1 : k + 1, :10]), rtol=1e-9, atol=1e-12)


def test_kernel_with_extras_equals_the_torch_model():
    """kernel.inputs_many == Forecaster._prep / _u (setpoint errors, heading-frame velocity, the setpoints
    in u, a missing setpoint read as its mean), and one-step predictions agree, for MDK and DMDc."""
    for kind in ("mdk", "dmdc"):
        torch.manual_seed(0)
        f = build(ModelConfig(kind=kind, formulation="damped", taus=[1, 3], lengths=[2, 3], latent=8,
                              hidden=16, extras=["att_target", "rates", "velocity"]))
        X = _with_extras(synth_flight(160, seed=3))
        f.fit_normalization([X])
        f.eval()
        if kind == "dmdc":
            with torch.no_grad():
                f.A.copy_(0.01 * torch.randn(f.A.shape))
                f.B.copy_(0.01 * torch.randn(f.B.shape))
        Xa = f.check_states(X)
        k = f.numpy_kernel()
        ends = np.arange(f.history - 1, 150)
        W = f._windows(torch.from_numpy(Xa), ends)
        with torch.no_grad():
            F, u = f._prep(W).double().numpy(), f._u(W[:, -1]).double().numpy()
            want = f._step(W).numpy()
        Fn, un = k.inputs_many(W.numpy()[:, f.input_rows.numpy()])
        np.testing.assert_allclose(Fn, F, rtol=1e-6, atol=1e-6)  # torch rounds its input to float32
        np.testing.assert_allclose(un, u, rtol=1e-6, atol=1e-6)
        assert np.all(Fn[ends[40 - f.history + 1] - ends[0], -1, 10:13] == 0.0)  # missing: the mean
        got = np.stack([f.predict_one(w) for w in W.numpy()])
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
