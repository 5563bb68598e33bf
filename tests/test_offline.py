"""mdk_mav.offline: the shared runner against the Twin itself, and the replay fixes a new user hit - another
flight's output dir, a log that already carries twin frames, a replay whose credibility never came to be.
Real tlogs (the sample flight, pymavlink-built ones), the bundled model, the real CLI."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from mdk_mav import cli, config
from mdk_mav.model import checkpoint
from mdk_mav.offline import runner
from mdk_mav.offline.summary import credibility_coverage
from mdk_mav.sinks import annotate
from mdk_mav.sinks.annotate import Record
from mdk_mav.twin import batch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import mavgen  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "tlogs" / "sample_short.tlog"
pytestmark = pytest.mark.skipif(not (SAMPLE.is_file() and checkpoint.default_model_path().is_file()),
                                reason="needs tlogs/sample_short.tlog and the bundled model")
FAST = ("--no-evolve", "--no-plot", "-q")


def _replay(capsys, *argv) -> tuple[int, str, str]:
    torch.set_num_threads(1)
    rc = cli.main(["replay", *map(str, argv)])
    out = capsys.readouterr()
    return rc, out.out, out.err


def _summary(d: Path) -> dict:
    return json.loads((d / "summary.json").read_text())


# ---- the runner is the Twin ----------------------------------------------------------------------------


def test_runner_is_run_segment_over_every_segment():
    """run_twin's arrays, event column and counters are the Twin's own, segment by segment (an evolving
    config low enough to trigger on the sample flight, so events happen)."""
    from mdk_mav.twin.runtime import Twin

    torch.set_num_threads(1)
    cfg = runner.replay_config(config.Config(), gamma=0.95)
    prep = runner.prepare(SAMPLE, cfg)
    run = batch.run_twin(prep.model, prep.cfg, prep.series)
    twin = Twin(checkpoint.load(checkpoint.default_model_path()), prep.cfg)
    # each segment with its extras, as run_twin passes them (the bundled model reads att_target, rates and
    # velocity since 2026-12-23: without E the Twin would predict from the state alone)
    assert prep.model.n_extra and all(s.E is not None for s in prep.series.segments)
    parts = [twin.run_segment(s.t, s.X, s.E) for s in prep.series.segments]
    twin.close()
    for key in ("t", "y_hat", "C", "triggered", "evolved", "ground", "reverted"):
        np.testing.assert_array_equal(getattr(run, key), np.concatenate([p[key] for p in parts]), err_msg=key)
    events = [e for p in parts for e in p["event"].tolist()]
    assert list(run.event) == events and any(e is not None for e in events)
    assert run.counters == twin.counters and run.counters["triggers"] > 0
    assert run.event_times("accepted") == [float(t) for t, e in zip(run.t, events, strict=True)
                                           if e == "accepted"]
    assert run.new_segment.sum() == len(prep.series.segments) and run.new_segment[0]


def test_summary_events_are_the_twins_event_column(tmp_path, capsys):
    rc, _, err = _replay(capsys, SAMPLE, "-o", tmp_path, "--gamma", "0.95", "--no-plot", "-q")
    assert rc == 0, err
    s = _summary(tmp_path)
    prep = runner.prepare(SAMPLE, runner.replay_config(config.Config(), gamma=0.95))
    run = batch.run_twin(prep.model, prep.cfg, prep.series)
    want = [(float(t), e) for t, e in zip(run.t, run.event, strict=True) if e is not None]
    assert [(ev["t"], ev["outcome"]) for ev in s["evolution"]["events"]] == want
    n = {k: sum(1 for _, e in want if e == k) for k in ("accepted", "rolled_back", "reverted")}
    assert n == {k: s["evolution"][k] for k in n}


# ---- -o DIR of another flight ---------------------------------------------------------------------------


def test_outdir_of_another_flight_is_refused_and_force_overwrites(tmp_path, capsys):
    d = tmp_path / "out"
    assert _replay(capsys, SAMPLE, "-o", d, *FAST)[0] == 0
    other = tmp_path / "other_flight.tlog"
    shutil.copyfile(SAMPLE, other)
    rc, out, err = _replay(capsys, other, "-o", d, *FAST)
    lines = [x for x in err.splitlines() if x.strip()]
    assert rc == 2 and len(lines) == 1, err
    assert str(d) in lines[0] and SAMPLE.name in lines[0] and "--force" in lines[0]
    assert _summary(d)["input"] == str(SAMPLE)  # untouched
    assert _replay(capsys, SAMPLE, "-o", d, *FAST)[0] == 0  # the same input again: a rerun
    rc, _, err = _replay(capsys, other, "-o", d, "--force", *FAST)
    assert rc == 0, err
    assert _summary(d)["input"] == str(other)
    assert _replay(capsys, other, "-o", d, *FAST)[0] == 0


# ---- a log that already carries the twin's frames --------------------------------------------------------


def _twin_frames(path: Path) -> list:
    """Independent reader (pymavlink): the twin's NAMED_VALUE_FLOAT / STATUSTEXT in a tlog."""
    return [m for m in mavgen.read_tlog(path) if m.get_srcComponent() == annotate.COMPID_TWIN
            and ((m.get_type() == "NAMED_VALUE_FLOAT" and m.name.startswith("MDK_"))
                 or (m.get_type() == "STATUSTEXT" and m.text.startswith("MDK:")))]


def _cred(path: Path) -> list[tuple[float, float]]:
    return [(round(m._timestamp, 6), m.value) for m in _twin_frames(path)
            if m.get_type() == "NAMED_VALUE_FLOAT" and m.name == "MDK_CRED"]


