"""Algorithm 1: lr schedule, smoothing, trigger/cooldown, rollback guard, background swap, NaN guard."""

from __future__ import annotations

import copy
import threading

import numpy as np
import pytest
import torch
from torch import nn

from mdk_mav.config import Config, EvolutionConfig, ModelConfig, TrainConfig
from mdk_mav.model.forecaster import Forecaster
from mdk_mav.training.fit import fit
from mdk_mav.twin.evolution import Evolver, adaptive_lr, finetune, smooth_params, split_window

torch.set_num_threads(1)


# What LinearForecaster was written for: the 10-D state alone and the "relative" formulation (a residual on
# persistence). Explicit since the built-in defaults became damped + extras (2026-12-23): these tests are
# about the evolution's mechanism, not the default model.
PLAIN = ModelConfig(formulation="relative", extras=[])


class LinearForecaster(Forecaster):
    """A small real Forecaster: one linear map from the normalized window + control u to the next target."""

    kind = "linear-test"

    def __init__(self, history: int = 3, mcfg: ModelConfig | None = None):
        super().__init__(PLAIN if mcfg is None else mcfg, history=history)
        # the window's rows (width channels each: the state and the extras it reads) and u
        self.lin = nn.Linear(len(self.lags) * self.width + self.n_u, self.dim)

    def _core(self, F, u):
        return self.lin(torch.cat([F.reshape(F.shape[0], -1), u], dim=1))


def synth_flight(n: int, seed: int = 0, gain: float = 1.0, dt: float = 0.02) -> np.ndarray:
    """A linear, motor-driven 'vehicle': attitude follows motor differences, velocity follows attitude and
    collective thrust. ``gain`` changes the actuator effectiveness (a different regime)."""
    rng = np.random.default_rng(seed)
    k = np.arange(n)
    m = 0.5 + 0.05 * np.stack([np.sin(0.03 * k + p) for p in rng.uniform(0, 6, 4)], axis=1)
    m += 0.005 * rng.standard_normal((n, 4))
    X = np.zeros((n, 10))
    att = np.zeros(3)
    vel = np.zeros(3)
    pos = np.zeros(3)
    for i in range(n):
        X[i, :4] = m[i]
        X[i, 4:7] = pos
        X[i, 7:10] = att
        d = m[i] - m[i].mean()
        att = 0.97 * att + gain * 0.3 * np.array([d[0] - d[1], d[2] - d[3], d[0] - d[2]])
        vel = 0.99 * vel + gain * np.array([att[1], -att[0], 4.0 * (m[i].mean() - 0.5)]) * 2.0 * dt
        pos = pos + vel * dt
    X[:, 4:] += 1e-4 * rng.standard_normal((n, 6))
    return X


def with_extras(X: np.ndarray, dt: float = 0.02) -> np.ndarray:
    """States + the 12 contract extras (layout.EXTRA_FIELDS) a log carries: an attitude setpoint a little
    ahead of the attitude, body rates and velocity from the state's steps, the rate setpoint."""
    rates = np.gradient(X[:, 7:10], dt, axis=0)
    return np.hstack([X, X[:, 7:10] + 0.1 * rates, rates, 1.1 * rates, np.gradient(X[:, 4:7], dt, axis=0)])


def trained(history: int = 3, seed: int = 0, gain: float = 1.0,
            mcfg: ModelConfig | None = None) -> LinearForecaster:
    """Fitted on three synthetic flights (with their extras when ``mcfg`` reads some)."""
    torch.manual_seed(seed)
    f = LinearForecaster(history, mcfg)
    tcfg = TrainConfig(epochs=6, batch_size=64, lr=3e-3, patience=3, threads=1)
    flights = [synth_flight(800, seed=seed + s, gain=gain) for s in range(3)]
    fit(f, [with_extras(X) for X in flights] if f.n_extra else flights, None, tcfg, progress=False)
    return f


@pytest.fixture(scope="module")
def model():
    return trained()


