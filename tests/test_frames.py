"""Frames with 4 to 8 motors: the state is N motors + the six pose channels (mdk_mav.layout).

Hexa and octa flights (real pymavlink tlogs with N SERVO_OUTPUT_RAW channels) train and replay end to end
through the CLI; every model kind builds for N and its numpy fast path agrees with torch; credibility,
the ground gate, the report and the checkpoints follow N; a model for another frame refuses the data with
one line naming the fix - in replay, train, the runner and the daemon's stage. The bundled quad model is
untouched (tests/test_checkpoint.py pins its predictions bit for bit)."""

from __future__ import annotations

import csv
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from mdk_mav import cli, config, layout
from mdk_mav.errors import CheckpointError
from mdk_mav.model import checkpoint
from mdk_mav.state.series import Sample, Segment, StateSeries
from mdk_mav.training.fit import fit

sys.path.insert(0, str(Path(__file__).resolve().parent))
import mavgen  # noqa: E402

torch.set_num_threads(1)

SMALL = {"taus": [1, 5], "lengths": [3, 3], "latent": 8, "hidden": 16, "rnn_window": 6}
KINDS = ("mdk", "koopman", "lstm", "gru", "bilstm", "bigru", "dmdc", "persistence", "constvel")
MAV_TYPE = {4: mavgen.mav.MAV_TYPE_QUADROTOR, 6: mavgen.mav.MAV_TYPE_HEXAROTOR,
            8: mavgen.mav.MAV_TYPE_OCTOROTOR}


def synth(n_motors: int, n: int = 400, seed: int = 0, dt: float = 0.02) -> np.ndarray:
    """A motor-driven linear 'vehicle' with N motors: attitude follows motor differences, velocity the
    attitude and the collective thrust (states in mdk_mav.layout order)."""
    rng = np.random.default_rng(seed)
    k = np.arange(n)
    m = 0.5 + 0.05 * np.stack([np.sin(0.03 * k + p) for p in rng.uniform(0, 6, n_motors)], axis=1)
    X = np.zeros((n, layout.state_dim(n_motors)))
    att, vel, pos = np.zeros(3), np.zeros(3), np.zeros(3)
    h = n_motors // 2
    for i in range(n):
        X[i, :n_motors] = m[i]
        X[i, layout.position(n_motors)] = pos
        X[i, layout.attitude(n_motors)] = att
        d = m[i] - m[i].mean()
        att = 0.97 * att + 0.3 * np.array([d[:h].sum() - d[h:].sum(), d[::2].sum() - d[1::2].sum(), d[0]])
        vel = 0.99 * vel + np.array([att[1], -att[0], 4.0 * (m[i].mean() - 0.5)]) * 2.0 * dt
        pos = pos + vel * dt
    X[:, n_motors:] += 1e-4 * rng.standard_normal((n, 6))
    return X


def with_extras(X: np.ndarray, n_motors: int, dt: float = 0.02) -> np.ndarray:
    """States + the 12 contract extras (layout.EXTRA_FIELDS) a flight log carries: an attitude setpoint a
    little ahead of the attitude, body rates and velocity from the state's steps, the rate setpoint."""
    att, pos = X[:, layout.attitude(n_motors)], X[:, layout.position(n_motors)]
    rates = np.gradient(att, dt, axis=0)
    E = np.hstack([att + 0.3 * rates * dt * 5, rates, 1.1 * rates, np.gradient(pos, dt, axis=0)])
    return np.hstack([X, E])


