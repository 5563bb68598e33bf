"""Assembling a fleet of logs: each log parsed once into the segment cache, many at a time.

``assemble_many`` hashes each log, takes its series from the cache (``state/cache.py``) when the entry is
there and otherwise assembles it (``state.logs.assemble_log``, any format) in a process pool and stores
it. It returns the cache entries, not the arrays: the parent process never holds the fleet in memory,
the training stream (``training/dataset.py``) reads segments from the entries when it needs them.

The first good log fixes the grid rate (the config's, or what "auto" chose for it) and every other log
is assembled on that grid, as ``mdk-mav train`` always did: one model sees one grid. A log that cannot
be read, or that has no usable state sample, is a one-line warning naming it and is left out; the caller
reports how many were (``Assembled.skipped``). Workers are spawned, not forked: the parent may already
hold torch's thread pools or a gloo process group, which a fork would copy in an unusable state.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

from mdk_mav import log
from mdk_mav.errors import MdkError
from mdk_mav.settings.state import StateConfig
from mdk_mav.state.cache import Entry, SegmentCache, content_hash, entry_key

logger = log.get(__name__)


@dataclass
class Assembled:
    entries: list[Entry] = field(default_factory=list)  # good logs, in input order
    paths: list[Path] = field(default_factory=list)  # the log file of each entry
    skipped: list[tuple[str, str]] = field(default_factory=list)  # (log, one-line reason)
    hits: int = 0  # entries taken from the cache
    parsed: int = 0  # logs assembled (and stored) in this run
    seconds: float = 0.0

    @property
    def rate_hz(self) -> float | None:
        return self.entries[0].rate_hz if self.entries else None


def one(path: str, scfg: StateConfig, root: str, use_cache: bool = True) -> tuple[str, object, bool]:
    """Entry of one log: ("ok", Entry, from_cache) or ("bad", reason, False). Runs in a worker."""
    from mdk_mav.state.logs import assemble_log

    cache = SegmentCache(root)
    try:
        key = entry_key(content_hash(path), scfg)
        hit = cache.entry(key) if use_cache else None
        if hit is not None:
            return "ok", hit, True
        series = assemble_log(path, scfg)
    except (MdkError, OSError, ValueError) as e:  # a damaged log must not stop the fleet
        return "bad", str(e).splitlines()[0] if str(e) else type(e).__name__, False
    if not series.segments:
        return "bad", f"{path}: no usable state samples (see `mdk-mav inspect {path}`)", False
    return "ok", cache.put(key, series), False


def _lookup(path: Path, scfg: StateConfig, cache: SegmentCache) -> Entry | None:
    try:
        return cache.entry(entry_key(content_hash(path), scfg))
    except OSError:
        return None  # unreadable: the worker says so in its one line


def _worker_init(level: str) -> None:
    from mdk_mav import process

    process.configure(level, "auto")


def assemble_many(paths, scfg: StateConfig, cache: SegmentCache, jobs: int = 0, progress: bool = True,
                  use_cache: bool = True, log_level: str = "warning") -> Assembled:
    """Every log of ``paths`` into ``cache`` (see the module docstring); ``jobs`` 0 = one per CPU core."""
    from tqdm import tqdm

    paths = [Path(p) for p in paths]
    out = Assembled()
    t0 = time.perf_counter()
    show = progress and sys.stderr.isatty()
    bar = tqdm(total=len(paths), desc="assemble", unit="log", disable=not show, leave=False)
    results: dict[int, tuple] = {}

    def note(i: int, res: tuple) -> None:
        results[i] = res
        if res[0] == "bad":
            logger.warning("log_skipped", log=str(paths[i]), reason=res[1])
        bar.update(1)

    rest = 0
    for i, p in enumerate(paths):  # the first good log fixes the grid rate
        rest = i + 1
        note(i, one(str(p), scfg, str(cache.root), use_cache))
        if results[i][0] == "ok":
            scfg = dataclasses.replace(scfg, rate_hz=float(results[i][1].rate_hz))
            break
    todo = []
    for i in range(rest, len(paths)):  # hits here: a worker's start costs more than a warm fleet's lookups
        hit = _lookup(paths[i], scfg, cache) if use_cache else None
        if hit is not None:
            note(i, ("ok", hit, True))
        else:
            todo.append(i)
    jobs = jobs or os.cpu_count() or 1
    if jobs <= 1 or len(todo) <= 1:
        for i in todo:
            note(i, one(str(paths[i]), scfg, str(cache.root), use_cache))
    else:
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=min(jobs, len(todo)), mp_context=ctx, initializer=_worker_init,
                                 initargs=(log_level,)) as ex:
            futs = {ex.submit(one, str(paths[i]), scfg, str(cache.root), use_cache): i for i in todo}
            for f in as_completed(futs):
                note(futs[f], f.result())
    bar.close()
    for i in range(len(paths)):
        status, value, hit = results[i]
        if status == "ok":
            out.entries.append(value)
            out.paths.append(paths[i])
            out.hits += int(hit)
            out.parsed += int(not hit)
        else:
            out.skipped.append((str(paths[i]), value))
    out.seconds = time.perf_counter() - t0
    logger.info("fleet_assembled", logs=len(paths), cached=out.hits, parsed=out.parsed,
                skipped=len(out.skipped), seconds=round(out.seconds, 2))
    return out
