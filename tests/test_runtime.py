"""Twin runtime: step() bookkeeping, NaN rejection, run_segment == looping step(), background swap."""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch

from mdk_mav.config import Config
from mdk_mav.training.fit import fit
from mdk_mav.twin.runtime import Twin
from tests.test_evolution import synth_flight, trained

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def model():
    return trained()


def cfg_for(**evo):
    base = {"background": False, "cooldown_s": 1.0}
    base.update(evo)
    # one-step credibility and no ground gate unless a test asks: the synthetic flights have no ground
    c = Config().replace("credibility", window=40, horizon=1, ground_gate=False)
    return c.replace("evolution", **base)


def drifting_flight(n=900, change=400):
    """Nominal, then the actuators get 1.8x stronger (a regime the twin never saw)."""
    a = synth_flight(change, seed=11, gain=1.0)
    b = synth_flight(n - change + 200, seed=12, gain=1.8)[200:]
    b = b - np.r_[np.zeros(4), b[0, 4:]] + np.r_[np.zeros(4), a[-1, 4:]]
    return np.arange(n) * 0.02, np.vstack([a, b])


def steps(twin, t, X):
    """Twin.step over a whole flight (a new segment at the start)."""
    return [twin.step(t[k], X[k], new_segment=(k == 0)) for k in range(len(t))]


def col(rows, name):
    """One StepResult field over the rows: a float array (None -> NaN), or (n, 10) for vector fields."""
    vals = [getattr(r, name) for r in rows]
    if any(isinstance(v, np.ndarray) for v in vals):
        return np.array([np.full(10, np.nan) if v is None else v for v in vals])
    return np.array([np.nan if v is None else v for v in vals], dtype=float)


def test_step_bookkeeping_and_reset(model):
    twin = Twin(model, cfg_for(enabled=False))
    t, X = drifting_flight(120, 100)
    history = model.history
    prev_next = None
    for k in range(60):
        r = twin.step(t[k], X[k], new_segment=(k == 0))
        if k < history:
            assert r.y_hat is None
        else:
            assert np.array_equal(r.y_hat, prev_next)  # scored against the prediction made one step earlier
        assert (r.y_pred_next is None) == (k < history - 1)
        if k <= history:  # C needs two scored samples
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
    rows = steps(b, t, X)
    yh, C = col(rows, "y_hat"), col(rows, "C")
    assert np.array_equal(out["triggered"], [r.triggered for r in rows])
    assert np.array_equal(out["evolved"], [r.evolved for r in rows])
    assert list(out["event"]) == [r.event for r in rows]
    # a trigger's event is its outcome (accepted where the new weights came in, else rolled back); the
    # other events are probations that undid an evolution
    trig = out["triggered"]
    assert list(out["event"][trig]) == ["accepted" if ev else "rolled_back" for ev in out["evolved"][trig]]
    assert list(out["event"][~trig & (out["event"] != None)]) == ["reverted"] * int(out["reverted"].sum())  # noqa: E711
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
    from mdk_mav.model import checkpoint
    from mdk_mav.model.mdk import MDK

    torch.manual_seed(0)
    mdk = MDK(ModelConfig(taus=[1, 3], lengths=[2, 3], latent=8, hidden=16, dropout=0.0))
    fit(mdk, [synth_flight(600, seed=s) for s in range(3)], None,
            TrainConfig(epochs=2, batch_size=64, lr=3e-3, threads=1), progress=False)
    assert mdk.history == 7 and "val_error_level" in mdk.meta
    t, X = drifting_flight(700, 300)
    cfg = cfg_for(steps=5)
    out = Twin(mdk, cfg).run_segment(t, X)
    stepper = Twin(mdk, cfg)
    rows = steps(stepper, t, X)
    assert out["triggered"].sum() >= 1
    assert np.array_equal(out["triggered"], [r.triggered for r in rows])
    assert np.array_equal(out["evolved"], [r.evolved for r in rows])
    assert np.allclose(out["C"], col(rows, "C"), rtol=1e-5, atol=1e-6, equal_nan=True)
    assert np.isfinite(out["C"][7 + 2 :]).all()
    # horizon credibility through the MDK's latent rollout: batched replay == stepping
    # (live: StreamingRollout's in-flight latents, rebuilt after every swap; replay: batched rollouts)
    for mode, first in (("replace", 7 + 5), ("combined", 7 + 1)):
        hcfg = cfg.replace("credibility", horizon=5, horizon_error_scale=0.5, horizon_mode=mode)
        out_h = Twin(mdk, hcfg).run_segment(t, X)
        hstep = Twin(mdk, hcfg)
        hrows = steps(hstep, t, X)
        assert out_h["evolved"].sum() >= 1
        assert np.array_equal(out_h["triggered"], [r.triggered for r in hrows])
        assert np.array_equal(out_h["evolved"], [r.evolved for r in hrows])
        assert np.allclose(out_h["C"], col(hrows, "C"), rtol=1e-5, atol=1e-6, equal_nan=True)
        assert np.isfinite(out_h["C"][first:]).all() and np.isnan(out_h["C"][:first]).all()
        assert np.allclose(out_h["y_hat_h"], col(hrows, "y_hat_h"), rtol=1e-5, atol=1e-6, equal_nan=True)
    # an evolved MDK is still a valid checkpoint
    if stepper.counters["accepted"]:
        p = checkpoint.save(stepper.model, tmp_path / "evolved.pt", stepper.model.meta)
        back = checkpoint.load(p)
        assert np.allclose(back.predict(X[:50]), stepper.model.predict(X[:50]), equal_nan=True)


