"""`mdk-mav replay` end to end: a real tlog, a real (bundled or freshly trained) model, all five outputs
checked by reading them back with independent readers (csv, json, PNG signature, pymavlink)."""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import struct
from collections import Counter
from pathlib import Path

import mavgen
import numpy as np
import pytest
import torch

from mdk_mav import cli
from mdk_mav.sinks import report
from mdk_mav.training.fit import fit

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "tlogs" / "sample_short.tlog"


@pytest.fixture(scope="module")
def flight(tmp_path_factory) -> Path:
    """The short sample flight, else a 30 s synthetic one written in time order."""
    if SAMPLE.is_file():
        return SAMPLE
    recs = sorted(mavgen.flight_records(duration_s=30.0, rate_hz=50.0, seed=3), key=lambda r: r[0])
    return mavgen.write_tlog(tmp_path_factory.mktemp("flight") / "synthetic.tlog", recs)


@pytest.fixture(scope="module")
def model(flight, tmp_path_factory) -> Path:
    """The bundled model, else a tiny MDK trained for real on the flight (a few seconds)."""
    from mdk_mav.model import checkpoint

    bundled = checkpoint.default_model_path()
    if bundled.is_file():
        return bundled
    from mdk_mav.config import Config, ModelConfig, TrainConfig
    from mdk_mav.state.logs import assemble_log

    torch.set_num_threads(1)
    series = assemble_log(flight, Config().state)
    f = checkpoint.build(ModelConfig(kind="mdk", taus=[1, 5], lengths=[3, 3], latent=8, hidden=16))
    fit(f, series, tcfg=TrainConfig(epochs=3, threads=1), progress=False, rate_hz=series.rate_hz)
    return checkpoint.save(f, tmp_path_factory.mktemp("model") / "tiny.pt")


def _replay(capsys, *argv) -> tuple[int, str, str]:
    torch.set_num_threads(1)
    rc = cli.main(["replay", *map(str, argv)])
    out = capsys.readouterr()
    return rc, out.out, out.err


@pytest.fixture(scope="module")
def evolved(flight, model, tmp_path_factory):
    """One evolving replay shared by the output checks (module scope: capsys is per test)."""
    out = tmp_path_factory.mktemp("replay")
    o, e = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(o), contextlib.redirect_stderr(e):
        torch.set_num_threads(1)
        rc = cli.main(["replay", str(flight), "--model", str(model), "-o", str(out)])
    return rc, o.getvalue(), e.getvalue(), out


def _tlog_messages(path: Path) -> list:
    """Independent reader: pymavlink's own tlog parser."""
    return mavgen.read_tlog(path)


def _tlog_timestamps(path: Path) -> list[int]:
    data = path.read_bytes()
    ts = [int(round(m._timestamp * 1e6)) for m in mavgen.read_tlog(path)]
    assert struct.unpack(">Q", data[:8])[0] == ts[0]
    return ts


def test_replay_writes_all_outputs(evolved):
    rc, out, err, d = evolved
    assert rc == 0, err
    for name in ("credibility.csv", "summary.json", "report.png", "annotated.tlog"):
        assert (d / name).is_file(), name
    for text in ("twin, evolving", "twin, frozen", "persistence", "constant velocity", "triggers",
                 "rolled back", "time below gamma", "parse+assemble"):
        assert text in out


