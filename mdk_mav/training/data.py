"""Training data: logs -> assembled series (in memory, or through the segment cache) -> held-out flights ->
the nominal airborne pieces the model trains and validates on.

    flights = load(paths, val_paths, cfg, stream=False)   # one InputError for the first bad log
    flights = load(paths, val_paths, cfg, stream=True)    # the cache and a process pool; bad logs skipped
    parts = pieces(flights, cfg, history, chunk_samples)  # train / val pieces, the split, counts by label

Both ways give the same entries interface (``load_series``, ``load_X``, ``lengths``, ``dim``), so what
follows - the held-out choice, the airborne gate, the pieces, the chunks - is one code path. Every file
after the first is assembled at the first file's grid rate so that one model sees one grid. Validation is
``val_paths`` when given, else whole flights held out (train.val_split "flights", two or more logs), else
the last val_fraction of each flight (a time split, which leaks the flight's conditions).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mdk_mav import layout
from mdk_mav.config import Config
from mdk_mav.errors import InputError
from mdk_mav.training import dataset, distributed


@dataclass(frozen=True)
class MemoryEntry:
    """An assembled log held in memory, seen through the cache entry's interface."""

    series: object  # StateSeries
    path: Path

    key = None  # not cached: provenance is the file's sha256

    @property
    def lengths(self) -> tuple[int, ...]:
        return tuple(len(s) for s in self.series.segments)

    @property
    def dim(self) -> int:
        return int(self.series.segments[0].X.shape[1]) if self.series.segments else 0

    @property
    def n_samples(self) -> int:
        return sum(self.lengths)

    @property
    def position_source(self) -> str:
        return self.series.position_source

    @property
    def warnings(self) -> tuple[str, ...]:
        return tuple(self.series.warnings)

    def load_series(self):
        return self.series

    def load_X(self, i: int) -> np.ndarray:
        return self.series.segments[i].X

    def load_rows(self, i: int) -> np.ndarray:
        from mdk_mav.state.cache import rows_of

        seg = self.series.segments[i]
        return rows_of(seg.X, seg.E)


@dataclass
class Flights:
    """The run's logs: ``entries[:n_train]`` train, the rest validate; their paths, grid rate and split."""

    entries: list
    paths: list[str]
    n_train: int
    rate_hz: float
    split: str  # "given" | "flights" | "time"
    fleet: dict = field(default_factory=dict)  # cache / pool statistics of a streamed run

    @property
    def train_entries(self) -> list:
        return self.entries[: self.n_train]

    @property
    def val_entries(self) -> list:
        return self.entries[self.n_train :]

    @property
    def val_names(self) -> list[str]:
        return [Path(p).name for p in self.paths[self.n_train :]]

    def n_motors(self) -> int:
        """Motors of the frame the logs come from; an InputError when they mix frames."""
        dims = {e.dim for e in self.entries if e.dim}
        if len(dims) > 1:
            have = ", ".join(str(d - layout.N_POSE) for d in sorted(dims))
            raise InputError(f"training data mixes frames ({have} motors): train one model per frame")
        return dims.pop() - layout.N_POSE if dims else 4


def pick_val_flights(names: list[str], fraction: float, seed: int) -> list[int]:
    """Indices of the flights held out whole for validation: round(fraction * n), at least 1 and leaving
    at least 1 to train on; drawn with ``seed`` from the flights sorted by name, so the choice does not
    depend on the order they were given in. Fewer than two flights: none (a time split is the fallback)."""
    n = len(names)
    if n < 2 or fraction <= 0:
        return []
    k = min(max(1, int(round(fraction * n))), n - 1)
    order = sorted(range(n), key=lambda i: (names[i], i))
    rng = np.random.default_rng(seed)
    return sorted(order[i] for i in rng.permutation(n)[:k])


