"""Checkpoints: round trip, metadata, and one clean CheckpointError for every kind of bad file."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mdk_mav.config import ModelConfig
from mdk_mav.errors import CheckpointError
from mdk_mav.twin import checkpoint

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
