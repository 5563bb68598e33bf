"""The training envelope (credibility/envelope.py): the maths on hand-checked numbers, the Twin's per-step
verdict, the GCS messages and the policy's texts (sinks/gcs.py), the csv columns and the summary block. The
end-to-end replay of a flight flown at twice the training speed and the daemon's MDK_ENV over UDP are at
the end."""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from mdk_mav.config import Config
from mdk_mav.credibility import envelope as ev
from mdk_mav.record import StepResult
from mdk_mav.sinks import gcs
from mdk_mav.training.fit import fit
from mdk_mav.twin.alerts import AlertPolicy
from mdk_mav.twin.batch import TwinRun

ROOT = Path(__file__).resolve().parents[1]
RATE = 10.0  # span = 0.2 s * 10 Hz = 2 samples


def _flight(n=200, speed=2.0, motor=0.5):
    """Straight and level northwards at ``speed`` m/s, motors at ``motor``, on a 10 Hz grid."""
    t = np.arange(n) / RATE
    X = np.zeros((n, 10))
    X[:, :4] = motor
    X[:, 4] = speed * t
    X[:, 6] = -10.0
    return t, X


# ---- maths --------------------------------------------------------------------------------------------

def test_feature_table_by_hand():
    t = np.arange(5) / RATE
    X = np.zeros((5, 10))
    X[:, 4] = 3.0 * t  # 3 m/s north
    X[:, 5] = 4.0 * t  # 4 m/s east: 5 m/s horizontal
    X[:, 6] = -1.0 * t  # NED z falling: climbing 1 m/s
    X[:, 7] = math.radians(30.0)  # roll 30 deg, pitch 0: tilt 30 deg
    X[:, 9] = math.radians(20.0) * t  # yaw at 20 deg/s
    X[:, :4] = [0.4, 0.5, 0.6, 0.5]
    tab = ev.feature_table(t, X, ev.span_samples(RATE))
    assert ev.span_samples(RATE) == 2
    assert np.isnan(tab["h_speed"][:2]).all() and np.isnan(tab["rate_hz"][0])
    assert tab["h_speed"][2:] == pytest.approx([5.0] * 3)
    assert tab["v_speed"][2:] == pytest.approx([1.0] * 3)
    assert tab["yaw_rate"][2:] == pytest.approx([20.0] * 3)
    assert tab["tilt"] == pytest.approx([30.0] * 5)
    assert tab["roll"] == pytest.approx([30.0] * 5) and tab["pitch"] == pytest.approx([0.0] * 5)
    assert tab["motor_spread"] == pytest.approx([0.2] * 5)
    assert tab["m3"] == pytest.approx([0.6] * 5)
    assert tab["rate_hz"][1:] == pytest.approx([10.0] * 4)
    # the runtime's per-sample form gives the same numbers
    one = ev.sample_features(t[4], X[4].tolist(), t[2], X[2].tolist(), t[3])
    assert one == pytest.approx({k: float(v[4]) for k, v in tab.items()})


def test_per_sample_form_matches_the_table_on_random_flight():
    rng = np.random.default_rng(4)
    t = np.cumsum(rng.uniform(0.03, 0.04, 60))
    X = rng.normal(size=(60, 12))  # a hexa
    X[:, 11] = np.cumsum(rng.normal(0, 2.0, 60))  # unwrapped yaw with big steps: the wrap matters
    tab = ev.feature_table(t, X, 3)
    for k in range(3, 60):
        one = ev.sample_features(t[k], X[k], t[k - 3], X[k - 3], t[k - 1])
        assert one == pytest.approx({n: float(v[k]) for n, v in tab.items()})
    assert set(tab) == set(ev.feature_names(6))


