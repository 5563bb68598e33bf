"""`mdk-mav replay FILE.tlog`: run a recorded flight through the twin offline and write what it saw.

Outputs (in ``-o OUTDIR``, default ``./out/<tlog stem>/``):

* ``credibility.csv`` - per grid sample: t, C, Error, S, triggered, evolved, predicted / true state;
* ``summary.json``    - one-step RMSE of the twin with and without evolution next to the persistence and
  constant-velocity baselines on the same samples (physical and normalized), evolution counters, time
  below gamma, the fault ground truth of a sidecar ``<stem>.json`` and the detection latency, timings;
* ``report.png``      - truth vs prediction (x y z roll pitch yaw) and C(t) with gamma and evolution events;
* ``annotated.tlog``  - the input log with the twin's NAMED_VALUE_FLOAT / STATUSTEXT frames interleaved.

The twin runs twice on the same samples: once evolving (inline fine-tunes, deterministic) and once
frozen, so the effect of evolution is measured, not assumed. Predictions are batched between evolution
events (``Twin.run_segment``), which keeps the model cost below the cost of parsing the log.

The run is split into stages that a realtime mode can reuse: :func:`prepare` (config, model, assembly),
:func:`run_twins`, :func:`twin_stream` (the annotated record stream, in time order) and
:func:`write_outputs`.

``--realtime`` (a demo with no drone): after the same offline run, the annotated stream - every frame
of the log plus the twin's NAMED_VALUE_FLOAT / STATUSTEXT - is sent to a GCS over a pymavlink link
(``--gcs``, default ``udpout:127.0.0.1:14550``, where QGroundControl and MAVProxy listen), paced on the
tlog timestamps (``--speed K`` = K times real time). The twin is precomputed, not run while streaming:
the stream is then the frames of ``annotated.tlog`` (deterministic, inline evolution) and the pacing never
waits for a fine-tune. ``-o -`` streams without writing any file (and runs only the twin that is
streamed, not the frozen comparison). Pacing is :func:`pace_offsets` (pure) + :func:`stream_records`.
"""

from __future__ import annotations

import copy
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mdk_mav import log
from mdk_mav.errors import InputError, MdkError

HELP = ("replay a .tlog through the twin offline (credibility.csv, summary.json, report.png, "
        "annotated.tlog); --realtime also streams the log + the twin's messages to a GCS at the log's pace")

logger = log.get(__name__)

DEFAULT_GCS = "udpout:127.0.0.1:14550"
DEFAULT_MAX_GAP_S = 5.0  # a log with a pause between two flights should not make the demo sit idle


def add_arguments(p) -> None:
    p.add_argument("tlog", help="telemetry log (.tlog)")
    p.add_argument("--model", metavar="CKPT", help="model checkpoint (default: the bundled model)")
    p.add_argument("--no-evolve", action="store_true", help="frozen twin only: no fine-tuning")
    p.add_argument("--gamma", type=float, metavar="G", help="evolution threshold (evolution.gamma)")
    p.add_argument("--window", type=int, metavar="N", help="credibility window, samples (credibility.window)")
    p.add_argument("-o", "--outdir", metavar="OUTDIR",
                   help="output directory (default: ./out/<tlog stem>/); with --realtime, '-' writes no "
                        "files (streams only, and skips the frozen-twin comparison)")
    p.add_argument("--no-plot", action="store_true", help="skip report.png")
    p.add_argument("--quiet", "-q", action="store_true", help="no progress bars, no table")
    g = p.add_argument_group("realtime (a demo with no drone)")
    g.add_argument("--realtime", action="store_true",
                   help="after the replay, send the log's frames and the twin's NAMED_VALUE_FLOAT/STATUSTEXT "
                        "(the frames of annotated.tlog; twin precomputed, deterministic) to a GCS, paced "
                        "on the tlog timestamps; Ctrl-C stops it")
    g.add_argument("--gcs", metavar="URL",
                   help=f"with --realtime: pymavlink URL to send to (default {DEFAULT_GCS}; also udpin:, "
                        "tcp:, tcpin:, /dev/ttyX,BAUD)")
    g.add_argument("--speed", type=float, metavar="K", help="with --realtime: K times real time (default 1)")
    g.add_argument("--max-gap", type=float, metavar="S",
                   help=f"with --realtime: idle stretches of the log longer than S seconds are cut to S "
                        f"(default {DEFAULT_MAX_GAP_S:g}; 0 = keep every gap)")


