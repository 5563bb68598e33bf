"""Training windows streamed from the segment cache: a fleet in shuffled chunks, memory bounded.

A *piece* is a slice of one cached segment (``Piece(entry, seg, start, stop)``). The fleet's pieces are
grouped into *chunks* of at most ``chunk_samples`` samples; one chunk at a time is loaded from the cache
(``Entry.load_X``), turned into network inputs (``fit.cache``) and trained on, so memory holds one chunk,
whatever the number of logs. Which pieces share a chunk is drawn anew each epoch from (seed, epoch), so
a batch mixes windows of many flights and the chunk order changes between epochs.

Exactness: a fleet that fits in one chunk is one chunk holding every piece in input order, which is the
in-memory training set of ``mdk-mav train`` sample for sample. A segment longer than a chunk is cut into
pieces that overlap by ``overlap`` samples (the model's history + train.rollout_steps + 1), so every
training window of the segment is in a piece: exactly one for the multi-step models (MDK, Koopman), and
for the others the ``rollout_steps - 1`` windows before each cut in two.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mdk_mav.state.cache import Entry


@dataclass(frozen=True, order=True)
class Piece:
    entry: int  # index into the entry list
    seg: int
    start: int
    stop: int

    @property
    def n(self) -> int:
        return self.stop - self.start


def pieces(spans, max_len: int = 0, overlap: int = 0) -> list[Piece]:
    """One piece per (entry, segment, start, stop) span, a span longer than ``max_len`` (> 0) cut into
    overlapping pieces of at most ``max_len`` samples."""
    out = []
    for e, s, start, stop in spans:
        if max_len <= overlap or stop - start <= max_len:
            out.append(Piece(e, s, start, stop))
            continue
        a = start
        while True:
            b = min(a + max_len, stop)
            out.append(Piece(e, s, a, b))
            if b == stop:
                break
            a = b - overlap
    return out


def whole(entries: Sequence[Entry]) -> list[tuple[int, int, int, int]]:
    """Every segment of every entry as a span."""
    return [(e, s, 0, n) for e, entry in enumerate(entries) for s, n in enumerate(entry.lengths)]


def split_by_time(ps: Sequence[Piece], fraction: float) -> tuple[list[Piece], list[Piece]]:
    """``fit.split_by_time`` on pieces: the last ``fraction`` of each held out for validation."""
    train, val = [], []
    for p in ps:
        cut = p.start + int(round(p.n * (1.0 - fraction)))
        if fraction > 0 and cut < p.stop:
            val.append(Piece(p.entry, p.seg, cut, p.stop))
        train.append(Piece(p.entry, p.seg, p.start, cut))
    return train, val


def chunks(ps: Sequence[Piece], chunk_samples: int, seed: int, epoch: int) -> list[list[Piece]]:
    """The pieces grouped into chunks of at most ``chunk_samples`` samples (a longer piece alone), the
    grouping drawn from (seed, epoch); pieces keep their input order inside a chunk."""
    ps = list(ps)
    if sum(p.n for p in ps) <= chunk_samples:
        return [ps] if ps else []
    # epoch -1 (the sample) and -2 (validation order) are draws of their own: entropy must be >= 0
    order = np.random.default_rng([int(seed) % (2**32), int(epoch) + 3]).permutation(len(ps))
    groups, cur, n = [], [], 0
    for i in order:
        if cur and n + ps[i].n > chunk_samples:
            groups.append(sorted(cur))
            cur, n = [], 0
        cur.append(int(i))
        n += ps[i].n
    if cur:
        groups.append(sorted(cur))
    return [[ps[i] for i in g] for g in groups]


def load(entries: Sequence[Entry], chunk: Sequence[Piece], rows: bool = False) -> list[np.ndarray]:
    """The state arrays of a chunk's pieces (each segment read once per chunk); ``rows``: the state and
    its 12 extras side by side (a model that reads the extras)."""
    out, seen = [], {}
    for p in chunk:
        k = (p.entry, p.seg)
        if k not in seen:
            seen.clear()  # pieces of one segment are adjacent in a chunk: keep only the current segment
            e = entries[p.entry]
            seen[k] = e.load_rows(p.seg) if rows else e.load_X(p.seg)
        out.append(seen[k][p.start : p.stop])
    return out


def sample(entries: Sequence[Entry], ps: Sequence[Piece], max_samples: int, seed: int,
           rows: bool = False) -> list[np.ndarray]:
    """At most ``max_samples`` samples of pieces drawn across flights (all of them when they fit): what
    the normalization, the metrics and the baseline comparison are computed on."""
    got = chunks(ps, max_samples, seed, epoch=-1)
    return load(entries, got[0], rows) if got else []


def rank_rows(perm, rank: int, world: int):
    """Rank ``rank``'s share of a permutation shared by all ranks: every ``world``-th element, the tail
    cut so that every rank gets as many (and so makes as many optimizer steps: DDP all-reduces each)."""
    n = (len(perm) // world) * world
    return perm[rank:n:world]
