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
# z runs 2.3 m below the ground there (the old model's stayed within 0.07 m); 1060 is airborne. Re-pinned
# again that evening for the 8-epoch bundled model (docs/MODEL.md B: the 20-epoch one had the motors' sign
# wrong): val_nominal 0.0202 / 0.0390; start 1060 ends 0.085 m from the recorded position, 60 (ground) 2.5 m.
PINNED_PREDICT = {
    61: [0.4706175063299884, 0.46954934627023975, 0.4711178182347876, 0.4685961318270481,
         -0.007465341881361738, -0.021727718607832666, 0.32383695028651494, 0.0014632106479842625,
         -0.009124361943949982, 1.6211311160060335],
    900: [0.47896760938874083, 0.47979397187532047, 0.4789754792382698, 0.47889458036919214,
          3.478295262883152, 6.939414983353307, -3.575818045090924, -0.013156336483792578,
          -0.03350369940658312, 3.554154353598933],
    1816: [-0.0013185845930151763, -0.0029373127188033706, 0.0018622203741442238, 0.0026047480160516687,
           3.6710842570555795, -2.1582327198891935, 0.13068679052621812, 0.0023985129290286333,
           0.007336568988215992, 3.173022343100232],
}
PINNED_ROLLOUT_15 = {  # start -> X_hat[start + 15]
    60: [0.5325616955985711, 0.5309769994777289, 0.53281907758965, 0.5310310684475196, 0.39157253088252486,
         -0.31283489456128044, 2.5389321148110624, -0.06408836380644425, 0.015995580721785425,
         1.5832851711996223],
    1060: [0.46800902057335386, 0.4688176037525189, 0.46909616078693306, 0.4690888091266748,
           0.5345885098699573, 5.339326136597215, -5.721637897007254, 0.05111439222643388,
           -0.017408275963139395, 3.5849238668232632],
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
