"""The twin's per-sample record, declared once: what one step produced, and where each fact goes.

``Twin.step`` returns a :class:`StepResult`; a replay keeps the same fields as per-sample columns
(``twin.batch.TwinRun``). Everything downstream is derived from ``FIELDS``: the credibility.csv columns
(``csv``), the NAMED_VALUE_FLOATs the GCS gets live and in annotated.tlog (``gcs``), the fleet rows and the
operator's view (they read the columns by name). A new signal is one ``Field`` here, the line in the twin
that fills it, and - when it is not a plain number - its encoder in the sink (sinks/report.py for the
csv, sinks/gcs.py for MAVLink).

Field kinds and how a missing value is kept in a column: ``float`` NaN; ``flag`` 1 / 0 / NaN (no verdict);
``bool`` False; ``int`` 0; ``vector`` a row of NaN (the state's N + 6 channels); ``object`` None.
``only``: the twin produces the field only in that set-up (``horizon``: credibility.horizon > 1;
``combined``: its H-step Error term; ``cusum``: the CUSUM detector; ``thrust``: the thrust-asymmetry test,
a model calibrated on healthy flights; ``detectors``: the project's detectors, credibility.detector
cusum) - elsewhere the column is absent (None). ``keep`` False: live only, not kept per sample.
"""

from __future__ import annotations

from dataclasses import dataclass, make_dataclass
from dataclasses import field as _field

KINDS = ("float", "flag", "bool", "int", "vector", "object")

# MAV_SEVERITY (MAVLink common.xml), the ``alerts`` field's first element: QGroundControl reads NOTICE and
# worse aloud and flags ERROR and worse as critical
EMERGENCY, ALERT, CRITICAL, ERROR, WARNING, NOTICE, INFO, DEBUG = range(8)


@dataclass(frozen=True)
class Field:
    name: str
    kind: str
    doc: str
    csv: tuple[str, ...] = ()  # credibility.csv columns ("_pred" / "_true": one per state channel)
    gcs: str | None = None  # NAMED_VALUE_FLOAT name (<= 10 bytes), sent when the value is finite
    only: str | None = None  # "horizon" | "combined" | "cusum" | "thrust" | "detectors"
    keep: bool = True


FIELDS: tuple[Field, ...] = (
    Field("t", "float", "sample time, s (the vehicle's clock; tlog time in a replay)", csv=("t",)),
    Field("C", "float", "credibility C(t) in [0, 1]; missing on the ground and while the window fills",
          csv=("C",), gcs="MDK_CRED"),
    Field("error", "float", "raw window one-step Error, normalized units", csv=("Error",), gcs="MDK_ERR"),
    Field("seq", "float", "scaled sequence consistency S", csv=("S",), gcs="MDK_SEQ"),
    Field("triggered", "bool", "an evolution was triggered here (C below gamma long enough)",
          csv=("triggered",)),
    Field("evolved", "bool", "an evolved model was swapped in here", csv=("evolved",)),
    Field("evolutions", "int", "evolved models swapped in so far", gcs="MDK_EVO"),
    Field("lat_ms", "float", "the step's cost, ms (filled by whoever timed it: the daemon, the replay)",
          gcs="MDK_LAT"),
    Field("error_h", "float", "raw window H-step Error (the combined Error term)", csv=("Error_H",),
          gcs="MDK_ERRH", only="combined"),
    Field("reverted", "bool", "a probation ended here and undid its evolution", csv=("reverted",)),
    Field("ground", "bool", "the ground gate held this sample out of scoring", csv=("ground",)),
    Field("envelope", "object", "credibility.envelope verdict: None not judged, () inside, else the "
          "conditions outside", csv=("out_of_envelope", "envelope_features"), gcs="MDK_ENV"),
    Field("alarm", "flag", "the CUSUM's alarm (what raises the WARNING)", csv=("alarm",), only="cusum"),
    Field("alarm_level", "float", "the CUSUM statistic over its threshold h (the WARNING comes at 1)",
          csv=("cusum",), gcs="MDK_ALRM", only="cusum"),
    Field("cusum", "float", "the CUSUM statistic S, in H-step validation means", only="cusum"),
    Field("thrust_alarm", "flag", "the thrust-asymmetry test's alarm (credibility/thrust.py; 1 / 0, empty "
          "where it has no verdict: on the ground, no prediction)", csv=("thrust_alarm",), only="thrust"),
    Field("thrust_evidence", "float", "its largest CUSUM over its threshold (the alarm at 1)",
          csv=("thrust",), gcs="MDK_BIAS", only="thrust"),
    Field("event_alarm", "flag", "a clear event's alarm: tumble, a motor at its limit, the setpoint not "
          "followed (credibility/events.py)", csv=("event_alarm",), only="detectors"),
    Field("event_evidence", "float", "the clear events' largest evidence (1 = at a rule's limit)",
          csv=("event",), gcs="MDK_EVT", only="detectors"),
    Field("finding", "object", "the finding of the detector whose alarm is on (credibility/finding.py: "
          "kind, text, started, numbers; events first, then thrust, then the CUSUM), None = no alarm",
          csv=("finding_kind", "finding"), only="detectors"),
    Field("y_hat", "vector", "one-step prediction of this sample, made at the previous step",
          csv=("_pred",)),
    Field("x", "vector", "the sample itself", csv=("_true",)),
    Field("y_hat_h", "vector", "H-step prediction of this sample", only="horizon"),
    Field("y_pred_next", "vector", "prediction of the next sample", keep=False),
    Field("below", "bool", "C < gamma"),
    Field("event", "object", 'evolution outcome here: "accepted" | "rolled_back" | "reverted" | None'),
    Field("excluded", "object", "why the ground gate held it out (state.segments reasons), None = scored"),
    Field("sample_error", "float", "this sample's one-step error as the Error term averages it (raw "
          "||y - y_hat|| over the channels, deflated by the sensor noise beyond training)"),
    Field("sample_error_h", "float", "this sample's H-step error over the H-step channels (the CUSUM's "
          "input before its unit)", only="horizon"),
    Field("alerts", "object", "what the twin tells the operator here: ((MAV_SEVERITY, text), ...)"),
)
BY_NAME = {f.name: f for f in FIELDS}

StepResult = make_dataclass("StepResult", [(f.name, object, _field(default=None)) for f in FIELDS])
StepResult.__module__ = __name__
StepResult.__doc__ = "One twin step (mdk_mav.record.FIELDS: every field, its meaning and its outputs)."


def produced(f: Field, flags: dict) -> bool:
    """Whether a twin with ``flags`` ({"horizon", "combined", "cusum"} -> bool) produces ``f``."""
    return f.only is None or bool(flags.get(f.only))


def columns(n: int, dim: int, flags: dict) -> dict:
    """Empty per-sample columns of every kept field the twin produces (the missing value of each kind)."""
    import numpy as np

    def empty(f: Field):
        if f.kind in ("float", "flag"):
            return np.full(n, np.nan)
        if f.kind == "bool":
            return np.zeros(n, dtype=bool)
        if f.kind == "int":
            return np.zeros(n, dtype=np.int64)
        if f.kind == "vector":
            return np.full((n, dim), np.nan)
        return np.full(n, None, dtype=object)

    return {f.name: empty(f) for f in FIELDS if f.keep and produced(f, flags)}


def store(cols: dict, k: int, r) -> None:
    """Row ``k`` of ``cols`` from step result ``r`` (a missing value leaves the column's)."""
    for name, col in cols.items():
        v = getattr(r, name)
        if v is not None:
            col[k] = v
