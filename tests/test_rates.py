"""A model runs on its own grid (state.checks.grid_rate): faster streams are resampled onto it (latest sample
at or before each grid point), slower streams and another state.rate_hz are refused with one line;
``replay --force-rate`` keeps the old behaviour with a loud warning. bench/rates.py measures why."""

from __future__ import annotations

import json
from pathlib import Path

import mavgen
import numpy as np
import pytest

from mdk_mav import config
from mdk_mav.errors import ConfigError
from mdk_mav.model import checkpoint
from mdk_mav.offline import runner

MODEL_HZ = 30.303  # the bundled model's grid
WARNING = 4  # MAV_SEVERITY_WARNING


def _cli(capsys, *argv):
    from mdk_mav.cli import main

    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def test_bundled_model_rate():
    from mdk_mav.state.checks import model_rate

    assert model_rate(checkpoint.load(checkpoint.default_model_path())) == MODEL_HZ


def test_slower_streams_are_refused_and_force_rate_warns(tmp_path, capsys):
    """A model named with --model refuses slower streams; without one (the bundled model) the generic twin
    runs at the log's rate (offline/warmup.py); --force-rate runs the model anyway."""
    tlog = mavgen.sample_flight(tmp_path / "slow.tlog", 30.0, rate_hz=15.0)
    rc, _, err = _cli(capsys, "replay", tlog, "-o", tmp_path / "g", "--no-plot", "-q", "--no-evolve")
    assert rc == 0, err
    g = json.loads((tmp_path / "g" / "summary.json").read_text())
    assert g["generic"]["why"].endswith("the log's streams 14.9 Hz") and g["model"]["kind"] == "generic"
    assert g["rate_hz"] == pytest.approx(14.925, abs=1e-3)
    rc, _, err = _cli(capsys, "replay", tlog, "-o", tmp_path / "o", "--no-plot", "-q", "--no-evolve",
                      "--model", checkpoint.default_model_path())
    assert rc == 2
    assert err.strip().splitlines() == [
        f"mdk-mav: error: {tlog}: streams run at 14.93 Hz, below the model's {MODEL_HZ:g} Hz grid: train a "
        f"model at this rate (mdk-mav train on logs like it) or record the telemetry at >= {MODEL_HZ:g} Hz "
        "(SET_MESSAGE_INTERVAL / SRn_ parameters); --force-rate runs it anyway"]
    rc, _, err = _cli(capsys, "replay", tlog, "-o", tmp_path / "f", "--no-plot", "-q", "--no-evolve",
                      "--force-rate")
    assert rc == 0, err
    s = json.loads((tmp_path / "f" / "summary.json").read_text())
    assert s["rate_hz"] == pytest.approx(14.925, abs=1e-3) and s["input_log"]["rate_forced"] is True
    assert any(w.startswith(f"RATE FORCED: {tlog}: streams run at 14.93 Hz") for w in s["warnings"])


def test_explicit_rate_other_than_the_models_is_refused(tmp_path, capsys):
    tlog = mavgen.sample_flight(tmp_path / "f.tlog", 10.0, rate_hz=50.0)
    cfg = tmp_path / "c.yaml"
    cfg.write_text("state:\n  rate_hz: 50\n")
    rc, _, err = _cli(capsys, "replay", tlog, "-c", cfg, "-o", tmp_path / "o", "--no-plot", "-q",
                      "--no-evolve")
    assert rc == 2
    assert err.strip().splitlines() == [
        f"mdk-mav: error: config: state.rate_hz is 50 Hz but the model's grid is {MODEL_HZ:g} Hz: set "
        "state.rate_hz to auto (the model's own grid) or train a model at this rate"]
    # the daemon: known before any link, the same line (exit 2 through the CLI)
    from mdk_mav.daemon.stage import rate_hz

    model = checkpoint.load(checkpoint.default_model_path())
    with pytest.raises(ConfigError, match="state.rate_hz is 50 Hz but the model's grid"):
        rate_hz(config.from_dict({"state": {"rate_hz": 50}}), model)
    assert rate_hz(config.Config(), model) == MODEL_HZ