def test_adaptive_lr_hand_numbers():
    # 1e-3 * 0.9 / (0.45 + 0) = 2e-3
    assert adaptive_lr(1e-3, 0.9, 0.45, 0.0, 1.0) == pytest.approx(2e-3)
    # C -> 0: capped
    assert adaptive_lr(1e-3, 0.9, 0.0, 1e-6, 1e-2) == 1e-2
    # C = gamma: lr0 (up to eps)
    assert adaptive_lr(1e-3, 0.9, 0.9, 1e-6, 1e-2) == pytest.approx(1e-3, rel=1e-5)
    # lower C, bigger step
    assert adaptive_lr(1e-3, 0.9, 0.3, 1e-6, 1.0) > adaptive_lr(1e-3, 0.9, 0.6, 1e-6, 1.0)


def test_smooth_params_hand_numbers():
    new = {"w": torch.tensor([1.0, 2.0]), "n": torch.tensor([3])}
    old = {"w": torch.tensor([3.0, 6.0]), "n": torch.tensor([7])}
    out = smooth_params(new, old, 0.7)
    # 0.7*1 + 0.3*3 = 1.6 ; 0.7*2 + 0.3*6 = 3.2 ; integer tensors are taken from new
    assert torch.allclose(out["w"], torch.tensor([1.6, 3.2]))
    assert int(out["n"]) == 3
    assert torch.equal(smooth_params(new, old, 1.0)["w"], new["w"])
    assert torch.equal(smooth_params(new, old, 0.0)["w"], old["w"])


def test_split_window_shapes():
    X = np.arange(23 * 10, dtype=float).reshape(23, 10)  # history 3 + 20 targets
    tr, ho = split_window(X, 3, 0.25)
    assert len(tr) == 3 + 15 and len(ho) == 3 + 5
    assert np.array_equal(ho[-1], X[-1]) and np.array_equal(tr[0], X[0])
    # held-out targets (last 5 rows) are never fine-tune targets
    assert np.array_equal(tr[-1], X[17]) and np.array_equal(ho[3], X[18])


def test_trigger_and_cooldown():
    ev = Evolver(EvolutionConfig(gamma=0.9, cooldown_s=5.0, background=False, trigger_after_s=0.0))
    assert not ev.due(0.0, None)
    assert not ev.due(0.0, 0.95)
    assert ev.due(0.0, 0.5)
    ev._last_trigger_t = 10.0  # as trigger() records it
    assert not ev.due(14.9, 0.5)
    assert ev.due(15.0, 0.5)


def test_finetune_accepts_on_new_regime_and_leaves_model_untouched(model):
    X = synth_flight(400, seed=5, gain=1.6)[-(80 + model.history):]
    before = {k: v.clone() for k, v in model.state_dict().items()}
    r = finetune(model, X, lr=5e-3, steps=30, smoothing=0.7, holdout_fraction=0.25, c=0.4, t=1.0,
                 objective="mse")
    assert r.outcome == "accepted", r
    assert r.loss_after < r.loss_before
    for k, v in model.state_dict().items():
        assert torch.equal(v, before[k])  # the original is never modified
    assert not torch.equal(r.model.lin.weight, model.lin.weight)


def test_finetune_on_the_default_config_with_extras():
    """The same mechanism on the built-in defaults (damped, extras att_target / rates / velocity): the copy
    is fine-tuned on rows with extras, a stale extra group (NaN) reads its mean and never reaches the loss."""
    f = trained(mcfg=ModelConfig())
    assert f.mcfg.formulation == "damped" and f.n_extra == 9 and f.width == 19 and f.n_u == 6
    X = with_extras(synth_flight(400, seed=5, gain=1.6))[-(80 + f.history):]
    before = {k: v.clone() for k, v in f.state_dict().items()}
    r = finetune(f, X, lr=5e-3, steps=30, smoothing=0.7, holdout_fraction=0.25, c=0.4, t=1.0, objective="mse")
    assert r.outcome == "accepted", r
    assert r.loss_after < r.loss_before
    assert all(torch.equal(v, before[k]) for k, v in f.state_dict().items())
    X[10:30, 10:13] = np.nan  # the attitude setpoint missing for a second
    r = finetune(f, X, lr=5e-3, steps=30, smoothing=0.7, holdout_fraction=0.25, c=0.4, t=1.0, objective="mse")
    assert r.outcome == "accepted", r
    assert np.isfinite(r.loss_after) and all(torch.isfinite(p).all() for p in r.model.parameters())


