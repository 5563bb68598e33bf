"""The twin stage: the vehicle's telemetry -> state assembly -> one twin step per grid sample.

The assembler puts samples on the autopilot's own clock (anchored to the receive time once, and again
after a reboot), so link jitter and a faster-than-real-time stream do not distort the dynamics; the twin
and the alert policy therefore run on the vehicle's clock, the rest of the daemon on its monotonic one.

Beside the assembler, every message of the locked vehicle feeds the autopilot's health monitor
(state/health_mavlink.py: its STATUSTEXTs, EKF_STATUS_REPORT, VIBRATION, SYS_STATUS, BATTERY_STATUS, mode
changes), whose events the twin's WARNINGs cite ("...; autopilot: EKF variance 2.1 s earlier"), and the
vehicle's facts (sources/vehicle_facts.py: HEARTBEAT, AUTOPILOT_VERSION, PARAM_VALUE, STATUSTEXT), which
are compared once per link-up, FACTS_WAIT_S after it, with the vehicle the model was trained on
(state/identity.py): a NOTICE when it is another one.

Without a model of this vehicle (the daemon runs the bundled model, no ``--model``) a link whose vehicle
the bundled model cannot run - another motor count at link-up, streams slower than its grid - gets the
generic twin (model/generic.py, evolution off, WARNINGs from the clear events only) at the vehicle's frame
and rate instead of an idle twin; a NOTICE says so. A model given with ``--model`` keeps today's refusal.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

from mdk_mav import log
from mdk_mav.daemon.link import TELEMETRY
from mdk_mav.daemon.part import Part
from mdk_mav.daemon.watch import ScoringWatch
from mdk_mav.errors import CheckpointError
from mdk_mav.state.checks import grid_rate, model_rate

logger = log.get("mdk_mav.daemon")

MAX_ERRORS_LOGGED = 5


FRAME_ALERT_EVERY_S = 30.0  # the idle twin's STATUSTEXT again, for a GCS that connects later
RATE_SETTLE_S = 2.0  # after link-up the autopilot switches to the requested intervals; judge after this
RATE_SAMPLES = 60  # autopilot times per stream the live rates are judged on
SCORING_MIN_S = 5.0  # the scoring watch's limit is never shorter (daemon/watch.py ScoringWatch)
RATE_JUDGE_MAX_S = 10.0  # without --model, WARNINGs wait at most this long (after the settle) for the rate
FACTS_WAIT_S = 5.0  # after link-up: AUTOPILOT_VERSION and the PARAM_VALUEs asked for (daemon/link.py) are in


class RateWatch:
    """The live streams' median rates on the autopilot clock, judged once per link-up against the model's
    grid: streams slower than it (the autopilot or a router ignored our request) are said, not hidden -
    the twin then sees held samples on its grid (bench/rates.py: 87 % of a nominal flight above gamma at
    20 Hz streams, 50 % at 10 Hz, against 98 % at the model's rate)."""

    KEYS = {"ATTITUDE": "ATTITUDE", "SERVO_OUTPUT_RAW": "SERVO_OUTPUT_RAW", "LOCAL_POSITION_NED": "position",
            "GLOBAL_POSITION_INT": "position"}

    def __init__(self, model_hz: float | None):
        self.model_hz = model_hz
        self.reset(math.inf)

    def reset(self, start: float) -> None:
        self.start = start  # monotonic time from which times are collected
        self.times: dict[str, list[float]] = {}
        self.done = self.model_hz is None

    def push(self, m, now: float) -> tuple[float, str] | None:
        """(slowest rate, stream) once, when the streams turn out slower than the model's grid."""
        if self.done or now < self.start:
            return None
        kind = m.get_type()
        key = self.KEYS.get(kind)
        if key is None:
            return None
        ts = self.times.setdefault(f"{key}:{kind}", [])
        if len(ts) >= RATE_SAMPLES:
            return None
        ts.append(m.time_usec * 1e-6 if kind == "SERVO_OUTPUT_RAW" else m.time_boot_ms * 1e-3)
        if len(ts) < RATE_SAMPLES:  # per message only this: the link's busiest seconds follow link-up
            return None
        full = {k.split(":")[0] for k, v in self.times.items() if len(v) >= RATE_SAMPLES}
        if len(full) < 3:
            return None
        from mdk_mav.state.assembly import median_rate

        rates: dict[str, float] = {}
        for k, v in self.times.items():
            r = median_rate(v) if len(v) >= RATE_SAMPLES else None
            if r is not None:
                name = k.split(":")[0]
                rates[name] = max(rates.get(name, 0.0), r)
        self.done = True
        if len(rates) < 3:
            return None
        slow = min(rates, key=rates.get)
        return (rates[slow], slow) if rates[slow] < self.model_hz * 0.99 else None


class FrameMismatch(CheckpointError):
    """The model's frame and rate cannot run with this config (known before any link: exit 2)."""


def rate_hz(cfg, model) -> float:
    """The sample grid: the model's own rate (state.checks.grid_rate; an explicit state.rate_hz that differs
    is refused), else state.rate_hz, else what we ask the autopilot for."""
    rate, _ = grid_rate(cfg.state.rate_hz, model_rate(model), None,
                        fallback=min(cfg.link.stream_hz, cfg.state.max_rate_hz))
    return float(rate)


class TwinStage(Part):
    """Owns the StateAssembler, the Twin, the vehicle's frame check and the count of failed steps; hands
    every step's result to the other parts through ``emit("on_step", sample, result, latency_ms, now)``.

    The frame is checked at link-up (and after a relock): with ``state.motor_channels: auto`` N is the
    vehicle's HEARTBEAT MAV_TYPE (sources/frame.py). A vehicle of another N than the model's leaves the
    twin off - ``idle`` holds the one line saying why, logged, sent as an ERROR STATUSTEXT every
    FRAME_ALERT_EVERY_S and in the sd_notify status - while the daemon stays up: the link, our heartbeat
    and the watchdog go on, and the next link-up checks again. Exiting would only have systemd restart
    it into the same refusal until the start limit, and leave the GCS with silence instead of a reason."""

    def __init__(self, cfg, model, emit: Callable[..., None], model_name: str = "",
                 vehicle_type: Callable[[], int | None] = lambda: None,
                 alert: Callable[[int, str], None] = lambda sev, text: None, fallback: bool | None = None):
        from mdk_mav.model.checkpoint import default_model_path
        from mdk_mav.sources import frame
        from mdk_mav.sources.vehicle_facts import VehicleFacts
        from mdk_mav.state.health_mavlink import HealthMonitor
        from mdk_mav.twin.runtime import Twin

        # no model of this vehicle: the bundled one (the daemon's default), which may give way to the generic
        self.fallback = (str(model_name) == str(default_model_path())) if fallback is None else bool(fallback)
        self.base_model = model
        self.generic: str | None = None  # why the generic twin runs, None: the model
        self.health = HealthMonitor()
        self.facts = VehicleFacts()
        self._facts_due: float | None = None
        self._judge_until: float | None = None  # until the streams' rate is judged, the bundled model's
        self._held: list = []  # WARNINGs are held here
        self.vehicle_note: str | None = None  # how this vehicle differs from the model's (state/identity.py)
        self.cfg = cfg
        self.rate_hz = rate_hz(cfg, model)
        self.twin = Twin(model, cfg)
        self.emit = emit
        self.step_errors = 0
        self.model_name = str(model_name)  # the checkpoint's path, for the frame-mismatch line
        self.vehicle_type = vehicle_type
        self.alert = alert
        self.idle: str | None = None  # why the twin is off (a frame mismatch), None while it runs
        self._short = ""
        self._idle_sent = -math.inf
        self.frame: dict = {}
        n = self.twin.n_motors
        # auto: the model's frame until the vehicle's heartbeat says otherwise (no sample comes before)
        auto = frame.is_auto(cfg.state)
        self.motor_channels = frame.channels(n) if auto else list(cfg.state.motor_channels)
        if len(self.motor_channels) != n:  # known before any link: a config error, exit 2
            ch = self.motor_channels
            raise FrameMismatch(f"{self._name()} is for {n} motors, state.motor_channels lists {len(ch)} "
                                f"({ch}): train a {len(ch)}-motor model (mdk-mav train LOG -o model.pt) and "
                                f"run with --model, or set state.motor_channels to auto or {n} channels")
        self.asm = self._assembler()
        self.rates = RateWatch(model_rate(model))
        self._held_evolver = None  # the twin's Evolver while a spoofer is active (on_spoof)
        tw = self.twin
        first_c = (tw.history + tw.window + tw.horizon) / self.rate_hz  # samples a fresh history needs
        self.scoring = ScoringWatch(max(SCORING_MIN_S, 2.0 * first_c))

    def _assembler(self):
        from mdk_mav.sources.frame import with_channels
        from mdk_mav.state.assembly import StateAssembler

        return StateAssembler(with_channels(self.cfg.state, self.motor_channels), self.rate_hz)

    def _name(self) -> str:
        return f"model {self.model_name}" if self.model_name else f"the {self.twin.model.kind} model"

    def _mismatch(self, n: int, source: str) -> str:
        return (f"{self._name()} is for {self.twin.n_motors} motors, the vehicle has {n} ({source}): the "
                f"twin is off; train a {n}-motor model (mdk-mav train LOG -o model.pt) and run with "
                "--model, or set state.motor_channels")

    def check_vehicle(self, now: float) -> None:
        """The frame check at link-up: the twin runs (on channels 1..N) or stays off with one line."""
        from mdk_mav.sources import frame

        vt = self.vehicle_type()
        declared, source = frame.declared_by_mav_type(vt)
        was, self.idle = self.idle, None
        if not frame.is_auto(self.cfg.state):
            if declared is not None and declared != len(self.motor_channels):
                logger.warning("frame_differs_from_config", vehicle=source, motors=declared,
                               motor_channels=self.motor_channels)
            self.frame = {"motors": len(self.motor_channels), "from": "state.motor_channels"}
            return
        info = frame.decide(declared, source, "the link")
        self.frame = {"motors": info["motors"], "from": info["from"]}
        if info["refusal"]:
            self.idle = info["refusal"]
            self._short = f"vehicle has {declared} rotors, not 4-8: twin off"
        elif info["motors"] != self.twin.n_motors and self.fallback:
            self._go_generic(info["motors"], self.rate_hz, f"the bundled model is for "
                             f"{self.base_model.n_motors} motors, the vehicle has {info['motors']} "
                             f"({info['from']})")
            return
        elif info["motors"] != self.twin.n_motors:
            self.idle = self._mismatch(info["motors"], info["from"])
            self._short = f"model {self.twin.n_motors} motors, vehicle has {info['motors']}: twin off"
        else:
            if info["warning"]:
                logger.warning("frame_undeclared", message=info["warning"])
            logger.info("vehicle_frame", motors=info["motors"], source=info["from"],
                        motor_channels=info["channels"])
            return
        if self.idle != was:
            logger.error("frame_mismatch", error=self.idle)
        self._idle_sent = -math.inf
        self.on_tick(now)

    def short_reason(self) -> str:
        """The STATUSTEXT (50 bytes with its prefix): the full line is in the log."""
        return self._short

    # ------------------------------------------------------------------ the generic twin (no model of it)
    def _go_generic(self, n_motors: int, rate_hz: float, why: str) -> None:
        """The twin becomes the generic one (model/generic.py) for ``n_motors`` at ``rate_hz``: evolution off,
        WARNINGs from the clear events only, its error levels from the per-rate table (a live link has no
        first minute to measure them on before it flies); said in the log and as a NOTICE."""
        from mdk_mav.model.generic import LABEL, Generic
        from mdk_mav.sinks.gcs import NOTICE
        from mdk_mav.sources.frame import channels

        rate = float(min(rate_hz, self.cfg.state.max_rate_hz))
        cfg = self.cfg.replace("evolution", enabled=False)
        g = Generic(n_motors=n_motors, rate_hz=rate).at_rate(rate, (int(cfg.credibility.horizon),))
        self.twin.rebuild(g, cfg)
        if self._held:
            logger.info("held_alerts_dropped", n=len(self._held), texts=[t for _, t in self._held])
        self._held, self._judge_until = [], None
        self.twin.alerts.note_autopilot(self.health.events)
        self.generic, self.rate_hz = why, rate
        self.motor_channels = channels(n_motors)
        self.asm = self._assembler()
        self.rates = RateWatch(rate)
        self.rates.done = True  # the generic twin runs at any rate: nothing to judge
        logger.warning("generic_twin", why=why, motors=n_motors, rate_hz=round(rate, 3),
                       message=f"{LABEL}: {why}; it warns on clear events only (tumble, a motor at its "
                               "limit, the setpoint not followed); --model: a twin of this vehicle")
        self.alert(NOTICE, LABEL)

    def _back_to_model(self) -> None:
        """Another vehicle (a relock): the bundled model again, judged afresh."""
        if self.generic is None:
            return
        from mdk_mav.sources.frame import channels

        self.twin.rebuild(self.base_model, self.cfg)
        self.generic, self.rate_hz = None, rate_hz(self.cfg, self.base_model)
        self.motor_channels = channels(self.twin.n_motors)
        self.asm = self._assembler()
        self.rates = RateWatch(model_rate(self.base_model))

    # ------------------------------------------------------------------ the vehicle against the model's
    def _compare_vehicle(self) -> None:
        """Once per link-up: the facts the link gave against the model's ``meta["vehicle"]``; a NOTICE
        (the full line in the log) when another vehicle, an ERROR when another frame."""
        from mdk_mav.sinks.gcs import ERROR, NOTICE
        from mdk_mav.state.identity import compare, identity_of, summary_line

        self._facts_due = None
        known = (getattr(self.twin.model, "meta", None) or {}).get("vehicle")
        if self.generic is not None or not known:
            return
        diffs = compare(known, identity_of(self.facts))
        line = summary_line(diffs)
        self.vehicle_note = line
        if line is None:
            logger.info("vehicle_known", sysid=self.facts.sysid)
            return
        error = any(d.level == "error" for d in diffs)
        logger.warning("vehicle_differs", message=line, fields=[d.field for d in diffs])
        fields = ", ".join(d.field.replace("_", " ") for d in diffs)
        self.alert(ERROR if error else NOTICE, ("not the model's frame: " if error else
                                                "not the model's vehicle: ") + fields)

    def on_link_up(self, now: float, first: bool) -> None:
        self.check_vehicle(now)
        self.rates.reset(now + RATE_SETTLE_S)
        self._facts_due = now + FACTS_WAIT_S
        self._judge_until = now + RATE_SETTLE_S + RATE_JUDGE_MAX_S if self.fallback and not self.generic \
            else None

    def on_tick(self, now: float) -> None:
        if self.idle and now - self._idle_sent >= FRAME_ALERT_EVERY_S:
            self._idle_sent = now
            from mdk_mav.sinks.gcs import ERROR

            self.alert(ERROR, self.short_reason())
        if self._facts_due is not None and now >= self._facts_due:
            self._compare_vehicle()

    def on_message(self, m, now: float) -> None:
        self.facts.push(m)  # the locked vehicle's only (the daemon filters): HEARTBEAT, version, params
        ev = self.health.push(time.time(), m)  # the receive clock the assembler maps samples onto
        if ev:
            self.twin.alerts.note_autopilot(ev)
        if self.idle:
            return
        # the assembler takes the extras' messages too (ATTITUDE_TARGET, NAV_CONTROLLER_OUTPUT: a model that
        # reads att_target had only their training mean live) and ignores the rest; the rates are the state's
        slow = self.rates.push(m, now) if m.get_type() in TELEMETRY else None
        if slow is not None and self.fallback and self.generic is None:
            self._go_generic(self.twin.n_motors, slow[0], f"the vehicle streams {slow[1]} at {slow[0]:.3g} "
                             f"Hz, below the bundled model's {self.rates.model_hz:g} Hz grid")
        elif slow is not None:
            from mdk_mav.sinks.gcs import WARNING

            logger.warning("streams_below_model_rate", stream=slow[1], hz=round(slow[0], 3),
                           model_hz=self.rates.model_hz,
                           message=f"{slow[1]} arrives at {slow[0]:.4g} Hz, below the model's "
                                   f"{self.rates.model_hz:g} Hz grid: the twin sees held samples and its "
                                   "credibility drops; raise the autopilot's stream rates (SRn_ parameters, "
                                   "router limits)")
            self.alert(WARNING, f"streams {slow[0]:.0f} Hz < model {self.rates.model_hz:.0f} Hz")
        for s in self.asm.push(time.time(), m):
            self.step(s, now)
        if self._judge_until is not None and (self.rates.done or now >= self._judge_until):
            self._judge_until = None  # the verdict kept the bundled model: what it held back is said now
            held, self._held = self._held, []
            if held:
                logger.info("held_alerts_said", n=len(held))
            for sev, text in held:
                self.alert(sev, text)

    def step(self, s, now: float):
        """One twin step on sample ``s``; its StepResult, or None when the step failed."""
        if len(s.x) != self.twin.dim:  # cannot happen after check_vehicle; never a retried step failure
            self.idle = self._mismatch(len(s.x) - 6, "the link's samples")
            self._short = f"model {self.twin.n_motors} motors, vehicle has {len(s.x) - 6}: twin off"
            logger.error("frame_mismatch", error=self.idle)
            return None
        t0 = time.perf_counter()
        try:
            r = self.twin.step(s.t, s.x, s.new_segment, s.e)
        except Exception as e:  # e.g. a fine-tune that failed in the worker, re-raised here by poll()
            # The twin starts over on the next sample; the link, the GCS output and earlier
            # evolutions survive. Logged a few times, then counted only, so a persistent fault
            # cannot flood the journal.
            self.step_errors += 1
            if self.step_errors <= MAX_ERRORS_LOGGED:
                logger.error("twin_step_failed", error=f"{type(e).__name__}: {e}", count=self.step_errors)
            self.twin.reset()
            return None
        if self._judge_until is not None and r.alerts:  # the bundled model before the rate verdict: its
            self._held += [a for a in r.alerts if a[0] <= 4]  # WARNINGs wait (said if it stays, dropped if
            r.alerts = tuple(a for a in r.alerts if a[0] > 4)  # the generic twin takes over)
        self.emit("on_step", s, r, (time.perf_counter() - t0) * 1e3, now)
        said = self.scoring.update(s.t, r, {**self.asm.counters,
                                            "rejected": self.twin.counters.get("rejected", 0)})
        if said is not None:
            from mdk_mav.sinks.gcs import INFO, WARNING

            self.alert(WARNING if said[0] == "warning" else INFO, said[1])
        return r

    def on_spoof(self, now: float, active: bool, why: str | None) -> None:
        """A same-id spoofer: no fine-tune starts, none is swapped in while it lasts (the evolver is held
        aside); one that was running when it began learned from its frames and is dropped on resume."""
        tw = self.twin
        if active and self._held_evolver is None and tw.evolver is not None:
            self._held_evolver, tw.evolver = tw.evolver, None
            logger.warning("evolution_suspended", reason=why, finetune_running=self._held_evolver.busy)
        elif not active and self._held_evolver is not None:
            from mdk_mav.twin.evolution import Evolver

            old, self._held_evolver = self._held_evolver, None
            tw.evolver = old if not old.busy else Evolver(old.cfg, tw.counters, old.background, old.horizon,
                                                          old.horizon_channels)
            logger.info("evolution_resumed", dropped_finetune=old.busy)

    def on_reset(self, why: str) -> None:
        self.twin.reset()
        self.asm.reset()  # keeps its counters (nonfinite, out_of_order, ...) for the stats line
        logger.debug("stream_reset", reason=why)
        if why == "vehicle relocked":  # another vehicle: its own frame and streams, its own facts
            from mdk_mav.sources.vehicle_facts import VehicleFacts
            from mdk_mav.state.health_mavlink import HealthMonitor

            self._back_to_model()
            self.health, self.facts = HealthMonitor(), VehicleFacts()
            self.on_link_up(time.monotonic(), False)