# ------------------------------------------------------------------------------ horizon (opt-in, H > 1)


def horizon_cfg(horizon, mode="replace", **evo):
    return cfg_for(**evo).replace("credibility", horizon=horizon, horizon_error_scale=0.05, horizon_mode=mode)


def test_horizon_1_is_one_step_bit_for_bit(model):
    """credibility.horizon = 1: C is exactly the meter fed with the one-step predictions (the paper)."""
    from mdk_mav.credibility.meter import CredibilityMeter

    t, X = drifting_flight(300, 200)
    cfg = cfg_for(enabled=False)
    assert cfg.credibility.horizon == 1
    out = Twin(model, cfg).run_segment(t, X)
    assert "y_hat_h" not in out
    m = CredibilityMeter.from_model(model, cfg.credibility)
    Y = model.predict(X)
    ref = np.full(len(t), np.nan)
    for k in range(model.history, len(t)):
        r = m.update(X[k], Y[k])
        if r is not None:
            ref[k] = r[0]
    assert np.array_equal(out["C"], ref, equal_nan=True)
    r = Twin(model, cfg).step(t[0], X[0], new_segment=True)
    assert r.y_hat_h is None


def test_step_horizon_alignment(model):
    """The H-step prediction scored at step k was made from samples up to k - H (+ motors up to k - 1)."""
    horizon, history = 4, model.history
    t, X = drifting_flight(80, 60)
    twin = Twin(model, horizon_cfg(horizon, enabled=False))
    rows = [twin.step(t[k], X[k], new_segment=(k == 0)) for k in range(40)]
    first = history - 1 + horizon  # first sample with a full history at k - H
    assert all(r.y_hat_h is None for r in rows[:first]) and rows[first].y_hat_h is not None
    assert all(r.C is None for r in rows[: first + 1]) and rows[first + 1].C is not None  # S needs 2
    k = 30
    ref = model.rollout(X[: k + 1], [k - horizon], horizon)[0, -1]
    assert np.allclose(rows[k].y_hat_h, ref, rtol=1e-6, atol=1e-9)
    # poses after k - H (the future of the prediction) do not change it; motors up to k - 1 do
    Z = X.copy()
    Z[k - horizon + 1 :, 4:] += 50.0
    other = Twin(model, horizon_cfg(horizon, enabled=False))
    zrows = [other.step(t[j], Z[j], new_segment=(j == 0)) for j in range(k + 1)]
    assert np.array_equal(zrows[k].y_hat_h, rows[k].y_hat_h)
    Z = X.copy()
    Z[k - 1, :4] += 0.2
    other = Twin(model, horizon_cfg(horizon, enabled=False))
    zrows = [other.step(t[j], Z[j], new_segment=(j == 0)) for j in range(k + 1)]
    assert not np.allclose(zrows[k].y_hat_h, rows[k].y_hat_h)
    # the one-step path is untouched by the horizon
    plain = Twin(model, cfg_for(enabled=False))
    prow = [plain.step(t[j], X[j], new_segment=(j == 0)) for j in range(k + 1)]
    assert np.array_equal(rows[k].y_hat, prow[k].y_hat)