# ---------------------------------------------------------------------------------------------- stages


@dataclass
class Prepared:
    path: Path
    outdir: Path | None  # None: write nothing (realtime with -o -)
    cfg: Any  # the config actually used (overrides applied)
    model: Any
    model_path: Path
    series: Any  # StateSeries
    plan: dict
    warnings: list[str] = field(default_factory=list)
    timing: dict = field(default_factory=dict)


def effective_config(cfg, gamma: float | None = None, window: int | None = None, no_evolve: bool = False):
    """The config with the command-line overrides (validated like YAML: a bad value is a one-line
    ConfigError naming the key). Replay evolves inline, never in a worker thread."""
    evo: dict = {"background": False}
    if gamma is not None:
        evo["gamma"] = gamma
    if no_evolve:
        evo["enabled"] = False
    cfg = cfg.replace("evolution", **evo)
    if window is not None:
        cfg = cfg.replace("credibility", window=window)
    return cfg


def check_outdir(outdir: Path) -> Path:
    """Create OUTDIR and prove it is writable before any long work starts."""
    try:
        outdir.mkdir(parents=True, exist_ok=True)
        probe = outdir / f".mdk-write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise MdkError(f"output directory {outdir}: not writable: {e.strerror or e}") from None
    return outdir


def prepare(args, cfg, progress: bool) -> Prepared:
    from mdk_mav.sources.tlog import check_file
    from mdk_mav.state.assembly import assemble_tlog, plan_tlog
    from mdk_mav.state.checks import grid_rate, model_rate
    from mdk_mav.twin import checkpoint

    path = check_file(args.tlog)
    outdir = None if args.outdir == "-" else Path(args.outdir) if args.outdir else Path("out") / path.stem
    cfg = effective_config(cfg, args.gamma, args.window, args.no_evolve)
    if outdir is not None:
        check_outdir(outdir)
    model_path = Path(args.model) if args.model else checkpoint.default_model_path()
    if not args.model and not model_path.is_file():
        raise MdkError(f"no bundled model at {model_path}; pass --model CKPT "
                       "(train one with `mdk-mav train`)")
    model = checkpoint.load(model_path)

    t0 = time.perf_counter()
    plan = plan_tlog(path, cfg.state)
    warnings: list[str] = []
    rate, warn = grid_rate(cfg.state.rate_hz, model_rate(model), plan.get("rate_hz"))
    if warn:
        warnings.append(warn)
    if rate is not None and rate != plan.get("rate_hz"):
        cfg = cfg.replace("state", rate_hz=float(rate))
    try:
        series = assemble_tlog(path, cfg.state, progress=progress)
    except MdkError:
        raise
    except Exception as e:  # a decoder surprise on a damaged file is still the file's problem
        raise InputError(f"{path}: cannot read as a MAVLink log ({type(e).__name__}: {e})") from None
    t_parse = time.perf_counter() - t0
    warnings = list(series.warnings) + warnings
    short = [s for s in series.segments if len(s) <= model.history]
    if len(short) == len(series.segments):
        raise InputError(f"{path}: no segment longer than the model's history ({model.history} samples)")
    return Prepared(path, outdir, cfg, model, model_path, series, plan, warnings, {"parse_assemble": t_parse})


@dataclass
class TwinRun:
    t: Any
    y_hat: Any
    C: Any
    error: Any
    seq: Any
    triggered: Any
    evolved: Any
    lat_ms: Any  # per sample: the segment's twin time / its samples (batched, so no per-sample figure)
    counters: dict
    seconds: float
    ground: Any = None  # per sample: held out of scoring by the ground gate
    reverted: Any = None  # per sample: a probation ended here and the evolution was undone
    error_h: Any = None  # per sample: window H-step error (combined credibility), else None


