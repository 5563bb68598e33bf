"""Fleet replay: many logs through the twin, each in its own OUT/<name>/, and one table over all of them.

    names = flight_names(paths)                             # unique directory names, stable for a path set
    rows = run_fleet(paths, out, cfg, opts, jobs=2)         # OUT/<name>/ per flight + OUT/fleet.jsonl

Each flight is exactly a single-file replay (``runner.prepare`` -> ``run_twins`` -> ``outputs.write_outputs``)
run in a worker process (spawn: safe with torch; one torch thread per worker; the model is loaded once per
worker). ``--jobs 1`` is one worker, so 1 and N workers run the same code and give the same rows. A file
that fails is a row with its one-line error, never the end of the run; a worker that dies (killed, out of
memory) costs its flight, which is retried once alone before it becomes an error row. Every finished
flight is appended to fleet.jsonl at once (flushed and fsynced), so a crash loses no finished flight, and
``resume`` skips flights whose row there is ``ok`` and whose summary.json is still in place.
"""

from __future__ import annotations

import json
import os
import time
from collections import defaultdict
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path

from mdk_mav.offline import fleet_rows
from mdk_mav.sources.inputs import resolved

JSONL = "fleet.jsonl"


@dataclass(frozen=True)
class FleetOptions:
    model: str | None = None
    gamma: float | None = None
    window: int | None = None
    no_evolve: bool = False
    plot: bool = True  # each flight's report.png
    force: bool = False
    force_rate: bool = False  # replay --force-rate: run on a grid other than the model's (warned per flight)
    log_level: str = "error"  # the workers' own log lines (per-flight warnings are in summary.json)
    debug: bool = False
    timeout_s: float = 0.0  # one flight's wall-time limit in its worker (0 = none): a hung flight is its row


class FlightTimeout(BaseException):
    """Not an Exception: the flight's own error handling must not swallow it as an internal error."""


def _on_alarm(signum, frame) -> None:
    raise FlightTimeout()


def _label(p: Path, depth: int) -> str:
    parents = p.parent.parts[1:][-depth:] if depth else ()
    return "__".join([*parents, p.stem])


def flight_names(paths: list[Path]) -> list[str]:
    """A directory name per flight: its stem, and for stems that occur more than once (case-insensitively:
    a macOS or Windows disk folds case) as many parent directories as tell them apart, then the suffix,
    then a counter. The same set of paths always gives the same names."""
    full = [Path(os.path.abspath(p)) for p in paths]
    depth = [0] * len(full)
    while True:
        names = [_label(p, d) for p, d in zip(full, depth, strict=True)]
        groups: dict[str, list[int]] = defaultdict(list)
        for i, n in enumerate(names):
            groups[n.lower()].append(i)
        dups = [g for g in groups.values() if len(g) > 1]
        grew = False
        for g in dups:
            if len({full[i].parent for i in g}) == 1:
                continue  # one directory: only the suffix tells them apart
            for i in g:
                if depth[i] < len(full[i].parent.parts) - 1:
                    depth[i] += 1
                    grew = True
        if not dups or not grew:
            break
    seen: dict[str, int] = {}
    out = []
    for p, n in zip(full, names, strict=True):
        if len(groups[n.lower()]) > 1 and p.suffix:
            n = f"{n}_{p.suffix.lstrip('.')}"
        k = seen.get(n.lower(), 0)
        seen[n.lower()] = k + 1
        out.append(n if k == 0 else f"{n}-{k + 1}")
    return out


# ---- worker --------------------------------------------------------------------------------------------

_MODELS: dict = {}


PR_SET_PDEATHSIG = 1  # linux/prctl.h
PARENT_POLL_S = 1.0


def die_with_parent(parent_pid: int) -> str:
    """Make this (worker) process end when ``parent_pid`` does: a killed `replay --jobs N` must not leave
    its workers replaying for minutes as orphans (0.33 GB each). On Linux the kernel sends SIGKILL
    (prctl PR_SET_PDEATHSIG); elsewhere, or if prctl fails, a daemon thread polls the parent pid. Either
    way a parent already gone when this runs ends the worker at once. Returns which mechanism is on."""
    import signal
    import sys
    import threading

    how = "watchdog"
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            if libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) == 0:
                how = "pdeathsig"
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent_pid:  # the parent died before the line above took effect
        os._exit(1)
    if how == "watchdog":
        def watch() -> None:
            while True:
                time.sleep(PARENT_POLL_S)
                if os.getppid() != parent_pid:
                    os._exit(1)

        threading.Thread(target=watch, name="mdk-parent-watch", daemon=True).start()
    return how


def _init_worker(log_level: str, log_json: str, parent_pid: int | None = None) -> None:
    from mdk_mav import process
    from mdk_mav.twin.evolution import limit_torch_threads

    if parent_pid is not None:
        die_with_parent(parent_pid)
    process.configure(log_level, log_json)
    limit_torch_threads()


def _model(model_path: str | None):
    from mdk_mav.offline import runner

    key = model_path or ""
    if key not in _MODELS:
        _MODELS[key] = runner.load_model(model_path)
    return _MODELS[key]


