"""training/response.py: the mixer's differentials (hand-checked) and the motor-response check on the bundled
model, which `train` reports (a model trained on closed-loop flights can learn its motors with the wrong
sign)."""

from __future__ import annotations

import numpy as np
import pytest

from mdk_mav import geometry
from mdk_mav.training import response


def test_directions_are_the_mixer_factors_for_quad_x_and_plus():
    d = response.directions(geometry.geometry(1, 1))  # QUAD/X: 1 front-right, 2 rear-left, 3 front-left, ...
    np.testing.assert_allclose(d["roll"], [-1, 1, 1, -1], atol=1e-12)  # the left motors up rolls right
    np.testing.assert_allclose(d["pitch"], [1, -1, 1, -1], atol=1e-12)  # the front motors up: nose up
    d = response.directions(geometry.geometry(1, 0))  # QUAD/+: 1 right, 2 left, 3 front, 4 back
    np.testing.assert_allclose(d["roll"], [-1, 1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(d["pitch"], [0, 0, 1, -1], atol=1e-12)


def test_the_line_says_when_the_sign_is_wrong():
    ok = {"roll": {"right_sign": 1.0}, "pitch": {"right_sign": 0.999}, "windows": 10, "ok": True}
    bad = {"roll": {"right_sign": 0.02}, "pitch": {"right_sign": 0.0}, "windows": 10, "ok": False}
    assert response.response_line(ok).startswith("motor response: ") and "roll 100 %, pitch 100 %" in \
        response.response_line(ok)
    assert response.response_line(bad).startswith("warning: motor response") and "roll 2 %" in \
        response.response_line(bad)
    assert response.response_line(None) is None


def test_the_bundled_model_responds_as_the_vehicle_does_and_a_flipped_mixer_does_not():
    from pathlib import Path

    from mdk_mav.config import Config
    from mdk_mav.credibility.thrust import frame_geometry
    from mdk_mav.model import checkpoint
    from mdk_mav.state.logs import assemble_log
    from mdk_mav.training.data import airborne_parts

    model = checkpoint.load(checkpoint.default_model_path())
    cfg = Config().replace("state", rate_hz=float(model.meta["rate_hz"]))
    tlog = Path(__file__).resolve().parents[1] / "tlogs" / "val_nominal.tlog"
    parts, _ = airborne_parts(assemble_log(tlog, cfg.state), cfg)
    p = max(parts, key=lambda p: len(p.X))
    X = np.hstack([p.X, p.E])
    geom = frame_geometry(model.meta.get("frame"), model.n_motors)
    r = response.motor_response(model, X, geom, max_windows=500)
    assert r["ok"] and r["windows"] == 500 and r["roll"]["right_sign"] > 0.95
    assert model.meta["motor_response"]["ok"]  # what train stored when it made the bundled model
    # the same check with the motors numbered backwards (a wrong motor_channels map): the differentials
    # now push the wrong motors, and the check says so
    flipped = geometry.FrameGeometry(geom.frame_class, geom.frame_type, tuple(reversed(geom.motors)))
    assert not response.motor_response(model, X, flipped, max_windows=500)["ok"]


@pytest.mark.parametrize("kind", ["persistence", "constvel"])
def test_no_verdict_for_the_kinematic_baselines(kind):
    from mdk_mav.config import ModelConfig
    from mdk_mav.model import checkpoint

    m = checkpoint.build(ModelConfig(kind=kind))
    assert response.motor_response(m, np.zeros((10, 10)), geometry.geometry(1, 1)) is None