def run_twin(model, cfg, series, progress: bool, desc: str) -> TwinRun:
    """One pass of a Twin (its own copy of the model) over every segment of the series."""
    import numpy as np
    from tqdm import tqdm

    from mdk_mav.twin.runtime import Twin

    twin = Twin(copy.deepcopy(model), cfg)
    parts: list[dict] = []
    lat: list[np.ndarray] = []
    t0 = time.perf_counter()
    with tqdm(total=series.n_samples, desc=desc, unit="sample", disable=not progress, leave=False) as bar:
        for seg in series.segments:
            s0 = time.perf_counter()
            parts.append(twin.run_segment(seg.t, seg.X))
            lat.append(np.full(len(seg), (time.perf_counter() - s0) * 1000.0 / max(len(seg), 1)))
            bar.update(len(seg))
    seconds = time.perf_counter() - t0
    twin.close()

    def cat(key):
        return np.concatenate([p[key] for p in parts])

    return TwinRun(cat("t"), cat("y_hat"), cat("C"), cat("error"), cat("seq"), cat("triggered"),
                   cat("evolved"), np.concatenate(lat), dict(twin.counters), seconds, cat("ground"),
                   cat("reverted"), cat("error_h") if all("error_h" in p for p in parts) and parts else None)


def run_twins(prep: Prepared, progress: bool) -> tuple[TwinRun, TwinRun]:
    """(evolving, frozen). With evolution disabled both are the same frozen run."""
    frozen_cfg = prep.cfg.replace("evolution", enabled=False)
    frozen = run_twin(prep.model, frozen_cfg, prep.series, progress, "twin (frozen)")
    if not prep.cfg.evolution.enabled:
        return frozen, frozen
    evolving = run_twin(prep.model, prep.cfg, prep.series, progress, "twin (evolving)")
    return evolving, frozen


def evolution_events(run: TwinRun) -> list:
    """Per sample: None, "accepted", "rolled_back" or "reverted" (inline evolution: a trigger either swaps
    in the new weights at that sample or they are thrown away - a non-finite fine-tune counts as rolled
    back; "reverted": a probation ended there and the old weights came back)."""
    rev = run.reverted.tolist() if run.reverted is not None else [False] * len(run.triggered)
    return [("accepted" if e else "rolled_back") if tr else ("reverted" if rv else None)
            for tr, e, rv in zip(run.triggered.tolist(), run.evolved.tolist(), rev, strict=True)]


# ---- fault ground truth ------------------------------------------------------------------------------


def read_sidecar(path: Path) -> dict | None:
    """The fault ground truth next to the log (``<stem>.json``), or None. Unreadable -> a warning, not
    an error: the replay itself does not need it."""
    p = path.with_suffix(".json")
    if not p.is_file():
        return None
    try:
        data = json.loads(p.read_text())
    except (OSError, ValueError) as e:
        logger.warning("sidecar_unreadable", path=str(p), error=str(e))
        return {"_error": f"{p.name}: unreadable ({e})"}
    return data if isinstance(data, dict) else {"value": data}


def _onset_keys(d: Any, out: list) -> list:
    """Every (key, number) in a sidecar whose key mentions an onset, depth first, in file order."""
    if isinstance(d, dict):
        for k, v in d.items():
            if "onset" in str(k).lower() and isinstance(v, (int, float)) and not isinstance(v, bool):
                out.append((str(k), float(v)))
            else:
                _onset_keys(v, out)
    elif isinstance(d, list):
        for v in d:
            _onset_keys(v, out)
    return out


def fault_onset(sidecar: dict | None, t_first_tlog: float) -> float | None:
    """Fault onset on the tlog clock. A key naming the tlog clock (``fault_onset_tlog_s``) wins; otherwise
    an epoch-sized value is taken as tlog seconds and a small one as seconds since the first record."""
    if not sidecar:
        return None
    if "fault" in sidecar:  # mdk-mav-sim sidecars: "fault": null on a nominal flight
        sidecar = sidecar["fault"]
    hits = _onset_keys(sidecar, [])
    if not hits:
        return None
    key, v = next((h for h in hits if "tlog" in h[0].lower()), hits[0])
    if "tlog" in key.lower() or v > 1e8:
        return v
    return t_first_tlog + v