def _format_of(path: Path) -> str | None:
    try:
        from mdk_mav.sources.detect import detect

        return detect(path).kind
    except Exception:
        return path.suffix.lstrip(".").lower() or None


def replay_flight(path: str | Path, name: str, outdir: str | Path, cfg, opts: FleetOptions) -> dict:
    """One flight as ``mdk-mav replay FILE -o OUTDIR`` does it; its row (an error row on any failure)."""
    import signal

    path, outdir = Path(path), Path(outdir)
    c0 = time.process_time()
    t0 = time.perf_counter()
    timed = opts.timeout_s > 0 and hasattr(signal, "setitimer")
    if timed:  # the worker's main thread runs the flight: SIGALRM interrupts it between bytecodes
        signal.signal(signal.SIGALRM, _on_alarm)
        signal.setitimer(signal.ITIMER_REAL, float(opts.timeout_s))
    try:
        row = _guarded(path, name, outdir, cfg, opts, t0)
    except FlightTimeout:
        row = fleet_rows.error_row(path, name, _format_of(path), f"timed out after {opts.timeout_s:g} s "
                                   "(replay --flight-timeout)", time.perf_counter() - t0)
    except BaseException:
        _drop_if_empty(outdir)
        raise
    finally:
        if timed:
            signal.setitimer(signal.ITIMER_REAL, 0.0)
    row["cpu_s"] = time.process_time() - c0  # this worker's CPU for the flight: the load-independent cost
    if row["status"] != "ok":
        _drop_if_empty(outdir)  # a failed file leaves no empty directory behind
    return row


def _drop_if_empty(d: Path) -> None:
    try:
        d.rmdir()
    except OSError:
        pass


def _guarded(path: Path, name: str, outdir: Path, cfg, opts: FleetOptions, t0: float) -> dict:
    from mdk_mav.errors import MdkError

    try:
        return _replay(path, name, outdir, cfg, opts, t0)
    except MdkError as e:
        return fleet_rows.error_row(path, name, _format_of(path), str(e), time.perf_counter() - t0)
    except OSError as e:
        msg = f"{getattr(e, 'filename', None) or path}: {e.strerror or e}"
        return fleet_rows.error_row(path, name, _format_of(path), msg, time.perf_counter() - t0)
    except Exception as e:  # a bug or a decoder surprise: this flight's row, not the fleet's end
        if opts.debug:
            import traceback

            traceback.print_exc()
        msg = f"internal error: {type(e).__name__}: {e}"
        return fleet_rows.error_row(path, name, _format_of(path), msg, time.perf_counter() - t0)


def _replay(path: Path, name: str, outdir: Path, cfg, opts: FleetOptions, t0: float) -> dict:
    import numpy as np

    from mdk_mav.offline import outputs, runner

    cfg = runner.replay_config(cfg, opts.gamma, opts.window, opts.no_evolve)
    model, model_path = _model(opts.model)
    outputs.check_outdir(outdir, path, opts.force)
    prep = runner.prepare(path, cfg, model_path, model=model, force_rate=opts.force_rate,
                          fallback=opts.model is None)  # no --model: generic where the bundled refuses
    evo, frozen = runner.run_twins(prep)
    summary = outputs.write_outputs(prep, outdir, evo, frozen, plot=opts.plot)
    ground = np.asarray(evo.ground, dtype=bool) if evo.ground is not None else np.zeros(len(evo.t), bool)
    airborne_s = float((~ground).sum()) / float(prep.series.rate_hz)
    n_motors, _ = runner.series_motors(prep.series, prep.cfg)
    return fleet_rows.flight_row(path, name, str(prep.plan.get("format", "tlog")), summary, airborne_s,
                                 n_motors, outdir, time.perf_counter() - t0)


# ---- the fleet -----------------------------------------------------------------------------------------


def read_jsonl(path: Path) -> list[dict]:
    """The rows of a fleet.jsonl; a torn last line (a crash mid-write) is skipped."""
    rows = []
    try:
        lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError:
        return rows
    for line in lines:
        try:
            r = json.loads(line)
        except ValueError:
            continue
        if isinstance(r, dict):
            rows.append(r)
    return rows


def _done_rows(out: Path, paths: list[Path], names: list[str]) -> dict[int, dict]:
    """Flights of an earlier run in ``out`` that need no rerun: an ``ok`` row for the same file under the
    same name whose summary.json is still there."""
    prev = {(r.get("input_resolved"), r.get("name")): r for r in read_jsonl(out / JSONL)
            if r.get("status") == "ok"}
    done = {}
    for i, (p, n) in enumerate(zip(paths, names, strict=True)):
        r = prev.get((resolved(p), n))
        if r is not None and (out / n / "summary.json").is_file():
            done[i] = r
    return done


