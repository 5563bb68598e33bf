"""The assembled state: time-aligned segments on one fixed-rate grid, with the extra signals beside it.

``X`` is the state the twin predicts and scores (N motors, x y z, roll pitch yaw); ``E`` holds the extra
signals of :data:`mdk_mav.layout.EXTRA_FIELDS` on the same grid points (NaN where a group is missing or
stale: an extra never drops a sample). ``StateSeries.extras`` names the groups with data, ``missing`` the
state fields that were not measured (filled with 0, e.g. ``("x", "y")`` without an EKF position) and
``health`` the autopilot's own records (:mod:`mdk_mav.state.health`), ``vehicle`` which vehicle it is
(:mod:`mdk_mav.state.identity`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mdk_mav.layout import N_EXTRA


@dataclass
class Segment:
    t: np.ndarray  # (n,) float64 seconds, strictly increasing, on the grid
    X: np.ndarray  # (n, 10) float64 in STATE_FIELDS order, finite
    E: np.ndarray | None = None  # (n, 12) float64 in EXTRA_FIELDS order, NaN where unavailable / stale

    def __len__(self) -> int:
        return len(self.t)


@dataclass
class Sample:
    t: float
    x: np.ndarray  # (10,)
    new_segment: bool
    e: np.ndarray | None = None  # (12,) extras at this grid point, NaN where unavailable


@dataclass
class StateSeries:
    segments: list[Segment]
    rate_hz: float
    position_source: str  # "local" | "global" | "baro" (z only; x, y in ``missing``)
    source: str = ""
    warnings: list[str] = field(default_factory=list)
    motor_channels: list[int] | None = None  # servo channels of m1..mN (sources/frame.py), None = unknown
    motors_from: str = ""  # where N came from: "HEARTBEAT MAV_TYPE_HEXAROTOR", "state.motor_channels", ...
    extras: tuple[str, ...] = ()  # EXTRA_GROUPS with data in this log / link
    extras_from: dict[str, str] = field(default_factory=dict)  # group -> message / record it came from
    missing: tuple[str, ...] = ()  # state fields not measured (0 in X), e.g. ("x", "y")
    health: list = field(default_factory=list)  # [state.health.HealthEvent], time order, sample clock
    vehicle: dict = field(default_factory=dict)  # which vehicle (state.identity.identity_of), JSON-ready

    @property
    def n_samples(self) -> int:
        return sum(len(s) for s in self.segments)

    @property
    def duration_s(self) -> float:
        return sum(len(s) / self.rate_hz for s in self.segments)

    def concat(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(t, X, segment_index) over all segments, for CSV export and plotting."""
        if not self.segments:
            return np.zeros(0), np.zeros((0, 10)), np.zeros(0, dtype=int)
        t = np.concatenate([s.t for s in self.segments])
        X = np.concatenate([s.X for s in self.segments])
        idx = np.concatenate([np.full(len(s), i) for i, s in enumerate(self.segments)])
        return t, X, idx

    def concat_extras(self) -> np.ndarray:
        """(n, 12) E over all segments (NaN rows for a segment without extras)."""
        parts = [s.E if s.E is not None else np.full((len(s), N_EXTRA), np.nan) for s in self.segments]
        return np.concatenate(parts) if parts else np.zeros((0, N_EXTRA))


class Collect:
    """The assembler's samples into segments (t, X and the extras E), for every format."""

    def __init__(self) -> None:
        self.segs: list[tuple[list[float], list[np.ndarray], list[np.ndarray]]] = []

    def __call__(self, samples: list[Sample]) -> None:
        segs = self.segs
        for s in samples:
            if s.new_segment or not segs:
                segs.append(([], [], []))
            seg = segs[-1]
            seg[0].append(s.t)
            seg[1].append(s.x)
            seg[2].append(s.e)

    def segments(self) -> list[Segment]:
        out = [Segment(np.asarray(ts, dtype=float), np.vstack(xs), np.vstack(es)) for ts, xs, es in self.segs]
        self.segs = []
        return out

    @staticmethod
    def extras_into(series: StateSeries, sources: dict[str, str]) -> None:
        """``series.extras``: the groups with a value in some sample (E is None for all segments without
        any), with where each came from."""
        from mdk_mav.layout import EXTRA_GROUPS, extra_slice

        have = [g for g in EXTRA_GROUPS
                if any(np.isfinite(s.E[:, extra_slice(g)]).any() for s in series.segments)]
        series.extras = tuple(have)
        series.extras_from = {g: sources.get(g, "") for g in have}
        if not have:
            for s in series.segments:
                s.E = None
