"""Issue 21 prototype: the control loop's signals as inputs, the kinematic prior credibility compares with,
and the twin's response to a motor differential."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from test_model import flight

from mdk_mav import layout
from mdk_mav.config import Config, ModelConfig, TrainConfig
from mdk_mav.credibility.meter import CredibilityMeter
from mdk_mav.model import checkpoint
from mdk_mav.model import features as ft
from mdk_mav.training.fit import fit
from mdk_mav.twin.prior import Prior

torch.set_num_threads(1)
T = lambda v: torch.tensor([v], dtype=torch.float64)  # noqa: E731
ROOT = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------------------------- pure features
def test_extra_columns_follow_the_contract():
    assert layout.EXTRA_FIELDS[:3] == ("roll_des", "pitch_des", "yaw_des") and layout.N_EXTRA == 12
    assert layout.extra_columns(["velocity", "att_target"]) == [0, 1, 2, 9, 10, 11]
    with pytest.raises(ValueError, match="unknown extra"):
        layout.extra_columns(["wind"])


def test_relative_extras_hand_checked():
    # two rows, facing east (yaw pi/2) in the newest; extras: att_target then velocity
    f64 = dict(dtype=torch.float64)
    W = torch.zeros(1, 2, 10, **f64)
    W[0, :, 7:] = torch.tensor([[0.1, 0.0, math.pi / 2 - 0.2], [0.2, -0.1, math.pi / 2]], **f64)
    E = torch.zeros(1, 2, 6, **f64)
    E[0, :, :3] = torch.tensor([[0.15, 0.0, math.pi / 2], [0.1, 0.0, -math.pi + 0.1]], **f64)
    E[0, :, 3:] = torch.tensor([[0.0, 2.0, 0.5], [1.0, 0.0, 0.0]], **f64)  # NED velocity
    R = ft.relative_extras(E, W, ("att_target", "velocity"))[0].numpy()
    # the setpoint error of each row (yaw wrapped); velocity in the newest heading frame (east = forward)
    assert np.allclose(R[0, :3], [0.05, 0.0, 0.2]) and np.allclose(R[1, :3], [-0.1, 0.1, math.pi / 2 + 0.1])
    assert np.allclose(R[0, 3:], [2.0, 0.0, 0.5], atol=1e-12)  # 2 m/s east: straight ahead
    assert np.allclose(R[1, 3:], [0.0, -1.0, 0.0], atol=1e-12)  # 1 m/s north: to the left


def test_body_rates_from_euler_hand_checked():
    prev, cur = T([0] * 4 + [0, 0, 0, 0.0, 0.0, 0.0]), T([0] * 4 + [0, 0, 0, 0.1, 0.0, 0.0])
    assert np.allclose(ft.body_rates_from_euler(prev, cur, 0.1).numpy(), [[1.0, 0.0, 0.0]])
    # level, yawing at 1 rad/s: r = 1; rolled 90 deg, a yaw rate appears as q
    cur = T([0] * 4 + [0, 0, 0, 0.0, 0.0, 0.1])
    assert np.allclose(ft.body_rates_from_euler(prev, cur, 0.1).numpy(), [[0.0, 0.0, 1.0]])
    p2, c2 = T([0] * 4 + [0, 0, 0, math.pi / 2, 0.0, 0.0]), T([0] * 4 + [0, 0, 0, math.pi / 2, 0.0, 0.1])
    assert np.allclose(ft.body_rates_from_euler(p2, c2, 0.1).numpy(), [[0.0, 1.0, 0.0]], atol=1e-12)


# ----------------------------------------------------------------------------------- the prior
@pytest.mark.parametrize("formulation", ["damped", "kinematic", "relative"])
def test_prior_is_the_model_with_its_gate_closed(formulation):
    X = flight(300)
    torch.manual_seed(0)
    f = checkpoint.build(ModelConfig(kind="dmdc", formulation=formulation))
    f.fit_normalization([X])
    if formulation == "damped":
        assert not torch.allclose(f.beta[4:], torch.ones(6, dtype=torch.float64))  # a real damping
    with torch.no_grad():
        f.gate[4:] = 0.0
    p = Prior.of(f)
    Y = f.predict(X)
    ks = np.arange(f.history, len(X))
    P = np.stack([p.next(X[k - 2], X[k - 1]) for k in ks])
    assert np.allclose(P[:, 4:], Y[ks, 4:], atol=1e-9)
    R = f.rollout(X, [100, 150], 7)[:, -1]
    P7 = np.stack([p.rollout(X[s - 1], X[s], 7) for s in (100, 150)])
    assert np.allclose(P7[:, 4:], R[:, 4:], atol=1e-9)
    assert p.name == {"damped": "damped prior", "kinematic": "constant velocity", "relative": "persistence"}[
        formulation]


# -------------------------------------------------------------------------- credibility vs the prior
def _meter(mode, **kw):
    return CredibilityMeter(window=10, alpha=0.5, error_scale=100.0, seq_scale=100.0, channels=None,
                            inv_std=None, min_motion=1e-3, mode="increment", versus_prior=mode, **kw)


def test_versus_prior_caps_c_by_the_error_ratio_hand_checked():
    y = np.outer(np.arange(12.0), [1.0, 1.0])  # moving: S ~ 1, the paper's C ~ 1 at these scales
    on, off = _meter("cap"), _meter("off")
    for k in range(12):  # the twin 0.2 off, its prior 0.1 off: rho = 2, cap 1 - 0.1 * 2 = 0.8
        c_on = on.update(y[k], y[k] + [0.2, 0.0], y_prior=y[k] + [0.0, 0.1])
        c_off = off.update(y[k], y[k] + [0.2, 0.0])
    assert on.last_rho == pytest.approx(2.0)
    assert c_off[0] > 0.99 and c_on[0] == pytest.approx(0.8)
    better = _meter("cap", prior_c=0.95)
    for k in range(12):  # the twin twice as good as its prior: cap 1 - 0.05 * 0.5, above the paper's C
        c = better.update(y[k], y[k] + [0.05, 0.0], y_prior=y[k] + [0.1, 0.0])
    assert c[0] == pytest.approx(min(c_off[0], 0.975), abs=1e-3)


def test_versus_prior_horizon_term_takes_the_larger_ratio():
    m = _meter("cap_h", horizon_scale=100.0, horizon_window=5)
    for k in range(8):  # one step as good as the prior (rho 1), over H steps 3x worse (rho_h 3)
        y = np.array([k, k], dtype=float)
        c = m.update(y, y + [0.1, 0], y + [0.3, 0], y_prior=y + [0.1, 0], y_prior_h=y + [0.1, 0])
    assert m.last_rho == pytest.approx(1.0) and m.last_rho_h == pytest.approx(3.0)
    assert c[0] == pytest.approx(0.7)


def test_the_twin_scores_against_its_prior_in_replay():
    """A replayed twin with versus_prior: C never above 1 - (1 - prior_c) rho, rho computed offline from
    the same predictions and the prior (the meter's window, the pose channels)."""
    from mdk_mav.offline.runner import run_twin

    X = flight(400)
    torch.manual_seed(0)
    f = checkpoint.build(ModelConfig(kind="dmdc", formulation="relative"))  # a persistence-prior twin
    fit(f, X[:300], X[300:], TrainConfig(gate="off", threads=1), progress=False, rate_hz=50.0)
    cfg = Config().replace("credibility", versus_prior="cap", ground_gate=False, horizon=1, calibration="off")
    cfg = cfg.replace("evolution", enabled=False)
    run = run_twin(f, cfg, [(np.arange(len(X)) * 0.02, X)])
    p = Prior.of(f)
    inv = 1.0 / f.state_std.numpy()[4:]
    e_t = np.linalg.norm((X - run.y_hat)[:, 4:] * inv, axis=1)
    e_p = np.full(len(X), np.nan)
    e_p[2:] = [np.linalg.norm((X[k] - p.next(X[k - 2], X[k - 1]))[4:] * inv) for k in range(2, len(X))]
    ok = np.flatnonzero(np.isfinite(run.C))
    k = ok[-1]
    rho = np.nansum(e_t[k - 79 : k + 1]) / np.nansum(e_p[k - 79 : k + 1])
    assert run.C[k] <= 1.0 - 0.1 * rho + 1e-9


# ------------------------------------------------------------------------------- extras as inputs
def _with_extras(X: np.ndarray, lead: int = 3) -> np.ndarray:
    """X + the 12 extras: the attitude setpoint = the attitude ``lead`` samples later (a controller that
    leads its vehicle), body rates from the attitude change, velocity from the position change."""
    n = len(X)
    E = np.full((n, layout.N_EXTRA), np.nan)
    E[:, 0:3] = np.vstack([X[lead:, -3:], np.repeat(X[-1:, -3:], lead, axis=0)])
    E[1:, 3:6] = np.diff(X[:, -3:], axis=0) / 0.02
    E[1:, 9:12] = np.diff(X[:, -6:-3], axis=0) / 0.02
    return np.hstack([X, E])


def test_a_model_with_extras_reads_them_and_falls_back_without():
    X = _with_extras(flight(300))
    torch.manual_seed(0)
    f = checkpoint.build(ModelConfig(kind="mdk", formulation="damped", taus=[1, 2], lengths=[3, 3],
                                     extras=["velocity", "att_target"]))
    # u: the 4 motors and the roll / pitch setpoints (commands only: a rollout's u never reads a measurement)
    assert f.extras == ("att_target", "velocity") and f.width == 16 and f.n_u == 6
    assert f.layers[0].encoder.linears()[0].in_features == 16 * 3 and f.layers[0].Ku.in_features == 6
    f.fit_normalization([X])
    f.eval()
    assert f.check_states(X).shape == (300, 16) and f.check_states(X[:, :10]).shape == (300, 16)
    Y = f.predict(X)
    Y0 = f.predict(X[:, :10])  # no extras in this log: NaN, read as the training mean
    assert Y.shape == (300, 10) and np.isfinite(Y[f.history :]).all() and np.isfinite(Y0[f.history :]).all()
    assert not np.allclose(Y[f.history :], Y0[f.history :])
    R = f.rollout(X, [50, 80], 5)
    assert R.shape == (2, 5, 10) and np.isfinite(R).all()
    assert f.numpy_kernel() is not None  # the numpy fast path reads the extras too (tests/test_rollout.py)
    assert np.allclose(f.predict_one(X[50 - f.history + 1 : 51]), Y[51], rtol=1e-5, atol=1e-6)
    f2 = checkpoint.build(ModelConfig(kind="mdk", taus=[1, 2], lengths=[3, 3], extras=["att_target"],
                                      extras_in="embedding"))
    assert f2.n_u == 4


def test_setpoints_through_the_control_make_a_linear_twin_exact():
    """A vehicle whose attitude follows its setpoint (roll_{k+1} - roll_k = 0.3 (des_k - roll_k)): DMDc with
    the setpoint in u recovers it; without, it cannot know where the next step goes."""
    rng = np.random.default_rng(1)
    n = 600
    X = np.zeros((n, 10))
    X[:, :4] = 0.5
    des = np.cumsum(rng.normal(0, 0.02, n))
    for k in range(n - 1):
        X[k + 1, 7] = X[k, 7] + 0.3 * (des[k] - X[k, 7])
    E = np.full((n, 12), np.nan)
    E[:, 0], E[:, 1], E[:, 2] = des, 0.0, 0.0
    XE = np.hstack([X, E])
    errs = {}
    for extras in ([], ["att_target"]):
        f = checkpoint.build(ModelConfig(kind="dmdc", formulation="relative", taus=[1], lengths=[2],
                                         extras=extras))
        fit(f, [XE[:400]], [XE[400:]], TrainConfig(gate="off", threads=1), progress=False, rate_hz=50.0)
        Y = f.predict(XE[400:])
        errs[bool(extras)] = float(np.sqrt(np.nanmean((Y[5:, 7] - X[405:, 7]) ** 2)))
    assert errs[True] < 1e-6 < 0.01 * errs[False]


def test_window_rollout_derives_rates_and_velocity_from_the_predicted_step():
    """model.rollout window: a predicted row's body rates and velocity are the predicted step's, the
    setpoints the recorded ones - the rollout never reads a measurement after its start."""
    X = _with_extras(flight(200))
    torch.manual_seed(0)
    f = checkpoint.build(ModelConfig(kind="dmdc", formulation="damped", taus=[1], lengths=[3],
                                     extras=["rates", "velocity", "att_target"]))
    f.fit_normalization([X])
    f.sample_dt.fill_(0.02)
    with torch.no_grad():  # any linear map that reads every input
        f.A.copy_(0.01 * torch.randn(f.A.shape, generator=torch.Generator().manual_seed(0)))
        f.B.copy_(0.01 * torch.randn(f.B.shape, generator=torch.Generator().manual_seed(1)))
    Xa = f.check_states(X)
    s = 100
    base = f.rollout(Xa, [s], 4)
    leak = Xa.copy()
    leak[s + 1 :, 13:19] += 5.0  # measured rates / velocity after the start (columns 13..18): no effect
    assert np.allclose(f.rollout(leak, [s], 4), base)
    moved = Xa.copy()
    moved[s + 1 :, 10:13] += 0.1  # recorded setpoints after the start: known inputs, they do matter
    assert not np.allclose(f.rollout(moved, [s], 4)[:, 1:], base[:, 1:])


def test_latent_rollout_reads_only_commands_after_its_start():
    """MDK's latent rollout (z <- K_x z + K_u u): u at a future step is the recorded motors and setpoints,
    never the measured attitude or extras of that step."""
    X = _with_extras(flight(200))
    torch.manual_seed(0)
    f = checkpoint.build(ModelConfig(kind="mdk", formulation="damped", taus=[1, 2], lengths=[3, 3],
                                     extras=["att_target", "rates", "velocity"]))
    f.fit_normalization([X])
    f.eval()
    Xa = f.check_states(X)
    s = 100
    base = f.rollout(Xa, [s], 5)
    leak = Xa.copy()
    leak[s + 1 :, 4:10] += 0.3  # the measured pose after the start
    leak[s + 1 :, 13:19] += 5.0  # ... rates and velocity
    assert np.allclose(f.rollout(leak, [s], 5), base)
    moved = Xa.copy()
    moved[s + 1 :, 10:12] += 0.1  # the recorded roll / pitch setpoints: they drive it
    assert not np.allclose(f.rollout(moved, [s], 5)[:, 2:], base[:, 2:])


# -------------------------------------------------------------------------- the twin uses its motors
@pytest.mark.skipif(not (ROOT / "tlogs" / "val_nominal.tlog").exists(), reason="bundled tlogs absent")
def test_bundled_model_rolls_right_when_the_left_motors_push():
    """Quad X, ArduPilot numbering: more output on motors 2 and 3 (left), less on 1 and 4 rolls right; on
    the bundled model the predicted roll acceleration rises on (nearly) every airborne window of a nominal
    flight, and the nose-up differential raises the pitch acceleration (bench/motor_response.py)."""
    import sys

    sys.path.append(str(ROOT / "bench"))
    import motor_response as mr

    from mdk_mav.state.logs import assemble_log
    from mdk_mav.training.data import airborne_parts

    model = checkpoint.load(checkpoint.default_model_path())
    cfg = Config().replace("state", rate_hz=float(model.meta["rate_hz"]))
    parts, _ = airborne_parts(assemble_log(ROOT / "tlogs" / "val_nominal.tlog", cfg.state), cfg)
    # the model's rows: the state and the extras it reads (the bundled model reads att_target, rates and
    # velocity since 2026-12-23; the state alone would feed their training mean, not the flight's)
    p = max(parts, key=lambda p: len(p.X))
    X = model.check_states(np.hstack([p.X, p.E]) if p.E is not None else p.X)[:2000]
    assert not model.n_extra or np.isfinite(X[:, model.dim :]).all()
    for axis, direction in ((0, mr.ROLL_RIGHT), (1, mr.NOSE_UP)):
        acc, u = mr.response(model, X, float(model.meta["rate_hz"]), 0.01, direction, axis)
        phys = mr.physical_gain(u.mean(0), direction, axis) * 0.01
        assert phys > 0 and np.mean(acc > 0) > 0.95
        assert 0.3 < np.median(acc) / phys < 5.0  # the physics' order of magnitude (2.7x / 1.6x measured)


def test_measured_prior_uses_the_measured_velocity_and_falls_back_without():
    """model.prior measured: on a flight whose velocity is measured exactly, the prior's one-step position
    error is far below the damped prior's; a row without the measurement gets the damped prior."""
    X = flight(400)
    t = np.arange(400) * 0.02
    XE = np.hstack([X, np.full((400, layout.N_EXTRA), np.nan)])
    XE[:, 19], XE[:, 20], XE[:, 21] = -3 * np.sin(0.3 * t), 3 * np.cos(0.3 * t), 0.5 * np.cos(0.5 * t)
    errs = {}
    for prior in ("last_step", "measured"):
        torch.manual_seed(0)
        f = checkpoint.build(ModelConfig(kind="dmdc", formulation="damped", taus=[1], lengths=[2],
                                         extras=["velocity"], prior=prior))
        f.sample_dt.fill_(0.02)
        f.fit_normalization([XE])
        with torch.no_grad():
            f.gate.zero_()  # the prior alone
        Y = f.predict(XE)
        errs[prior] = float(np.sqrt(np.mean((Y[5:, 4:7] - X[5:, 4:7]) ** 2)))
        if prior == "measured":
            assert f.measured_prior and float(f.kappa[4]) > 0.5
            Y0 = f.predict(X)  # no measurement in the rows: the damped prior (a rollout's predicted rows)
            W = torch.from_numpy(X)
            zero = torch.zeros(len(X) - 2, 10, dtype=torch.float64)
            expect = ft.apply_kinematic(W[:-2], W[1:-1], zero, 4, f.beta).numpy()
            assert np.allclose(Y0[2:, 4:], expect[:, 4:], atol=1e-9)
            measured = f
    assert errs["measured"] < 0.5 * errs["last_step"]
    # the credibility's reference (twin/prior.py) is the same prior, from the model's rows
    p = Prior.of(measured)
    rows = measured.check_states(XE)  # the model's rows: the state and its extras
    Y = measured.predict(XE)
    assert np.allclose(p.next(rows[99], rows[100])[4:7], Y[101, 4:7], atol=1e-9)
    assert np.allclose(p.next(X[99], X[100]), Prior(measured.beta.numpy(), 4).next(X[99], X[100]))
    # a rollout's first step reads the start's measurements, the later (predicted) rows the damped prior
    # (window-feedback rollouts derive those rows' rates: they are not measurements)
    measured.mcfg.rollout = "window"
    R = measured.rollout(rows, [100], 4)[0, -1]
    assert np.allclose(R[4:], p.rollout(rows[99], rows[100], 4)[4:], atol=1e-9)