class _Jsonl:
    def __init__(self, path: Path, keep: list[dict]):
        self.path = path
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text("".join(json.dumps(r) + "\n" for r in keep), encoding="utf-8")
        os.replace(tmp, path)
        self.f = open(path, "a", encoding="utf-8")  # noqa: SIM115 - open for the whole run, closed in close()

    def append(self, row: dict) -> None:
        from mdk_mav.sinks.report import jsonable

        self.f.write(json.dumps(jsonable(row), allow_nan=False) + "\n")
        self.f.flush()
        os.fsync(self.f.fileno())

    def close(self) -> None:
        self.f.close()


def _pool(jobs: int, log_level: str, log_json: str) -> ProcessPoolExecutor:
    import multiprocessing

    return ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_init_worker, initargs=(log_level, log_json, os.getpid()))


def _run_pool(tasks: list[tuple[int, Path, str]], out: Path, cfg, opts: FleetOptions, jobs: int,
              log_json: str, on_row) -> list[tuple[int, Path, str]]:
    """Run ``tasks`` on ``jobs`` workers, calling ``on_row(i, row)`` as each finishes; returns the tasks
    whose worker died."""
    broken = []
    with _pool(jobs, opts.log_level, log_json) as ex:
        futs = {ex.submit(replay_flight, p, n, out / n, cfg, opts): (i, p, n) for i, p, n in tasks}
        try:
            for fut in as_completed(futs):
                i, p, n = futs[fut]
                try:
                    row = fut.result()
                except BrokenProcessPool:
                    broken.append((i, p, n))
                    continue
                on_row(i, row)
        except BaseException:  # Ctrl-C (or SIGINT to this process only): stop the running flights too
            procs = list((getattr(ex, "_processes", None) or {}).values())  # no public API to stop a worker
            ex.shutdown(wait=False, cancel_futures=True)
            for proc in procs:
                proc.terminate()
            raise
    return broken


def run_fleet(paths: list[Path], out: Path, cfg, opts: FleetOptions, jobs: int = 1, resume: bool = False,
              on_row=None, log_json: str = "auto") -> tuple[list[dict], bool]:
    """Replay every flight into ``out/<name>/``: (rows in input order, interrupted). fleet.jsonl has them
    in finishing order. ``on_row(row, done, total)`` after each flight (progress). Ctrl-C stops the run
    with the finished flights' rows (interrupted = True)."""
    names = flight_names(paths)
    out.mkdir(parents=True, exist_ok=True)
    done = _done_rows(out, paths, names) if resume else {}
    rows: dict[int, dict] = dict(done)
    log = _Jsonl(out / JSONL, [done[i] for i in sorted(done)])
    total = len(paths)

    def finished(i: int, row: dict) -> None:
        rows[i] = row
        log.append(row)
        if on_row is not None:
            on_row(row, len(rows), total)

    for i in sorted(done):
        if on_row is not None:
            on_row({**done[i], "resumed": True}, len(rows), total)
    for i, p in enumerate(paths):  # a symlink loop cannot even be named by its real path: its row now
        if i not in done and (why := _unresolvable(p)) is not None:
            finished(i, _path_error_row(p, names[i], why))
    tasks = [(i, p, n) for i, (p, n) in enumerate(zip(paths, names, strict=True)) if i not in rows]
    interrupted = False
    try:
        broken = _run_pool(tasks, out, cfg, opts, max(1, min(jobs, len(tasks) or 1)), log_json, finished)
        for task in broken:  # alone, so a flight that kills its worker cannot take another one with it
            again = _run_pool([task], out, cfg, opts, 1, log_json, finished)
            for i, p, n in again:
                finished(i, fleet_rows.error_row(p, n, _format_of(p), "the worker process replaying this "
                                                 "file died (killed, or out of memory)", 0.0))
    except KeyboardInterrupt:
        interrupted = True
    finally:
        log.close()
    return [rows[i] for i in sorted(rows)], interrupted


def _unresolvable(p: Path) -> str | None:
    """The one-line reason a path cannot be resolved (a symlink loop), else None."""
    try:
        Path(p).resolve()
    except (OSError, RuntimeError):
        try:
            os.stat(p)
        except OSError as e:
            return f"{p}: cannot read: {e.strerror or e}"
        return f"{p}: cannot resolve the path (a symbolic link loop?)"
    return None


def _path_error_row(p: Path, name: str, why: str) -> dict:
    """fleet_rows.error_row for a path it cannot resolve itself (it records the resolved path)."""
    row = fleet_rows.error_row(Path(os.curdir), name, None, why, 0.0)
    row.update(file=str(p), input_resolved=resolved(p))
    return row


def write_tables(out: Path, rows: list[dict], gamma: float | None, plot: bool = True) -> list[dict]:
    """fleet.csv, fleet.md and fleet.png of ``rows`` ranked worst first; returns the ranked rows."""
    ranked = fleet_rows.ranked(rows)
    fleet_rows.write_csv(out / "fleet.csv", ranked)
    fleet_rows.write_markdown(out / "fleet.md", ranked, gamma)
    if plot:
        from mdk_mav.sinks.fleet_plot import plot_fleet

        plot_fleet(out / "fleet.png", ranked, gamma)
    return ranked