def test_fit_ranges_by_hand():
    # constant 2 m/s and motors 0.5: each range is the value +- the floor (the range itself is 0)
    env = ev.fit([_flight()[1]], RATE)
    f = env["features"]
    assert (f["h_speed"]["lo"], f["h_speed"]["hi"]) == pytest.approx((1.5, 2.5))
    assert (f["m1"]["lo"], f["m1"]["hi"]) == pytest.approx((0.47, 0.53))
    assert (f["tilt"]["lo"], f["tilt"]["hi"]) == pytest.approx((-3.0, 3.0))
    assert (f["rate_hz"]["lo"], f["rate_hz"]["hi"]) == pytest.approx((9.5, 10.5))
    assert env["samples"] == 198 and env["n_motors"] == 4  # 200 less the 2 without a speed
    # motors spread evenly over 0.4 .. 0.6 (1001 rows): percentiles 0.401 / 0.599, range 0.198,
    # pad 0.1 * 0.198 + 0.03 = 0.0498
    _, X = _flight(n=1003)
    X[2:, 0] = np.linspace(0.4, 0.6, 1001)
    m1 = ev.fit([X], RATE)["features"]["m1"]
    assert (m1["p_lo"], m1["p_hi"]) == pytest.approx((0.401, 0.599))
    assert (m1["lo"], m1["hi"]) == pytest.approx((0.3512, 0.6488))


def test_fit_needs_enough_samples():
    assert ev.fit([_flight(n=30)[1]], RATE) is None  # 28 rows with every feature < MIN_SAMPLES
    assert ev.fit([], RATE) is None


def test_outside_and_its_words():
    env = ev.fit([_flight()[1]], RATE)
    vals = {"h_speed": 14.2, "m1": 0.2, "tilt": float("nan"), "unknown": 99.0}
    out = ev.outside(env, vals)
    assert [o.name for o in out] == ["h_speed", "m1"]
    assert out[0].limit == pytest.approx(2.5) and out[1].limit == pytest.approx(0.47)
    assert out[0].text() == "horizontal speed 14.2 m/s > 2.5"
    assert out[1].text() == "motor 1 0.20 < 0.47"
    assert out[0].text(short=True) == "h speed 14.2 m/s > 2.5"
    assert ev.describe(out) == "horizontal speed 14.2 m/s > 2.5, motor 1 0.20 < 0.47"
    assert ev.names(out) == "h_speed+m1" and ev.names(None) == ""
    # a value and a limit equal at the usual digits get one more (not "v speed 1.8 m/s > 1.8")
    assert ev.Outside("v_speed", 1.83, 1.79).text(short=True) == "v speed 1.83 m/s > 1.79"
    assert ev.outside(env, {"h_speed": 2.0}) == ()


def test_check_needs_the_speed_history_and_resets():
    t, X = _flight()
    c = ev.EnvelopeCheck(ev.fit([X], RATE))
    fast = X.copy()
    fast[:, 4] = 10.0 * t  # 10 m/s: outside
    assert c.update(t[0], fast[0]) == () and c.update(t[1], fast[1]) == ()  # no speed yet: not judged
    assert [o.name for o in c.update(t[2], fast[2])] == ["h_speed"]
    assert c.update(t[2] + 0.1, fast[3], judge=False) is None
    c.reset()  # a gap: the speed across it is unknown
    assert c.update(t[10], fast[10]) == ()
    unknown = ev.EnvelopeCheck(None)
    assert not unknown.known and unknown.update(0.0, X[0]) is None
    assert "no training envelope" in unknown.why_unknown
    assert not ev.EnvelopeCheck({"version": 99}).known


# ---- the twin ------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def model():
    """A constant-velocity baseline: trains in no time, carries meta like any model."""
    from mdk_mav.config import ModelConfig, TrainConfig
    from mdk_mav.model import checkpoint

    f = checkpoint.build(ModelConfig(kind="constvel"))
    _, X = _flight(n=400)
    X[:, :4] += np.random.default_rng(0).normal(0, 0.01, (400, 4))  # z-scores need a spread
    X[:, 4:] += np.random.default_rng(1).normal(0, 0.01, (400, 6))
    fit(f, [X], tcfg=TrainConfig(epochs=1, threads=1), progress=False, rate_hz=RATE)
    f.meta["envelope"] = ev.fit([X], RATE)
    return f


