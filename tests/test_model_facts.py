"""Model facts travel with the model (its credibility signature wins over config), one gamma, and the
per-sample record declared once (mdk_mav/record.py): the csv, the GCS names and the run columns derive
from it."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from mdk_mav import config, record
from mdk_mav.config import Config
from mdk_mav.credibility.scales import SIGNATURE_KEYS, settle, signature
from mdk_mav.errors import ConfigError
from mdk_mav.model import checkpoint
from mdk_mav.sinks import gcs, report


@pytest.fixture(scope="module")
def bundled():
    return checkpoint.load(checkpoint.default_model_path())


def _calibrated(model, **sig):
    m = copy.deepcopy(model)
    s = signature(Config().credibility)
    s.update(sig)
    m.meta["calibration"] = {"scales": {"error_scale": 1.0, "seq_scale": 1.0, "horizon_scale": 1.0},
                             "signature": s}
    return m


def test_the_models_signature_wins_over_a_default_config(bundled):
    m = _calibrated(bundled, window=60, alpha=0.6)
    cfg = settle(m, Config())
    assert cfg.credibility.window == 60 and cfg.credibility.alpha == 0.6
    assert signature(cfg.credibility) == m.meta["calibration"]["signature"]
    assert settle(bundled, Config()) == Config()  # an uncalibrated model: the config as it is


def test_a_config_that_contradicts_the_model_is_one_line(bundled):
    m = _calibrated(bundled, window=60)
    with pytest.raises(ConfigError, match=r"credibility.window 100: the model was calibrated with 60"):
        settle(m, Config().replace("credibility", window=100))
    assert settle(m, Config().replace("credibility", window=60)).credibility.window == 60
    # the paper preset does not use calibrated scales: its own keys apply
    paper = config.load(None, preset="paper")
    assert settle(m, paper) == paper


def test_the_twin_runs_with_the_models_facts(bundled):
    from mdk_mav.twin.runtime import Twin

    twin = Twin(_calibrated(bundled, window=50), Config())
    assert twin.window == 50


def test_one_gamma_the_old_key_says_where_it_went(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("gcs:\n  alert_threshold: 0.8\n")
    with pytest.raises(ConfigError, match=r"gcs.alert_threshold: the alert threshold is evolution.gamma"):
        config.load(p)
    from mdk_mav.twin.alerts import AlertPolicy

    pol = AlertPolicy(Config().replace("evolution", gamma=0.7))
    assert pol.threshold == 0.7
    assert pol.update(0.0, 0.75) == [] and pol.update(5.0, 0.75) == []  # above 0.7: no WARNING
    assert pol.update(6.0, 0.6) == [] and pol.update(8.0, 0.6)[0][0] == gcs.WARNING


def test_signature_keys_are_credibility_keys():
    assert set(SIGNATURE_KEYS) <= {f for f in vars(Config().credibility)}


def test_the_record_is_the_one_declaration():
    names = [f.name for f in record.FIELDS]
    assert len(names) == len(set(names))
    assert gcs.NAMES == ("MDK_CRED", "MDK_ERR", "MDK_SEQ", "MDK_EVO", "MDK_LAT", "MDK_ERRH", "MDK_ENV",
                         "MDK_ALRM", "MDK_BIAS", "MDK_EVT")
    assert all(len(n) <= gcs.NAME_LEN for n in gcs.NAMES)
    cols = report.csv_columns(4)
    assert cols[:13] == ["t", "C", "Error", "S", "triggered", "evolved", "Error_H", "reverted", "ground",
                         "out_of_envelope", "envelope_features", "alarm", "cusum"]
    assert cols[13:19] == ["thrust_alarm", "thrust", "event_alarm", "event", "finding_kind", "finding"]
    assert cols[19:21] == ["m1_pred", "m1_true"] and len(cols) == 19 + 20
    r = record.StepResult(t=1.0, C=0.5)
    assert r.alerts is None and r.y_hat is None  # every field exists, missing = None
    cols = record.columns(3, 10, {"horizon": False, "combined": False, "cusum": False})
    assert "error_h" not in cols and "alarm" not in cols and "y_pred_next" not in cols
    record.store(cols, 1, r)
    assert cols["C"][1] == 0.5 and np.isnan(cols["C"][0])


def test_a_new_field_reaches_the_csv_and_the_gcs_from_its_declaration(monkeypatch):
    """Adding a signal is one Field: the csv writer and the GCS encoder pick it up."""
    extra = record.Field("bias", "float", "a test signal", csv=("Bias",), gcs="MDK_BIAS")
    fields = record.FIELDS[:4] + (extra,) + record.FIELDS[4:]
    monkeypatch.setattr(record, "FIELDS", fields)
    import importlib

    g = importlib.reload(gcs)
    rep = importlib.reload(report)
    try:
        assert "Bias" in rep.csv_columns(4) and "MDK_BIAS" in g.NAMES
        assert ("MDK_BIAS", 2.0) in g.values(type("R", (), {"bias": 2.0})())
    finally:
        monkeypatch.undo()
        importlib.reload(gcs)
        importlib.reload(report)
