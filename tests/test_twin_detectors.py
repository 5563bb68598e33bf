"""The twin's detectors end to end: one interface, the extras carried to them, findings in the operator's
words, the thrust test calibrated with the scales, and a verdict per flight against the healthy ones."""

from __future__ import annotations

import copy
import math
from pathlib import Path

import numpy as np
import pytest

from mdk_mav import config, geometry, layout
from mdk_mav.config import Config
from mdk_mav.credibility import bias, detector, thrust
from mdk_mav.credibility.events import EventRules
from mdk_mav.credibility.terms import inverse_std
from mdk_mav.offline import fleet_rows, runner, verdict
from mdk_mav.record import NOTICE, WARNING
from mdk_mav.twin import batch, scores
from mdk_mav.twin.alerts import AlertPolicy
from mdk_mav.twin.runtime import Twin

TLOGS = Path(__file__).resolve().parents[1] / "tlogs"
QUAD_X = geometry.geometry(1, 1)


@pytest.fixture(scope="module")
def bundled():
    return runner.load_model(None)[0]


@pytest.fixture(scope="module")
def short(bundled):
    cfg = runner.replay_config(config.load(None), no_evolve=True)
    return runner.prepare(TLOGS / "sample_short.tlog", cfg, model=bundled)


def _thrust_meta(h=50.0, level_std=0.01):
    """A hand-made calibration: z = the raw residual / output demand (mean 0, std 1), h in std x s."""
    ch = thrust.CHANNELS
    cal = bias.BiasCalibration(ch, (0.0,) * 5, (1.0,) * 5, (h,) * 5, 0.5, 0.0)
    level = {"mean": [0.0, 0.0, 0.0], "windows": [1.0], "window_std": [[level_std] * 3]}
    return {"bias": cal.to_meta(), "output_level": level}


def _finding(kind, text):
    return {"kind": kind, "text": text, "started": 0.0, "numbers": {}}


# ---------------------------------------------------------------------------------------------- interface


def test_every_detector_keeps_the_one_interface():
    dets = [detector.Cusum(2.0, 10.0), thrust.ThrustDetector.from_meta(_thrust_meta(), QUAD_X),
            EventRules(QUAD_X)]
    for d in dets:
        assert isinstance(d, detector.Detector)
        assert d.finding() is None and d.evidence == 0.0
        d.reset()


def test_frame_record_and_the_models_geometry():
    fr = thrust.frame_record(4, ["", "FRAME_CLASS=1, FRAME_TYPE=1"])
    assert (fr["class"], fr["type"], fr["label"], fr["assumed"]) == (1, 1, "QUAD/X", False)
    hexa = thrust.frame_record(6, ["HEARTBEAT MAV_TYPE_HEXAROTOR"])
    assert (hexa["class"], hexa["type"], hexa["assumed"]) == (2, 1, True)
    cw = thrust.frame_geometry({"frame": thrust.frame_record(6, ["FRAME_CLASS=2, FRAME_TYPE=14"])}, 6)
    assert cw.label == "HEXA/CW_X" and cw.motor(2).position == "right" and not cw.assumed
    old = thrust.frame_geometry({}, 8)  # an older checkpoint: X of its N
    assert old.label == "OCTA/X" and old.assumed
    assert thrust.frame_geometry({"frame": fr}, 6).label == "HEXA/X"  # a frame of another N is not used


def test_the_locator_names_the_motor_behind_another_detectors_alarm():
    det = thrust.ThrustDetector.from_meta(_thrust_meta(), QUAD_X)
    for i in range(50):  # 5 s at 10 Hz, motor 1 (front-right) 0.1 above the others: its thrust is low
        det.update(i / 10, np.array([0.6, 0.5, 0.5, 0.5]), [0.0, 0.0, 0.0])
    assert not det.bias.alarm  # h 50 std x s: the signed test has not alarmed
    f = det.motor_behind(1.5, {"mean_z": 3.1})
    assert f["kind"] == "thrust_asymmetry"
    assert f["text"].startswith("changed: thrust low motor 1 (front-right)")
    assert f["started"] == 1.5 and f["numbers"]["mean_z"] == 3.1 and f["numbers"]["location"]["motor"] == 1
    flat = thrust.ThrustDetector.from_meta(_thrust_meta(), QUAD_X)
    for i in range(50):
        flat.update(i / 10, np.array([0.5, 0.5, 0.5, 0.5]), [0.0, 0.0, 0.0])
    assert flat.motor_behind(0.0, {}) is None  # nothing to name: the CUSUM keeps its own words


# ------------------------------------------------------------------------------------------------ policy


