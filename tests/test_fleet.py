"""`mdk-mav replay DIR` as a fleet: real tlogs (the project's simulated sample flight, twice under one stem
in two directories, and a copy cut mid-frame), a garbage file and one cut too short to fly, through the
bundled model on real worker processes; every output read back with independent readers (csv, json, PNG
signature). --jobs 2 must give the rows of --jobs 1."""

from __future__ import annotations

import contextlib
import csv
import io
import json
from pathlib import Path

import numpy as np
import pytest

from mdk_mav import cli
from mdk_mav.offline import fleet, fleet_rows

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "tlogs" / "sample_short.tlog"
MODEL = ROOT / "mdk_mav" / "data" / "default_model.pt"

pytestmark = pytest.mark.skipif(not (SAMPLE.is_file() and MODEL.is_file()),
                                reason="needs tlogs/sample_short.tlog and the bundled model")

VOLATILE = ("wall_s", "cpu_s", "outdir", "rank")  # timings, and where the run wrote


def _cli(*argv) -> tuple[int, str, str]:
    o, e = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(o), contextlib.redirect_stderr(e):
        rc = cli.main(["replay", *map(str, argv)])
    return rc, o.getvalue(), e.getvalue()


@pytest.fixture(scope="module")
def fleet_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("fleet_in")
    data = SAMPLE.read_bytes()
    for sub in ("a", "b"):
        (d / sub).mkdir()
        (d / sub / "sample_short.tlog").write_bytes(data)
    (d / "cut_tail.tlog").write_bytes(data[:40_001])  # ~12 s of flight, the last frame cut in half
    (d / "cut_short.tlog").write_bytes(data[:4_000])  # shorter than the model's history
    (d / "garbage.tlog").write_bytes(np.random.default_rng(5).bytes(5_000))  # seeded: one error text
    (d / "notes.txt").write_text("not a log: a directory walk skips it")
    return d