def frame_tlog(path: Path, n_motors: int, duration_s: float = 20.0) -> Path:
    """mavgen's sample flight with the frame's MAV_TYPE and N servo channels (the first four as mavgen
    writes them, the others phase-shifted copies)."""
    out = []
    for t, msg in mavgen.flight_records(duration_s, vehicle_type=MAV_TYPE[n_motors]):
        if msg.get_type() == "SERVO_OUTPUT_RAW":
            base = [getattr(msg, f"servo{i}_raw") for i in range(1, 5)]
            pwm = [base[i % 4] + (40 * (i // 4) if i % 2 else -40 * (i // 4)) for i in range(n_motors)]
            msg = mavgen.servo_output_raw(msg.time_usec, pwm)
        out.append((t, msg))
    return mavgen.write_tlog(path, out)


def frame_config(tmp_path: Path, n_motors: int) -> Path:
    p = tmp_path / f"frame{n_motors}.yaml"
    p.write_text(yaml.safe_dump({
        "state": {"motor_channels": list(range(1, n_motors + 1))},
        "model": dict(SMALL),
        "train": {"epochs": 1, "threads": 1, "batch_size": 128},
    }))
    return p


def _cli(capsys, *argv) -> tuple[int, str, str]:
    rc = cli.main([str(a) for a in argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


def fitted(kind: str, n_motors: int, segs=None, **mc):
    f = checkpoint.build(config.ModelConfig(kind=kind, **{**SMALL, **mc}), n_motors)
    tcfg = config.TrainConfig(epochs=1, batch_size=128, threads=1, patience=1)
    fit(f, segs or [synth(n_motors, 300, seed=s) for s in range(2)], None, tcfg, progress=False, rate_hz=50.0)
    return f


# ---- the layout -------------------------------------------------------------------------------------------


def test_layout_is_motors_then_pose():
    assert layout.state_fields(4) == ("m1", "m2", "m3", "m4", "x", "y", "z", "roll", "pitch", "yaw")
    assert layout.state_fields(6)[:7] == ("m1", "m2", "m3", "m4", "m5", "m6", "x")
    assert layout.state_dim(8) == 14 and layout.n_motors_of(12) == 6
    assert layout.pose(6) == slice(6, 12) and layout.position(8) == slice(8, 11)
    assert layout.attitude(6) == slice(9, 12) and layout.motors(6) == slice(0, 6)
    assert layout.index("yaw", 8) == 13
    for bad in (3, 9, 4.5):
        with pytest.raises(ValueError):
            layout.check_n_motors(bad)
    from mdk_mav import MOTORS, POSE, STATE_FIELDS  # the quad names every older caller uses
    assert STATE_FIELDS == layout.state_fields(4) and POSE == slice(4, 10) and MOTORS == slice(0, 4)


def test_config_motor_channels_four_to_eight_distinct():
    for ch in ([1, 2, 3, 4], [1, 2, 3, 4, 5, 6], [9, 10, 11, 12, 13, 14, 15, 16]):
        assert config.from_dict({"state": {"motor_channels": ch}}).state.motor_channels == ch
    for ch in ([1, 2, 3], list(range(1, 10)), [1, 2, 3, 3], [0, 1, 2, 3], [1, 2, 3, 17]):
        with pytest.raises(config.ConfigError, match="state.motor_channels: need 4 to 8 distinct"):
            config.from_dict({"state": {"motor_channels": ch}})


# ---- models -------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", KINDS)
def test_every_kind_builds_fits_and_saves_for_six_motors(kind, tmp_path):
    f = fitted(kind, 6)
    assert f.n_motors == 6 and f.dim == 12 and f.state_mean.shape == (12,)
    X = synth(6, 200, seed=5)
    Y = f.predict(X)
    assert Y.shape == (200, 12) and np.isfinite(Y[f.history :]).all()
    R = f.rollout(X, [f.history - 1, 50], 5)
    assert R.shape == (2, 5, 12) and np.isfinite(R).all()
    # the per-sample path (the numpy kernel where the model has one) is the batch path
    W = X[60 - f.history : 60]
    assert np.allclose(f.predict_one(W), Y[60], rtol=1e-5, atol=1e-7)
    with pytest.raises(ValueError, match="12"):
        f.predict(synth(4, 50))
    g = checkpoint.load(checkpoint.save(f, tmp_path / "m.pt"))
    assert g.n_motors == 6 and g.kind == kind
    assert np.array_equal(g.predict(X), Y, equal_nan=True)


@pytest.mark.parametrize("kind", ("mdk", "dmdc"))
@pytest.mark.parametrize("extras", ("default", "none"))
def test_numpy_kernel_is_torch_for_eight_motors(kind, extras):
    """The kernel re-implements the relative frame by hand: with 8 motors the pose sits at 8..13, and with
    the default extras (att_target, rates, velocity) the extras' frame sits at 14.. of the model's rows.
    "none": the paper's 10-D-style input (extras []) in the relative formulation, what this was written for.
    The kernel takes the model's rows (Forecaster.check_states), as predict_one hands them."""
    mc = {} if extras == "default" else {"extras": [], "formulation": "relative"}
    segs = [with_extras(synth(8, 300, seed=s), 8) for s in range(2)]
    f = fitted(kind, 8, segs, **mc)
    assert f.n_extra == (9 if extras == "default" else 0)
    kernel = f.numpy_kernel()
    assert kernel is not None
    X = synth(8, 120, seed=3)
    X[:, layout.index("yaw", 8)] += np.linspace(0, 3 * math.pi, 120)  # turning: the heading frame matters
    # with the extras recorded, and without them (a log lacking them: NaN, read as their training mean)
    for rows in (f.check_states(with_extras(X, 8)), f.check_states(X)):
        Y = f.predict(rows)
        assert np.isfinite(Y[f.history :]).all()
        for k in (f.history, 70, 119):
            # float64 kernel vs the float32 torch network: equal to float32 precision
            assert np.allclose(kernel.predict_one(rows[k - f.history : k]), Y[k], rtol=1e-5, atol=1e-6)
            assert np.allclose(f.predict_one(rows[k - f.history : k]), Y[k], rtol=1e-5, atol=1e-6)


def test_yaw_z_score_is_the_circular_spread_for_every_frame():
    """normalize() scales yaw by its spread on the circle, not by the std of the unwrapped angle (whole turns
    would hide any yaw error): for 6 and 8 motors too (it read column 9, the quad's yaw, until 2026-12-23)."""
    stds = {}
    for n in (4, 6, 8):
        f = checkpoint.build(config.ModelConfig(kind="persistence"), n)
        X = synth(n, 300)
        yaw = layout.index("yaw", n)
        X[:, yaw] = np.linspace(0, 20 * math.pi, 300)  # ten steady turns: unwrapped std 18 rad
        f.fit_normalization([X])
        s = f.state_std.numpy()
        c = np.arctan2(np.mean(np.sin(X[:, yaw])), np.mean(np.cos(X[:, yaw])))
        assert s[yaw] == pytest.approx(np.std(np.arctan2(np.sin(X[:, yaw] - c), np.cos(X[:, yaw] - c))))
        assert s[yaw] < 2.0  # uniform on the circle: pi / sqrt(3) = 1.81
        np.testing.assert_allclose(s[:yaw], np.std(X[:, :yaw], axis=0))  # the others: their plain std
        stds[n] = s[yaw]
    assert stds[6] == pytest.approx(stds[4]) and stds[8] == pytest.approx(stds[4])


def test_checkpoint_without_n_motors_is_a_quad(tmp_path):
    """Checkpoints from before this change carry no n_motors: they load as quads. The bundled model was one
    until its retraining on the new defaults (2026-12-23), which stores n_motors 4; the old case is that
    blob with the key taken out."""
    blob = torch.load(checkpoint.default_model_path(), weights_only=True)
    assert blob["n_motors"] == 4
    assert checkpoint.load(checkpoint.default_model_path()).n_motors == 4
    del blob["n_motors"]
    torch.save(blob, tmp_path / "old_quad.pt")
    old = checkpoint.load(tmp_path / "old_quad.pt")
    assert old.n_motors == 4 and old.dim == 10
    f = fitted("dmdc", 6)
    p = checkpoint.save(f, tmp_path / "hexa.pt")
    blob = torch.load(p, weights_only=True)
    assert blob["n_motors"] == 6
    blob["n_motors"] = 9
    torch.save(blob, tmp_path / "bad.pt")
    with pytest.raises(CheckpointError, match="n_motors 9 is not in 4..8"):
        checkpoint.load(tmp_path / "bad.pt")


# ---- credibility, ground gate, evolution, twin ---------------------------------------------------------


def test_credibility_channels_and_ground_gate_follow_n():
    from mdk_mav.credibility import formulas as cr
    from mdk_mav.credibility.ground import is_idle, on_ground

    assert cr.channel_indices("pose", 6) == (6, 7, 8, 9, 10, 11)
    assert cr.channel_indices("all", 8) == tuple(range(14))
    assert cr.channel_indices("pose") == cr.POSE_CHANNELS  # the quad's, as before
    assert cr.horizon_error_channels("pose", "position", 6) == (0, 1, 2)
    assert cr.horizon_error_channels("all", "position", 6) == (6, 7, 8)
    ccfg = config.CredibilityConfig(horizon_channels="position")
    assert cr.horizon_state_channels(ccfg, 8) == (8, 9, 10)
    x = np.zeros(12)
    x[layout.index("z", 6)] = -5.0
    assert is_idle(x, 0.05)
    x[5] = 0.4  # motor 6 of a hexa spins: not idle, and 5 m above a ground at z = 0 is flying
    assert not is_idle(x, 0.05) and not on_ground(x, 0.0, 0.05, 0.3)
    x[5] = 0.0
    assert on_ground(x, None, 0.05, 0.3)


def test_hexa_twin_run_segment_equals_stepping():
    """The replay path (run_segment, batched predictions, inline evolution) is stepping, for 6 motors too."""
    from mdk_mav.twin.runtime import Twin

    f = fitted("mdk", 6)
    cfg = config.Config().replace("credibility", window=40, ground_gate=False)
    cfg = cfg.replace("evolution", background=False, cooldown_s=1.0, gamma=0.99, steps=3)
    X = synth(6, 500, seed=9)
    X[250:, 6:9] += np.linspace(0, 2.0, 250)[:, None]  # a drift the twin never saw: it evolves
    t = np.arange(len(X)) * 0.02
    out = Twin(f, cfg).run_segment(t, X)
    b = Twin(f, cfg)
    rows = [b.step(t[k], X[k], new_segment=k == 0) for k in range(len(t))]
    assert out["y_hat"].shape == (500, 12) and out["triggered"].sum() >= 1
    yh = np.array([np.full(12, np.nan) if r.y_hat is None else r.y_hat for r in rows])
    C = np.array([np.nan if r.C is None else r.C for r in rows])
    assert np.allclose(out["y_hat"], yh, rtol=1e-5, atol=1e-6, equal_nan=True)
    assert np.allclose(out["C"], C, rtol=1e-5, atol=1e-6, equal_nan=True)
    assert list(out["event"]) == [r.event for r in rows]
    with pytest.raises(ValueError, match="6 motors"):
        b.step(0.0, np.zeros(10))


# ---- refusals: one line naming the fix --------------------------------------------------------------------


def _series(n_motors: int) -> StateSeries:
    X = synth(n_motors, 300)
    return StateSeries([Segment(np.arange(len(X)) * 0.02, X)], 50.0, "local", "synthetic")


def test_runner_refuses_another_frame():
    from mdk_mav.offline import runner

    quad = checkpoint.load(checkpoint.default_model_path())
    cfg = config.from_dict({"state": {"motor_channels": [1, 2, 3, 4, 5, 6]}})
    with pytest.raises(CheckpointError) as e:
        runner.check_frame(quad, Path("hexa.tlog"), checkpoint.default_model_path(), _series(6), cfg)
    msg = str(e.value)
    assert "\n" not in msg
    assert msg == (f"model {checkpoint.default_model_path()} is for 4 motors, the log has 6 "
                   "(state.motor_channels [1, 2, 3, 4, 5, 6]): train a model for this frame with "
                   "`mdk-mav train hexa.tlog -o model.pt`")
    runner.check_frame(quad, Path("quad.tlog"), None, _series(4), config.Config())  # same frame: fine


def test_train_refuses_a_model_for_another_frame_and_mixed_frames():
    from mdk_mav.errors import InputError
    from mdk_mav.training.pipeline import data_motors, train_segments

    quad = checkpoint.build(config.ModelConfig(kind="persistence"))
    with pytest.raises(CheckpointError, match="^the persistence model is for 4 motors, the training data "
                                              "has 8: train a model for this frame"):
        train_segments(quad, [synth(8, 200)], [], config.Config(), 50.0, progress=False)
    assert data_motors([synth(6, 10), synth(6, 20)]) == 6
    with pytest.raises(InputError, match=r"mixes frames \(4, 6 motors\)"):
        data_motors([synth(4, 10), synth(6, 10)])


def test_daemon_stage_refuses_another_frame(capsys):
    """An explicit state.motor_channels of another N than the model's is known at start: FrameMismatch (an
    MdkError: the CLI prints it and exits 2). With auto, a hexa's heartbeat at link-up leaves the twin
    off (idle, one logged line, an ERROR STATUSTEXT) and no sample is stepped; a quad's steps.
    (tests/test_frames_auto.py runs both over real UDP.)"""
    from mdk_mav.daemon.stage import FrameMismatch, TwinStage

    quad = checkpoint.load(checkpoint.default_model_path())
    cfg = config.from_dict({"state": {"motor_channels": [1, 2, 3, 4, 5, 6]}})
    with pytest.raises(FrameMismatch) as e:
        TwinStage(cfg, quad, lambda hook, *a: None, model_name="base.pt")
    assert str(e.value) == ("model base.pt is for 4 motors, state.motor_channels lists 6 "
                            "([1, 2, 3, 4, 5, 6]): train a 6-motor model (mdk-mav train LOG -o model.pt) "
                            "and run with --model, or set state.motor_channels to auto or 4 channels")
    steps, alerts, vtype = [], [], [13]
    stage = TwinStage(config.Config(), quad, lambda hook, *a: steps.append(hook), model_name="base.pt",
                      vehicle_type=lambda: vtype[0], alert=lambda sev, text: alerts.append((sev, text)))
    stage.on_link_up(0.0, True)
    assert stage.idle == ("model base.pt is for 4 motors, the vehicle has 6 (HEARTBEAT MAV_TYPE_HEXAROTOR): "
                          "the twin is off; train a 6-motor model (mdk-mav train LOG -o model.pt) and run "
                          "with --model, or set state.motor_channels")
    assert alerts == [(3, "model 4 motors, vehicle has 6: twin off")]  # MAV_SEVERITY_ERROR
    assert len(b"MDK: " + alerts[0][1].encode()) <= 50
    stage.on_tick(10.0)
    stage.on_tick(31.0)  # repeated for a GCS that connects later
    assert len(alerts) == 2
    assert "frame_mismatch" in capsys.readouterr().err
    vtype[0] = 2  # a quadrotor after a relock: the twin runs again
    stage.on_reset("vehicle relocked")
    assert stage.idle is None
    assert stage.step(Sample(1.0, np.full(10, 0.5), True), 0.0) is not None and steps == ["on_step"]
    vtype[0] = 15  # a tricopter: refused, not read as a quad
    stage.on_link_up(40.0, False)
    assert "3 rotor(s)" in stage.idle and alerts[-1][1] == "vehicle has 3 rotors, not 4-8: twin off"


# ---- end to end: real tlogs, the real CLI ------------------------------------------------------------------


@pytest.mark.parametrize("n_motors", (6, 8))
def test_frame_trains_and_replays_end_to_end(n_motors, tmp_path, capsys):
    tlog = frame_tlog(tmp_path / f"frame{n_motors}.tlog", n_motors)
    cfg = frame_config(tmp_path, n_motors)
    ckpt = tmp_path / "model.pt"
    rc, out, err = _cli(capsys, "train", tlog, "-o", ckpt, "-c", cfg, "--no-progress")
    assert rc == 0, err
    assert f"{n_motors} motors" in out and f"saved {ckpt}" in out
    model = checkpoint.load(ckpt)
    assert model.n_motors == n_motors and model.meta["n_motors"] == n_motors

    outdir = tmp_path / "out"
    extra = ("--no-evolve",) if n_motors == 8 else ()  # the hexa also evolves on its N-motor windows
    rc, out, err = _cli(capsys, "replay", tlog, "--model", ckpt, "-c", cfg, "-o", outdir, *extra)
    assert rc == 0, err
    s = json.loads((outdir / "summary.json").read_text())
    fields = list(layout.state_fields(n_motors))
    assert s["model"]["n_motors"] == n_motors and s["state_fields"] == fields
    assert list(s["rmse"]["with_evolution"]["physical"]) == fields
    assert s["scored_samples"] > 500 and math.isfinite(s["rmse"]["with_evolution"]["normalized_pose"])
    with open(outdir / "credibility.csv") as fh:
        header = next(csv.reader(fh))
    assert f"m{n_motors}_pred" in header and f"m{n_motors + 1}_pred" not in header
    assert header[-2:] == ["yaw_pred", "yaw_true"]
    assert (outdir / "report.png").stat().st_size > 10_000 and (outdir / "annotated.tlog").is_file()

    # the bundled quad model given with --model refuses this log with one line, exit 2 (without --model
    # the generic twin of this frame runs: tests/test_replay.py)
    rc, out, err = _cli(capsys, "replay", tlog, "-c", cfg, "-o", tmp_path / "quad", "--no-plot", "-q",
                        "--model", checkpoint.default_model_path())
    assert rc == 2
    lines = err.strip().splitlines()
    assert lines == [f"mdk-mav: error: model {checkpoint.default_model_path()} is for 4 motors, the log "
                     f"has {n_motors} (state.motor_channels {list(range(1, n_motors + 1))}): train a model "
                     f"for this frame with `mdk-mav train {tlog} -o model.pt`"]


def test_plot_draws_one_panel_per_motor(tmp_path):
    from mdk_mav.sinks import plot

    X = synth(8, 200)
    Y_hat = X + 0.01
    C = np.linspace(1, 0.5, 200)
    captured = {}
    import matplotlib.figure

    orig = matplotlib.figure.Figure.savefig

    def spy(self, *a, **k):
        captured["titles"] = [ax.get_title() for ax in self.axes]
        return orig(self, *a, **k)

    matplotlib.figure.Figure.savefig = spy
    try:
        plot.plot_report(tmp_path / "r.png", np.arange(200) * 0.02, X, Y_hat, C, 0.9, dt=0.02)
    finally:
        matplotlib.figure.Figure.savefig = orig
    names = [t.split(" [")[0] for t in captured["titles"] if t]
    assert names[:6] == ["x", "y", "z", "roll", "pitch", "yaw, wrapped"]
    assert names[6:14] == [f"m{i}" for i in range(1, 9)]
    assert (tmp_path / "r.png").is_file()


def test_hexa_report_rmse_block_names_the_motors():
    from mdk_mav.sinks import report

    X = synth(6, 50)
    b = report.rmse_block(X + 0.1, X, np.ones(50, bool), np.ones(12))
    assert list(b["physical"]) == list(layout.state_fields(6))
    assert b["normalized_pose"] == pytest.approx(0.1)
    V = report.constvel_pred(X)
    assert np.array_equal(V[2:, :6], X[1:-1, :6])  # motors persist, all six
    assert report.csv_columns(6)[-14:-12] == ["m6_pred", "m6_true"]


def test_evolution_copy_keeps_the_frame():
    """The evolution fine-tunes a deep copy: it stays a hexa model, with hexa-sized weights."""
    import copy

    # Ku reads u: the 6 motors, plus the roll / pitch setpoints with the default extras (extras_in both)
    for mc, n_u in (({"extras": []}, 6), ({}, 8)):
        f = fitted("mdk", 6, **mc)
        g = copy.deepcopy(f)
        assert g.n_motors == 6 and g.n_u == n_u and g.layers[0].Ku.weight.shape[1] == n_u
        assert g.decoder[-1].out_features == 12 and g.extras == f.extras and g.width == f.width
        assert all(torch.equal(a, b) for a, b in zip(f.state_dict().values(), g.state_dict().values(),
                                                     strict=True))


def test_daemon_with_a_quad_model_and_six_channels_exits_2_at_start(tmp_path):
    """An explicit state.motor_channels of 6 with the bundled quad model is a config error known before any
    link: one line, exit 2 (with auto, a hexa link leaves the twin idle: tests/test_frames_auto.py)."""
    from daemonkit import daemon, write_cfg

    port = mavgen.free_udp_port()
    cfg = write_cfg(tmp_path / "cfg.yaml", tmp_path / "state", state={"motor_channels": [1, 2, 3, 4, 5, 6]})
    d = daemon(cfg, f"udpin:127.0.0.1:{port}")
    try:
        rc = d.p.wait(timeout=60)
    finally:
        d.kill()
    time.sleep(0.3)  # the pump threads drain
    assert rc == 2, d.err[-10:]
    assert not [e for e in d.events() if e.get("event") == "link_connecting"]
    assert d.err[-1] == (f"mdk-mav: error: model {checkpoint.default_model_path()} is for 4 motors, "
                         "state.motor_channels lists 6 ([1, 2, 3, 4, 5, 6]): train a 6-motor model "
                         "(mdk-mav train LOG -o model.pt) and run with --model, or set "
                         "state.motor_channels to auto or 4 channels")