# ---- outputs -----------------------------------------------------------------------------------------


def twin_stream(prep: Prepared, run: TwinRun, frames=None):
    """The annotated stream (input records with the twin's records interleaved, time order) and the
    vehicle sysid. ``frames`` may be passed when already read."""
    import numpy as np
    from pymavlink.dialects.v20 import ardupilotmega as mavlink2

    from mdk_mav.sinks import annotate
    from mdk_mav.sinks.gcs import AlertPolicy, TwinMessages

    if frames is None:
        frames = annotate.read_frames(prep.path)
    sysid = int(prep.plan.get("sysid") or 0) or annotate.vehicle_sysid(frames, prep.cfg.state.sysid)
    clock = annotate.BootClock.from_frames(frames, sysid)
    messages = TwinMessages(mavlink2.MAVLink(None), sysid, annotate.COMPID_TWIN)
    policy = AlertPolicy(prep.cfg.gcs)
    new_seg = np.zeros(len(run.t), dtype=bool)
    starts = np.cumsum([0] + [len(s) for s in prep.series.segments[:-1]])
    new_seg[starts[starts < len(run.t)]] = True
    evo_count = np.cumsum(run.evolved.astype(int))
    twin = annotate.twin_records(run.t, run.C, run.error, run.seq, evo_count, run.lat_ms,
                                 evolution_events(run), new_seg, messages, policy, prep.cfg.gcs.send_hz,
                                 clock, mavlink1=annotate.uses_mavlink1_only(frames), error_h=run.error_h)
    return annotate.annotated_stream(frames, twin), sysid


def build_summary(prep: Prepared, evo: TwinRun, frozen: TwinRun, onset: float | None,
                  sidecar: dict | None, sysid: int | None) -> dict:
    import numpy as np

    from mdk_mav import config as config_mod
    from mdk_mav.sinks import report
    from mdk_mav.state import checks

    series = prep.series
    _, X, _ = series.concat()
    P = report.per_segment(report.persistence_pred, [s.X for s in series.segments])
    V = report.per_segment(report.constvel_pred, [s.X for s in series.segments])
    mask = report.common_mask(evo.y_hat, frozen.y_hat, P, V)
    try:
        inv = report.inverse_std(prep.model.normalize)
    except Exception:  # a model without z-scores: physical numbers only
        inv = None
    gamma = float(prep.cfg.evolution.gamma)
    ec = evo.counters
    events = evolution_events(evo)
    t0 = float(evo.t[0]) if len(evo.t) else 0.0
    C = evo.C[np.isfinite(evo.C)]
    return {
        "input": str(prep.path),
        "vehicle_sysid": sysid,
        "samples": int(series.n_samples),
        "segments": len(series.segments),
        "scored_samples": int(mask.sum()),
        "duration_s": float(series.duration_s),
        "rate_hz": float(series.rate_hz),
        "position_source": series.position_source,
        "model": {"path": str(prep.model_path), "kind": getattr(prep.model, "kind", None),
                  "history": int(prep.model.history), "rate_hz": checks.model_rate(prep.model)},
        "rmse": {
            "with_evolution": report.rmse_block(evo.y_hat, X, mask, inv),
            "without_evolution": report.rmse_block(frozen.y_hat, X, mask, inv),
            "persistence": report.rmse_block(P, X, mask, inv),
            "constvel": report.rmse_block(V, X, mask, inv),
        },
        "evolution": {
            "enabled": bool(prep.cfg.evolution.enabled),
            "gamma": gamma,
            "window": int(prep.cfg.credibility.window),
            "triggers": int(ec.get("triggers", 0)),
            "accepted": int(ec.get("accepted", 0)),
            "rolled_back": int(ec.get("rolled_back", 0)),  # non-finite fine-tunes included
            "nonfinite": int(ec.get("nonfinite", 0)),
            "reverted": int(ec.get("reverted", 0)),  # accepted, then undone by the probation
            "kept": int(ec.get("kept", 0)),
            "time_below_gamma_s": float(ec.get("time_below_s", 0.0)),
            "events": [{"t": float(evo.t[k]), "t_rel_s": float(evo.t[k]) - t0, "outcome": e}
                       for k, e in enumerate(events) if e is not None],
        },
        "frozen": {"time_below_gamma_s": float(frozen.counters.get("time_below_s", 0.0)),
                   "detection_latency_s": report.detection_latency(frozen.t, frozen.C, gamma, onset)},
        "credibility": {"mean": float(C.mean()) if len(C) else None,
                        "min": float(C.min()) if len(C) else None, "defined_samples": int(len(C)),
                        "ground_samples": int(evo.ground.sum()) if evo.ground is not None else 0},
        "fault": sidecar.get("fault", sidecar) if isinstance(sidecar, dict) else None,
        "sidecar": str(prep.path.with_suffix(".json")) if sidecar is not None else None,
        "fault_onset_t": onset,
        "detection_latency_s": report.detection_latency(evo.t, evo.C, gamma, onset),
        "config": config_mod.to_dict(prep.cfg),
        "warnings": prep.warnings,
        "timing_s": dict(prep.timing),
    }