def test_rollback_when_holdout_is_another_regime(model):
    # Older part of the window from a strongly different regime, newest (held-out) part nominal:
    # fine-tuning towards the old part makes the held-out slice worse -> keep the old weights.
    history = model.history
    bad = synth_flight(300, seed=7, gain=3.0)[-(60 + history):]
    good = synth_flight(300, seed=8, gain=1.0)[-20:]
    good = good - good[0] + bad[-1]  # continuous positions at the seam
    X = np.vstack([bad, good])
    r = finetune(model, X, lr=1e-2, steps=40, smoothing=1.0, holdout_fraction=0.25, objective="mse")
    assert r.outcome == "rolled_back", r
    assert r.model is None and r.loss_after >= r.loss_before


def test_nan_never_enters_the_weights(model):
    X = synth_flight(200, seed=3)[-(80 + model.history):].copy()
    X[10:20, 4] = 1e300  # inf/NaN loss
    ev = Evolver(EvolutionConfig(background=False, lr0=1.0, lr_cap=1e30))
    r = ev.trigger(0.0, 0.1, model, X)
    assert r.outcome == "nonfinite" and r.model is None
    assert ev.counters["nonfinite"] == 1 and ev.counters["accepted"] == 0
    # an absurd learning rate that blows the weights up is caught the same way
    X2 = synth_flight(200, seed=3)[-(80 + model.history):]
    r2 = finetune(model, X2, lr=1e30, steps=5, smoothing=1.0, holdout_fraction=0.25, objective="mse")
    assert r2.outcome in ("nonfinite", "rolled_back") and r2.model is None
    assert all(torch.isfinite(p).all() for p in model.parameters())


def test_background_finetune_swaps_weights_and_leaves_old_model_alone(model):
    X = synth_flight(400, seed=5, gain=1.6)[-(80 + model.history):]
    probe = synth_flight(100, seed=9)
    old = copy.deepcopy(model)
    old_pred = old.predict(probe)
    ev = Evolver(EvolutionConfig(background=True, steps=200, lr0=5e-3, lr_cap=5e-3))
    assert ev.trigger(2.0, 0.5, old, X) is None
    assert ev.busy
    # while it runs the caller keeps predicting with the old model, unchanged
    preds_during = [old.predict(probe) for _ in range(3)]
    # a trigger while busy is skipped and counted
    assert ev.trigger(9.0, 0.5, old, X) is None
    assert ev.counters["skipped_busy"] == 1 and ev.counters["triggers"] == 2
    r = ev.wait(60)
    assert r is not None and r.outcome == "accepted"
    assert not ev.busy and ev.counters["accepted"] == 1
    for p in preds_during:
        assert np.array_equal(p, old_pred, equal_nan=True)
    assert np.array_equal(old.predict(probe), old_pred, equal_nan=True)
    new = r.model
    assert not torch.equal(new.lin.weight, old.lin.weight)
    assert not np.allclose(new.predict(probe)[5:], old_pred[5:])
    assert all(t.name != "mdk-evolve" for t in threading.enumerate())


def test_evolver_counts_and_last_lr(model):
    X = synth_flight(400, seed=5, gain=1.6)[-(80 + model.history):]
    cfg = Config().evolution
    ev = Evolver(cfg, background=False)
    r = ev.trigger(3.0, 0.45, model, X)
    assert r is not None
    assert ev.counters["triggers"] == 1
    assert ev.counters["accepted"] + ev.counters["rolled_back"] + ev.counters["nonfinite"] == 1
    assert ev.counters["last_lr"] == pytest.approx(adaptive_lr(cfg.lr0, cfg.gamma, 0.45, cfg.eps, cfg.lr_cap))


def test_worker_failure_is_counted_not_raised(model):
    ev = Evolver(EvolutionConfig(background=True))
    ev.trigger(0.0, 0.5, model, np.zeros((model.history + 1, 10)))  # too short to split: worker raises
    assert ev.wait(30) is None
    assert ev.counters["failed"] == 1 and ev.counters["accepted"] == 0 and not ev.busy