def test_twin_step_flags_and_ground_is_not_judged(model, capsys):
    from mdk_mav.twin.runtime import Twin

    cfg = Config().replace("evolution", enabled=False)
    twin = Twin(model, cfg)
    assert twin.envelope.known
    t, X = _flight(n=40)
    X[20:, 4] = X[20, 4] + 10.0 * (t[20:] - t[20])  # from 2 s on at 10 m/s
    res = [twin.step(t[k], X[k]) for k in range(40)]
    assert all(r.envelope == () for r in res[2:20])
    assert all(r.envelope and r.envelope[0].name == "h_speed" for r in res[22:])
    out = twin.run_segment(t, X)
    assert [bool(e) for e in out["envelope"][22:]] == [True] * 18 and out["envelope"][5] == ()
    ground = X[30].copy()
    ground[:4] = 0.0  # motors idle: the gate holds it out, no verdict
    r = twin.step(t[39] + 0.1, ground)
    assert r.ground and r.envelope is None


def test_old_checkpoint_without_envelope_runs(model, capsys):
    import copy

    from mdk_mav.twin.runtime import Twin

    old = copy.deepcopy(model)
    del old.meta["envelope"]
    twin = Twin(old, Config().replace("evolution", enabled=False))
    t, X = _flight(n=10)
    assert not twin.envelope.known
    assert all(twin.step(t[k], X[k]).envelope is None for k in range(10))


# ---- what the GCS gets ---------------------------------------------------------------------------------

def test_mdk_env_value():
    tm = gcs.TwinMessages(mavlink2.MAVLink(None), 1, 191)
    def nv(envelope):
        return tm.named_values(0, gcs.values(StepResult(C=0.9, error=0.1, seq=0.9, evolutions=0, lat_ms=0.3,
                                                        envelope=envelope)))

    msgs = nv((ev.Outside("tilt", 40.0, 30.0),))
    env = [m for m in msgs if m.name == "MDK_ENV"]
    assert len(env) == 1 and env[0].value == 1.0
    assert [m.value for m in nv(()) if m.name == "MDK_ENV"] == [0.0]
    assert all(m.name != "MDK_ENV" for m in nv(None))
    motors = (ev.Outside("m2", 0.9, 0.6), ev.Outside("motor_spread", 0.5, 0.1))
    assert gcs.env_value(motors) == 2.0  # motor levels only: how a motor fault looks
    assert gcs.env_value(motors + (ev.Outside("roll", 40.0, 30.0),)) == 1.0
    assert ev.verdict(None) is None and ev.verdict(()) == ev.INSIDE
    assert all(len(n) <= gcs.NAME_LEN for n in gcs.NAMES) and "MDK_ENV" in gcs.NAMES


def test_policy_envelope_texts_and_warning_note():
    p = AlertPolicy(Config())  # alert_after_s 2, min interval 2, threshold 0.9
    out = (ev.Outside("h_speed", 14.2, 9.8),)
    assert p.update(0.0, 0.95, None, ()) == []
    sent = p.update(1.0, 0.95, None, out)
    assert sent == [(gcs.NOTICE, "outside envelope: h speed 14.2 m/s > 9.8")]
    assert len(gcs.clip_text(gcs.PREFIX + sent[0][1])) == len((gcs.PREFIX + sent[0][1]).encode())
    assert p.update(1.5, 0.95, None, out) == []  # once per excursion
    texts = [x for k in range(30) for x in p.update(2.0 + 0.1 * k, 0.5, None, out)]
    assert texts == [(gcs.WARNING, "credibility low C=0.50 (outside envelope)")]
    assert len((gcs.PREFIX + texts[0][1]).encode()) <= gcs.STATUSTEXT_LEN
    assert p.update(6.0, 0.95, None, None) == []  # not judged: no change
    assert p.update(6.1, 0.95, None, ()) == []  # inside, but not yet for alert_after_s
    assert p.update(8.2, 0.95, None, ()) == [(gcs.INFO, "back inside training envelope"),
                                             (gcs.NOTICE, "C back 0.95")]
    q = AlertPolicy(Config())  # inside: the WARNING has no note
    assert [x for k in range(30) for x in q.update(0.1 * k, 0.5, None, ())] == \
        [(gcs.WARNING, "credibility low C=0.50")]
    # motor levels alone outside (a motor fault): no envelope text, and the WARNING is not softened
    m = AlertPolicy(Config())
    motors = (ev.Outside("m2", 0.9, 0.6),)
    assert [x for k in range(30) for x in m.update(0.1 * k, 0.5, None, motors)] == \
        [(gcs.WARNING, "credibility low C=0.50")]