def _in_memory(paths, val_paths, cfg: Config, progress: bool) -> tuple[list, list, float]:
    import sys

    from mdk_mav.state.logs import assemble_log

    progress = progress and sys.stderr.isatty()  # no progress bars into logs or pipes

    def one(p, rate):
        scfg = cfg.state if rate is None else dataclasses.replace(cfg.state, rate_hz=float(rate))
        s = assemble_log(p, scfg, progress=progress)  # any format, by content
        if not s.segments:
            raise InputError(f"{p}: no usable state samples (see `mdk-mav inspect {p}`)")
        return MemoryEntry(s, Path(p))

    first = one(paths[0], None)
    rate = first.series.rate_hz
    return [first] + [one(p, rate) for p in paths[1:]], [one(p, rate) for p in val_paths], rate


def _cached(paths, val_paths, cfg: Config, ctx, progress: bool):
    from mdk_mav.state import pool
    from mdk_mav.state.cache import SegmentCache

    tcfg = cfg.train
    store = SegmentCache(tcfg.cache_dir or None)
    jobs = tcfg.jobs if ctx.local_rank == 0 else 1

    def assemble():
        got = pool.assemble_many(paths, cfg.state, store, jobs, progress and ctx.is_main, tcfg.cache)
        vscfg = cfg.state if got.rate_hz is None else dataclasses.replace(cfg.state, rate_hz=got.rate_hz)
        return got, pool.assemble_many(val_paths, vscfg, store, jobs, False, tcfg.cache)

    if ctx.local_rank == 0:  # one assembler per node; the other ranks then find every entry cached
        got, vgot = assemble()
    distributed.barrier()
    if ctx.local_rank != 0:
        got, vgot = assemble()
    if not got.entries:
        why = got.skipped[0][1] if len(got.skipped) == 1 else f"none of the {len(paths)} logs is usable"
        raise InputError(why)
    stats = {"logs": len(got.entries), "skipped": [{"log": p, "reason": r} for p, r in got.skipped],
             "cached": got.hits, "parsed": got.parsed,
             "assemble_seconds": round(got.seconds + vgot.seconds, 3),
             "skipped_val": len(vgot.skipped)}
    return (list(got.entries), list(got.paths)), (list(vgot.entries), list(vgot.paths)), got.rate_hz, stats


def load(paths, val_paths, cfg: Config, stream: bool = False, ctx: distributed.Context | None = None,
         progress: bool = True) -> Flights:
    """The run's logs assembled (module docstring), with the flights held out for validation."""
    ctx = ctx or distributed.Context()
    paths, val_paths = [str(p) for p in paths], [str(p) for p in (val_paths or [])]
    if stream:
        (entries, tpaths), (ventries, vpaths), rate, stats = _cached(paths, val_paths, cfg, ctx, progress)
    else:
        entries, ventries, rate = _in_memory(paths, val_paths, cfg, progress)
        tpaths, vpaths, stats = list(paths), list(val_paths), {}
    tcfg = cfg.train
    held = [] if val_paths or tcfg.val_split != "flights" else pick_val_flights(
        [str(p) for p in tpaths], tcfg.val_fraction, tcfg.seed)
    if held:
        ventries, vpaths = [entries[i] for i in held], [tpaths[i] for i in held]
        entries = [e for i, e in enumerate(entries) if i not in held]
        tpaths = [p for i, p in enumerate(tpaths) if i not in held]
    split = "given" if (val_paths and not held) else ("flights" if held else "time")
    return Flights(entries + ventries, tpaths + vpaths, len(entries), rate, split, stats)


# ------------------------------------------------------------------------------------------ pieces
def airborne_spans(series, cfg: Config) -> tuple[list[tuple[int, int, int]], dict]:
    """The flight's nominal airborne stretches (train.airborne_only; mdk_mav.state.segments) as (segment
    index, start, end) spans, and the sample counts by label. With airborne_only off every segment is kept
    whole."""
    from mdk_mav.state import segments as sg

    ccfg = cfg.credibility
    gate = sg.AirborneGate(ccfg.ground_idle, ccfg.ground_height_m, ccfg.max_tilt_deg, ccfg.max_speed_m_s,
                           ccfg.jump_hold_s, enabled=cfg.train.airborne_only)
    labels = sg.label_series(series.segments, gate)
    spans = []
    for i, lab in enumerate(labels):
        keep = sg.training_mask(lab, series.rate_hz, cfg.train.exclude_margin_s if cfg.train.airborne_only
                                else 0.0)
        spans += [(i, a, b) for a, b in sg.runs(keep)]
    return spans, sg.count(labels)