def write_outputs(prep: Prepared, evo: TwinRun, frozen: TwinRun, plot: bool, frames=None) -> dict:
    from mdk_mav.sinks import annotate, report

    out = prep.outdir
    timing = prep.timing
    sidecar = read_sidecar(prep.path)

    t0 = time.perf_counter()
    if frames is None:
        frames = annotate.read_frames(prep.path)
    first = next((r.t_us for r in frames if r.kind == "orig"), 0) * 1e-6
    onset = fault_onset(sidecar, first)
    stream, sysid = twin_stream(prep, evo, frames)
    counts = annotate.write_tlog(out / "annotated.tlog", stream)
    timing["annotated_tlog"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    _, X, _ = prep.series.concat()
    report.write_csv(out / "credibility.csv", evo.t, evo.C, evo.error, evo.seq, evo.triggered, evo.evolved,
                     evo.y_hat, X, error_h=evo.error_h, reverted=evo.reverted, ground=evo.ground)
    timing["csv"] = time.perf_counter() - t0

    summary = build_summary(prep, evo, frozen, onset, sidecar, sysid)
    summary["annotated_frames"] = counts
    if plot:
        t0 = time.perf_counter()
        events = evolution_events(evo)
        acc = [float(evo.t[k]) for k, e in enumerate(events) if e == "accepted"]
        rb = [float(evo.t[k]) for k, e in enumerate(events) if e == "rolled_back"]
        title = (f"{prep.path.name}: {summary['model']['kind']} twin, {prep.series.rate_hz:g} Hz, "
                 f"gamma {summary['evolution']['gamma']:g}, window {summary['evolution']['window']}")
        report.plot_report(out / "report.png", evo.t, X, evo.y_hat, evo.C, summary["evolution"]["gamma"],
                           dt=1.0 / prep.series.rate_hz,
                           Y_frozen=frozen.y_hat if prep.cfg.evolution.enabled else None,
                           C_frozen=frozen.C if prep.cfg.evolution.enabled else None,
                           accepted_t=acc, rolled_back_t=rb, fault_onset=onset, title=title,
                           mask=report.common_mask(evo.y_hat, frozen.y_hat, report.per_segment(
                               report.constvel_pred, [s.X for s in prep.series.segments])))
        timing["png"] = time.perf_counter() - t0
    timing["outputs"] = timing["annotated_tlog"] + timing["csv"] + timing.get("png", 0.0)
    summary["timing_s"] = dict(timing)
    summary["outputs"] = {k: str(out / k) for k in ("credibility.csv", "summary.json", "annotated.tlog")}
    if plot:
        summary["outputs"]["report.png"] = str(out / "report.png")
    report.write_summary(out / "summary.json", summary)
    return summary


# ---- realtime: stream the annotated log to a GCS -------------------------------------------------------


def check_realtime_args(args) -> tuple[float, float]:
    """(speed, max_gap_s) from the command line; one-line MdkError for a bad value or a realtime-only
    flag without --realtime."""
    if not args.realtime:
        used = [f for f, v in (("--gcs", args.gcs), ("--speed", args.speed), ("--max-gap", args.max_gap))
                if v is not None]
        if args.outdir == "-":
            used.append("-o -")
        if used:
            raise MdkError(f"{', '.join(used)}: only with --realtime")
        return 1.0, DEFAULT_MAX_GAP_S
    speed = 1.0 if args.speed is None else args.speed
    if not (math.isfinite(speed) and speed > 0):
        raise MdkError(f"--speed: need a positive number, got {args.speed:g}")
    gap = DEFAULT_MAX_GAP_S if args.max_gap is None else args.max_gap
    if not (math.isfinite(gap) and gap >= 0):
        raise MdkError(f"--max-gap: need a number of seconds >= 0, got {args.max_gap:g}")
    return speed, gap


def open_gcs(url: str):
    """The pymavlink link to the GCS, opened before any long work so a bad URL or a busy port is a
    one-line LinkError at once. A udpout host is resolved here: pymavlink would resolve it on every
    write and swallow the failure, streaming into the void."""
    import socket

    from mdk_mav.errors import LinkError
    from mdk_mav.sources.live import open_link, parse_url

    dev, baud = parse_url(url)
    if baud is None and dev.startswith(("udpout:", "udpbcast:")):
        host = dev.split(":", 1)[1].rpartition(":")[0]
        try:
            socket.gethostbyname(host)
        except OSError:
            raise LinkError(f"--gcs {url}: cannot resolve host {host!r}") from None
    return open_link(url)


def pace_offsets(t_us, speed: float = 1.0, max_gap_s: float = 0.0):
    """Wall-clock send time of each record, seconds after the first, from tlog timestamps (microseconds).

    Intervals are divided by ``speed``; an interval longer than ``max_gap_s`` (> 0) counts as ``max_gap_s``
    and a backwards timestamp (a clock step in the log) as 0, so the schedule never runs backwards.
    Accumulated in integer microseconds: a long log does not drift.
    """
    import numpy as np

    t = np.asarray(t_us, dtype=np.int64)
    if len(t) == 0:
        return np.zeros(0)
    dt = np.diff(t, prepend=t[:1]).clip(min=0)
    if max_gap_s > 0:
        dt = dt.clip(max=int(round(max_gap_s * 1e6)))
    return np.cumsum(dt) * 1e-6 / float(speed)


@dataclass
class StreamStats:
    sent: int = 0
    twin: int = 0
    total: int = 0
    wall_s: float = 0.0
    log_s: float = 0.0  # flight seconds streamed (gaps cut to --max-gap)
    late_s: float = 0.0  # worst lateness of a frame against its schedule
    interrupted: bool = False


def stream_records(conn, records, speed: float = 1.0, max_gap_s: float = 0.0, progress: bool = False,
                   clock=time.monotonic, sleep=time.sleep) -> StreamStats:
    """Send every framed record (``"junk"`` bytes are skipped) with ``conn.write`` at its scheduled time.

    Each frame's due time is the stream start + its :func:`pace_offsets` entry - absolute, not "sleep
    the interval since the last frame", so send and sleep overheads do not add up; a late frame
    (a loaded machine) goes out at once and the ones after it are on time again. Ctrl-C stops the stream
    cleanly: the stats say how far it got.
    """
    from tqdm import tqdm

    recs = [r for r in records if r.kind != "junk"]
    off = pace_offsets([r.t_us for r in recs], speed, max_gap_s)
    st = StreamStats(total=len(recs))
    total_log = float(off[-1]) * speed if len(off) else 0.0
    bar = tqdm(total=round(total_log, 1), desc="streaming", unit="s flight", disable=not progress,
               leave=False, bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} s flight [{elapsed}<{remaining}]")
    t0 = clock()
    shown = 0.0
    try:
        for rec, o in zip(recs, off.tolist(), strict=True):
            wait = t0 + o - clock()
            if wait > 0:
                sleep(wait)
            else:
                st.late_s = max(st.late_s, -wait)
            conn.write(rec.frame)
            st.sent += 1
            st.twin += rec.kind == "twin"
            st.log_s = o * speed
            step = round(st.log_s - shown, 1)
            if step >= 0.1:  # per frame would be ~300 tqdm calls per second of flight
                bar.update(step)
                shown += step
    except KeyboardInterrupt:
        st.interrupted = True
    finally:
        bar.close()
        st.wall_s = clock() - t0
    return st


def format_stream_line(st: StreamStats, url: str, speed: float) -> str:
    head = (f"realtime: stopped by Ctrl-C after {st.sent} of {st.total} frames" if st.interrupted
            else f"realtime: sent {st.sent} frames")
    return (f"{head} ({st.twin} from the twin) to {url} in {st.wall_s:.1f} s wall "
            f"({st.log_s:.1f} s of flight at x{speed:g})")


def run(args, cfg) -> int:
    from mdk_mav.twin.evolution import limit_torch_threads

    speed, max_gap = check_realtime_args(args)
    progress = not args.quiet and sys.stderr.isatty()
    # The twin's tensors are tiny (one window per fine-tune, batched one-step predictions): one thread is
    # the fastest setting, and with more a fine-tune on a busy 2-core machine ran ~10x slower (measured).
    limit_torch_threads()
    url = args.gcs or DEFAULT_GCS
    conn = open_gcs(url) if args.realtime else None
    try:
        return _run(args, cfg, progress, conn, url, speed, max_gap)
    finally:
        if conn is not None:
            conn.close()


def _run(args, cfg, progress, conn, url, speed, max_gap) -> int:
    from mdk_mav.sinks import annotate

    try:
        prep = prepare(args, cfg, progress)
        summary = None
        if prep.outdir is None:  # -o -: only the twin that is streamed
            evo = run_twin(prep.model, prep.cfg, prep.series, progress, "twin")
            frames = annotate.read_frames(prep.path)
        else:
            evo, frozen = run_twins(prep, progress)
            prep.timing["twin_evolving"] = evo.seconds if prep.cfg.evolution.enabled else 0.0
            prep.timing["twin_frozen"] = frozen.seconds
            frames = annotate.read_frames(prep.path) if conn is not None else None
            summary = write_outputs(prep, evo, frozen, plot=not args.no_plot, frames=frames)
    except OSError as e:  # e.g. the disk filled up while writing
        raise MdkError(f"{getattr(e, 'filename', None) or 'output'}: {e.strerror or e}") from None
    for w in prep.warnings:
        logger.warning("replay_warning", message=w)
    if not args.quiet and summary is not None:
        from mdk_mav.sinks import report

        tm = summary["timing_s"]
        print(report.format_table(summary))
        twin_s = (f"twin {tm['twin_evolving']:.2f} s evolving + {tm['twin_frozen']:.2f} s frozen"
                  if prep.cfg.evolution.enabled else f"twin {tm['twin_frozen']:.2f} s (frozen only)")
        print(f"time: parse+assemble {tm['parse_assemble']:.2f} s, {twin_s}, outputs {tm['outputs']:.2f} s")
        print(f"outputs in {prep.outdir}/")
    if conn is None:
        return 0
    stream, sysid = twin_stream(prep, evo, frames)
    if not args.quiet:
        print(f"realtime: streaming {prep.path.name} (vehicle sysid {sysid}, twin component "
              f"{annotate.COMPID_TWIN}) to {url} at x{speed:g}; Ctrl-C stops", flush=True)
    st = stream_records(conn, stream, speed, max_gap, progress)
    logger.info("realtime_done", sent=st.sent, twin=st.twin, wall_s=round(st.wall_s, 3),
                late_max_s=round(st.late_s, 4), interrupted=st.interrupted)
    print(format_stream_line(st, url, speed), flush=True)
    return 0
