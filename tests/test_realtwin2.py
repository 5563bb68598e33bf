"""train.input_noise and train.select_horizon: off by default, deterministic, and doing what they say."""

from __future__ import annotations

import numpy as np
import torch

from mdk_mav.config import ModelConfig, TrainConfig
from mdk_mav.model import checkpoint
from mdk_mav.training import gate, loop
from mdk_mav.training.fit import fit

torch.set_num_threads(1)


def flight(n=500, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 0.1
    X = np.zeros((n, 10))
    X[:, :4] = 0.5 + 0.05 * np.sin(t)[:, None] + 0.01 * rng.normal(size=(n, 4))
    X[:, 4], X[:, 5], X[:, 6] = 5 * np.cos(0.3 * t), 5 * np.sin(0.3 * t), -3 + np.sin(0.4 * t)
    X[:, 7], X[:, 8], X[:, 9] = 0.1 * np.sin(t), 0.1 * np.cos(t), 0.3 * t
    return X


def _fit(epochs=3, model=None, **tc):
    f = checkpoint.build(ModelConfig(kind="mdk", taus=[1, 3], lengths=[3, 3], formulation="damped",
                                     **(model or {})))
    m = fit(f, [flight()], [flight(300, seed=1)], TrainConfig(epochs=epochs, seed=2, rollout_steps=3, **tc),
              progress=False, rate_hz=10.0)
    return f, m


def test_new_keys_default_off():
    tc = TrainConfig()
    assert tc.input_noise == 0.0 and tc.select_horizon == 0


def test_input_noise_changes_training_and_is_deterministic():
    X = flight(200, seed=5)
    f0, _ = _fit()
    f1, _ = _fit(input_noise=0.1)
    f2, _ = _fit(input_noise=0.1)
    h = f0.history
    np.testing.assert_array_equal(f1.predict(X)[h:], f2.predict(X)[h:])
    assert not np.array_equal(f0.predict(X)[h:], f1.predict(X)[h:])


def test_select_horizon_uses_the_rollout_pose_mse():
    f, m = _fit(select_horizon=5, gate="off")
    val = [flight(300, seed=1)]
    hist = m["loss_history"]
    # the restored epoch is the one whose validation score was best, and that score is the 5-step pose MSE
    assert m["best_val_loss"] == min(h["val_loss"] for h in hist)
    assert np.isclose(loop.val_rollout(f, val, 5), m["best_val_loss"], rtol=1e-9)
    assert np.isclose(loop.val_rollout(f, val, 5), float(np.sum(gate.pose_mse(f, val, 5)[1])))
    # off: the one-step validation loss (a different number)
    _, m0 = _fit(gate="off")
    assert m0["loss_history"][0]["val_loss"] != hist[0]["val_loss"]


def test_attitude_loss_weight_reweights_the_loss():
    f, _ = _fit(epochs=1, attitude_loss_weight=4.0, motor_loss_weight=0.5)
    w = f._loss_w.numpy()
    assert np.isclose(w.mean(), 1.0)
    assert np.allclose(w[-3:] / w[4], 4.0) and np.allclose(w[:4] / w[4], 0.5)
    f1, _ = _fit(epochs=1, motor_loss_weight=1.0)  # every channel alike
    assert np.allclose(f1._loss_w.numpy(), 1.0)
    # the default since 2026-12-23 (recipe W): motors at 0.1 of the pose, attitude like the position
    f2, _ = _fit(epochs=1)
    w2 = f2._loss_w.numpy()
    assert np.isclose(w2.mean(), 1.0)
    assert np.allclose(w2[:4] / w2[4], 0.1) and np.allclose(w2[4:] / w2[4], 1.0)


def test_window_rollout_re_embeds_predictions():
    from mdk_mav.model.forecaster import Forecaster
    from mdk_mav.model.rollout import latent_kernel

    # trained and first rolled out latent (the paper's rollout; the default is "window" since 2026-12-23)
    f, _ = _fit(epochs=1, model={"rollout": "latent"})
    X = flight(120, seed=7)
    starts = np.arange(f.history - 1, 100)
    latent = f.rollout(X, starts, 4)
    assert latent_kernel(f) is not None
    f.mcfg.rollout = "window"
    f._kernel_cache = None
    win = f.rollout(X, starts, 4)
    with torch.no_grad():
        # the torch reference reads the model's rows (the state + its extras, NaN here), as rollout does
        ref = Forecaster._rollout_batch(f, torch.from_numpy(f.check_states(X)), starts, 4).numpy()
    np.testing.assert_allclose(win, ref)
    np.testing.assert_allclose(win[:, 0], latent[:, 0], rtol=1e-6, atol=1e-9)  # the first step is one step
    assert not np.allclose(win[:, -1], latent[:, -1])
    assert latent_kernel(f) is None  # the live H-step then takes the generic path (model.rollout)


def test_weight_decay_shrinks_the_weights():
    f0, _ = _fit(epochs=2)
    f1, _ = _fit(epochs=2, weight_decay=5.0)
    n0 = sum(float((p.detach()**2).sum()) for p in f0.decoder.parameters())
    n1 = sum(float((p.detach()**2).sum()) for p in f1.decoder.parameters())
    assert n1 < n0


def test_the_real_10hz_config_is_the_benchs_recipe_w():
    """configs/real_10hz.yaml (what the README tells an operator to train with) over the built-in defaults
    is bench/realflight.py's recipe W, key for key, so the measured numbers are the shipped file's.

    Since the defaults became recipe W's method (2026-12-23) the file keeps only what differs at 10 Hz (the
    delays): every key it sets is one of W's, and W's keys hold in the loaded config except the bench's
    epoch cap (train.epochs=8, there so the table fits the 2-core box; the file trains the default 30 with
    early stopping). Recipe V (the defaults + this file, under the cap) is the file key for key."""
    import ast
    import sys
    from pathlib import Path

    import yaml

    from mdk_mav import config

    root = Path(__file__).resolve().parents[1]
    sys.path.insert(0, str(root / "bench"))
    import realflight

    cfg = config.load(str(root / "configs" / "real_10hz.yaml"))
    data = yaml.safe_load((root / "configs" / "real_10hz.yaml").read_text())
    cap = "train.epochs=8"

    def parse(item):
        key, _, raw = item.partition("=")
        try:
            return key, ast.literal_eval(raw)
        except (ValueError, SyntaxError):
            return key, raw

    w = dict(parse(i) for i in realflight.RECIPES["W"])
    file_keys = {f"{section}.{name}" for section, keys in data.items() for name in keys}
    assert file_keys and file_keys <= set(w), file_keys - set(w)
    assert cap in realflight.RECIPES["W"] and cfg.train.epochs == config.TrainConfig().epochs
    for key, want in w.items():
        section, name = key.split(".")
        if f"{key}={want}" != cap:
            assert getattr(getattr(cfg, section), name) == want, key
    v = dict(parse(i) for i in realflight.RECIPES["V"] if i != cap)
    assert {f"{s_}.{n}": val for s_, keys in data.items() for n, val in keys.items()} == v


def test_train_hints_the_10hz_recipe_only_where_it_applies():
    from mdk_mav.training.report import verdict_lines

    v = {"worse": ["mdk is worse than constant velocity at one step"], "not_checked": [], "ok": False,
         "checks": []}
    base = {"kind": "mdk", "rate_hz": 10.0, "taus": [1, 5, 20], "vs_baselines": v}
    assert any("configs/real_10hz.yaml" in x for x in verdict_lines(base))
    for other in ({"rate_hz": 30.303}, {"taus": [1, 2, 7]}, {"kind": "gru"},
                  {"vs_baselines": {**v, "worse": [], "ok": True}}):
        assert not any("real_10hz" in x for x in verdict_lines({**base, **other})), other
