"""The generic twin for a log no model of this vehicle can run (issue 22 item 1): when, why, how it is set.

``replay LOG`` without ``--model`` runs the bundled model when it can. When the bundled model refuses the
log - streams slower than its grid, or another frame (motor count) - there is no model of this vehicle,
and instead of refusing, replay runs the generic twin (model/generic.py: a kinematic prior with constants
in seconds) at the log's own rate and frame:

    why = fallback_reason(model, plan, slowest, cfg)     # None: the bundled model runs
    g = generic_for(series, cfg)                         # at the series' rate and N, levels from its start

Its error levels come from the log's first minute of nominal airborne flight (``warmup``: at most a third
of the airborne samples), so C judges the rest against this vehicle's own noise; a change present from
take-off is then "normal" for it. Its WARNINGs come only from the clear events (credibility/events.py:
tumble, a motor at its limit, the setpoint not followed): it has no healthy level of this vehicle for a
CUSUM or a thrust test, and it never evolves. What it can and cannot tell is said in ``CAN`` / ``CANNOT``
(terminal, summary.json ``generic``, report.png, the GCS NOTICE ``model.generic.LABEL``).
"""

from __future__ import annotations

WARMUP_S = 60.0  # the first minute of airborne flight (at most a third of it) sets the error levels
CAN = ("a motor stopped or at its limit, a tumble past 60 deg, the attitude setpoint not followed for 1 s "
       "(the clear events; WARNING)", "the autopilot's own health records beside them",
       "C against this log's own first airborne minute (a change within the flight, telemetry only)")
CANNOT = ("whether this vehicle is healthy: it has no healthy flight of this vehicle to compare with",
          "a fault present from take-off (it sets its levels on the first airborne minute)",
          "a subtle change (thrust asymmetry, a damaged propeller): that needs a model trained and "
          "calibrated on this vehicle (mdk-mav train, mdk-mav calibrate)")


def warmup(series, cfg, seconds: float = WARMUP_S) -> tuple[list, float | None]:
    """(the first ``seconds`` - at most a third - of nominal airborne samples as Segments with their
    extras, the time of the last one; None without airborne samples)."""
    from mdk_mav.state.series import Segment
    from mdk_mav.training.data import airborne_spans

    spans = airborne_spans(series, cfg)[0]
    total = sum(b - a for _, a, b in spans)
    out, left, end = [], min(int(round(seconds * series.rate_hz)), total // 3), None
    for i, a, b in spans:
        if left <= 0:
            break
        seg = series.segments[i]
        b = min(b, a + left)
        out.append(Segment(seg.t[a:b], seg.X[a:b], None if seg.E is None else seg.E[a:b]))
        left -= b - a
        end = float(seg.t[b - 1])
    return out, end


def fallback_reason(model, n_log: int | None, slowest: float | None, cfg) -> str | None:
    """Why the bundled ``model`` cannot run this log (one line), None when it can: streams slower than its
    grid (``state.checks.grid_rate``'s refusal) or another motor count. An explicit ``state.rate_hz`` that
    is not the model's stays a config error (the operator asked for it)."""
    from mdk_mav.errors import InputError
    from mdk_mav.state.checks import grid_rate, model_rate

    if n_log is not None and n_log != int(getattr(model, "n_motors", 4)):
        return (f"the bundled model is for {int(getattr(model, 'n_motors', 4))} motors, this vehicle has "
                f"{n_log}")
    try:
        grid_rate(cfg.state.rate_hz, model_rate(model), slowest)
    except InputError:
        return (f"the bundled model's grid is {model_rate(model):g} Hz, the log's streams "
                f"{slowest:.3g} Hz")
    return None


def generic_for(series, cfg, levels: bool = True):
    """The generic model for ``series``: its N motors, at its grid rate, with the H-step horizon of
    ``cfg``; ``levels``: the error levels from the series' own first airborne minute (else the per-rate
    table of model/generic.py). Its ``meta["generic"]`` says what it is and where its levels came from."""
    from mdk_mav.model.generic import LABEL, Generic

    seg = next((s for s in series.segments if len(s)), None)
    n = int(seg.X.shape[1]) - 6 if seg is not None else 4
    horizon = int(cfg.credibility.horizon)
    g = Generic(n_motors=n, rate_hz=float(series.rate_hz)).at_rate(float(series.rate_hz), (horizon,))
    source = "the per-rate table (simulated flights)" if g.meta.get("val_error_level") else None
    end = None
    if levels:
        warm, end = warmup(series, cfg)
        warm = [s for s in warm if len(s) > g.history + 1]
        if warm:
            g.levels_from(warm, (horizon,))
            source = f"the first {sum(map(len, warm)) / series.rate_hz:.0f} s of airborne flight of this log"
    g.meta["generic"] = {"label": LABEL, "levels_from": source, "levels_until_t": end,
                         "can": list(CAN), "cannot": list(CANNOT)}
    return g
