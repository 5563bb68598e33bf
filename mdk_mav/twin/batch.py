"""One Twin over recorded segments: the replay loop every offline user shares (replay, calibration, the
benches), per sample the twin's own step results, concatenated over the segments.

    run = run_twin(model, cfg, segments)         # segments: a StateSeries, Segments or (t, X) pairs

A :class:`TwinRun` holds the per-sample arrays of ``Twin.run_segment`` plus the twin's counters, so nothing
downstream re-derives what the twin decided. Evolution is inline (``evolution.background`` off in replay
configs): deterministic, and equal to stepping.
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass, field

import numpy as np

from mdk_mav import record


@dataclass
class TwinRun:
    """One twin's pass over a flight: the record's columns (``run.C``, ``run.y_hat``, ... - every kept field
    of mdk_mav.record the twin produced; a field it does not produce reads None), concatenated over the
    segments, and what describes the pass as a whole."""

    cols: dict  # field name -> (n, ...) array (mdk_mav.record.columns)
    new_segment: np.ndarray  # True at the first sample of each segment
    counters: dict
    seconds: float
    segment_lengths: list[int] = field(default_factory=list)
    combined: bool = False  # the twin's credibility combined its one-step and H-step terms
    envelope_known: bool = False  # the model carries a training envelope (credibility/envelope.py)
    detector: dict | None = None  # the twin's cusum_params (k, h, unit, source); None: window detector
    started: tuple = ()  # the policy's "twin started" alerts, said before the first sample
    thrust: dict | None = None  # the thrust test's settings (twin/detectors.py), None: it did not run
    detectors: bool = False  # the project's detectors ran (credibility.detector cusum)
    peaks: dict = field(default_factory=dict)  # per detector its largest uncapped evidence (detectors.py)
    alert_lines: list = field(default_factory=list)  # per WARNING its whole line (twin/alerts.py ``lines``)

    def __getattr__(self, name: str):
        cols = self.__dict__.get("cols")
        if cols is not None and name in cols:
            return cols[name]
        if name in record.BY_NAME:
            return None
        raise AttributeError(name)

    @classmethod
    def of(cls, t, x, flags: dict | None = None, **given) -> TwinRun:
        """A run of one segment from columns given by name (tests, tools): the other kept fields of the
        record hold their missing value; ``flags``: which optional fields exist (default: all)."""
        x = np.asarray(x, dtype=np.float64)
        flags = {"horizon": True, "combined": True, "cusum": True, "thrust": True, "detectors": True} \
            if flags is None else flags
        cols = record.columns(len(x), x.shape[1], flags)
        cols["t"][:], cols["x"][:] = np.asarray(t, dtype=np.float64), x
        for name, v in given.items():
            if v is None:
                cols.pop(name, None)
            elif isinstance(cols[name], np.ndarray) and cols[name].dtype == object:
                cols[name][:] = np.array(list(v) + [None], dtype=object)[:-1]
            else:
                cols[name][:] = v
        return cls(cols, np.eye(1, len(x), 0, bool)[0] if len(x) else np.zeros(0, bool), {}, 0.0, [len(x)])

    def event_times(self, outcome: str) -> list[float]:
        return [float(self.t[k]) for k, e in enumerate(self.event) if e == outcome]

    def statustexts(self) -> list[tuple[float, int, str]]:
        """(t, severity, text) of everything the twin told the operator over the pass, in time order."""
        t0 = float(self.t[0]) if len(self.t) else 0.0
        out = [(t0, sev, text) for sev, text in self.started]
        for k in np.flatnonzero([bool(a) for a in self.alerts]).tolist():
            out += [(float(self.t[k]), sev, text) for sev, text in self.alerts[k]]
        return out


def _segments(segments) -> list[tuple[np.ndarray, np.ndarray, np.ndarray | None]]:
    """(t, X, E) from a StateSeries, a list of Segments or a list of (t, X) / (t, X, E); E None without
    extras."""
    segs = getattr(segments, "segments", segments)
    return [(s.t, s.X, getattr(s, "E", None)) if hasattr(s, "X") else
            (s[0], s[1], s[2] if len(s) > 2 else None) for s in segs]


def run_twin(model, cfg, segments, progress: bool = False, desc: str = "twin",
             copy_model: bool = True) -> TwinRun:
    """One Twin over every segment (``copy_model``: on its own copy, so an evolving run leaves the
    caller's model untouched). ``lat_ms`` per sample is its segment's twin time / its samples (batched
    predictions have no per-sample figure)."""
    from tqdm import tqdm

    from mdk_mav.twin.runtime import Twin

    segs = _segments(segments)
    twin = Twin(copy.deepcopy(model) if copy_model else model, cfg)
    twin.alerts.note_autopilot(getattr(segments, "health", None) or ())  # the autopilot's own words
    twin.gate.no_xy = {"x", "y"} <= set(getattr(segments, "missing", None) or ())  # attitude scored only
    started = tuple(twin.alerts.on_start(float(segs[0][0][0]))) if segs and len(segs[0][0]) else ()
    parts: list[dict] = []
    t0 = time.perf_counter()
    try:
        with tqdm(total=sum(len(t) for t, _, _ in segs), desc=desc, unit="sample", disable=not progress,
                  leave=False) as bar:
            for t, X, E in segs:
                s0 = time.perf_counter()
                part = twin.run_segment(t, X, E)
                part["lat_ms"][:] = (time.perf_counter() - s0) * 1000.0 / max(len(t), 1)
                parts.append(part)
                bar.update(len(t))
    finally:
        twin.close()
    seconds = time.perf_counter() - t0
    lengths = [len(t) for t, _, _ in segs]
    cols = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]} if parts else \
        record.columns(0, twin.dim, twin.produces)
    new_seg = np.zeros(sum(lengths), dtype=bool)
    starts = np.cumsum([0] + lengths[:-1])
    new_seg[starts[starts < len(new_seg)]] = True
    return TwinRun(cols, new_seg, dict(twin.counters), seconds, lengths, bool(twin.combined),
                   twin.envelope.known, twin.cusum_params, started, twin.detectors.thrust_info,
                   twin.detectors.enabled, dict(twin.detectors.peaks), list(twin.alerts.lines))