def test_policy_says_each_finding_once_in_its_own_words():
    pol = AlertPolicy(Config())  # alert_after_s 2, statustext_min_interval_s 2
    th = _finding("thrust_asymmetry", "thrust low motor 1 (front-right) 97%")
    cu = _finding("dynamics_changed", "dynamics changed: H-step error 3.1x")
    assert pol.update(0.0, 0.95, alarm=False) == []
    assert pol.update(0.1, 0.95, alarm=False, findings=(th,)) == [(WARNING, th["text"])]
    assert pol.update(0.2, 0.95, alarm=False, findings=(th,)) == []  # once per episode
    assert pol.update(0.3, 0.94, alarm=True, findings=(th, cu)) == []  # a new kind waits for the rate limit
    assert pol.update(2.2, 0.94, alarm=True, findings=(th, cu)) == [(WARNING, cu["text"])]
    assert pol.update(2.3, 0.95, alarm=False) == []  # the all-clear waits alert_after_s
    assert pol.update(4.4, 0.95, alarm=False) == [(NOTICE, "residual back 0.95")]
    assert pol.update(6.5, 0.95, alarm=False, findings=(th,)) == [(WARNING, th["text"])]  # a new episode


def test_a_cusum_alarm_named_after_a_motor_is_not_said_twice():
    pol = AlertPolicy(Config())
    cu = _finding("dynamics_changed", "dynamics changed: H-step error 3.5x")
    named = {**_finding("thrust_asymmetry", "changed: thrust low motor 1 (front-right) 99%"),
             "numbers": {"covers": ["dynamics_changed"]}}
    th = _finding("thrust_asymmetry", "thrust low motor 1 (front-right) 99%")
    assert pol.update(0.0, 0.9, alarm=True, findings=(named, cu)) == [(WARNING, named["text"])]
    assert pol.update(3.0, 0.9, alarm=True, findings=(th, named, cu)) == []  # both kinds told
    pol = AlertPolicy(Config())  # the signed test first: the CUSUM's alarm then in its own words
    assert pol.update(0.0, 0.9, alarm=False, findings=(th,)) == [(WARNING, th["text"])]
    assert pol.update(3.0, 0.9, alarm=True, findings=(th, named, cu)) == [(WARNING, cu["text"])]


def test_a_clear_event_needs_no_c_and_the_window_rule_is_unchanged():
    pol = AlertPolicy(Config())
    tumble = _finding("tumble", "tumble: roll +75 deg")
    assert pol.update(0.0, None, alarm=False, findings=(tumble,)) == [(WARNING, "tumble: roll +75 deg")]
    pol = AlertPolicy(Config())  # the paper preset's window rule: C below gamma for alert_after_s
    assert pol.update(0.0, 0.5) == [] and pol.update(1.9, 0.5) == []
    assert pol.update(2.0, 0.5) == [(WARNING, "credibility low C=0.50")]
    assert pol.update(4.1, 0.95) == [] and pol.update(6.2, 0.95) == [(NOTICE, "C back 0.95")]


def test_the_envelope_note_where_it_fits():
    from mdk_mav.twin.alerts import ENV_NOTE, with_note

    assert with_note("dynamics changed", ENV_NOTE) == "dynamics changed (outside envelope)"
    long = "changed: thrust low motor 1 (front-right) 99%"
    assert with_note(long, ENV_NOTE) == long


# ---------------------------------------------------------------------------------- the twin, extras in


def _injected(prep, what: str, at_s: float = 30.0, for_s: float = 1.5):
    """sample_short's segment with a clear event written into it from ``at_s`` after its start."""
    seg = prep.series.segments[0]
    t, X = seg.t, seg.X.copy()
    E = np.full((len(t), layout.N_EXTRA), np.nan) if seg.E is None else seg.E.copy()
    n = X.shape[1] - 6
    k = (t - t[0] >= at_s) & (t - t[0] < at_s + for_s)
    if what == "motor":
        X[k, 1] = 0.0  # motor 2 at 1000 us while the others run
    elif what == "setpoint":
        E[:, layout.EXTRA_FIELDS.index("roll_des")] = X[:, n + 3]
        E[k, layout.EXTRA_FIELDS.index("roll_des")] = X[k, n + 3] + math.radians(40.0)
    return t, X, E, float(t[k][0])


@pytest.mark.parametrize("what,text", [("motor", "motor 2 (rear-left) stopped"),
                                       ("setpoint", "setpoint not followed: roll 40 deg")])
