"""The twin's change detectors: what raises the operator's WARNING, fed by ``Twin.step`` every sample.

Three detectors behind one interface (``credibility.detector.Detector``: ``update(t, ...) -> bool``,
``evidence``, ``reset()``, ``finding()``), owned here so the twin and its replay say the same:

- ``Cusum`` on the size of the H-step error in validation means (``credibility.detector``; the twin
  hands it the residual, after an evolution the smaller of the current and the base model's). When the
  thrust test runs, its locator names the motor behind a CUSUM alarm where the motors' output
  differential against the healthy level points at one ("changed: thrust low motor 1 (front-right)
  99%"): on a damaged propeller's hover the size test alarms seconds before the signed test does;
- ``ThrustDetector`` (``credibility.thrust``): the base model's one-step roll / pitch / yaw residual
  x - y_hat and the motors' roll / pitch demand, airborne samples only (u None on the ground, the residual
  None while the twin has no prediction). It needs the vehicle's healthy level, so it runs only on a model
  calibrated on held-out healthy flights (``meta["calibration"]["detector"]["thrust"]``, training/
  calibrate.py): an uncalibrated model has no healthy mean of its own residual or of the vehicle's trim
  to test against (measured on the bundled model: docs/CREDIBILITY.md "Detectors in the twin");
- ``EventRules`` (``credibility.events``): tumble, a motor at its limit, the attitude setpoint not
  followed (``roll_des`` / ``pitch_des`` from the extras). They need no healthy level, so they run on any
  model, calibrated or not.

All three run with ``credibility.detector: cusum`` (the project's); ``window`` (the paper preset) is the
paper's rule on C alone. The frame the thrust test locates on is the model's (``meta["frame"]``, X of
its N for an older checkpoint). Resets: everything at a new segment; the thrust test also at a take-off
from the ground (not after a tip-over or a position jump in flight: a damaged propeller stays damaged).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mdk_mav import log
from mdk_mav.credibility.detector import Cusum
from mdk_mav.credibility.events import EventRules
from mdk_mav.credibility.scales import CALIBRATION_META_KEY, cusum_params
from mdk_mav.credibility.thrust import ThrustDetector, frame_geometry
from mdk_mav.layout import EXTRA_FIELDS

logger = log.get(__name__)

LANDED = ("idle", "near_ground")  # state.segments labels on the ground: leaving them is a take-off
_DES = (EXTRA_FIELDS.index("roll_des"), EXTRA_FIELDS.index("pitch_des"))
_SAID = {"thrust_uncalibrated": False}
LOCATE_EVERY_S = 0.5


def calibrated_thrust(meta: dict | None, ccfg) -> dict | None:
    """The thrust test's calibration `train` / `calibrate` stored, when calibrations apply
    (credibility.calibration model); None otherwise."""
    cal = (meta or {}).get(CALIBRATION_META_KEY)
    if ccfg.calibration != "model" or not isinstance(cal, dict):
        return None
    th = (cal.get("detector") or {}).get("thrust")
    return th if isinstance(th, dict) and "bias" in th else None


@dataclass
class Verdicts:
    """One step's detector outputs (None: the detector does not run, or had no verdict here)."""

    cusum_on: bool | None = None
    cusum_s: float | None = None
    thrust_on: bool | None = None
    thrust_evidence: float | None = None
    event_on: bool | None = None
    event_evidence: float | None = None
    findings: tuple = ()  # the findings of the detectors whose alarm is on: events, thrust, CUSUM