def test_own_adam_matches_torch_adam_step_for_step():
    import torch

    from mdk_mav.twin.evolution import Adam

    torch.manual_seed(0)
    w0 = torch.randn(5, 3)
    data = torch.randn(32, 5)
    target = torch.randn(32, 3)
    a = w0.clone().requires_grad_(True)
    b = w0.clone().requires_grad_(True)
    mine, ref = Adam([a], lr=3e-2), torch.optim.Adam([b], lr=3e-2)
    for _ in range(25):
        for w, opt in ((a, mine), (b, ref)):
            opt.zero_grad()
            ((data @ w - target) ** 2).mean().backward()
            opt.step()
    assert torch.allclose(a, b, atol=1e-6)
    assert not torch.allclose(a, w0, atol=1e-2)  # it did move


def test_trigger_after_s_needs_c_low_that_long():
    ev = Evolver(EvolutionConfig(gamma=0.9, cooldown_s=0.0, background=False, trigger_after_s=1.0))
    assert not ev.due(0.0, 0.5) and not ev.due(0.99, 0.5)
    assert ev.due(1.0, 0.5)
    assert not ev.due(1.1, 0.95)  # back above gamma: the clock restarts
    assert not ev.due(1.2, 0.5) and not ev.due(2.1, 0.5) and ev.due(2.2, 0.5)
    assert not ev.due(2.3, None) and not ev.due(2.4, 0.5)  # no C (ground, window): restarts too


def test_min_gain_and_horizon_guard(model):
    X = synth_flight(400, seed=5, gain=1.6)[-(80 + model.history):]
    kw = dict(lr=5e-3, steps=30, smoothing=0.7, holdout_fraction=0.25, objective="mse")
    r = finetune(model, X, **kw)
    assert r.outcome == "accepted" and np.isnan(r.horizon_before)  # one-step guard only
    gain = 1 - r.loss_after / r.loss_before
    assert finetune(model, X, **kw, min_gain=gain * 0.9).outcome == "accepted"
    assert finetune(model, X, **kw, min_gain=min(0.99, gain * 1.1)).outcome == "rolled_back"
    rh = finetune(model, X, **kw, horizon=5, horizon_channels=(4, 5, 6))
    assert np.isfinite(rh.horizon_before) and np.isfinite(rh.horizon_after)
    assert (rh.outcome == "accepted") == (rh.horizon_after <= rh.horizon_before)  # same one-step result as r


def test_horizon_holdout_error_hand_numbers():
    import torch

    from mdk_mav.model.baselines import Persistence
    from mdk_mav.twin.evolution import horizon_holdout_error

    f = Persistence()
    f.state_std.copy_(torch.full((10,), 2.0, dtype=torch.float64))
    X = np.zeros((30, 10))
    X[:, 4] = 0.1 * np.arange(30)  # x moves 0.1 per sample: persistence H steps behind = 0.1 H
    assert horizon_holdout_error(f, X, 5, 4, (4, 5, 6)) == pytest.approx(0.1 * 4 / 2.0)
    assert horizon_holdout_error(f, X, 5, 4) == pytest.approx(0.2)  # default channels: the pose
    assert np.isnan(horizon_holdout_error(f, X[:4], 4, 4))  # no target has a start with a history


def test_window_objective_is_the_training_loss():
    from mdk_mav.config import ModelConfig
    from mdk_mav.model.mdk import MDK

    torch.manual_seed(0)
    f = MDK(ModelConfig(taus=[1, 2], lengths=[2, 2], latent=8, hidden=16, dropout=0.0))
    fit(f, [synth_flight(300, seed=1)], None,
        TrainConfig(epochs=1, batch_size=64, threads=1, rollout_steps=4), progress=False, level_horizons=())
    X = synth_flight(120, seed=2)
    obj = f.window_objective(X)
    loss = obj()
    loss.backward()
    assert torch.isfinite(loss) and any(p.grad is not None and p.grad.abs().sum() > 0 for p in f.parameters())
    with torch.no_grad():  # the multi-step L3 is in it
        assert float(obj()) != pytest.approx(float(f.window_objective(X, steps=1)()))
    with pytest.raises(ValueError):
        f.window_objective(X[: f.history + 2])
    lin = trained()
    assert torch.isfinite(lin.window_objective(X)())  # models without a multi-step loss: one-step MSE