def test_clear_events_warn_from_the_uncalibrated_bundled_model(bundled, short, what, text):
    t, X, E, t0 = _injected(short, what)
    cfg = short.cfg
    if what == "setpoint":
        # 2026-12-23: the bundled model reads att_target (model.extras), so it predicts the 40 deg roll the
        # vehicle never makes and its CUSUM says "dynamics changed: H-step error 7.3x" at t0 + 0.46 s, before
        # the setpoint rule's 1 s hold; the default run must still warn first, within the hold, and the rule
        # must still see its finding. The rule's own words and timing are tested with the CUSUM out of reach.
        dflt = batch.run_twin(bundled, cfg, [(t, X, E)])
        first = [(tt, txt) for tt, sev, txt in dflt.statustexts() if sev == WARNING][0]
        assert t0 <= first[0] <= t0 + 1.1 and first[1].startswith("dynamics changed: H-step error")
        seen = [tt for tt, f in zip(dflt.t, dflt.finding, strict=True) if f and f["text"] == text]
        assert seen and t0 + 0.95 <= seen[0] <= t0 + 1.1
        # and the operator hears it: a clear event has its own rate limit, so it is not held (and lost, the
        # event being short) behind the CUSUM's WARNING half a second earlier
        said = [tt for tt, sev, txt in dflt.statustexts() if sev == WARNING and txt == text]
        assert said and said[0] == seen[0]
        cfg = cfg.replace("credibility", cusum_h=1e9)
    run = batch.run_twin(bundled, cfg, [(t, X, E)])
    assert run.thrust is None and run.detectors  # uncalibrated: no thrust test, the clear events run
    warns = [(tt, txt) for tt, sev, txt in run.statustexts() if sev == WARNING]
    assert warns and warns[0][1] == text  # first; the H-step error may follow (a stopped motor: 8x)
    plain = batch.run_twin(bundled, short.cfg, short.series)
    assert not [1 for _, sev, _ in plain.statustexts() if sev == WARNING]  # the flight itself: quiet
    hold = 0.2 if what == "motor" else 1.0
    assert t0 + hold - 0.05 <= warns[0][0] <= t0 + hold + 0.1
    k = int(np.flatnonzero(run.t == warns[0][0])[0])
    assert run.event_alarm[k] == 1.0 and run.finding[k]["text"] == text and run.event_evidence[k] >= 1.0


def test_stepping_with_extras_equals_run_segment(bundled, short):
    t, X, E, _ = _injected(short, "setpoint", at_s=15.0)
    n = 700  # 23 s
    a = Twin(copy.deepcopy(bundled), short.cfg).run_segment(t[:n], X[:n], E[:n])
    tw = Twin(copy.deepcopy(bundled), short.cfg)
    rows = [tw.step(t[k], X[k], k == 0, E[k]) for k in range(n)]
    for name in ("event_evidence", "alarm_level", "C"):
        got = np.array([np.nan if getattr(r, name) is None else getattr(r, name) for r in rows], dtype=float)
        # streamed and batched predictions agree to float rounding (tests/test_runtime.py's tolerance)
        np.testing.assert_allclose(got, a[name], rtol=1e-5, atol=1e-6, equal_nan=True)
    assert [r.finding for r in rows if r.finding]
    assert [r.event_alarm for r in rows] == a["event_alarm"].tolist()
    with pytest.raises(ValueError, match="E must be"):
        Twin(bundled, short.cfg).run_segment(t[:10], X[:10], E[:5])


def test_the_paper_preset_runs_no_detector_but_the_window_rule(bundled, short):
    paper = runner.replay_config(config.load(None, preset="paper"), no_evolve=True)
    t, X, E, _ = _injected(short, "motor")
    run = batch.run_twin(bundled, paper, [(t, X, E)])
    assert not run.detectors and run.finding is None and run.event_alarm is None and run.thrust_alarm is None


# ------------------------------------------------------------------------------- calibration and verdict


@pytest.fixture(scope="module")
def calibrated(bundled, short):
    from mdk_mav.training import calibrate as calibration

    m = copy.deepcopy(bundled)
    fl = calibration.nominal_flight(m, short.cfg, short.series, "sample_short")
    cal = calibration.calibrate_model(m, short.cfg, [fl], "test")
    return m, fl, cal


