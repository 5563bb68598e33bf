"""Twin runtime: step() bookkeeping, NaN rejection, run_segment == looping step(), background swap."""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch

from mdk_mav.config import Config
from mdk_mav.twin.runtime import Twin
from tests.test_evolution import synth_flight, trained

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def model():
    return trained()


def cfg_for(**evo):
    base = {"background": False, "cooldown_s": 1.0}
    base.update(evo)
    return Config().replace("credibility", window=40).replace("evolution", **base)


def drifting_flight(n=900, change=400):
    """Nominal, then the actuators get 1.8x stronger (a regime the twin never saw)."""
    a = synth_flight(change, seed=11, gain=1.0)
    b = synth_flight(n - change + 200, seed=12, gain=1.8)[200:]
    b = b - np.r_[np.zeros(4), b[0, 4:]] + np.r_[np.zeros(4), a[-1, 4:]]
    return np.arange(n) * 0.02, np.vstack([a, b])


def test_step_bookkeeping_and_reset(model):
    twin = Twin(model, cfg_for(enabled=False))
    t, X = drifting_flight(120, 100)
    h = model.history
    prev_next = None
    for k in range(60):
        r = twin.step(t[k], X[k], new_segment=(k == 0))
        if k < h:
            assert r.y_hat is None
        else:
            assert np.array_equal(r.y_hat, prev_next)  # scored against the prediction made one step earlier
        assert (r.y_pred_next is None) == (k < h - 1)
        if k <= h:  # C needs two scored samples
            assert r.C is None
        else:
            assert 0.0 <= r.C <= 1.0 and r.error >= 0 and 0.0 <= r.seq <= 1.0
            assert r.below == (r.C < 0.9)
        prev_next = r.y_pred_next
    # the single-sample path agrees with the batched predict
    Y = model.predict(X[:60])
    assert np.allclose(prev_next, model.predict(np.vstack([X[:60], X[59:60]]))[-1], rtol=1e-6, atol=1e-9)
    assert np.allclose(r.y_hat, Y[59], rtol=1e-6, atol=1e-9)
    r = twin.step(t[60], X[60], new_segment=True)
    assert r.y_hat is None and r.C is None and twin.meter.count == 0


def test_nan_samples_rejected_and_counted(model):
    twin = Twin(model, cfg_for(enabled=False))
    t, X = drifting_flight(40, 30)
    for k in range(10):
        twin.step(t[k], X[k])
    bad = X[10].copy()
    bad[5] = np.nan
    r = twin.step(t[10], bad)
    assert r.y_hat is None and r.C is None and twin.counters["rejected"] == 1
    bad[5] = np.inf
    twin.step(t[11], bad)
    assert twin.counters["rejected"] == 2
    for k in range(12, 40):
        r = twin.step(t[k], X[k])
        assert r.C is None or np.isfinite(r.C)
    assert r.C is not None


def test_run_segment_equals_stepping(model):
    t, X = drifting_flight()
    cfg = cfg_for(steps=10)
    a = Twin(model, cfg)
    out = a.run_segment(t, X)
    assert out["triggered"].sum() >= 2 and out["evolved"].sum() >= 1  # the drift really made it evolve
    b = Twin(model, cfg)
    rows = [b.step(t[k], X[k], new_segment=(k == 0)) for k in range(len(t))]
    yh = np.array([r.y_hat if r.y_hat is not None else np.full(10, np.nan) for r in rows])
    C = np.array([np.nan if r.C is None else r.C for r in rows])
    assert np.array_equal(out["triggered"], [r.triggered for r in rows])
    assert np.array_equal(out["evolved"], [r.evolved for r in rows])
    assert np.allclose(out["y_hat"], yh, rtol=1e-5, atol=1e-6, equal_nan=True)
    assert np.allclose(out["C"], C, rtol=1e-5, atol=1e-6, equal_nan=True)
    for key in ("triggers", "accepted", "rolled_back", "nonfinite"):
        assert a.counters[key] == b.counters[key]
    assert a.counters["time_below_s"] == pytest.approx(b.counters["time_below_s"])
    # the evolved model is the twin's model now, and differs from the one it started with
    assert a.model is not model
    assert not torch.equal(a.model.lin.weight, model.lin.weight)
    # a replay is deterministic
    again = Twin(model, cfg).run_segment(t, X)
    assert np.array_equal(again["C"], out["C"], equal_nan=True)


def test_evolution_lowers_error_after_drift(model):
    t, X = drifting_flight()
    off = Twin(model, cfg_for(enabled=False)).run_segment(t, X)
    on = Twin(model, cfg_for(steps=20)).run_segment(t, X)
    late = slice(650, 900)
    assert np.nanmean(on["error"][late]) < np.nanmean(off["error"][late])


def test_background_step_swaps_model(model):
    t, X = drifting_flight()
    twin = Twin(model, cfg_for(background=True, steps=60))
    swapped_at = None
    triggered_at = None
    for k in range(len(t)):
        r = twin.step(t[k], X[k], new_segment=(k == 0))
        if r.triggered and triggered_at is None:
            triggered_at = k
            assert twin.model is model  # the loop keeps predicting with the old model meanwhile
        if r.evolved:
            swapped_at = k
            break
        if triggered_at is not None:
            time.sleep(0.002)  # a live loop's sample period, gives the worker time
    twin.close(30)
    assert triggered_at is not None and swapped_at is not None and swapped_at > triggered_at
    assert twin.model is not model and twin.counters["accepted"] >= 1
    assert not torch.equal(twin.model.lin.weight, model.lin.weight)


def test_real_mdk_twin_evolves_and_replays_like_stepping(tmp_path):
    from mdk_mav.config import ModelConfig, TrainConfig
    from mdk_mav.twin import checkpoint
    from mdk_mav.twin.model import MDK

    torch.manual_seed(0)
    mdk = MDK(ModelConfig(taus=[1, 3], lengths=[2, 3], latent=8, hidden=16, dropout=0.0))
    mdk.fit([synth_flight(600, seed=s) for s in range(3)], None,
            TrainConfig(epochs=2, batch_size=64, lr=3e-3, threads=1), progress=False)
    assert mdk.history == 7 and "val_error_level" in mdk.meta
    t, X = drifting_flight(700, 300)
    cfg = cfg_for(steps=5)
    out = Twin(mdk, cfg).run_segment(t, X)
    stepper = Twin(mdk, cfg)
    rows = [stepper.step(t[k], X[k], new_segment=(k == 0)) for k in range(len(t))]
    assert out["triggered"].sum() >= 1
    assert np.array_equal(out["triggered"], [r.triggered for r in rows])
    assert np.array_equal(out["evolved"], [r.evolved for r in rows])
    C = np.array([np.nan if r.C is None else r.C for r in rows])
    assert np.allclose(out["C"], C, rtol=1e-5, atol=1e-6, equal_nan=True)
    assert np.isfinite(out["C"][7 + 2 :]).all()
    # an evolved MDK is still a valid checkpoint
    if stepper.counters["accepted"]:
        p = checkpoint.save(stepper.model, tmp_path / "evolved.pt", stepper.model.meta)
        back = checkpoint.load(p)
        assert np.allclose(back.predict(X[:50]), stepper.model.predict(X[:50]), equal_nan=True)
