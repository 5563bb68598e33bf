"""A disk cache of assembled state series, so a fleet is parsed once, not once per training run.

The key of an entry is a blake2b digest of: the log file's bytes (its content, not its name or mtime:
a renamed or copied log hits, an edited one misses), the state config the log is assembled with (every
``StateConfig`` field, the grid rate included: train assembles later files at the first file's rate) and
the mdk_mav version plus this module's ``FORMAT`` (a new assembler may assemble differently).

An entry is one ``.npz`` (uncompressed: the arrays load with no decoding cost) holding ``t{i}`` / ``X{i}``
(and ``E{i}``, the extra signals, when the log has any) per segment and a JSON ``meta`` (rate, position
source, source name, warnings, segment lengths, extras and where they came from, missing state fields, the
autopilot's health events); written
to a temporary file and renamed into place, so a reader never sees half an entry and two writers of the
same key (two nodes sharing a cache directory) both leave a whole one. An entry that cannot be read back
is a warning naming it, is deleted, and the log is parsed again.

Where: ``train.cache_dir``, or when that is empty ``$XDG_CACHE_HOME/mdk-mav/segments`` (default
``~/.cache/mdk-mav/segments``). Entries are never evicted here: delete the directory to reclaim the space.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mdk_mav import __version__, log
from mdk_mav.settings.state import StateConfig
from mdk_mav.state.series import Segment, StateSeries

logger = log.get(__name__)

FORMAT = 3  # bump when the entry layout changes (2: extras E{i}, missing, health; 3: vehicle)


def default_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "mdk-mav" / "segments"


def content_hash(path: str | Path) -> str:
    """blake2b (160 bits) of the file's bytes, read in 1 MiB blocks."""
    h = hashlib.blake2b(digest_size=20)
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def entry_key(content: str, scfg: StateConfig) -> str:
    """The cache key of a log with content hash ``content`` assembled with ``scfg``."""
    ident = {"format": FORMAT, "mdk_mav": __version__, "content": content, "state": dataclasses.asdict(scfg)}
    blob = json.dumps(ident, sort_keys=True, default=str).encode()
    return hashlib.blake2b(blob, digest_size=20).hexdigest()


@dataclass(frozen=True)
class Entry:
    """What the training stream needs to know of a cached log without loading its arrays."""

    key: str
    path: Path
    source: str
    rate_hz: float
    position_source: str
    lengths: tuple[int, ...]  # samples per segment
    dim: int  # state channels (n_motors + 6), 0 for a log with no segment
    warnings: tuple[str, ...] = ()
    meta: dict = dataclasses.field(default_factory=dict, compare=False)  # extras, missing, health

    def _series(self, z) -> StateSeries:
        from mdk_mav.state.health import HealthEvent

        m = self.meta
        segs = [Segment(z[f"t{i}"], z[f"X{i}"], z[f"E{i}"] if f"E{i}" in z.files else None)
                for i in range(len(self.lengths))]
        return StateSeries(segs, self.rate_hz, self.position_source, self.source, list(self.warnings),
                           extras=tuple(m.get("extras", ())), extras_from=dict(m.get("extras_from", {})),
                           missing=tuple(m.get("missing", ())),
                           health=[HealthEvent(**h) for h in m.get("health", [])],
                           vehicle=dict(m.get("vehicle", {})))

    @property
    def n_samples(self) -> int:
        return sum(self.lengths)

    def load_series(self) -> StateSeries:
        """The whole series (one log's arrays)."""
        with np.load(self.path, allow_pickle=False) as z:
            return self._series(z)

    def load_X(self, i: int) -> np.ndarray:
        """Segment ``i``'s state array (only that member of the file is read)."""
        with np.load(self.path, allow_pickle=False) as z:
            return z[f"X{i}"]

    def load_rows(self, i: int) -> np.ndarray:
        """Segment ``i``'s state and its 12 extras side by side (n, D + 12), NaN where the log has none."""
        with np.load(self.path, allow_pickle=False) as z:
            X = z[f"X{i}"]
            E = z[f"E{i}"] if f"E{i}" in z.files else None
        return rows_of(X, E)