def test_calibration_sets_the_thrust_test_and_the_healthy_reference(calibrated, short):
    m, fl, cal = calibrated
    th = cal["detector"]["thrust"]
    assert th["frame"]["label"] == "QUAD/X" and th["bias"]["channels"] == list(thrust.CHANNELS)
    assert sum(th["alarms"]) == 0  # within the budget on its own flight (0 allowed in 1 min)
    ref = verdict.reference(m.meta)
    assert [f["name"] for f in ref["flights"]] == ["sample_short"] and ref["max"]["thrust"]["alarms"] == 0
    run = batch.run_twin(m, short.cfg, short.series)
    assert run.thrust is not None
    # the twin feeds its thrust test what calibration fed it: the same S / h, sample for sample
    ratio, _ = bias.episodes(fl.t, thrust.inputs(fl.U, fl.R, QUAD_X),
                             bias.BiasCalibration.from_meta(th["bias"]))
    ok = np.isfinite(ratio).all(axis=1)
    got = np.where(ok, np.max(np.where(np.isfinite(ratio), ratio, 0.0), axis=1), np.nan)
    assert ok.sum() > 1000
    np.testing.assert_allclose(run.thrust_evidence[ok], got[ok], rtol=1e-9, atol=1e-12)
    assert np.all(np.isnan(run.thrust_evidence[~ok]))
    # and the replay of a calibration flight scores what calibration stored: "looks like", at 1.00x
    # in the z-scores calibration used (offline/summary.py does the same); in physical units the skill ratio
    # is another number (2026-12-23, the bundled model: the score read 1.063x instead of 1.00x)
    s = scores.flight_scores(run, inverse_std(m))
    v = verdict.judge(s, ref)
    assert v["status"] == "healthy" and v["score"] == pytest.approx(1.0, rel=1e-6)
    assert v["line"].startswith("looks like your healthy ones (1 held-out flight")


def test_verdict_by_hand():
    ref = {"flights": [{"name": "a"}, {"name": "b"}],
           "max": {"cusum": {"peak": 0.5, "alarm_s": 0.0, "alarms": 0},
                   "thrust": {"peak": 0.8, "alarm_s": 0.0, "alarms": 0}, "events": None, "skill_ratio": 0.6}}
    f = {"kind": "thrust_asymmetry", "text": "thrust low motor 1 (front-right) 97%", "t_rel_s": 3.0}
    bad = {"cusum": {"peak": 0.4, "alarm_s": 0.0, "alarms": 0}, "thrust": {"peak": 2.56, "alarm_s": 20.0,
           "alarms": 2}, "events": None, "skill": {"ratio": 0.62}, "findings": [f]}
    v = verdict.judge(bad, ref)
    assert v["status"] == "unlike" and v["score"] == pytest.approx(3.2)
    assert v["line"] == ("unlike your healthy ones: thrust low motor 1 (front-right) 97%, evidence 3.2x the "
                         "healthy max")
    calm = {**bad, "thrust": {"peak": 0.4, "alarm_s": 0.0, "alarms": 0}, "findings": []}
    v2 = verdict.judge(calm, ref)
    assert v2["status"] == "healthy" and v2["line"] == ("looks like your healthy ones (2 held-out flights; "
                                                        "largest evidence 1.03x theirs)")
    worse = {**calm, "skill": {"ratio": 0.9}}  # 1.5x the healthy largest > SKILL_MARGIN
    assert verdict.judge(worse, ref)["reasons"][0]["text"] == ("the twin fits it worse: one-step error "
                                                              "0.90x constant velocity, healthy <= 0.60x")
    unk = verdict.judge(bad, None)
    assert unk["status"] == "unknown" and "alarm: thrust low motor 1" in unk["line"]
    order = sorted([v2, unk, v, verdict.judge(worse, ref)], key=verdict.rank_key)
    assert [o["status"] for o in order] == ["unlike", "unlike", "unknown", "healthy"]
    assert order[0]["score"] == pytest.approx(3.2)


def test_fleet_rows_rank_by_the_verdict_first():
    def row(name, status, score, share=0.0):
        return {"status": "ok", "name": name, "verdict": status, "verdict_score": score, "below_share": share,
                "warnings": 0, "criticals": 0, "min_c": 0.9}

    rows = [row("calm", "healthy", 0.9, 0.5), row("cut", "unlike", 3.2), row("bent", "unlike", 7.0),
            row("new", "unknown", None), {"status": "error", "name": "bad"}]
    assert [r["name"] for r in fleet_rows.ranked(rows)] == ["bent", "cut", "new", "calm", "bad"]


def test_scores_constant_velocity_is_the_reports():
    from mdk_mav.sinks import report

    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(30, 10)), rng.normal(size=(20, 10))
    seg = np.zeros(50, dtype=bool)
    seg[[0, 30]] = True
    got = scores.constvel(np.vstack([a, b]), seg)
    want = np.vstack([report.constvel_pred(a), report.constvel_pred(b)])
    np.testing.assert_allclose(got, want, equal_nan=True)