def _raw(tlog: Path) -> dict:
    """Each stream's (boot s, values) straight from the frames: the truth resampling must reproduce."""
    out: dict = {"ATTITUDE": ([], []), "LOCAL_POSITION_NED": ([], []), "SERVO_OUTPUT_RAW": ([], [])}
    for m in mavgen.read_tlog(tlog):
        k = m.get_type()
        if k == "ATTITUDE":
            out[k][0].append(m.time_boot_ms / 1000.0)
            out[k][1].append((m.roll, m.pitch))
        elif k == "LOCAL_POSITION_NED":
            out[k][0].append(m.time_boot_ms / 1000.0)
            out[k][1].append((m.x, m.y, m.z))
        elif k == "SERVO_OUTPUT_RAW":
            out[k][0].append(m.time_usec / 1e6)
            out[k][1].append([(getattr(m, f"servo{c}_raw") - 1000.0) / 1000.0 for c in (1, 2, 3, 4)])
    return {k: (np.asarray(t), np.asarray(v, dtype=float)) for k, (t, v) in out.items()}


def test_faster_streams_are_resampled_by_latest_sample_not_interpolated(tmp_path):
    """A 50 Hz log on the 30.303 Hz model grid: every grid sample is the latest raw sample at or before the
    grid point, for every stream; an interpolating or nearest-sample resampler fails this."""
    t0, boot0 = 1_700_000_000.0, 100.0
    tlog = mavgen.sample_flight(tmp_path / "fast.tlog", 20.0, rate_hz=50.0, t0=t0, boot_s=boot0)
    model = checkpoint.load(checkpoint.default_model_path())
    prep = runner.prepare(tlog, config.Config(), model=model)
    assert prep.series.rate_hz == MODEL_HZ and prep.rates["resampled"] is True
    (seg,) = prep.series.segments
    assert np.allclose(np.diff(seg.t), 1.0 / MODEL_HZ)
    offset = t0 + 0.002 - boot0  # tlog time - boot time of the first timed frame (mavgen's latency)
    boot = seg.t - offset
    raw = _raw(tlog)
    cols = {"SERVO_OUTPUT_RAW": slice(0, 4), "LOCAL_POSITION_NED": slice(4, 7), "ATTITUDE": slice(7, 9)}
    for name, sl in cols.items():
        tr, vr = raw[name]
        k = np.searchsorted(tr, boot + 1e-6, side="right") - 1
        assert (k >= 0).all()
        np.testing.assert_allclose(seg.X[:, sl], vr[k], rtol=0, atol=1e-12, err_msg=name)
    # 50 Hz into 30.3 Hz: no raw sample is used twice, and some are skipped (resampled down, not held)
    k_att = np.searchsorted(raw["ATTITUDE"][0], boot + 1e-6, side="right") - 1
    assert len(np.unique(k_att)) == len(k_att) and k_att[-1] - k_att[0] > len(k_att)


def test_simulate_rates_option():
    from mdk_mav.commands.simulate import parse_rates
    from mdk_mav.errors import MdkError

    assert parse_rates(None) is None
    assert parse_rates("20,10,50") == {"ATTITUDE": 20.0, "LOCAL_POSITION_NED": 10.0, "SERVO_OUTPUT_RAW": 50.0}
    for bad in ("20,10", "20,x,5", "0.1,10,10", "10,10,500"):
        with pytest.raises(MdkError, match=r"^simulate: --rates must be three rates ATT,POS,MOT in 0.5..200"):
            parse_rates(bad)


