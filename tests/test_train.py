"""Offline training: time split, determinism, early stopping, error levels in meta, the `train` command."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from mdk_mav import cli
from mdk_mav.config import Config, ModelConfig, TrainConfig
from mdk_mav.model import checkpoint
from mdk_mav.model.baselines import Persistence
from mdk_mav.model.metrics import versus_baselines
from mdk_mav.state.series import Segment
from mdk_mav.training.fit import fit, split_by_time
from mdk_mav.training.pipeline import compare, train_segments
from mdk_mav.training.report import format_report

torch.set_num_threads(1)
SHARED = Path(__file__).resolve().parents[2] / "shared"
REAL = SHARED / "tlogs" / "real" / "arducopter_sitl_esc.tlog"


def flight(n=600, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 0.05
    X = np.zeros((n, 10))
    X[:, :4] = 0.5 + 0.05 * np.sin(t)[:, None] + 0.01 * rng.normal(size=(n, 4))
    X[:, 4], X[:, 5], X[:, 6] = 5 * np.cos(0.3 * t), 5 * np.sin(0.3 * t), -3 + np.sin(0.4 * t)
    X[:, 7], X[:, 8], X[:, 9] = 0.1 * np.sin(t), 0.1 * np.cos(t), 0.3 * t
    return X


def test_split_by_time_hand_checked():
    a, b = np.zeros((100, 10)), np.ones((40, 10))
    tr, va = split_by_time([a, b], 0.25)
    assert [len(x) for x in tr] == [75, 30] and [len(x) for x in va] == [25, 10]
    assert va[1][0, 0] == 1.0  # the *last* part of each segment, in order
    tr, va = split_by_time([a], 0.0)
    assert len(tr[0]) == 100 and va == []


def _fit(kind="koopman", seed=3, epochs=2, **tc):
    torch.manual_seed(123)  # fit must not depend on the generator state before it
    f = checkpoint.build(ModelConfig(kind=kind, taus=[1, 3], lengths=[3, 3]))
    m = fit(f, [Segment(t=np.arange(600) * 0.05, X=flight())], None,
              TrainConfig(epochs=epochs, seed=seed, **tc), progress=False, rate_hz=20.0)
    return f, m


@pytest.mark.parametrize("kind", ["mdk", "gru"])
def test_training_is_deterministic_with_a_seed(kind):
    f1, m1 = _fit(kind)
    f2, m2 = _fit(kind)
    X = flight(300, seed=5)
    np.testing.assert_array_equal(f1.predict(X), f2.predict(X))
    assert m1["loss_history"][-1]["train_loss"] == m2["loss_history"][-1]["train_loss"]
    f3, _ = _fit(kind, seed=4)
    assert not np.array_equal(f3.predict(X)[f3.history :], f1.predict(X)[f1.history :])


def test_training_improves_and_early_stops():
    f, m = _fit("mdk", epochs=6)
    hist = m["loss_history"]
    assert hist[-1]["train_loss"] < hist[0]["train_loss"]
    assert m["val"]["n"] > 0 and m["val"]["rmse_pose"] > 0
    _, m0 = _fit("mdk", epochs=10, lr=0.0, patience=2)  # nothing can improve: stop after patience
    assert m0["epochs_run"] == 3


def test_meta_error_levels():
    f, _ = _fit("koopman")
    lv = f.meta["val_error_level"]
    for key in ("pose", "all", "dy_pose", "dy_all"):
        assert 0 < lv[key]["mean"] <= lv[key]["p95"] <= lv[key]["p99"]
    assert lv["all"]["mean"] >= lv["pose"]["mean"]
    assert f.meta["rate_hz"] == 20.0 and f.meta["kind"] == "koopman"
    # persistence predicts y(t-1): its error IS the motion ||dy||, sample for sample, over the samples with
    # a full history: 1 sample in the "relative" formulation (every step of the validation part), 2 in the
    # default "damped" one since 2026-12-23 (its prior reads x[k-1]: the first step is not scored)
    _, va = split_by_time([flight()], 0.15)
    for mc, first in (({"formulation": "relative"}, 0), ({}, 1)):
        p = Persistence(ModelConfig(**mc))
        fit(p, [flight()], None, TrainConfig(), progress=False)
        assert p.history == first + 1
        lv = p.meta["val_error_level"]
        assert lv["pose"] == pytest.approx(lv["dy_pose"]) and lv["all"] == pytest.approx(lv["dy_all"])
        d = np.linalg.norm(np.diff(p.normalize(va[0]), axis=0)[first:, 4:], axis=1)
        assert lv["pose"]["mean"] == pytest.approx(d.mean())
        assert lv["pose"]["p99"] == pytest.approx(np.percentile(d, 99))


def test_report_compares_with_baselines_on_same_rows():
    cfg = Config().replace("model", kind="dmdc").replace("train", epochs=1)
    f = checkpoint.build(cfg.model)
    rep = train_segments(f, [flight()], [], cfg, rate_hz=20.0, progress=False)
    table = rep["comparison"]
    assert set(table) == {"dmdc", "persistence", "constvel"}
    assert len({r["n"] for r in table.values()}) == 1 and table["dmdc"]["horizon"] == 10
    # persistence, by hand, on the common rows (k >= the longest history)
    va = split_by_time([flight()], 0.15)[1][0]
    history = f.history
    E = f.normalize(va[history:]) - f.normalize(va[history - 1 : -1])
    assert table["persistence"]["rmse_pose"] == pytest.approx(np.sqrt(np.mean(E[:, 4:] ** 2)))
    assert table["dmdc"]["rmse_pose"] < table["persistence"]["rmse_pose"]
    again = compare({"p": Persistence()}, [va], 10, ref=f)  # unfitted model, fitted ref units
    assert again["p"]["rmse_pose"] > 0


def test_train_command_on_arrays_is_clean_about_short_data(capsys):
    cfg = Config()
    f = checkpoint.build(cfg.model)
    from mdk_mav.errors import InputError

    with pytest.raises(InputError, match="too short"):
        train_segments(f, [flight(30)], [], cfg, rate_hz=20.0, progress=False)


def test_train_command_bad_input(tmp_path, capsys):
    rc = cli.main(["train", str(tmp_path / "nope.tlog"), "-o", str(tmp_path / "m.pt")])
    assert rc == 2 and "nope.tlog: no such file" in capsys.readouterr().err
    (tmp_path / "junk.tlog").write_bytes(b"\x01" * 1000)
    rc = cli.main(["train", str(tmp_path / "junk.tlog"), "-o", str(tmp_path / "m.pt")])
    assert rc == 2 and not (tmp_path / "m.pt").exists()


@pytest.mark.skipif(not REAL.exists(), reason="needs ../shared/tlogs/real")
def test_train_command_on_a_real_log(tmp_path, capsys):
    out = tmp_path / "m.pt"
    rc = cli.main(["train", str(REAL), "-o", str(out), "--model", "dmdc", "--seed", "1", "--no-progress"])
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "persistence" in text and "constvel" in text and "saved" in text
    f = checkpoint.load(out)
    assert f.kind == "dmdc" and f.meta["rate_hz"] > 0
    assert f.meta["data"]["train"][0]["sha256"] == checkpoint.sha256_file(REAL)
    assert "val_error_level" in f.meta


# ----------------------------------------------------------------------------- the verdict vs the baselines
def test_report_says_plainly_when_the_model_loses_to_persistence(tmp_path):
    """A deliberately bad twin (the paper's absolute formulation, 1 epoch, a 30 s flight) must be called
    out: in the report's text, in the report dict and in the checkpoint meta."""
    cfg = (Config().replace("model", kind="mdk", formulation="absolute", taus=[1, 3], lengths=[3, 3])
           .replace("train", epochs=1))
    f = checkpoint.build(cfg.model)
    rep = train_segments(f, [flight()], [], cfg, rate_hz=20.0, progress=False)
    t, v = rep["comparison"], rep["vs_baselines"]
    assert t["mdk"]["rmse_pose"] > t["persistence"]["rmse_pose"]  # the premise: it really is bad
    assert v["ok"] is False and len(v["checks"]) == 4
    text = format_report(rep)
    line = next(x for x in text.splitlines() if "at one step" in x and x.startswith("WARNING"))
    assert "mdk is worse than persistence" in line
    assert line.endswith("this twin will not tell a fault from a manoeuvre")
    assert f"pose RMSE {t['mdk']['rmse_pose']:.4f} vs {t['persistence']['rmse_pose']:.4f}" in line
    assert any("0.5 s (10 steps)" in w for w in v["worse"])
    g = checkpoint.load(checkpoint.save(f, tmp_path / "m.pt"))
    assert g.meta["vs_baselines"]["ok"] is False and g.meta["metrics"]["beats_baselines"] is False


def test_report_says_so_when_the_model_beats_the_baselines():
    cfg = Config().replace("model", kind="dmdc", taus=[1, 3], lengths=[3, 3])
    f = checkpoint.build(cfg.model)
    rep = train_segments(f, [flight()], [], cfg, rate_hz=20.0, progress=False)
    v = rep["vs_baselines"]
    assert v["ok"] is True and v["worse"] == [] and f.meta["metrics"]["beats_baselines"] is True
    assert len(v["checks"]) == 4 and not any(c["worse"] for c in v["checks"])
    text = format_report(rep)
    assert "WARNING" not in text
    assert ("dmdc beats persistence and constant velocity (pose RMSE) at one step and at 0.5 s (10 steps)"
            in text)


def test_versus_baselines_wording_and_missing_rows():
    table = {"m": {"rmse_pose": 0.5, "horizon": 15}, "persistence": {"rmse_pose": 0.4, "roll_rmse_pose": 1.0},
             "constvel": {"rmse_pose": 0.6, "roll_rmse_pose": 2.0}}
    v = versus_baselines(table, "m", 0.5)
    assert v["worse"] == ["m is worse than persistence at one step: pose RMSE 0.5000 vs 0.4000"
                          " - this twin will not tell a fault from a manoeuvre"]
    assert len(v["not_checked"]) == 2 and not v["ok"]  # no rollout rows: said, not silently passed
    table["m"]["rmse_pose"] = 0.7
    assert "worse than persistence and constant velocity at one step: pose RMSE 0.7000 vs 0.4000 and 0.6000" \
        in versus_baselines(table, "m", 0.5)["worse"][0]
    # a persistence "model" is not compared with itself; constant velocity is worse than it at one step
    assert versus_baselines(table, "persistence", 0.5)["ok"]


def test_train_command_prints_the_warning(tmp_path, capsys):
    tlog = Path(__file__).resolve().parents[1] / "tlogs" / "sample_short.tlog"
    out = tmp_path / "bad.pt"
    rc = cli.main(["train", str(tlog), "-o", str(out), "--model", "mdk", "--formulation", "absolute",
                   "--epochs", "1", "--no-progress"])
    cap = capsys.readouterr()
    assert rc == 0 and out.exists()
    warning = next(x for x in cap.out.splitlines() if x.startswith("WARNING") and "at one step" in x)
    assert "mdk is worse than persistence" in warning and "pose RMSE" in warning
    assert checkpoint.load(out).meta["vs_baselines"]["ok"] is False
    rc = cli.main(["train", str(tlog), "-o", str(out), "--model", "mdk", "--formulation", "absolute",
                   "--epochs", "1", "--no-progress", "--json"])
    cap = capsys.readouterr()
    assert rc == 0 and json.loads(cap.out)["vs_baselines"]["ok"] is False
    assert "WARNING: mdk is worse than persistence" in cap.err  # a person running --json still sees it