def test_csv_and_summary(evolved, flight):
    _, _, _, d = evolved
    s = json.loads((d / "summary.json").read_text())
    rows = list(csv.DictReader(open(d / "credibility.csv")))
    assert list(rows[0]) == report.csv_columns()
    assert len(rows) == s["samples"] > 100
    C = np.array([float(r["C"]) for r in rows if r["C"]])
    assert len(C) > 0.5 * len(rows) and np.all((C >= 0) & (C <= 1))
    for key in ("with_evolution", "without_evolution", "persistence", "constvel"):
        blk = s["rmse"][key]
        vals = [*blk["physical"].values(), *blk["normalized"].values(), blk["normalized_pose"]]
        assert all(isinstance(v, float) and math.isfinite(v) for v in vals), key
    e = s["evolution"]
    for k in ("triggers", "accepted", "rolled_back", "time_below_gamma_s"):
        assert isinstance(e[k], (int, float)) and e[k] >= 0
    assert e["accepted"] + e["rolled_back"] == e["triggers"]
    assert s["duration_s"] > 0 and s["model"]["kind"] and s["config"]["evolution"]["background"] is False
    assert all(v >= 0 for v in s["timing_s"].values())
    # the RMSE in the summary is the RMSE of the CSV's columns on the scored rows
    Y = np.array([[float(r[f"{c}_true"]) for c in ("x", "z")] for r in rows])
    Yh = np.array([[float(r[f"{c}_pred"]) if r[f"{c}_pred"] else np.nan for c in ("x", "z")] for r in rows])
    # scored: rows with a prediction that the ground gate did not hold out (airborne only)
    ok = np.isfinite(Yh).all(axis=1) & np.array([r["ground"] == "0" for r in rows])
    x_rmse = np.sqrt(np.mean((Yh[ok, 0] - Y[ok, 0]) ** 2))
    # the scorer also needs the constant-velocity baseline, which lacks the first 2 rows of a segment
    exact = ok.sum() == s["scored_samples"]
    assert ok.sum() - s["scored_samples"] <= 2 * s["segments"]
    assert x_rmse == pytest.approx(s["rmse"]["with_evolution"]["physical"]["x"], rel=1e-9 if exact else 0.05)
    assert (d / "report.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_annotated_tlog(evolved, flight):
    _, _, _, d = evolved
    s = json.loads((d / "summary.json").read_text())
    src = _tlog_messages(flight)
    ann = _tlog_messages(d / "annotated.tlog")
    want = Counter(m.get_type() for m in src)
    got = Counter(m.get_type() for m in ann)
    for k, v in want.items():
        if k in ("NAMED_VALUE_FLOAT", "STATUSTEXT"):
            continue
        assert got[k] == v, k
    # every original frame is there byte for byte, in order
    ours = [m for m in ann if m.get_srcComponent() == 191]
    theirs = [bytes(m.get_msgbuf()) for m in ann if m.get_srcComponent() != 191]
    assert theirs == [bytes(m.get_msgbuf()) for m in src if m.get_srcComponent() != 191]
    cred = [m for m in ours if m.get_type() == "NAMED_VALUE_FLOAT" and m.name == "MDK_CRED"]
    assert cred and all(0.0 <= m.value <= 1.0 for m in cred)
    sysid = s["vehicle_sysid"]
    assert all(m.get_srcSystem() == sysid for m in ours)
    names = {m.name for m in ours if m.get_type() == "NAMED_VALUE_FLOAT"}
    assert {"MDK_CRED", "MDK_ERR", "MDK_SEQ", "MDK_EVO", "MDK_LAT", "MDK_ERRH", "MDK_ALRM"} <= names
    alrm = [m.value for m in ours if m.get_type() == "NAMED_VALUE_FLOAT" and m.name == "MDK_ALRM"]
    assert all(v >= 0.0 for v in alrm)  # the CUSUM over its threshold (credibility.detector cusum)
    # about 5 Hz over the time C is defined
    tc = np.array([m._timestamp for m in cred])
    rate = (len(tc) - 1) / (tc[-1] - tc[0])
    assert rate == pytest.approx(5.0, rel=0.1)
    assert any(m.get_type() == "STATUSTEXT" and "twin started" in m.text for m in ours)
    # timestamps in order (the input is; otherwise: ours are, and never after the next input frame)
    ts = _tlog_timestamps(d / "annotated.tlog")
    src_ts = _tlog_timestamps(flight)
    if src_ts == sorted(src_ts):
        assert ts == sorted(ts)
    else:
        assert [int(round(m._timestamp * 1e6)) for m in ours] == sorted(int(round(m._timestamp * 1e6))
                                                                        for m in ours)


def test_no_evolve_with_fault_sidecar(flight, model, tmp_path, capsys):
    log = tmp_path / "faulty.tlog"
    log.write_bytes(flight.read_bytes())
    side = {"fault": {"kind": "motor-degradation", "onset_s": 10.0}}
    (tmp_path / "faulty.json").write_text(json.dumps(side))
    out_dir = tmp_path / "out"
    rc, out, err = _replay(capsys, log, "--model", model, "-o", out_dir, "--no-evolve", "--no-plot", "-q")
    assert rc == 0, err
    assert out == ""  # --quiet
    s = json.loads((out_dir / "summary.json").read_text())
    first = struct.unpack(">Q", log.read_bytes()[:8])[0] * 1e-6
    assert s["fault"] == side["fault"] and s["fault_onset_t"] == pytest.approx(first + 10.0)
    rows = list(csv.DictReader(open(out_dir / "credibility.csv")))
    t = np.array([float(r["t"]) for r in rows])
    C = np.array([float(r["C"]) if r["C"] else np.nan for r in rows])
    gamma = s["evolution"]["gamma"]
    assert s["detection_latency_s"] == report.detection_latency(t, C, gamma, first + 10.0)
    tmp_path = out_dir
    assert s["evolution"]["enabled"] is False
    assert s["evolution"]["triggers"] == 0 and s["evolution"]["accepted"] == 0
    assert s["rmse"]["with_evolution"] == s["rmse"]["without_evolution"]
    assert not (tmp_path / "report.png").exists()
    rows = list(csv.DictReader(open(tmp_path / "credibility.csv")))
    assert not any(r["triggered"] == "1" or r["evolved"] == "1" for r in rows)


def test_gamma_and_window_flags_reach_the_config(flight, model, tmp_path, capsys):
    # 2026-12-23: the bundled model is calibrated under window 80, a fact of the model: --window 20 is
    # refused with it (one line, the key and the fix) and reaches the config with calibration off
    line = _one_line_exit_2(capsys, flight, "--model", model, "-o", tmp_path / "refused", "--window", "20")
    assert "credibility.window 20" in line and "calibrated with 80" in line
    off = tmp_path / "off.yaml"
    off.write_text("credibility:\n  calibration: \"off\"\n")
    rc, _, err = _replay(capsys, flight, "--model", model, "-o", tmp_path, "--gamma", "0.0", "--window",
                         "20", "--no-plot", "-q", "--config", off)
    assert rc == 0, err
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["config"]["evolution"]["gamma"] == 0.0 and s["config"]["credibility"]["window"] == 20
    assert s["evolution"]["triggers"] == 0  # C is never below 0
    # C is defined once the 20-sample window of scored predictions is full, in every segment
    lag = s["model"]["history"] + 20 + 2
    # (less the samples the ground gate holds out: on the ground and near it, plus a window after each)
    g = s["credibility"]["ground_samples"]
    assert g > 0
    d = s["credibility"]["defined_samples"]
    assert s["samples"] - s["segments"] * lag - g * 2 <= d < s["samples"] - g


def _one_line_exit_2(capsys, *argv) -> str:
    rc, out, err = _replay(capsys, *argv)
    assert rc == 2
    lines = [x for x in err.splitlines() if x.strip()]
    assert len(lines) == 1 and lines[0].startswith("mdk-mav: error:"), err
    assert "Traceback" not in err
    return lines[0]


def test_bad_inputs_exit_2_with_one_line(flight, model, tmp_path, capsys):
    missing = tmp_path / "nope.tlog"
    assert "no such file" in _one_line_exit_2(capsys, missing, "--model", model, "-o", tmp_path / "o")
    garbage = tmp_path / "garbage.tlog"
    garbage.write_bytes(np.random.default_rng(0).bytes(5000))
    _one_line_exit_2(capsys, garbage, "--model", model, "-o", tmp_path / "o")
    no_servo = mavgen.write_tlog(tmp_path / "noservo.tlog", [
        r for r in mavgen.flight_records(duration_s=3.0) if r[1].get_type() != "SERVO_OUTPUT_RAW"])
    assert "SERVO_OUTPUT_RAW" in _one_line_exit_2(capsys, no_servo, "--model", model, "-o", tmp_path / "o")
    bad_ckpt = tmp_path / "bad.pt"
    bad_ckpt.write_bytes(b"not a checkpoint")
    assert "bad.pt" in _one_line_exit_2(capsys, flight, "--model", bad_ckpt, "-o", tmp_path / "o")
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert "not writable" in _one_line_exit_2(capsys, flight, "--model", model, "-o", blocker / "sub")
    assert "gamma" in _one_line_exit_2(capsys, flight, "--model", model, "-o", tmp_path / "o", "--gamma", "2")


def test_fault_onset_clock():
    from mdk_mav.sources.sidecar import fault_onset

    assert fault_onset(None, 100.0) is None
    assert fault_onset({"fault": None}, 100.0) is None
    assert fault_onset({"onset_s": 5.0}, 100.0) == 105.0
    assert fault_onset({"onset_s": 5.0, "x": {"fault_onset_tlog_s": 1.7e9}}, 100.0) == 1.7e9
    # the simulator's sidecar: only its "fault" entry counts, and null means a nominal flight
    sim = {"fault": {"kind": "motor", "onset_s": 40.0, "onset_tlog": 1.7e9 + 40.1}, "time": {"onset_s": 1}}
    assert fault_onset(sim, 1.7e9) == 1.7e9 + 40.1
    assert fault_onset({"fault": None, "wind": None, "x": {"onset_s": 3.0}}, 100.0) is None
    assert fault_onset({"faults": [{"onset": 1.7e9 + 3}]}, 100.0) == 1.7e9 + 3