def test_run_segment_equals_stepping_horizon(model):
    import copy

    from mdk_mav.credibility.scales import store_horizon_level

    horizon = 6
    m = copy.deepcopy(model)
    store_horizon_level(m, [synth_flight(800, seed=5)], horizon)  # the "model" scale path
    t, X = drifting_flight()
    cfg = cfg_for(steps=10).replace("credibility", horizon=horizon, horizon_error_k=3.0,
                                    horizon_mode="replace")
    a = Twin(m, cfg)
    out = a.run_segment(t, X)
    assert out["triggered"].sum() >= 2 and out["evolved"].sum() >= 1
    b = Twin(m, cfg)
    rows = steps(b, t, X)
    yhh, C, E = col(rows, "y_hat_h"), col(rows, "C"), col(rows, "error")
    assert np.array_equal(out["triggered"], [r.triggered for r in rows])
    assert np.array_equal(out["evolved"], [r.evolved for r in rows])
    assert np.allclose(out["y_hat_h"], yhh, rtol=1e-5, atol=1e-6, equal_nan=True)
    assert np.allclose(out["C"], C, rtol=1e-5, atol=1e-6, equal_nan=True)
    assert np.allclose(out["error"], E, rtol=1e-5, atol=1e-6, equal_nan=True)
    assert np.isfinite(out["C"][m.history + horizon :]).all()
    assert a.counters["accepted"] == b.counters["accepted"]
    # the Error term really is the H-step one: larger than the one-step error of the same run
    one = Twin(m, cfg_for(enabled=False)).run_segment(t, X)
    assert np.nanmean(Twin(m, cfg.replace("evolution", enabled=False)).run_segment(t, X)["error"]) > \
        1.5 * np.nanmean(one["error"])


def test_probation_scores_hand_numbers():
    from mdk_mav.twin.swap import Probation
    from tests.test_credibility import unscaled_meter

    m = unscaled_meter(window=4, error_scale=2.0, horizon_scale=0.5)
    p = Probation(old=None, until=1.0)
    y = np.zeros(2)
    for _ in range(3):
        p.add(m, y, y + [0.3, 0.4], None, y + [0.06, 0.08], None)  # ||e|| new 0.5, old 0.1
    p.add(m, y, None, None, y, None)  # no prediction from one of them: not counted
    assert p.n == 3 and p.scores(m) == pytest.approx((0.25, 0.05))
    p.add(m, y, y, y + [0.6, 0.8], y, y)  # H-step errors: new 1.0, old 0
    new, old = p.scores(m)
    assert new == pytest.approx(max(0.375 / 2.0, 1.0 / 0.5)) and old == pytest.approx(0.075 / 2.0)


def test_probation_reverts_a_worse_swap_and_keeps_a_better_one(model):
    """An accepted evolution that predicts worse than the old model over the next probation_s seconds is
    undone; one that predicts better stays."""
    import copy

    from mdk_mav.twin.evolution import FinetuneResult

    t, X = drifting_flight(700, 650)
    cfg = cfg_for(enabled=False).replace("evolution", probation_s=2.0)  # 2 s = 100 samples at 50 Hz
    worse = copy.deepcopy(model)
    with torch.no_grad():
        worse.lin.weight.mul_(1.3)
    for cand, reverted in ((worse, True), (copy.deepcopy(model), False)):
        tw = Twin(model, cfg)
        rows = []
        for k in range(len(t)):
            if k == 200:
                done = FinetuneResult("accepted", cand, 1e-3, 0.5, t[k], 1.0, 0.5, 1.0, 0.5, 0.01)
                assert tw.swap.accept(done)
            rows.append(tw.step(t[k], X[k], new_segment=(k == 0)))
        ends = [k for k, r in enumerate(rows) if r.reverted]
        assert tw.counters["reverted"] == int(reverted) and tw.counters["kept"] == int(not reverted)
        if reverted:
            assert tw.model is model and ends == [300]  # decided once t >= swap time + 2 s
            # the old model's predictions again
            assert np.allclose(rows[301].y_hat, model.predict(X[:302])[301], rtol=1e-6, atol=1e-9)
        else:
            assert tw.model is cand and not ends