def rows_of(X: np.ndarray, E: np.ndarray | None) -> np.ndarray:
    """The state beside the contract's extras (layout.EXTRA_FIELDS), NaN where there are none."""
    from mdk_mav.layout import N_EXTRA

    E = np.full((len(X), N_EXTRA), np.nan) if E is None else np.asarray(E, dtype=np.float64)
    return np.hstack([np.asarray(X, dtype=np.float64), E])


class SegmentCache:
    def __init__(self, root: str | Path | None = None):
        self.root = Path(root).expanduser() if root else default_dir()

    def path(self, key: str) -> Path:
        return self.root / key[:2] / f"{key}.npz"

    def entry(self, key: str) -> Entry | None:
        """The entry's meta (the arrays stay on disk), None when absent or unreadable (then deleted)."""
        p = self.path(key)
        if not p.exists():
            return None
        try:
            with np.load(p, allow_pickle=False) as z:
                meta = json.loads(bytes(z["meta"]).decode())
                names = set(z.files)
            if meta.get("key") != key or any(f"X{i}" not in names for i in range(len(meta["lengths"]))):
                raise ValueError("entry does not match its key")
            return Entry(key, p, meta["source"], float(meta["rate_hz"]), meta["position_source"],
                         tuple(int(n) for n in meta["lengths"]), int(meta["dim"]), tuple(meta["warnings"]),
                         {k: meta[k] for k in ("extras", "extras_from", "missing", "health", "vehicle")
                          if k in meta})
        except Exception as e:  # noqa: BLE001 -- any damage means: parse the log again
            logger.warning("cache_entry_corrupt", path=str(p), error=f"{type(e).__name__}: {e}",
                           action="re-parsing the log")
            p.unlink(missing_ok=True)
            return None

    def load(self, key: str) -> StateSeries | None:
        """The whole series of an entry, or None (absent or unreadable: the caller parses the log)."""
        e = self.entry(key)
        if e is None:
            return None
        try:
            with np.load(e.path, allow_pickle=False) as z:
                return e._series(z)
        except Exception as err:  # noqa: BLE001
            logger.warning("cache_entry_corrupt", path=str(e.path), error=f"{type(err).__name__}: {err}",
                           action="re-parsing the log")
            e.path.unlink(missing_ok=True)
            return None

    def put(self, key: str, series: StateSeries) -> Entry:
        """Store ``series`` under ``key`` atomically; returns its entry."""
        p = self.path(key)
        p.parent.mkdir(parents=True, exist_ok=True)
        lengths = [len(s) for s in series.segments]
        dim = int(series.segments[0].X.shape[1]) if series.segments else 0
        extra = {"extras": list(series.extras), "extras_from": dict(series.extras_from),
                 "missing": list(series.missing), "health": [dataclasses.asdict(h) for h in series.health],
                 "vehicle": dict(series.vehicle)}
        meta = {"key": key, "source": series.source, "rate_hz": float(series.rate_hz),
                "position_source": series.position_source, "lengths": lengths, "dim": dim,
                "warnings": [str(w) for w in series.warnings], **extra}
        arrays = {"meta": np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)}
        for i, s in enumerate(series.segments):
            arrays[f"t{i}"] = np.asarray(s.t, dtype=np.float64)
            arrays[f"X{i}"] = np.asarray(s.X, dtype=np.float64)
            if s.E is not None:
                arrays[f"E{i}"] = np.asarray(s.E, dtype=np.float64)
        fd, tmp = tempfile.mkstemp(prefix=f".{key}.", suffix=".tmp", dir=p.parent)
        try:
            with os.fdopen(fd, "wb") as fh:
                np.savez(fh, **arrays)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, p)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return Entry(key, p, series.source, float(series.rate_hz), series.position_source, tuple(lengths),
                     dim, tuple(meta["warnings"]), extra)