class TwinDetectors:
    def __init__(self, model, cfg, n_motors: int, combined: bool) -> None:
        ccfg = cfg.credibility
        self.n_motors = int(n_motors)
        meta = getattr(model, "meta", None) or {}
        # the generic twin (model/generic.py) knows no healthy level of this vehicle: no CUSUM, no thrust
        # test; only the clear events may WARN, and C never does (``events_only``: the alarm is off, not None)
        self.events_only = bool(meta.get("generic")) and ccfg.detector == "cusum"
        self.cusum_params = cusum_params(model, ccfg) if combined and not self.events_only else None
        p = self.cusum_params
        self.cusum = None if p is None else Cusum(p["k"], p["h"])
        self.enabled = ccfg.detector == "cusum"
        self.geom = frame_geometry(meta, self.n_motors)
        self.thrust: ThrustDetector | None = None
        self.events: EventRules | None = EventRules(self.geom) if self.enabled else None
        th = calibrated_thrust(meta, ccfg) if self.enabled and not self.events_only else None
        if th is not None:
            try:
                self.thrust = ThrustDetector.from_meta(th, self.geom)
            except (KeyError, TypeError, ValueError) as e:
                logger.warning("thrust_calibration_unusable", error=f"{type(e).__name__}: {e}",
                               action="the thrust test is off; run `mdk-mav calibrate` on healthy flights")
        elif self.enabled and not self.events_only and not _SAID["thrust_uncalibrated"]:
            _SAID["thrust_uncalibrated"] = True  # once per process: replay builds two twins per flight
            logger.info("thrust_test_off", reason="the checkpoint has no thrust calibration; `mdk-mav "
                                                  "calibrate` on this vehicle's healthy flights sets one")
        # the largest uncapped evidence of each detector over the twin's life (resets keep it): what a
        # flight's verdict compares (twin/scores.py); None for a detector that does not run
        self.peaks = {"cusum": None if self.cusum is None else 0.0, "thrust": None if self.thrust is None
                      else 0.0, "events": None if self.events is None else 0.0}
        self._located: tuple | None = None
        n = self.n_motors
        self._u = slice(0, n)
        self._att = (n + 3, n + 4, n + 5)

    @property
    def flags(self) -> dict:
        """Which optional record fields these detectors produce (mdk_mav.record: Field.only)."""
        return {"cusum": self.cusum is not None, "thrust": self.thrust is not None,
                "detectors": self.enabled}

    @property
    def thrust_info(self) -> dict | None:
        """What summary.json says of the thrust test: None when it does not run."""
        if self.thrust is None:
            return None
        return {"channels": list(self.thrust.cal.channels), "h": list(self.thrust.cal.h),
                "frame": self.geom.label, "frame_assumed": self.geom.assumed}

    def reset(self) -> None:
        """A new segment: every detector starts over (evidence never joins across a gap)."""
        for d in (self.cusum, self.thrust, self.events):
            if d is not None:
                d.reset()
        self._located: tuple | None = None  # (the CUSUM finding, its located version or None, when tried)

    def _behind(self, t: float, f: dict) -> dict:
        """The CUSUM's finding, named after the motor the thrust test's locator points at when it can
        (``ThrustDetector.motor_behind``: a damaged propeller the size test saw before the signed test
        did), tried at the rising edge and every LOCATE_EVERY_S while the alarm is on."""
        if self.thrust is None:
            return f
        got = self._located
        if got is None or got[0] is not f or (got[1] is None and t - got[2] >= LOCATE_EVERY_S):
            got = (f, self.thrust.motor_behind(f["started"], f["numbers"]), t)
            self._located = got
        return got[1] or f

    def take_off(self, reason: str | None) -> None:
        """The twin's gate opened after ``reason`` (its label on the ground side)."""
        if self.thrust is not None and reason in LANDED:
            self.thrust.reset()

    def residual(self, x: np.ndarray, y_hat: np.ndarray | None) -> list[float] | None:
        """x - y_hat of roll, pitch, yaw (rad, yaw wrapped); None without a prediction."""
        if y_hat is None:
            return None
        out = [float(x[i]) - float(y_hat[i]) for i in self._att]
        out[2] = math.remainder(out[2], 2.0 * math.pi)
        return out if all(math.isfinite(v) for v in out) else None

    def update(self, t: float, x: np.ndarray, e: np.ndarray | None, z_h: float | None, scored: bool,
               airborne: bool, y_base: np.ndarray | None) -> Verdicts:
        """Feed every detector this sample: ``z_h`` the CUSUM's input (None: no verdict, the sum restarts),
        ``scored`` whether the twin scored the sample, ``airborne`` its gate's verdict, ``y_base`` the base
        model's one-step prediction of x (the residual the thrust test was calibrated on). ``x`` may be the
        model's row (the state + its extras): the detectors read the state."""
        x = x[: self.n_motors + 6]  # the rules read the motors and the pose from the end (credibility/events)
        v = Verdicts()
        found = []
        if self.events is not None:
            des = (None, None) if e is None else (float(e[_DES[0]]), float(e[_DES[1]]))
            v.event_on = self.events.update(t, x, des[0], des[1])
            v.event_evidence = float(self.events.evidence)
            self.peaks["events"] = max(self.peaks["events"], v.event_evidence)
            if v.event_on and self.events.finding() is not None:
                found.append(self.events.finding())
        if self.thrust is not None:
            u = x[self._u] if airborne else None
            on = self.thrust.update(t, u, self.residual(x, y_base) if airborne else None)
            fed = u is not None and self.thrust.bias.t_prev is not None  # scored: the sums ran here
            v.thrust_on = on if fed else None
            v.thrust_evidence = float(self.thrust.evidence) if fed else None
            self.peaks["thrust"] = max(self.peaks["thrust"], self.thrust.evidence_uncapped)
            if on and self.thrust.finding() is not None:
                found.append(self.thrust.finding())
        if self.cusum is not None:
            on = self.cusum.update(t, z_h)
            if scored:
                v.cusum_on, v.cusum_s = on, self.cusum.s
            self.peaks["cusum"] = max(self.peaks["cusum"], self.cusum.evidence_uncapped)
            if on and self.cusum.finding() is not None:
                f = self.cusum.finding()
                named = self._behind(t, f)
                found += [named, f] if named is not f else [f]  # its own words when the named one was said
            elif not on:
                self._located = None
        v.findings = tuple(found)
        return v
