"""The assembled 10-D state: time-aligned segments on one fixed-rate grid."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Segment:
    t: np.ndarray  # (n,) float64 seconds, strictly increasing, on the grid
    X: np.ndarray  # (n, 10) float64 in STATE_FIELDS order, finite

    def __len__(self) -> int:
        return len(self.t)


@dataclass
class Sample:
    t: float
    x: np.ndarray  # (10,)
    new_segment: bool


@dataclass
class StateSeries:
    segments: list[Segment]
    rate_hz: float
    position_source: str  # "local" | "global"
    source: str = ""
    warnings: list[str] = field(default_factory=list)
    motor_channels: list[int] | None = None  # servo channels of m1..mN (state/frame.py), None = unknown
    motors_from: str = ""  # where N came from: "HEARTBEAT MAV_TYPE_HEXAROTOR", "state.motor_channels", ...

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