def test_rate_watch_hand_checked():
    """The daemon's judgement of the live streams: once, after the settle time, the slowest of attitude,
    motors and position (the faster of LOCAL_POSITION_NED / GLOBAL_POSITION_INT)."""
    from mdk_mav.daemon.stage import RATE_SAMPLES, RateWatch

    def feed(w, rate, now=10.0, n=RATE_SAMPLES + 5, pos_rate=None):
        out = []
        for k in range(n):
            ms = 1000 + round(1000 * k / rate)
            msgs = [mavgen.attitude(ms), mavgen.servo_output_raw(ms * 1000)]
            if pos_rate is None or k % round(rate / pos_rate) == 0:
                msgs.append(mavgen.local_position_ned(ms))
            msgs.append(mavgen.global_position_int(ms, 47.0, 8.0, 500.0, 10.0))
            out += [r for r in (w.push(m, now) for m in msgs) if r is not None]
        return out

    w = RateWatch(MODEL_HZ)
    assert feed(w, 15.0, now=0.0) == []  # before reset: the link is not up yet
    w.reset(5.0)
    assert feed(w, 15.0, now=4.0) == []  # within the settle time
    out = feed(w, 15.0)
    assert len(out) == 1 and out[0][0] == pytest.approx(15.0, rel=0.01)
    assert feed(w, 15.0) == []  # judged once per link-up
    w.reset(0.0)
    assert feed(w, 50.0) == []
    w.reset(0.0)
    assert feed(w, 50.0, pos_rate=10.0) == []  # global at 50 Hz covers a slow local
    assert RateWatch(None).push(mavgen.attitude(1), 10.0) is None  # a model without a rate


def test_daemon_says_when_the_vehicle_streams_slower_than_the_model(tmp_path):
    """A vehicle that ignores our interval request and streams at 15 Hz, to a daemon run with --model: one
    warning line and a WARNING STATUSTEXT; the twin keeps running on the model's grid (it is not idle).
    (Without --model the generic twin takes over: tests/test_daemon.py.)"""
    from daemonkit import fly

    tlog = mavgen.sample_flight(tmp_path / "slow.tlog", 24.0, rate_hz=15.0)
    run = fly(tmp_path, tlog, "streams_below_model_rate", model=checkpoint.default_model_path(),
              done_timeout=30, settle_s=0.5)
    rc, e, gcs, d = run.rc, run.event, run.gcs, run.d
    assert rc == 0
    assert e["level"] == "warning" and e["model_hz"] == MODEL_HZ
    assert e["hz"] == pytest.approx(15.0, rel=0.01)  # the autopilot clock: --speed 2 does not change it
    assert e["stream"] in ("ATTITUDE", "SERVO_OUTPUT_RAW", "position")
    assert (WARNING, "MDK: streams 15 Hz < model 30 Hz") in [(s, t) for _, s, t in gcs.texts()]
    assert len([x for x in d.events() if x.get("event") == "streams_below_model_rate"]) == 1
    assert gcs.named()  # not idle: the twin steps on its own grid, with held samples


def test_fleet_replay_refuses_slow_flights_as_rows_and_force_rate_reaches_the_workers(tmp_path, capsys):
    (tmp_path / "logs").mkdir()
    slow = mavgen.sample_flight(tmp_path / "logs" / "slow.tlog", 30.0, rate_hz=15.0)
    mavgen.sample_flight(tmp_path / "logs" / "fast.tlog", 30.0, rate_hz=50.0)
    rc, _, err = _cli(capsys, "replay", slow.parent, "-o", tmp_path / "o", "--no-plot", "--no-evolve",
                      "--model", checkpoint.default_model_path())
    rows = {r["name"]: r for r in map(json.loads, (tmp_path / "o" / "fleet.jsonl").read_text().splitlines())}
    assert rc == 0, err
    assert "below the model's" in rows["slow"]["error"] and not rows["fast"].get("error")
    rc, _, err = _cli(capsys, "replay", slow.parent, "-o", tmp_path / "g", "--no-plot", "--no-evolve")
    rows = {r["name"]: r for r in map(json.loads, (tmp_path / "g" / "fleet.jsonl").read_text().splitlines())}
    assert rc == 0 and rows["slow"]["twin"] == "generic" and rows["fast"]["twin"] != "generic", (err, rows)
    rc, _, err = _cli(capsys, "replay", slow.parent, "-o", tmp_path / "f", "--no-plot", "--no-evolve",
                      "--force-rate")
    rows = {r["name"]: r for r in map(json.loads, (tmp_path / "f" / "fleet.jsonl").read_text().splitlines())}
    assert rc == 0 and not any(r.get("error") for r in rows.values()), (err, rows)
    s = json.loads((tmp_path / "f" / "slow" / "summary.json").read_text())
    assert s["input_log"]["rate_forced"] is True