def test_the_record_reaches_the_csv_and_the_gcs(tmp_path):
    from mdk_mav.sinks import gcs, report

    x = np.zeros((3, 10))
    f = {"kind": "tumble", "text": "tumble: roll +75 deg", "started": 0.0, "numbers": {}}
    run = batch.TwinRun.of([0.0, 0.1, 0.2], x, thrust_evidence=[0.1, 0.5, 1.0], thrust_alarm=[0, 0, 1],
                           event_evidence=[0.2, 1.1, 1.3], event_alarm=[0, 1, 1], finding=[None, f, f])
    rows = (tmp_path / "c.csv")
    report.write_csv(rows, run)
    lines = rows.read_text().splitlines()
    head = lines[0].split(",")
    for c in ("thrust_alarm", "thrust", "event_alarm", "event", "finding_kind", "finding"):
        assert c in head
    last = dict(zip(head, lines[-1].split(","), strict=True))
    assert last["finding"] == "tumble: roll +75 deg" and last["thrust_alarm"] == "1"
    from types import SimpleNamespace

    sent = dict(gcs.values(SimpleNamespace(thrust_evidence=0.5, event_evidence=1.1, finding=f)))
    assert sent == {"MDK_BIAS": 0.5, "MDK_EVT": 1.1} and all(len(n) <= gcs.NAME_LEN for n in gcs.NAMES)


def test_the_daemon_stage_hands_the_extras_to_the_twin(bundled):
    from mdk_mav.daemon.stage import TwinStage
    from mdk_mav.state.series import Sample

    stage = TwinStage(Config(), bundled, lambda *a: None)
    got = {}

    def step(t, x, new_segment=False, e=None):
        from mdk_mav.record import StepResult

        got["e"] = e
        return StepResult(t=t, ground=True)  # what the stage's scoring watch reads

    stage.twin.step = step
    e = np.arange(layout.N_EXTRA, dtype=float)
    stage.step(Sample(1.0, np.zeros(10), True, e), 0.0)
    assert got["e"] is e


# ------------------------------------------------------------------ end to end on the real CUAV quad

CUAV = Path(__file__).resolve().parents[1].parent / "shared" / "logs" / "ardupilot_cuav"


@pytest.mark.skipif(not CUAV.is_dir(), reason="../shared/logs/ardupilot_cuav not present")
def test_train_calibrate_replay_on_the_cuav_quad(tmp_path, capsys):
    """`train` records the frame the logs declare and calibrates the thrust test and the healthy reference
    on the held-out flight; `calibrate` redoes both on other flights; `replay` says the verdict (a linear
    DMDc twin: seconds to train; the numbers of the default recipe are bench/propeller.py --twin's)."""
    import json

    from mdk_mav import cli
    from mdk_mav.model import checkpoint

    out = tmp_path / "m.pt"
    logs = [str(CUAV / f"{n}.BIN") for n in ("hover_good_1", "line_good_1")]
    rc = cli.main(["train", *logs, "--val", str(CUAV / "hover_good_2.BIN"), "-o", str(out), "--model", "dmdc",
                   "--no-progress"])
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "thrust-asymmetry test (QUAD/X)" in text and "healthy reference for replay verdicts: 1" in text
    m = checkpoint.load(out)
    assert m.meta["frame"]["label"] == "QUAD/X" and m.meta["frame"]["from"] == "FRAME_CLASS=1, FRAME_TYPE=1"
    cal = m.meta["calibration"]
    assert cal["detector"]["thrust"]["frame"]["label"] == "QUAD/X"
    assert [f["name"] for f in cal["verdict"]["flights"]] == ["hover_good_2.BIN"]
    rc = cli.main(["calibrate", str(out), str(CUAV / "line_good_2.BIN")])
    assert rc == 0 and "thrust-asymmetry test" in capsys.readouterr().out
    m = checkpoint.load(out)
    assert [f["name"] for f in m.meta["calibration"]["verdict"]["flights"]] == ["line_good_2.BIN"]
    rc = cli.main(["replay", str(CUAV / "line_good_2.BIN"), "--model", str(out), "-o", str(tmp_path / "r"),
                   "--no-plot", "--no-evolve"])
    text = capsys.readouterr().out
    assert rc == 0 and "verdict: looks like your healthy ones (1 held-out flight" in text
    s = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert s["verdict"]["status"] == "healthy" and s["detectors"]["thrust"]["frame"] == "QUAD/X"
    assert s["detectors"]["scores"]["thrust"]["alarms"] == 0