# ---- replay outputs ------------------------------------------------------------------------------------

def test_csv_columns(tmp_path):
    import csv

    from mdk_mav.sinks import report

    t, X = _flight(n=3)
    t, X = _flight(n=4)
    env = [None, (), (ev.Outside("h_speed", 5.0, 2.5), ev.Outside("tilt", 40.0, 30.0)),
           (ev.Outside("motor_spread", 0.5, 0.1),)]
    p = report.write_csv(tmp_path / "c.csv", TwinRun.of(t, X, y_hat=X, envelope=env))
    rows = list(csv.DictReader(open(p)))
    assert [r["out_of_envelope"] for r in rows] == ["", "0", "1", "2"]
    assert [r["envelope_features"] for r in rows] == ["", "", "h_speed+tilt", "motor_spread"]


def test_summary_block_by_hand():
    from types import SimpleNamespace

    from mdk_mav.offline.summary import envelope_summary
    from mdk_mav.sinks.report import format_table

    o = ev.Outside("h_speed", 5.0, 2.5)
    m = ev.Outside("m1", 0.8, 0.6)
    run = SimpleNamespace(envelope_known=True,
                          envelope=np.array([None, (), (m,), (o,), (o, ev.Outside("tilt", 33.0, 30.0))],
                                            dtype=object))
    s = envelope_summary(run, 10.0)
    assert s["judged_samples"] == 4 and s["outside_samples"] == 2 and s["fraction_outside"] == 0.5
    assert s["motors_only_samples"] == 1 and s["motors_only_s"] == pytest.approx(0.1)
    assert s["outside_s"] == pytest.approx(0.2) and s["outside_s_by_feature"] == pytest.approx(
        {"h_speed": 0.2, "tilt": 0.1, "m1": 0.1})
    assert s["line"] == ("outside the training envelope 0.2 s of 0.4 s airborne (50 %): horizontal speed "
                         "0.2 s, tilt 0.1 s; worst horizontal speed 5.0 m/s > 2.5; motor levels beyond "
                         "training with the flight conditions inside 0.1 s (as a motor fault looks), worst "
                         "motor 1 0.80 > 0.60")
    inside = envelope_summary(SimpleNamespace(envelope_known=True, envelope=[(), ()]), 10.0)
    assert inside["line"] == "flight conditions inside the training envelope (0.2 s airborne)"
    unknown = envelope_summary(SimpleNamespace(envelope_known=False, envelope=None), 10.0)
    assert unknown["known"] is False and "unknown" in unknown["line"]
    summary = {"rmse": {}, "evolution": {"gamma": 0.9, "triggers": 0, "accepted": 0, "rolled_back": 0,
                                         "time_below_gamma_s": 0.0},
               "samples": 5, "duration_s": 0.5, "scored_samples": 4, "envelope": s}
    assert f"envelope: {s['line']}" in format_table(summary).splitlines()
    summary["envelope"] = unknown
    assert "envelope" not in format_table(summary)


# ---- end to end: a flight at twice the training speed ----------------------------------------------------

@pytest.fixture(scope="module")
def flights(tmp_path_factory, mdk_mav_exe):
    """(nominal, 2x speed, model): two simulated 35 s flights of the same plan (seed 1: a transfer and
    spinning hovers; at --speed-scale 2 the transfer is twice as fast), simulated side by side, and a DMDc
    twin trained on the nominal one (a ridge fit: no epochs)."""
    import subprocess

    from mdk_mav import cli

    d = tmp_path_factory.mktemp("envelope")
    procs = {}
    for name, scale in (("nominal", 1), ("fast", 2)):
        argv = [str(mdk_mav_exe), "simulate", "--duration", "35", "--seed", "1", "--speed-scale", str(scale),
                "-o", str(d / f"{name}.tlog"), "--no-progress"]
        procs[name] = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    for name, p in procs.items():
        _, err = p.communicate(timeout=600)
        assert p.returncode == 0, f"simulate {name}: {err[-500:]}"
    model = d / "dmdc.pt"
    assert cli.main(["train", str(d / "nominal.tlog"), "--model", "dmdc", "-o", str(model), "--no-progress",
                     "--threads", "1"]) == 0
    return d / "nominal.tlog", d / "fast.tlog", model


