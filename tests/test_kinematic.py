"""The "kinematic" formulation (a learned residual on constant velocity) and the residual gate."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from test_model import flight

from mdk_mav.config import ModelConfig, TrainConfig
from mdk_mav.model import checkpoint
from mdk_mav.model import features as ft
from mdk_mav.model.baselines import ConstVel, Persistence
from mdk_mav.model.rollout import StreamingRollout
from mdk_mav.training import gate
from mdk_mav.training.fit import fit

torch.set_num_threads(1)
T = lambda v: torch.tensor([v], dtype=torch.float64)  # noqa: E731


def test_kinematic_target_hand_checked():
    # facing east (yaw pi/2), one motor channel set aside: N = 4
    prev = T([0.5, 0.5, 0.5, 0.5, 0.0, 0.0, -1.0, 0.00, 0.0, math.pi / 2 - 0.1])
    cur = T([0.6, 0.5, 0.5, 0.5, 0.0, 1.0, -1.0, 0.01, 0.0, math.pi / 2])  # moved 1 m east, yawed +0.1
    nxt = T([0.7, 0.5, 0.5, 0.5, 0.0, 2.5, -1.2, 0.02, 0.0, math.pi / 2 + 0.1])
    prior = ft.step_prior(prev, cur, 4)[0]
    # the last step in the current heading frame: 1 m east = 1 m forward; motors do not extrapolate
    assert np.allclose(prior.numpy(), [0, 0, 0, 0, 1.0, 0.0, 0.0, 0.01, 0.0, 0.1], atol=1e-12)
    q = ft.kinematic_target(prev, cur, nxt, 4)[0]
    # 1.5 m forward this step = 0.5 m more than the prior; 0.2 m up; roll and yaw rates unchanged
    assert np.allclose(q.numpy(), [0.1, 0, 0, 0, 0.5, 0.0, -0.2, 0.0, 0.0, 0.0], atol=1e-12)
    assert torch.allclose(ft.apply_kinematic(prev, cur, q[None], 4), nxt, atol=1e-12)


def test_kinematic_prior_wraps_yaw():
    prev = T([0.5] * 4 + [0, 0, 0, 0, 0, math.pi - 0.05])
    cur = T([0.5] * 4 + [0, 0, 0, 0, 0, -math.pi + 0.05])
    assert abs(float(ft.step_prior(prev, cur, 4)[0, -1]) - 0.1) < 1e-12


def _model(kind: str, formulation: str, X: np.ndarray):
    torch.manual_seed(0)
    f = checkpoint.build(ModelConfig(kind=kind, formulation=formulation))
    f.fit_normalization([X])
    f.eval()
    return f


@pytest.mark.parametrize("kind", ["mdk", "dmdc", "gru"])
@pytest.mark.parametrize("formulation, prior", [("kinematic", ConstVel), ("relative", Persistence)])
def test_gate_zero_is_exactly_the_prior(kind, formulation, prior):
    """Whatever the network says, gate 0 on the pose gives the kinematic baseline: one step, rollouts
    (MDK: the latent rollout), the numpy kernel and the streaming rollout the daemon uses."""
    X = flight(300)
    f = _model(kind, formulation, X)
    with torch.no_grad():
        f.gate[4:] = 0.0
    b = prior(ModelConfig(kind=prior.kind))
    first = f.history
    Y, Yb = f.predict(X)[first:], b.predict(X)[first:]
    assert np.allclose(Y[:, 4:], Yb[:, 4:], atol=1e-9)
    starts = np.arange(first - 1, len(X) - 5)
    R, Rb = f.rollout(X, starts, 5), b.rollout(X, starts, 5)
    assert np.allclose(R[..., 4:], Rb[..., 4:], atol=1e-9)
    k = first + 7
    assert np.allclose(f.predict_one(X[k - first + 1 : k + 1])[4:], Yb[k + 1 - first, 4:], atol=1e-9)
    sr = StreamingRollout(f, 5)
    for e in range(first - 1, first + 12):
        y1, yh = sr.push(X[e - first + 1 : e + 1])
    assert np.allclose(y1[4:], b.predict(X)[e + 1, 4:], atol=1e-9)
    assert np.allclose(yh[4:], Rb[e + 1 - 5 - (first - 1), -1, 4:], atol=1e-9)


def test_kinematic_history_is_at_least_two():
    p = checkpoint.build(ModelConfig(kind="persistence", formulation="kinematic"))
    assert p.history == 2
    assert checkpoint.build(ModelConfig(kind="persistence", formulation="relative")).history == 1
    assert checkpoint.build(ModelConfig(kind="persistence")).history == 2  # the default: damped


def test_checkpoint_without_gate_loads_as_ungated():
    X = flight(200)
    f = _model("dmdc", "kinematic", X)
    sd = {k: v for k, v in f.state_dict().items() if k != "gate"}
    g = checkpoint.build(ModelConfig(kind="dmdc", formulation="kinematic"))
    with torch.no_grad():
        g.gate.zero_()
    g.load_state_dict(sd, strict=True)
    assert torch.equal(g.gate, torch.ones_like(g.gate))


def damped(n=500, beta=0.5, seed=0):
    """Pose increments that decay by beta each step (kicked at random): neither persistence nor constant
    velocity, but exactly linear in the last two samples (yaw held: the heading frame then stays fixed)."""
    rng = np.random.default_rng(seed)
    X = np.zeros((n, 10))
    X[:, :4] = 0.5 + 0.02 * rng.normal(size=(n, 4))
    v = np.zeros(6)
    for k in range(1, n):
        v = beta * v + (0.05 * rng.normal(size=6) if k % 7 == 0 else 0.0)
        v[-1] = 0.0
        X[k, 4:] = X[k - 1, 4:] + v
    return X


def test_gate_keeps_a_residual_that_helps_and_drops_one_that_does_not():
    X, V = damped(600, seed=0), damped(400, seed=1)
    f = checkpoint.build(ModelConfig(kind="dmdc", formulation="kinematic", taus=[1], lengths=[3]))
    fit(f, [X], [V], TrainConfig(gate="rollout"), progress=False, rate_hz=10.0)
    # DMDc recovers the damping (up to the unpredictable kicks): the residual is kept on every pose channel
    assert min(f.meta["metrics"]["gate"]["gate"][:5]) >= 0.75
    # a residual of pure noise on the same data: every channel back to constant velocity
    with torch.no_grad():
        f.A.normal_(0.0, 0.5)
    info = gate.fit_gate(f, [V], 10.0)
    assert info["gate"][:5] == [0.0] * 5
    assert torch.equal(f.gate[:4], torch.ones(4, dtype=torch.float64))  # motors are not gated


def test_gate_off_and_absolute_leave_the_network_alone():
    X, V = damped(400, seed=0), damped(300, seed=1)
    f = checkpoint.build(ModelConfig(kind="dmdc", formulation="kinematic", taus=[1], lengths=[3]))
    fit(f, [X], [V], TrainConfig(gate="off"), progress=False, rate_hz=10.0)
    assert "gate" not in f.meta["metrics"] and torch.equal(f.gate, torch.ones_like(f.gate))
    a = checkpoint.build(ModelConfig(kind="dmdc", formulation="absolute", taus=[1], lengths=[3]))
    fit(a, [X], [V], TrainConfig(), progress=False, rate_hz=10.0)
    assert a.meta["metrics"]["gate"] is None


def test_fit_damping_hand_checked():
    p = torch.tensor([[0.0, 1.0, 2.0, 1.0], [0.0, -1.0, 1.0, 2.0]], dtype=torch.float64)
    q = torch.tensor([[0.0, 0.5, -2.0, 3.0], [0.0, -0.5, -1.0, 6.0]], dtype=torch.float64)
    # no motion -> 1 (nothing to learn); half kept; reversing -> 0 (clipped); amplifying -> 1 (clipped)
    assert ft.fit_damping([(p, q)]).tolist() == [1.0, 0.5, 0.0, 1.0]


def test_damped_prior_is_fitted_and_carried_by_the_rollout():
    X, V = damped(600, beta=0.5, seed=0), damped(300, beta=0.5, seed=1)
    f = checkpoint.build(ModelConfig(kind="dmdc", formulation="damped", taus=[1], lengths=[2]))
    fit(f, [X], [V], TrainConfig(gate="off"), progress=False, rate_hz=10.0)
    assert np.allclose(f.beta.numpy()[4:9], 0.5, atol=0.05)  # the data's damping (yaw: held, beta 1)
    with torch.no_grad():
        f.gate[4:] = 0.0  # the prior alone: x[k+j] = x[k] + sum_i beta^i (x[k] - x[k-1])
    s = 100
    R = f.rollout(V, [s], 3)[0]
    b = f.beta.numpy()[4:]
    v = V[s, 4:] - V[s - 1, 4:]
    want = V[s, 4:] + (b + b**2 + b**3) * v
    assert np.allclose(R[-1, 4:], want, atol=1e-9)
    assert np.allclose(f.predict_one(V[s - f.history + 1 : s + 1])[4:], V[s, 4:] + b * v, atol=1e-9)


def test_loss_weights_and_huber_hand_checked():
    f = checkpoint.build(ModelConfig(kind="dmdc"))
    err = torch.tensor([[1.0, 1.0, 1.0, 1.0, 2.0, 0.0, 0.0, 0.0, 0.0, 3.0]])
    f.set_loss_weights(1.0)
    assert abs(float(f._sq(err)) - (4 + 4 + 9) / 10) < 1e-6
    f.set_loss_weights(0.0)  # motors out; pose weights 10/6 (mean 1)
    assert abs(float(f._sq(err)) - (4 + 9) / 10 * 10 / 6) < 1e-6
    f.set_loss_weights(1.0, huber=1.0)  # |e| > 1 counts 2|e| - 1: 2 -> 3, 3 -> 5
    assert abs(float(f._sq(err)) - (4 + 3 + 5) / 10) < 1e-6


def test_attitude_loss_weight_in_one_place_and_kept_by_a_loaded_model():
    f = checkpoint.build(ModelConfig(kind="dmdc"))
    err = torch.tensor([[1.0, 1.0, 1.0, 1.0, 2.0, 0.0, 0.0, 0.0, 0.0, 3.0]])
    f.set_loss_weights(1.0, attitude_weight=2.0)  # weights 1 x7, 2 x3: mean 1.3
    assert abs(float(f._sq(err)) - (4 + 4 + 2 * 9) / 1.3 / 10) < 1e-6
    # a loaded model (no _loss_w yet: the evolution's fine-tune) rebuilds them from its train_config
    g = checkpoint.build(ModelConfig(kind="dmdc"))
    g.meta["train_config"] = {"motor_loss_weight": 1.0, "huber_delta": 0.0, "attitude_loss_weight": 2.0}
    g.__dict__.pop("_loss_w", None)
    assert abs(float(g._sq(err)) - float(f._sq(err))) < 1e-9