def test_background_swap_catches_the_prepared_rollouts_up():
    """Live, the fine-tune's thread prepares the new model's in-flight rollouts on its trigger window and
    the loop only pushes the samples that arrived meanwhile: the H-step predictions after the swap are
    the new model's rollouts, exactly."""
    from mdk_mav.config import ModelConfig, TrainConfig
    from mdk_mav.model.mdk import MDK

    torch.manual_seed(0)
    mdk = MDK(ModelConfig(taus=[1, 3], lengths=[2, 3], latent=8, hidden=16, dropout=0.0))
    fit(mdk, [synth_flight(600, seed=s) for s in range(2)], None,
            TrainConfig(epochs=1, batch_size=64, lr=3e-3, threads=1, rollout_steps=3), progress=False,
            level_horizons=())
    horizon = 5
    t, X = drifting_flight(900, 300)
    cfg = cfg_for(background=True, steps=40).replace("credibility", horizon=horizon, horizon_error_scale=0.3)
    tw = Twin(mdk, cfg)
    checked, busy_at = 0, None
    for k in range(len(t)):
        r = tw.step(t[k], X[k], new_segment=(k == 0))
        # once, 10 samples after the first trigger: let the worker finish (its result is left for the
        # twin's own poll at the next step), so the swap lands inside the flight with samples to catch up
        # whatever the machine's load (it raced the flight's end on a loaded box, 2026-12-23)
        if busy_at is None and tw.evolver.busy:
            busy_at = k
        if busy_at is not None and k == busy_at + 10 and tw.evolver.busy:
            tw.evolver._thread.join(60)
        if r.evolved:
            lag = tw._rows.pushed - tw.evolver.last_result.prepared.done  # samples since the trigger
            ref = tw.model.rollout(np.vstack([X[: k + 1], X[k : k + 1]]), [k + 1 - horizon], horizon)[0, -1]
            assert np.allclose(r.y_pred_next, tw.model.predict_one(X[k + 1 - tw.history : k + 1]), rtol=1e-9)
            assert np.allclose(tw._pred[1], ref, rtol=1e-5, atol=1e-5), lag
            checked += lag > 0
        time.sleep(0.001)
    tw.close(30)
    assert tw.counters["accepted"] >= 1 and checked >= 1


def test_stream_predictions_catch_a_prepared_roll_up_from_its_trigger_mark(model):
    """The prepared rollouts carry the rows position of their own trigger: the source pushes exactly the
    samples since then (a later trigger, e.g. one skipped while the fine-tune ran, cannot move it), and
    rebuilds when that is not possible (a reset in between) or not cheaper (horizon or more samples)."""
    import copy

    from mdk_mav.model.rollout import StreamingRollout
    from mdk_mav.twin.predictions import Rows, StreamPredictions

    horizon, history = 4, model.history
    _, X = drifting_flight(80, 60)
    new = copy.deepcopy(model)
    with torch.no_grad():
        new.lin.weight.mul_(1.01)

    def rebuilt(rows):
        roll = StreamingRollout(new, horizon)
        return roll.rebuild(rows.last(min(rows.n, roll.need)))

    for lag, catches_up in ((0, True), (2, True), (horizon - 1, True), (horizon, False)):
        src, rows = StreamPredictions(horizon), Rows(40)
        for k in range(30):
            rows.push(X[k])
        prepare = src.preparer(rows)  # the trigger, at 30 rows
        window = rows.last(20).copy()
        for k in range(30, 30 + lag):
            rows.push(X[k])
        src.preparer(rows)  # a later trigger: its mark goes nowhere
        prepared = prepare(new, window)
        assert prepared.done == 30
        y1, yh = src.next(new, rows, prepared)
        ref1, refh = rebuilt(rows)
        assert np.allclose(y1, ref1, rtol=1e-9) and np.allclose(yh, refh, rtol=1e-9)
        assert (src._tracks[0].roll is prepared.roll) == catches_up
    rows.reset()  # a gap: a roll prepared before it cannot be caught up
    for k in range(history + horizon):
        rows.push(X[k])
    prepared = prepare(new, window)
    src = StreamPredictions(horizon)
    y1, yh = src.next(new, rows, prepared)
    assert src._tracks[0].roll is not prepared.roll and np.allclose(yh, rebuilt(rows)[1], rtol=1e-9)


def test_run_segment_equals_stepping_across_rejected_samples(model):
    """Non-finite samples split the segment into blocks (each starts afresh): the batched predictions
    start again after each, as the stepping twin's buffer does."""
    t, X = drifting_flight()
    X = X.copy()
    X[150, 5] = np.nan
    X[500:503, 2] = np.inf
    cfg = horizon_cfg(4, steps=10)
    out = Twin(model, cfg).run_segment(t, X)
    stepper = Twin(model, cfg)
    rows = steps(stepper, t, X)
    assert out["evolved"].sum() >= 1 and stepper.counters["rejected"] == 4
    assert np.isnan(out["C"][[150, 500, 501, 502, 503]]).all() and np.isfinite(out["C"][520:]).all()
    assert np.array_equal(out["triggered"], [r.triggered for r in rows])
    assert np.array_equal(out["evolved"], [r.evolved for r in rows])
    for key in ("y_hat", "y_hat_h", "C"):
        assert np.allclose(out[key], col(rows, key), rtol=1e-5, atol=1e-6, equal_nan=True), key