def _replay(tlog: Path, model: Path, out: Path) -> tuple[dict, str]:
    import contextlib
    import io
    import json

    from mdk_mav import cli

    o = io.StringIO()
    with contextlib.redirect_stdout(o):
        assert cli.main(["replay", str(tlog), "--model", str(model), "-o", str(out), "--no-evolve",
                         "--no-plot"]) == 0
    return json.loads((out / "summary.json").read_text()), o.getvalue()


def test_replay_flags_the_fast_flight_not_the_nominal_one(flights, tmp_path):
    import csv

    import mavgen

    from mdk_mav.model import checkpoint

    nominal, fast, model = flights
    env = checkpoint.load(model).meta["envelope"]
    assert env["version"] == ev.VERSION and env["n_motors"] == 4
    s_nom, out_nom = _replay(nominal, model, tmp_path / "nominal")
    s_fast, out_fast = _replay(fast, model, tmp_path / "fast")
    e_nom, e_fast = s_nom["envelope"], s_fast["envelope"]
    assert e_nom["known"] and e_fast["known"]
    assert e_nom["fraction_outside"] < 0.02, e_nom["line"]
    assert e_fast["fraction_outside"] > 0.05, e_fast["line"]
    assert e_fast["outside_s_by_feature"].get("h_speed", 0.0) >= 0.5, e_fast["line"]
    assert "envelope: outside the training envelope" in out_fast
    assert ("envelope:" in out_nom) == bool(e_nom["outside_samples"])
    rows = list(csv.DictReader(open(tmp_path / "fast" / "credibility.csv")))
    flagged = [r for r in rows if r["out_of_envelope"] == "1"]
    assert len(flagged) == e_fast["outside_samples"]
    assert any("h_speed" in r["envelope_features"].split("+") for r in flagged)
    assert all(r["out_of_envelope"] == "" for r in rows if r["ground"] == "1")
    # annotated.tlog: MDK_ENV and the NOTICE, decoded by pymavlink's own reader
    msgs = mavgen.read_tlog(tmp_path / "fast" / "annotated.tlog")
    values = {m.value for m in msgs if m.get_type() == "NAMED_VALUE_FLOAT" and m.name == "MDK_ENV"}
    assert {0.0, 1.0} <= values <= {0.0, 1.0, 2.0}
    notes = [m for m in msgs if m.get_type() == "STATUSTEXT" and m.text.startswith("MDK: outside envelope")]
    assert notes and all(m.severity == gcs.NOTICE for m in notes)
    nom = mavgen.read_tlog(tmp_path / "nominal" / "annotated.tlog")
    assert 0.0 in {m.value for m in nom if m.get_type() == "NAMED_VALUE_FLOAT" and m.name == "MDK_ENV"}


def test_daemon_sends_mdk_env_over_udp(flights, tmp_path):
    from daemonkit import Gcs, daemon, vehicle, write_cfg
    from mavgen import free_udp_port

    _, fast, model = flights
    dport, gport = free_udp_port(), free_udp_port()
    cfg = write_cfg(tmp_path / "cfg.yaml", tmp_path / "state",
                    gcs={"extra_output": f"udpout:127.0.0.1:{gport}"}, evolution={"enabled": False})
    g = Gcs(gport)
    d = daemon(cfg, f"udpin:127.0.0.1:{dport}", model)
    v = None
    try:
        d.wait_event("link_connecting", timeout=40)
        # the excursion is 5 .. 9 s into the log (the fast transfer); 14 s at 1.5x pace
        v = vehicle(fast, f"udpout:127.0.0.1:{dport}", "--speed", 1.5, "--end-at", 14, "--start-delay", 0.3)
        v.wait_event("done", which="out", timeout=60)
        time.sleep(0.5)
        assert d.stop() == 0, d.err[-10:]
    finally:
        d.kill()
        if v is not None:
            v.kill()
        g.close()
    env = [m.value for _, m in g.named("MDK_ENV")]
    assert 1.0 in env and 0.0 in env, env
    assert {m.get_srcComponent() for _, m in g.named("MDK_ENV")} == {191}
    texts = g.texts()
    out = [x for x in texts if x[2].startswith("MDK: outside envelope")]
    assert out and all(sev == gcs.NOTICE for _, sev, _ in out), texts