def airborne_parts(series, cfg: Config) -> tuple[list, dict]:
    """``airborne_spans`` as Segments, and the counts by label (with the look-back ``margin``)."""
    from mdk_mav.state import segments as sg
    from mdk_mav.state.series import Segment

    spans, counts = airborne_spans(series, cfg)
    segs = series.segments
    parts = [Segment(segs[i].t[a:b], segs[i].X[a:b], None if segs[i].E is None else segs[i].E[a:b])
             for i, a, b in spans]
    counts["margin"] = counts[sg.AIRBORNE] - sum(len(p) for p in parts)  # airborne, cut by the look-back
    return parts, counts


def _spans(entries, cfg: Config, first: int) -> tuple[list, dict]:
    """Every entry's airborne spans as (entry index, segment, start, stop), one log loaded at a time, and
    the counts by label summed."""
    from mdk_mav.state import segments as sg

    spans, counts = [], {}
    for j, e in enumerate(entries):
        sp, c = airborne_spans(e.load_series(), cfg)
        spans += [(first + j, i, a, b) for i, a, b in sp]
        c["margin"] = c[sg.AIRBORNE] - sum(b - a for _, a, b in sp)
        for k, v in c.items():
            counts[k] = counts.get(k, 0) + int(v)
    return spans, counts


@dataclass
class Parts:
    train: list  # dataset.Piece, every one (what the samples are drawn from)
    val: list
    excluded: dict  # {"train": counts by label, "val": ..., "rate_hz": grid}


def pieces(flights: Flights, cfg: Config, overlap: int, chunk_samples: int = 0) -> Parts:
    """The flights' nominal airborne pieces (cut at ``chunk_samples`` with ``overlap``, 0 = never), the
    time split when no flight validates, and the excluded samples by label. An InputError when nothing is
    left to train on."""
    n = flights.n_train
    tspans, tcounts = _spans(flights.train_entries, cfg, 0)
    vspans, vcounts = _spans(flights.val_entries, cfg, n)
    tr = dataset.pieces(tspans, chunk_samples, overlap)
    va = dataset.pieces(vspans, chunk_samples, overlap)
    if not tr:
        names = ", ".join(Path(p).name for p in flights.paths[:n][:5]) + (" ..." if n > 5 else "")
        raise InputError(f"no nominal airborne samples to train on in {names} (all on the ground, tipped "
                         "or after position jumps; see `mdk-mav inspect`, or set train.airborne_only: false)")
    if not va:
        tr, va = dataset.split_by_time(tr, cfg.train.val_fraction)
    return Parts(tr, va, {"train": tcounts, "val": vcounts, "rate_hz": flights.rate_hz})


def tails(flights: Flights, chunk: list) -> list[tuple[np.ndarray, np.ndarray]]:
    """(t, X) of validation pieces (the time split's tails), for the calibration."""
    out = []
    for p in chunk:
        seg = flights.entries[p.entry].load_series().segments[p.seg]
        out.append((seg.t[p.start : p.stop], seg.X[p.start : p.stop]))
    return out


def provenance(flights: Flights) -> dict:
    """What the checkpoint records of its data: each file with its sha256 (in memory) or cache key."""
    from mdk_mav.model import checkpoint

    def ident(p, e):
        if e.key is None:
            return {"file": Path(p).name, "sha256": checkpoint.sha256_file(p)}
        return {"file": Path(p).name, "cache_key": e.key}

    pairs = list(zip(flights.paths, flights.entries, strict=True))
    out = {"train": [ident(p, e) for p, e in pairs[: flights.n_train]],
           "val": [ident(p, e) for p, e in pairs[flights.n_train :]],
           "position_source": sorted({e.position_source for e in flights.entries}),
           "warnings": [w for e in flights.entries for w in e.warnings][:20]}
    if flights.fleet:
        out["skipped"] = len(flights.fleet["skipped"]) + flights.fleet.get("skipped_val", 0)
    return out
