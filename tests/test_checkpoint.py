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


# Predictions of the bundled model on tlogs/sample_short.tlog: the bundled checkpoint must keep loading into
# the same model. Exact on the recording machine; atol covers other BLAS builds (float32 network).
# Re-pinned 2026-12-23 (this 2-core sandbox) when the bundled model was retrained on the new defaults
# (damped, extras att_target / rates / velocity, window rollout): the values moved because it is another
# model, and they are taken from the model's rows (the state + the log's extras, as replay feeds it; the
# state alone reads the extras' training mean). Checked first on that run: airborne (> 1 m up) one-step
# pose z-RMSE 0.0148 against persistence 0.0203 / constant velocity 0.0334, 15 steps (0.5 s) 0.0246
# against 0.0960 / 0.300 (val_nominal: 0.0162 / 0.0290 against persistence 0.0276 / 0.278). The start at
# 60 is on the ground before take-off, where the model was not trained (train.airborne_only): its 15-step
# z runs 2.3 m below the ground there (the old model's stayed within 0.07 m); 1060 is airborne.
PINNED_PREDICT = {
    61: [0.4701655104773182, 0.4699466253186431, 0.4690615918370507, 0.4680735209430563,
         0.06814135405572917, 0.02155411926439656, 0.15709411849609783, -0.04111223431767151,
         0.00691075787532161, 1.5429573890267487],
    900: [0.47885241224746544, 0.4796383893554048, 0.4787583947809824, 0.4787185512639477,
          3.4736871623989827, 6.929528627694016, -3.5757186019651446, -0.011062700828646585,
          -0.03431696876899582, 3.556282120670334],
    1816: [0.002541391090656371, 0.002423809682670419, 0.0021555194178195358, 0.0006145449402103242,
           3.742597949440566, -2.165346045925751, 0.14987301772596928, 0.004004063390664641,
           0.014900093896375387, 3.1693301468197452],
}
PINNED_ROLLOUT_15 = {  # start -> X_hat[start + 15]
    60: [0.5296707787206261, 0.5308082281912934, 0.5324213618222617, 0.5306189907542684,
         0.7942170866717323, -0.48709163764236496, 2.336238543802837, -0.011823301547299995,
         0.011946479875025192, 1.5738400392452612],
    1060: [0.46804216571294277, 0.46896814407875725, 0.468871337013734, 0.46885369021738454,
           0.6629380982420848, 5.342271897416924, -5.716923921041002, 0.047002901460934485,
           -0.01797455052246769, 3.5840769199805345],
}


def test_bundled_model_predictions_are_pinned():
    from pathlib import Path

    from mdk_mav.config import Config
    from mdk_mav.state.logs import assemble_log

    f = checkpoint.load(checkpoint.default_model_path())
    tlog = Path(__file__).resolve().parents[1] / "tlogs" / "sample_short.tlog"
    (seg,) = assemble_log(tlog, Config().state).segments
    assert f.extras == ("att_target", "rates", "velocity") and np.isfinite(seg.E).all()
    X = np.hstack([seg.X, seg.E])  # the model's rows come from these (the state + the 12 contract extras)
    Y = f.predict(X)
    for k, y in PINNED_PREDICT.items():
        np.testing.assert_allclose(Y[k], y, rtol=0, atol=1e-6)
        np.testing.assert_allclose(f.predict_one(X[k - f.history : k]), y, rtol=0, atol=1e-6)  # numpy kernel
    assert np.abs(f.predict(seg.X)[61] - Y[61]).max() > 1e-3  # it reads the extras: without them it differs
    starts = list(PINNED_ROLLOUT_15)
    R = f.rollout(X, starts, 15)[:, -1]
    np.testing.assert_allclose(R, [PINNED_ROLLOUT_15[s] for s in starts], rtol=0, atol=1e-6)
    # a re-pin must stay a sane model: airborne, 0.5 s ahead within 0.1 m of the recorded position
    assert np.abs(R[1, 4:7] - seg.X[1060 + 15, 4:7]).max() < 0.1
