"""The thrust-asymmetry WARNING (issue 21 items 4-5): a persistent change, and the motor behind it.

One ``bias.BiasDetector`` reads, per sample, two kinds of channels (``CHANNELS``):

- the twin's one-step residual of roll, pitch and yaw (rad): a weak motor leaves a torque the twin's
  prediction from the motor outputs does not see. On the real CUAV quad (bench/propeller.py) it is what
  finds a cut propeller within 10 s of take-off: the damage is there from the start, so only a model of the
  healthy vehicle can tell it from wind or a battery placed off centre;
- the roll and pitch demand of the motor outputs (``motors.wrench``, 0..1 units, ``*_mix``): the
  autopilot's own answer to the weak motor. On the simulator, where a fault starts in flight, it finds
  10 % in ~1 s where the residual of a twin that has not seen the manoeuvre cannot (bench/rotor_faults.py).
  Its test reads 2 s means (the boxcar: a manoeuvre's demand averages out) and only shifts of 2 healthy std,
  with twice the calibrated threshold: its healthy level drifts with wind and trim.

When it alarms, ``motors.OutputDifferential`` names the motor from the output differential since the
change began: "thrust low motor 1 (front-right) 97%". Per sample the twin calls

    det = ThrustDetector.from_meta(meta["calibration"]["detector"]["thrust"], geom)
    on = det.update(t, u, residual)   # u: the N motor outputs, None when not airborne; residual: the twin's
                                      # one-step (roll, pitch, yaw) residual, None when it has no verdict
    det.finding()                     # {"kind": "thrust_asymmetry" | "persistent_change", "text", ...}
    det.reset()                       # at take-off / a new flight

and ``calibrate([(t, U, R), ...], geom)`` makes that meta from healthy flights the twin did not train on.
The frame it locates on is the model's: ``frame_record`` is what training stores in meta["frame"] (the
frame the training logs declared), ``frame_geometry`` reads it back (X of the model's N for a checkpoint
without one).
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from mdk_mav import geometry
from mdk_mav.credibility import bias, motors
from mdk_mav.credibility.finding import make_finding
from mdk_mav.geometry import FrameGeometry

RESIDUAL = ("roll", "pitch", "yaw")
OUTPUT = ("roll_mix", "pitch_mix")
CHANNELS = RESIDUAL + OUTPUT
# per group: reference k (std), threshold margin, boxcar (s). Chosen 2026-12-23 on bench/propeller.py
# (CUAV leave-one-out) and bench/rotor_faults.py (quad and hexa; the octa was run after: see the report).
DEFAULTS = {"residual": {"k": 0.5, "margin": 1.2, "smooth_s": 0.0},
            "output": {"k": 2.0, "margin": 2.0, "smooth_s": 2.0}}


def frame_record(n_motors: int, declared: Iterable = ()) -> dict:
    """meta["frame"] of a model trained on logs that declared ``declared`` (per log its
    ``StateSeries.motors_from``, or an object carrying one - a series; the first that names a frame
    wins): {"motors", "class", "type", "label", "from", "assumed"}."""
    names = (d if isinstance(d, str) or d is None else getattr(d, "motors_from", "") for d in declared)
    src = next((d for d in names if d), "")
    g = geometry.from_declared(int(n_motors), src)
    return {"motors": int(n_motors), "class": g.frame_class, "type": g.frame_type, "label": g.label,
            "from": src or f"{n_motors} motors, no frame declared", "assumed": bool(g.assumed)}


def frame_geometry(meta: dict | None, n_motors: int) -> FrameGeometry:
    """The frame a model is for: its meta["frame"] when it names one for its N, else X of its N
    (``assumed``: an older checkpoint)."""
    fr = (meta or {}).get("frame")
    if isinstance(fr, dict) and int(fr.get("motors", -1)) == int(n_motors):
        try:
            g = geometry.for_vehicle(int(n_motors), fr.get("class"), fr.get("type"))
            return FrameGeometry(g.frame_class, g.frame_type, g.motors, bool(fr.get("assumed")) or g.assumed)
        except (TypeError, ValueError):
            pass
    return geometry.for_vehicle(int(n_motors))


def group(channel: str) -> str:
    return "output" if channel.endswith("_mix") else "residual"


def inputs(U, R, geom: FrameGeometry, channels: tuple[str, ...] = CHANNELS) -> np.ndarray:
    """The detector's channels from motor outputs ``U`` (..., N) and the twin's residual ``R`` (..., 3:
    roll, pitch, yaw; None without one): (..., len(channels)); NaN where a part is missing."""
    U = np.asarray(U, dtype=float)
    W = motors.wrench(U, geom)
    R = np.full(W.shape, np.nan) if R is None else np.asarray(R, dtype=float)
    cols = [R[..., RESIDUAL.index(c)] if group(c) == "residual" else W[..., motors.AXES.index(c[:-4])]
            for c in channels]
    return np.stack(cols, axis=-1)


def calibrate(flights: list[tuple[np.ndarray, np.ndarray, np.ndarray | None]], geom: FrameGeometry,
              channels: tuple[str, ...] = CHANNELS, budget_per_h: float = 1.0, settings: dict | None = None
              ) -> dict:
    """Meta for ``ThrustDetector.from_meta`` from healthy held-out flights [(t, U, R)]: U (n, N) motor
    outputs with NaN rows where not airborne, R (n, 3) the twin's residual (NaN = no verdict; None = no
    residual, for output-only channels). ``settings`` overrides ``DEFAULTS`` per group."""
    cfg = {g: {**v, **((settings or {}).get(g, {}))} for g, v in DEFAULTS.items()}

    def per(key):
        return tuple(cfg[group(c)][key] for c in channels)

    series = [(t, inputs(U, R, geom, channels)) for t, U, R in flights]
    res = bias.choose_bias(series, channels, k=per("k"), budget_per_h=budget_per_h, margin=per("margin"),
                           smooth_s=per("smooth_s"))
    level = motors.output_level([(t, U) for t, U, _ in flights], geom)
    return {"bias": res["calibration"].to_meta(), "output_level": level.to_meta(),
            "frame": {"class": geom.frame_class, "type": geom.frame_type, "label": geom.label},
            "hours": res["hours"], "alarms": res["alarms"], "notes": res["notes"]}


class ThrustDetector:
    """``bias.BiasDetector`` on ``inputs`` plus the locator; the detector contract of credibility.finding."""

    def __init__(self, cal: bias.BiasCalibration, level: motors.OutputLevel, geom: FrameGeometry) -> None:
        self.cal, self.geom = cal, geom
        self.bias = bias.BiasDetector(cal)
        self.diff = motors.OutputDifferential(geom, level)
        # per sample: the output channels are u @ B_out; the residual ones are picked from the residual
        B = motors.mixer(geom)[1:].T  # (N, 3)
        self._out = [i for i, c in enumerate(cal.channels) if group(c) == "output"]
        self._B_out = B[:, [motors.AXES.index(cal.channels[i][:-4]) for i in self._out]]
        self._res = [(i, RESIDUAL.index(c)) for i, c in enumerate(cal.channels) if group(c) == "residual"]
        self.reset()

    @classmethod
    def from_meta(cls, meta: dict, geom: FrameGeometry) -> ThrustDetector:
        cal = bias.BiasCalibration.from_meta(meta["bias"])
        return cls(cal, motors.OutputLevel.from_meta(meta["output_level"]), geom)

    @property
    def evidence(self) -> float:
        return self.bias.evidence

    @property
    def evidence_uncapped(self) -> float:
        return self.bias.evidence_uncapped

    def reset(self) -> None:
        self.bias.reset()
        self.diff.reset()
        self._finding: dict | None = None
        self._t0: float | None = None  # start of the first episode since the reset: the evidence window
        self._located = -float("inf")

    def _row(self, u: np.ndarray, residual) -> list[float] | None:
        row = [0.0] * len(self.cal.channels)
        if self._res:
            if residual is None:
                return None  # no verdict from the twin: not scored
            for i, j in self._res:
                row[i] = float(residual[j])
        if self._out:
            for i, v in zip(self._out, (u @ self._B_out).tolist(), strict=True):
                row[i] = v
        return row

    def update(self, t: float, u, residual=None) -> bool:
        r = None
        if u is not None:
            u = np.asarray(u, dtype=float)
            self.diff.update(t, u)
            r = self._row(u, residual)
        was = self.bias.alarm
        on = self.bias.update(t, r)  # None / NaN: not scored
        # located at the rising edge, then again while on (every REFRESH_S): the evidence grows
        if on and (not was or t - self._located >= bias.BiasDetector.REFRESH_S):
            self._finding, self._located = self._locate(), t
        return on

    def _locate(self) -> dict:
        base = self.bias.finding() or {}
        started = base.get("started")
        if started is not None and (self._t0 is None or started < self._t0):
            self._t0 = started  # a persistent change that flickers off and on keeps its first start
        loc = self.diff.locate(self._t0)
        numbers = {**base.get("numbers", {}), "location": None if loc is None else loc.to_dict()}
        if loc is None or loc.motor is None:
            return make_finding("persistent_change", base.get("text", "persistent change"), started, numbers)
        return make_finding("thrust_asymmetry", motors.thrust_text(loc), started, numbers)

    def finding(self) -> dict | None:
        return self._finding

    def motor_behind(self, started: float | None, numbers: dict) -> dict | None:
        """For another detector's alarm (the twin's CUSUM): the motor the output differential since the
        reset points at, as a thrust-asymmetry finding "changed: thrust low motor 1 (front-right) 99%"
        (``started`` and ``numbers`` the other detector's), or None when the locator cannot name one. The
        locator speaks only after an alarm, so it has to tell which motor, not whether (credibility.motors
        MIN_STRENGTH)."""
        loc = self.diff.locate(None)
        if loc is None or loc.motor is None:
            return None
        return make_finding("thrust_asymmetry", "changed: " + motors.thrust_text(loc), started,
                            {**numbers, "location": loc.to_dict(), "located_by": "output differential",
                             "covers": ["dynamics_changed"]})