@pytest.fixture(scope="module")
def run1(fleet_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("fleet_j1")
    rc, so, se = _cli(fleet_dir, "-o", out, "--jobs", "1")
    return rc, so, se, out


@pytest.fixture(scope="module")
def run2(fleet_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("fleet_j2")
    rc, so, se = _cli(fleet_dir, "-o", out, "--jobs", "2", "--no-plot")
    return rc, so, se, out


def _rows(out: Path) -> dict[str, dict]:
    return {r["name"]: r for r in fleet.read_jsonl(out / "fleet.jsonl")}


def test_fleet_rows_for_every_file_failures_with_their_error(run1):
    rc, so, se, out = run1
    assert rc == 0, se
    rows = _rows(out)
    assert set(rows) == {"a__sample_short", "b__sample_short", "cut_tail", "cut_short", "garbage"}
    ok = {n for n, r in rows.items() if r["status"] == "ok"}
    assert ok == {"a__sample_short", "b__sample_short", "cut_tail"}
    # random bytes hold stray MAVLink start bytes: which of the two refusals comes depends on the bytes
    assert any(m in rows["garbage"]["error"] for m in ("not a telemetry log", "no MAVLink vehicle found"))
    assert "no segment longer than the model's history" in rows["cut_short"]["error"]
    for r in rows.values():
        assert r["status"] == "ok" or ("\n" not in r["error"] and r["error"].startswith(str(r["file"])))
    full = rows["a__sample_short"]
    assert full["format"] == "tlog" and full["sysid"] == 1 and full["frame"] == "quad"
    assert 59 < full["duration_s"] < 61 and 0 < full["airborne_s"] <= full["duration_s"]
    assert full["excluded_samples"] == sum(full["excluded"].values()) > 0  # the ground at take-off/landing
    summary = json.loads((out / "a__sample_short" / "summary.json").read_text())
    assert full["excluded"] == {k: v for k, v in summary["excluded"]["by_reason"].items() if v}
    assert full["airborne_s"] == pytest.approx(summary["airborne_samples"] / summary["rate_hz"])
    assert full["min_c"] == pytest.approx(summary["credibility"]["min"])
    assert full["below_gamma_s"] == pytest.approx(summary["evolution"]["time_below_gamma_s"])
    assert full["evolutions"] == summary["evolution"]["accepted"]
    assert rows["cut_tail"]["duration_s"] < 20
    # one line per flight on stdout, then the fleet line; no per-flight log lines from the workers
    lines = so.strip().splitlines()
    assert len(lines) == 6 and lines[-1].startswith("fleet: 5 of 5 files, 3 replayed, 2 failed")
    assert sum("FAILED" in x for x in lines) == 2
    assert "replay_warning" not in se
    assert not (out / "garbage").exists() and not (out / "cut_short").exists()  # no empty directories


def test_fleet_warnings_are_what_the_operator_receives(run1):
    """The WARNING count is the alert policy's STATUSTEXTs in annotated.tlog, decoded independently."""
    import mavgen

    from mdk_mav.sinks.annotate import COMPID_TWIN

    _, _, _, out = run1
    for name, row in _rows(out).items():
        if row["status"] != "ok":
            continue
        sent = [m for m in mavgen.read_tlog(out / name / "annotated.tlog")
                if m.get_type() == "STATUSTEXT" and m.get_srcComponent() == COMPID_TWIN]
        assert row["warnings"] == sum(1 for m in sent if m.severity == 4), name  # MAV_SEVERITY_WARNING
        assert row["criticals"] == sum(1 for m in sent if m.severity == 2), name  # MAV_SEVERITY_CRITICAL


def test_fleet_tables_sorted_worst_first(run1):
    _, _, _, out = run1
    with open(out / "fleet.csv", newline="") as f:
        table = list(csv.DictReader(f))
    assert [r["rank"] for r in table] == [str(i) for i in range(1, 6)]
    assert [r["status"] for r in table][-2:] == ["error", "error"]  # no verdict: last
    keys = [fleet_rows.worst_key(r) for r in fleet_rows.ranked(list(_rows(out).values()))]
    assert keys == sorted(keys)
    assert [r["name"] for r in table] == [r["name"] for r in fleet_rows.ranked(list(_rows(out).values()))]
    md = (out / "fleet.md").read_text()
    assert md.count("**failed**") == 2 and "[a__sample_short](a__sample_short/report.png)" in md
    assert (out / "fleet.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "a__sample_short" / "report.png").is_file()
    assert (out / "a__sample_short" / "annotated.tlog").is_file()


def test_jobs_2_gives_the_rows_of_jobs_1(run1, run2):
    rc, _, se, out2 = run2
    assert rc == 0, se
    r1, r2 = _rows(run1[3]), _rows(out2)
    assert set(r1) == set(r2)
    for name in r1:
        a = {k: v for k, v in r1[name].items() if k not in VOLATILE}
        b = {k: v for k, v in r2[name].items() if k not in VOLATILE}
        assert a == b, name
    # the same flight under two names: the same figures
    same = ("min_c", "below_gamma_s", "warnings", "evolutions", "excluded_samples")
    assert [r1["a__sample_short"][k] for k in same] == [r1["b__sample_short"][k] for k in same]
    assert not (out2 / "fleet.png").exists() and not (out2 / "a__sample_short" / "report.png").exists()


def test_resume_skips_finished_flights_and_retries_failures(run1, tmp_path):
    _, _, _, out = run1
    stamp = (out / "a__sample_short" / "summary.json").stat().st_mtime_ns
    fleet_in = Path(json.loads((out / "a__sample_short" / "summary.json").read_text())["input"]).parents[1]
    rc, so, se = _cli(fleet_in, "-o", out, "--resume")
    assert rc == 0, se
    assert so.count("(resumed)") == 3 and so.count("FAILED") == 2
    assert (out / "a__sample_short" / "summary.json").stat().st_mtime_ns == stamp
    assert len(fleet.read_jsonl(out / "fleet.jsonl")) == 5


def test_all_failed_is_exit_2_with_the_table(tmp_path):
    d = tmp_path / "in"
    d.mkdir()
    (d / "x.tlog").write_bytes(b"\0" * 3000)
    (d / "y.bin").write_bytes(b"hello, not a dataflash log" * 100)
    out = tmp_path / "out"
    rc, so, se = _cli(d, "-o", out)
    assert rc == 2
    assert se.strip().splitlines()[-1].startswith("mdk-mav: error: none of the 2 files could be replayed")
    rows = _rows(out)
    assert set(rows) == {"x", "y"} and all(r["status"] == "error" for r in rows.values())
    assert "Traceback" not in se
    assert (out / "fleet.md").read_text().count("**failed**") == 2


def test_fleet_refusals_are_one_line(tmp_path, fleet_dir):
    rc, _, se = _cli(fleet_dir, "--realtime")
    assert rc == 2 and "--realtime streams one log" in se
    rc, _, se = _cli(fleet_dir, tmp_path / "missing.tlog", "-o", tmp_path / "o")
    assert rc == 2 and "missing.tlog: no such file or directory" in se
    rc, _, se = _cli(fleet_dir, "-o", tmp_path / "o", "--jobs", "0")
    assert rc == 2 and "--jobs 0" in se
    rc, _, se = _cli(fleet_dir, "-o", tmp_path / "o", "--flight-timeout", "0")
    assert rc == 2 and "--flight-timeout 0" in se


def test_a_flight_over_its_time_limit_is_a_row(tmp_path, fleet_dir):
    """A flight that does not finish within --flight-timeout is its row, not a stalled worker."""
    out = tmp_path / "out"
    rc, _, se = _cli(fleet_dir / "a", "-o", out, "--flight-timeout", "0.05", "--no-plot")
    assert rc == 2 and "Traceback" not in se
    (row,) = _rows(out).values()
    assert row["status"] == "error" and "timed out after 0.05 s" in row["error"]


# ---- the pure parts, hand-checked -----------------------------------------------------------------------


def test_flight_names_unique_and_stable():
    paths = [Path("/d/x/a.tlog"), Path("/d/y/a.tlog"), Path("/d/y/b.bin"), Path("/d/y/b.BIN"),
             Path("/e/x/a.tlog"), Path("/d/c.ulg")]
    names = fleet.flight_names(paths)
    assert names == ["d__x__a", "y__a", "b_bin", "b_BIN-2", "e__x__a", "c"]
    assert len({n.lower() for n in names}) == len(names)
    assert fleet.flight_names(paths) == names
    assert fleet.flight_names([Path("/q/r/s.tlog")]) == ["s"]


def _ok(name, share, warnings, criticals, min_c):
    return {"status": "ok", "name": name, "below_share": share, "warnings": warnings, "criticals": criticals,
            "min_c": min_c}


def test_worst_key_order():
    rows = [_ok("calm", 0.0, 0, 0, 0.95), {"status": "error", "name": "bad"}, _ok("mostly", 0.9, 1, 0, 0.5),
            _ok("nverdict", 0.0, 0, 0, None), _ok("low", 0.3, 1, 1, 0.5), _ok("lower", 0.3, 1, 1, 0.4),
            _ok("loud", 0.3, 3, 1, 0.85), _ok("dip", 0.0, 0, 0, 0.7)]
    assert [r["name"] for r in fleet_rows.ranked(rows)] == ["mostly", "loud", "lower", "low", "dip", "calm",
                                                             "nverdict", "bad"]
    assert [r["rank"] for r in fleet_rows.ranked(rows)] == list(range(1, 9))


def test_excluded_counts_by_reason():
    assert fleet_rows.excluded_counts({"credibility": {"ground_samples": 7}}) == {"ground": 7}
    summary = {"excluded": {"by_reason": {"idle": 3, "near_ground": 2, "tipped": 0}, "airborne": 90},
               "credibility": {"ground_samples": 5}}
    assert fleet_rows.excluded_counts(summary) == {"idle": 3, "near_ground": 2}
    assert fleet_rows.excluded_counts({"excluded": {"by_reason": {}}}) == {}
    assert fleet_rows.one_line("a\n  b\tc") == "a b c"