def test_add_envelope_script_refits_what_train_recorded(flights, tmp_path):
    import importlib.util

    from mdk_mav.model import checkpoint

    nominal, fast, model = flights
    spec = importlib.util.spec_from_file_location("add_envelope", ROOT / "scripts" / "add_envelope.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    old = checkpoint.load(model)
    recorded = old.meta.pop("envelope")
    bare = checkpoint.save(old, tmp_path / "old.pt")  # a checkpoint from before the envelope
    assert "envelope" not in checkpoint.load(bare).meta
    assert mod.main([str(bare), str(fast)]) == 2  # not a flight it was trained on
    assert mod.main([str(bare), str(nominal), "-o", str(tmp_path / "new.pt")]) == 0
    env = checkpoint.load(tmp_path / "new.pt").meta["envelope"]
    # train fits on its train + validation pieces (a time split: a few speed rows fewer at the cut)
    assert abs(env["samples"] - recorded["samples"]) <= 2 * ev.span_samples(recorded["rate_hz"])
    for name, b in recorded["features"].items():
        assert env["features"][name]["hi"] == pytest.approx(b["hi"], abs=0.05), name
        assert env["features"][name]["lo"] == pytest.approx(b["lo"], abs=0.05), name


def test_add_envelope_script_changes_nothing_but_the_envelope(flights, tmp_path):
    """scripts/add_envelope.py writes back the stored blob as read plus meta["envelope"]: the weights and the
    format fields are the same, and a key the old checkpoint lacked (n_motors) is not added."""
    import importlib.util

    import torch

    from mdk_mav.model import checkpoint

    nominal, _, model = flights
    spec = importlib.util.spec_from_file_location("add_envelope", ROOT / "scripts" / "add_envelope.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    blob = torch.load(model, weights_only=True)
    del blob["meta"]["envelope"], blob["n_motors"]  # as a checkpoint from before both
    torch.save(blob, tmp_path / "old.pt")
    assert mod.main([str(tmp_path / "old.pt"), str(nominal), "-o", str(tmp_path / "new.pt")]) == 0
    new = torch.load(tmp_path / "new.pt", weights_only=True)
    assert set(new) == set(blob) and "n_motors" not in new
    assert all(new[k] == blob[k] for k in blob if k not in ("meta", "state_dict"))
    assert all(torch.equal(new["state_dict"][k], v) for k, v in blob["state_dict"].items())
    assert {k: v for k, v in new["meta"].items() if k != "envelope"} == blob["meta"]
    assert checkpoint.load(tmp_path / "new.pt").meta["envelope"]["samples"] > 0


def test_bundled_model_carries_an_envelope_from_its_training_flights():
    """mdk_mav/data/default_model.pt: envelope fitted by scripts/add_envelope.py on tlogs/train_nominal.tlog
    and tlogs/val_nominal.tlog (the flights its meta["data"] names), so the twin judges it (no
    envelope_unknown)."""
    from mdk_mav.model import checkpoint

    m = checkpoint.load(checkpoint.default_model_path())
    env = m.meta["envelope"]
    assert env["samples"] == 26787 and env["rate_hz"] == pytest.approx(m.meta["rate_hz"])
    assert env["features"]["h_speed"]["hi"] == pytest.approx(5.28, abs=0.01)
    assert env["features"]["tilt"]["hi"] == pytest.approx(30.32, abs=0.01)
    assert ev.usable(env) is None and ev.EnvelopeCheck.for_model(m).known