def test_replaying_a_recording_of_the_twin_keeps_one_twin_series(tmp_path, capsys):
    first = tmp_path / "first"
    assert _replay(capsys, SAMPLE, "-o", first, *FAST)[0] == 0
    # a GCS recording of the twin: the log with the twin's frames in it (what replay --realtime sends)
    rec = tmp_path / "recording.tlog"
    shutil.copyfile(first / "annotated.tlog", rec)
    old = _twin_frames(rec)
    assert len(old) > 100
    second = tmp_path / "second"
    rc, out, err = _replay(capsys, rec, "-o", second, "--no-evolve", "--no-plot")
    assert rc == 0, err
    s = _summary(second)
    assert s["input_twin_frames_dropped"] == len(old)
    assert any(f"already carries {len(old)} twin frames" in w for w in s["warnings"])
    assert f"{len(old)} twin frames of an earlier run dropped" in out
    # one MDK_CRED series, the same as the first replay's (the old one is not doubled or interleaved)
    assert _cred(second / "annotated.tlog") == _cred(first / "annotated.tlog")
    assert len(_twin_frames(second / "annotated.tlog")) == len(old)
    # the vehicle's frames pass through unchanged
    theirs = [bytes(m.get_msgbuf()) for m in mavgen.read_tlog(second / "annotated.tlog")
              if m.get_srcComponent() != annotate.COMPID_TWIN]
    assert theirs == [bytes(m.get_msgbuf()) for m in mavgen.read_tlog(SAMPLE)
                      if m.get_srcComponent() != annotate.COMPID_TWIN]
    assert _summary(first)["input_twin_frames_dropped"] == 0


def _rec(msg, compid: int) -> Record:
    frame = bytes(msg.pack(mavlink2.MAVLink(None, srcSystem=1, srcComponent=compid)))
    return list(annotate.split_records(b"\0" * 8 + frame))[0]


def test_is_twin_frame_by_component_and_name():
    nvf = mavlink2.MAVLink_named_value_float_message
    st = mavlink2.MAVLink_statustext_message
    assert annotate.is_twin_frame(_rec(nvf(1, b"MDK_CRED", 0.5), 191))
    assert annotate.is_twin_frame(_rec(st(4, b"MDK: credibility low C=0.50"), 191))
    assert not annotate.is_twin_frame(_rec(nvf(1, b"MDK_CRED", 0.5), 1))  # not the twin's component
    assert not annotate.is_twin_frame(_rec(nvf(1, b"BATT_T", 0.5), 191))
    assert not annotate.is_twin_frame(_rec(st(4, b"PreArm: check"), 191))
    assert not annotate.is_twin_frame(_rec(mavlink2.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3), 191))
    kept, n = annotate.drop_twin_frames([_rec(nvf(1, b"MDK_ERR", 0.5), 191), _rec(nvf(1, b"X", 0.5), 1)])
    assert n == 1 and len(kept) == 1


# ---- credibility that never came to be -------------------------------------------------------------------


def test_coverage_says_why_c_is_undefined():
    def run(C, ground, lengths):
        n = len(C)
        return SimpleNamespace(t=np.arange(n) * 0.1, C=np.asarray(C, float), ground=np.asarray(ground, bool),
                               segment_lengths=lengths)

    ok = credibility_coverage(run([np.nan] * 5 + [0.9] * 95, [False] * 100, [100]), history=5, window=20)
    assert ok["computed"] and ok["window_full"] and ok["undefined_reason"] is None
    gated = credibility_coverage(run([np.nan] * 100, [True] * 100, [100]), history=5, window=20)
    assert not gated["computed"]
    assert gated["undefined_reason"].startswith("C was never computed: 100 of 100 samples gated as on the")
    short = credibility_coverage(run([np.nan] * 18, [False] * 18, [6, 6, 6]), history=5, window=20)
    assert short["segments_too_short_for_c"] == 3 and short["samples_needed_for_c"] == 7
    assert "3 of 3 segments shorter than the 7 samples C needs" in short["undefined_reason"]
    # C defined, but no stretch of 20 scored samples: the window never fills, so no trigger can happen
    part = credibility_coverage(run([np.nan] * 5 + [0.9] * 25, [False] * 5 + [True] * 10 + [False] * 15,
                                    [30]), history=5, window=20)
    assert part["computed"] and not part["window_full"] and part["longest_scored_run"] == 15
    assert "window was never full" in part["undefined_reason"]
    assert credibility_coverage(run([0.9] * 30, [False] * 30, [30]), 5, 40, evolution=False)[
        "undefined_reason"] is None  # frozen: nothing to trigger, C itself is there


def test_a_flight_all_on_the_ground_says_c_was_never_computed(tmp_path, capsys):
    recs = [(t, mavgen.servo_output_raw(m.time_usec, (1000,) * 4)) if m.get_type() == "SERVO_OUTPUT_RAW"
            else (t, m) for t, m in mavgen.flight_records(duration_s=20.0, rate_hz=50.0)]
    log = mavgen.write_tlog(tmp_path / "idle.tlog", recs)
    rc, out, err = _replay(capsys, log, "-o", tmp_path / "o", "--no-plot")
    assert rc == 0, err
    s = _summary(tmp_path / "o")
    c = s["credibility"]
    assert c["computed"] is False and c["defined_samples"] == 0 and c["ground_samples"] == s["samples"]
    assert c["undefined_reason"].startswith(f"C was never computed: {s['samples']} of {s['samples']} samples "
                                            "gated as on the ground")
    assert f"credibility: C was never computed: {s['samples']} of" in out
    # nothing airborne: the RMSE table is not scored either (scored = airborne samples only)
    assert s["scored_samples"] == 0 and s["airborne_samples"] == 0
    assert s["excluded"]["by_reason"]["idle"] == s["samples"]
