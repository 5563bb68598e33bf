"""Smoke test of bench/paper.py --quick on short generated flights: the report is written, with every table
and only finite numbers where numbers are expected. (Speed and the real numbers are the bench's job.)"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

torch = pytest.importorskip("torch")
KINDS = "mdk,koopman,dmdc,persistence,constvel"


def _flights(d: Path) -> None:
    import mavgen

    # smooth synthetic flights; the "fault" one is another flight whose sidecar declares an onset
    mavgen.sample_flight(d / "train_nominal.tlog", duration_s=18.0, rate_hz=20.0, seed=1)
    mavgen.sample_flight(d / "val_nominal.tlog", duration_s=16.0, rate_hz=20.0, seed=2)
    mavgen.sample_flight(d / "fault_synth.tlog", duration_s=16.0, rate_hz=20.0, seed=3)
    (d / "fault_synth.json").write_text(json.dumps({"fault": {"kind": "synthetic", "onset_s": 8.0}}))


def test_quick_report(tmp_path):
    import paper

    torch.set_num_threads(1)
    tl = tmp_path / "tlogs"
    tl.mkdir()
    _flights(tl)
    out = tmp_path / "docs" / "RESULTS.md"
    rc = paper.main(["--tlogs", str(tl), "--out", str(out), "--quick", "--jobs", "1", "--no-progress",
                     "--cache", str(tmp_path / "cache"), "--kinds", KINDS])
    assert rc == 0
    md = out.read_text()
    for head in ("## Table 3", "## Table 2", "## Fig. 5", "## Fig. 8", "## 0.5 s horizon",
                 "## Credibility as an operator sees it", "## Compared with the paper"):
        assert head in md, head
    for name in ("fig5_evolution_windows.png", "fig8_gamma_window.png", "fig4_mdk_vs_koopman.png",
                 "credibility_faults.png"):
        p = out.parent / "figures" / name
        assert p.is_file() and p.stat().st_size > 5000, name
    # Table 3 rows: one per model, every RMSE cell a finite number
    t3 = md.split("## Table 3")[1].split("\n## ")[0]
    rows = [r for r in t3.splitlines() if r.startswith("| ") and not r.startswith("| model")]
    assert len(rows) == len(KINDS.split(","))
    for r in rows:
        cells = [c.strip() for c in r.strip("|").split("|")]
        for c in cells[2:10]:
            v = float(c.split("±")[0])
            assert 0.0 < v < 100.0, (r, c)
    # horizon table: persistence and MDK present with finite numbers
    hz = md.split("## 0.5 s horizon")[1].split("\n## ")[0]
    for label in ("| MDK |", "| persistence |"):
        row = next(r for r in hz.splitlines() if r.startswith(label))
        nums = [float(c.split("±")[0]) for c in row.strip("|").split("|")[1:]]
        assert all(0.0 < v < 100.0 for v in nums), row
    assert "nan" not in md.lower()
    assert re.search(r"\| fault_synth \| 8\.0 s \|", md)
    # a rerun reuses the cached models and twin runs (same numbers)
    out2 = tmp_path / "again" / "RESULTS.md"
    assert paper.main(["--tlogs", str(tl), "--out", str(out2), "--quick", "--jobs", "1", "--no-progress",
                       "--cache", str(tmp_path / "cache"),
                       "--kinds", KINDS]) == 0
    strip = lambda s: s.split("## Data")[1]  # noqa: E731 - the header holds the wall times
    assert strip(out2.read_text()) == strip(md)


def test_missing_flight_is_one_line(tmp_path, capsys):
    import paper

    assert paper.main(["--tlogs", str(tmp_path), "--out", str(tmp_path / "R.md"), "--quick", "--jobs", "1",
                       "--cache", str(tmp_path / "c")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "train_nominal.tlog" in err[0]


def test_pure_helpers():
    import numpy as np
    import paper

    assert paper.mean_std([1.0, 3.0]) == (2.0, pytest.approx(np.sqrt(2.0)), 2)
    assert paper.mean_std([0.5]) == (0.5, 0.0, 1)
    # two flights: residual sums 4 (n=1) and 0 (n=3) over one channel -> sqrt(4 / 4) = 1
    assert paper.pooled_rmse(np.array([4.0]), 4) == 1.0
    assert paper.scored_mask([3, 2], 2).tolist() == [False, False, True, False, False]
    assert paper.rollout_starts(10, 2, 3, 2).tolist() == [2, 4, 6]
