"""StreamingRollout (live H-step predictions) == Forecaster.rollout, for the fast latent path and the
generic one; rebuild after a weight change; and it is fed only the past."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mdk_mav.config import ModelConfig, TrainConfig
from mdk_mav.twin.checkpoint import build
from mdk_mav.twin.rollout import StreamingRollout
from tests.test_evolution import synth_flight

torch.set_num_threads(1)


def _model(kind, formulation="relative", fusion="softmax"):
    torch.manual_seed(0)
    mc = ModelConfig(kind=kind, taus=[1, 3], lengths=[2, 3], latent=8, hidden=16, dropout=0.0,
                     formulation=formulation, fusion=fusion)
    f = build(mc)
    f.fit([synth_flight(400, seed=s) for s in range(2)], None,
          TrainConfig(epochs=1, batch_size=64, lr=3e-3, threads=1, rollout_steps=3), progress=False,
          level_horizons=())
    return f


def _stream(f, X, H):
    r = StreamingRollout(f, H)
    h = f.history
    Y1 = np.full((len(X), 10), np.nan)
    YH = np.full((len(X), 10), np.nan)
    for k in range(h - 1, len(X) - 1):
        y1, yh = r.push(X[k - h + 1 : k + 1])
        Y1[k + 1] = y1
        if yh is not None:
            YH[k + 1] = yh
    return r, Y1, YH


def _reference(f, X, H):
    """Row k = rollout from k - H (history up to k - H, recorded motors k - H .. k - 1), last step."""
    Y = np.full((len(X), 10), np.nan)
    starts = np.arange(f.history - 1, len(X) - H)
    Y[starts + H] = f.rollout(X, starts, H)[:, -1]
    return Y


@pytest.mark.parametrize("kind,formulation,fusion", [
    ("mdk", "relative", "softmax"), ("mdk", "absolute", "concat"), ("mdk", "relative", "free"),
    ("koopman", "relative", "softmax"), ("gru", "relative", "softmax"),
    ("persistence", "relative", "softmax"),
])
def test_streaming_equals_batched_rollout(kind, formulation, fusion):
    f = _model(kind, formulation, fusion)
    X = synth_flight(160, seed=9)
    H = 6
    r, Y1, YH = _stream(f, X, H)
    assert r.fast == (kind in ("mdk", "koopman"))
    assert np.allclose(Y1, f.predict(X), rtol=1e-5, atol=1e-6, equal_nan=True)  # step 1 = predict_one
    ref = _reference(f, X, H)
    assert np.array_equal(np.isnan(YH[:, 0]), np.isnan(ref[:, 0]))
    assert np.allclose(YH, ref, rtol=1e-5, atol=1e-5, equal_nan=True)


def test_rebuild_after_weight_change_and_only_the_past():
    f = _model("mdk")
    X = synth_flight(120, seed=4)
    H, h = 5, f.history
    r, _, YH = _stream(f, X, H)
    with torch.no_grad():  # an evolution changed the weights: the in-flight latents are stale
        for p in f.parameters():
            p.mul_(1.05)
    k = 100
    y1, yh = r.rebuild(X[: k + 1])
    assert np.allclose(yh, _reference(f, X[: k + 2], H)[k + 1], rtol=1e-5, atol=1e-5)
    assert np.allclose(y1, f.predict_one(X[k - h + 1 : k + 1]), rtol=1e-9, atol=1e-12)
    # the H-step prediction of x[k+1] does not depend on poses after k + 1 - H, nor on anything after k
    Z = X.copy()
    Z[k + 2 - H :, 4:] += 10.0
    Z[k + 1 :] += 3.0
    r2 = StreamingRollout(f, H)
    _, yh2 = r2.rebuild(np.vstack([X[: k + 2 - H], Z[k + 2 - H : k + 1]]))
    Zm = X[: k + 1].copy()
    Zm[k + 2 - H :, :4] = Z[k + 2 - H : k + 1, :4]  # same motors, other poses: same prediction
    _, yh3 = StreamingRollout(f, H).rebuild(Zm)
    assert np.allclose(yh2, yh3, rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError):
        r.push(X[:3])
    with pytest.raises(ValueError):
        StreamingRollout(f, 0)
