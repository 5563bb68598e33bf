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


@dataclass
class TwinRun:
    """One twin's pass over a flight, per sample (concatenated segments)."""

    t: np.ndarray
    y_hat: np.ndarray  # (n, N + 6) one-step prediction, NaN where there is none
    C: np.ndarray  # NaN while undefined
    error: np.ndarray
    seq: np.ndarray
    triggered: np.ndarray
    evolved: np.ndarray
    event: list  # the twin's outcome per sample: None / "accepted" / "rolled_back" / "reverted"
    ground: np.ndarray  # held out of scoring by the ground gate
    reverted: np.ndarray
    error_h: np.ndarray | None  # window H-step error (combined credibility), else None
    new_segment: np.ndarray  # True at the first sample of each segment
    lat_ms: np.ndarray  # the segment's twin time / its samples (batched: no per-sample figure)
    counters: dict
    seconds: float
    segment_lengths: list[int] = field(default_factory=list)
    y_hat_h: np.ndarray | None = None  # (n, N + 6) H-step prediction (credibility.horizon > 1), else None
    combined: bool = False  # the twin's credibility combined its one-step and H-step terms
    excluded: np.ndarray | None = None  # why the gate held a sample out (state.segments), None = scored
    envelope: np.ndarray | None = None  # StepResult.envelope per sample (None not judged, () inside)
    envelope_known: bool = False  # the model carries a training envelope (credibility/envelope.py)
    alarm: np.ndarray | None = None  # credibility.detector cusum: 1 / 0 / NaN (no verdict); else None
    cusum: np.ndarray | None = None  # ... the CUSUM statistic S (H-step validation means)
    detector: dict | None = None  # the twin's cusum_params (k, h, unit, source); None: window detector
    sample_error: np.ndarray | None = None  # StepResult.sample_error per sample (NaN where no C)

    def event_times(self, outcome: str) -> list[float]:
        return [float(self.t[k]) for k, e in enumerate(self.event) if e == outcome]


def _segments(segments) -> list[tuple[np.ndarray, np.ndarray]]:
    """(t, X) pairs from a StateSeries, a list of Segments or a list of (t, X)."""
    segs = getattr(segments, "segments", segments)
    return [(s.t, s.X) if hasattr(s, "X") else (s[0], s[1]) for s in segs]


def run_twin(model, cfg, segments, progress: bool = False, desc: str = "twin",
             copy_model: bool = True) -> TwinRun:
    """One Twin over every segment (``copy_model``: on its own copy, so an evolving run leaves the
    caller's model untouched)."""
    from tqdm import tqdm

    from mdk_mav.twin.runtime import Twin

    segs = _segments(segments)
    twin = Twin(copy.deepcopy(model) if copy_model else model, cfg)
    parts: list[dict] = []
    lat: list[np.ndarray] = []
    t0 = time.perf_counter()
    try:
        with tqdm(total=sum(len(t) for t, _ in segs), desc=desc, unit="sample", disable=not progress,
                  leave=False) as bar:
            for t, X in segs:
                s0 = time.perf_counter()
                parts.append(twin.run_segment(t, X))
                lat.append(np.full(len(t), (time.perf_counter() - s0) * 1000.0 / max(len(t), 1)))
                bar.update(len(t))
    finally:
        twin.close()
    seconds = time.perf_counter() - t0
    lengths = [len(t) for t, _ in segs]

    def cat(key, dtype=None):
        if not parts:
            return np.zeros((0, twin.dim) if key == "y_hat" else 0, dtype=dtype or float)
        return np.concatenate([p[key] for p in parts])

    new_seg = np.zeros(sum(lengths), dtype=bool)
    starts = np.cumsum([0] + lengths[:-1])
    new_seg[starts[starts < len(new_seg)]] = True
    error_h = cat("error_h") if parts and all("error_h" in p for p in parts) else None
    event = [e for p in parts for e in p["event"].tolist()]
    y_hat_h = cat("y_hat_h") if parts and all("y_hat_h" in p for p in parts) else None
    return TwinRun(cat("t"), cat("y_hat"), cat("C"), cat("error"), cat("seq"), cat("triggered", bool),
                   cat("evolved", bool), event, cat("ground", bool), cat("reverted", bool), error_h, new_seg,
                   np.concatenate(lat) if lat else np.zeros(0), dict(twin.counters), seconds, lengths,
                   y_hat_h, bool(twin.combined), cat("excluded", object), cat("envelope", object),
                   twin.envelope.known,
                   cat("alarm") if parts and all("alarm" in p for p in parts) else None,
                   cat("cusum") if parts and all("cusum" in p for p in parts) else None,
                   twin.cusum_params, cat("sample_error"))
