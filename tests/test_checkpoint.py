"""Checkpoints: round trip, metadata, and one clean CheckpointError for every kind of bad file."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mdk_mav.config import ModelConfig
from mdk_mav.errors import CheckpointError
from mdk_mav.model import checkpoint

torch.set_num_threads(1)


def flight(n=200):
    t = np.arange(n) * 0.05
    X = np.zeros((n, 10))
    X[:, :4] = 0.5 + 0.05 * np.sin(t)[:, None]
    X[:, 4], X[:, 5], X[:, 6], X[:, 9] = np.cos(t), np.sin(t), -2 + 0.1 * t, 0.5 * t
    return X


def model(kind="mdk", **mc):
    torch.manual_seed(0)
    f = checkpoint.build(ModelConfig(kind=kind, **mc))
    f.fit_normalization([flight()])
    f.eval()
    return f


@pytest.mark.parametrize("kind", ["mdk", "koopman", "lstm", "bigru", "dmdc", "persistence", "constvel"])
def test_round_trip_same_predictions(tmp_path, kind):
    f = model(kind)
    f.meta["val_error_level"] = {"pose": {"mean": 0.1, "p95": 0.2, "p99": 0.3}}
    p = checkpoint.save(f, tmp_path / "m.pt", {"rate_hz": 20.0, "data": {"train": [{"sha256": "ab"}]}})
    g = checkpoint.load(p)
    assert type(g) is type(f) and g.kind == kind and g.history == f.history
    assert not g.training
    X = flight()
    np.testing.assert_array_equal(g.predict(X), f.predict(X))
    np.testing.assert_array_equal(g.normalize(X), f.normalize(X))
    assert g.meta["rate_hz"] == 20.0 and g.meta["val_error_level"]["pose"]["p99"] == 0.3
    assert g.meta["data"]["train"][0]["sha256"] == "ab"
    assert not list(tmp_path.glob("*.tmp"))  # atomic write leaves nothing behind


def test_config_variants_round_trip(tmp_path):
    f = model("mdk", fusion="concat", taus=[1, 3], lengths=[2, 3], formulation="absolute")
    g = checkpoint.load(checkpoint.save(f, tmp_path / "m.pt"))
    assert g.mcfg.fusion == "concat" and g.history == 7 and g.mcfg.formulation == "absolute"
    np.testing.assert_array_equal(g.predict(flight()), f.predict(flight()))


def _err(path) -> str:
    with pytest.raises(CheckpointError) as ei:
        checkpoint.load(path)
    msg = str(ei.value)
    assert "\n" not in msg and str(path) in msg
    return msg


def test_bad_files_are_one_line_errors(tmp_path):
    assert "no such file" in _err(tmp_path / "missing.pt")
    (tmp_path / "garbage.pt").write_bytes(b"\x00\xffnot a checkpoint" * 50)
    assert "unreadable" in _err(tmp_path / "garbage.pt")
    good = checkpoint.save(model(), tmp_path / "good.pt").read_bytes()
    (tmp_path / "trunc.pt").write_bytes(good[: len(good) // 2])
    assert "unreadable" in _err(tmp_path / "trunc.pt")
    (tmp_path / "empty.pt").write_bytes(b"")
    _err(tmp_path / "empty.pt")
    torch.save({"weights": torch.zeros(3)}, tmp_path / "other.pt")  # a torch file, not ours
    assert "not an mdk-mav checkpoint" in _err(tmp_path / "other.pt")
    torch.save([1, 2, 3], tmp_path / "list.pt")
    assert "not an mdk-mav checkpoint" in _err(tmp_path / "list.pt")
    _err(tmp_path)  # a directory


class _Evil:
    def __reduce__(self):
        return (print, ("pickled code ran",))


def test_pickled_code_is_refused(tmp_path):
    torch.save({"format": checkpoint.FORMAT, "x": _Evil()}, tmp_path / "evil.pt")
    assert "unreadable" in _err(tmp_path / "evil.pt")


def _tamper(tmp_path, **changes):
    blob = torch.load(checkpoint.save(model(), tmp_path / "m.pt"), weights_only=True)
    for k, v in changes.items():
        if callable(v):
            v(blob)
        else:
            blob[k] = v
    torch.save(blob, tmp_path / "bad.pt")
    return _err(tmp_path / "bad.pt")


def test_incompatible_checkpoints(tmp_path):
    assert "format version 99" in _tamper(tmp_path, format_version=99)
    assert "does not match" in _tamper(tmp_path, kind="lstm")
    msg = _tamper(tmp_path, kind="warp", model_config=lambda b: b["model_config"].update(kind="warp"))
    assert "bad model config" in msg and "model.kind" in msg

    def shrink(b):
        b["model_config"]["latent"] = 32  # weights are 64-wide: shape mismatch

    assert "weights do not fit" in _tamper(tmp_path, shrink=shrink)

    def drop(b):
        b["state_dict"].pop("decoder.0.weight")

    assert "weights do not fit" in _tamper(tmp_path, drop=drop)
    assert "model config missing" in _tamper(tmp_path, model_config=None)


def test_default_model_is_bundled_and_loads():
    p = checkpoint.default_model_path()
    assert p.name == "default_model.pt" and p.parent.name == "data"
    f = checkpoint.load(p)
    assert p.stat().st_size < 1_000_000
    assert f.meta["rate_hz"] > 0
    lv = f.meta["val_error_level"]
    assert 0 < lv["pose"]["mean"] <= lv["pose"]["p95"] <= lv["pose"]["p99"]
    assert lv["dy_pose"]["mean"] > 0
    Y = f.predict(flight(f.history + 5))
    assert np.isfinite(Y[f.history :]).all()


# Predictions of the bundled model on tlogs/sample_short.tlog, recorded with the code before the issue-9
# refactor (forecaster.py split into fit/metrics/kernel): the bundled checkpoint must keep loading into
# the same model. Exact on the recording machine; atol covers other BLAS builds (float32 network).
PINNED_PREDICT = {
    61: [0.46975149574520514, 0.4705906461193737, 0.4674483720865373, 0.46899159242623095,
         0.014230463028870108, -0.0029072909209252058, 0.01034501460832004, 0.0007682313043877783,
         0.0011556124896517197, 1.575872603250682],
    900: [0.47869652985947053, 0.4796742287627068, 0.4788206282568463, 0.47896092263290146,
          3.474707033964633, 6.9339065553973676, -3.5831291066170685, -0.013250063966478312,
          -0.03130976592300455, 3.5482649382277622],
    1816: [0.0007049684551171972, 0.0005796894375892034, 0.00113470179782873, 0.0009040414590407824,
           3.695669521246773, -2.17020834736183, -0.009206549968952385, 0.00016145640961713603,
           0.0008313983395178202, 3.180797886670293],
}
PINNED_ROLLOUT_15 = {  # start -> X_hat[start + 15]
    60: [0.5280798774319024, 0.5279194256311034, 0.5288412745519694, 0.5287959047027132,
         0.031122636852107977, -0.02999075060855441, -0.11360322215172361, 4.5914850875517865e-05,
         0.004133330837215477, 1.5806925295701897],
    1060: [0.468044927580375, 0.46893730495355374, 0.46855067924422633, 0.468618736687484,
           0.6041452720961897, 5.367485491100349, -5.72840669632007, 0.04176153274567252,
           -0.02925782073612191, 3.5982425443649206],
}


def test_bundled_model_predictions_are_pinned():
    from pathlib import Path

    from mdk_mav.config import Config
    from mdk_mav.state.logs import assemble_log

    f = checkpoint.load(checkpoint.default_model_path())
    tlog = Path(__file__).resolve().parents[1] / "tlogs" / "sample_short.tlog"
    (seg,) = assemble_log(tlog, Config().state).segments
    X = seg.X
    Y = f.predict(X)
    for k, y in PINNED_PREDICT.items():
        np.testing.assert_allclose(Y[k], y, rtol=0, atol=1e-6)
        np.testing.assert_allclose(f.predict_one(X[k - f.history : k]), y, rtol=0, atol=1e-6)  # numpy kernel
    starts = list(PINNED_ROLLOUT_15)
    R = f.rollout(X, starts, 15)[:, -1]
    np.testing.assert_allclose(R, [PINNED_ROLLOUT_15[s] for s in starts], rtol=0, atol=1e-6)
