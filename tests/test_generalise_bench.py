"""bench/generalise.py's pure parts: config overrides, the per-family summary (ratios to the better
baseline, targets met per seed) and the table. The real numbers are the bench's job (docs/RESULTS.md)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

import generalise as gen  # noqa: E402

from mdk_mav import config  # noqa: E402
from mdk_mav.errors import ConfigError  # noqa: E402


def test_set_overrides_are_validated_like_the_config_file():
    cfg = gen.apply_sets(config.load(None), ["model.formulation=absolute", "train.epochs=7"])
    assert cfg.model.formulation == "absolute" and cfg.train.epochs == 7
    with pytest.raises(ConfigError, match="formulation"):
        gen.apply_sets(config.load(None), ["model.formulation=nonsense"])
    with pytest.raises(ConfigError, match="section.key=value"):
        gen.apply_sets(config.load(None), ["epochs=7"])


def _run(m1, p1, c1, mh, ph, ch, c_ok):
    return {"n": 100, "rate_hz": 20.0, "one": {"model": m1, "persistence": p1, "constvel": c1},
            "roll": {"model": mh, "persistence": ph, "constvel": ch}, "c_ok": c_ok}


def test_summary_ratios_to_the_better_baseline_and_targets_per_seed():
    runs = [_run(0.08, 0.10, 0.20, 0.30, 0.50, 0.40, 0.99),  # ratios 0.8 (met), 0.75 (missed), C met
            _run(0.09, 0.10, 0.20, 0.20, 0.50, 0.40, 0.90)]  # ratios 0.9 (missed), 0.5 (met), C missed
    (row,) = gen.summarise({"fam": runs})
    assert row["one"]["ratio"] == pytest.approx((0.85, 0.05))
    assert row["roll"]["ratio"] == pytest.approx((0.625, 0.125))
    assert row["one"]["met"] == 1 and row["roll"]["met"] == 1 and row["c_met"] == 1
    assert row["one"]["model"] == pytest.approx((0.085, 0.005))
    table = gen.markdown([row], "head")
    assert "| fam | 100 (20 Hz) | 0.0850 ± 0.0050 |" in table
    assert "0.85 ± 0.05 met 1/2 seeds" in table and "94.5 % ± 4.5 met 1/2 seeds" in table


def test_section_replaces_only_the_text_between_its_markers(tmp_path):
    md = tmp_path / "RESULTS.md"
    md.write_text("# top\n\nkeep me\n")
    gen.put_section(md, "table 1")
    assert md.read_text().startswith("# top\n\nkeep me\n\n" + gen.BEGIN) and "table 1" in md.read_text()
    md.write_text(md.read_text() + "\n## after\nkeep me too\n")
    gen.put_section(md, "table 2")
    text = md.read_text()
    assert "table 1" not in text and "table 2" in text and text.endswith("## after\nkeep me too\n")
