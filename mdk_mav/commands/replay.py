"""`mdk-mav replay FILE.tlog`: run a recorded flight through the twin offline and write what it saw.

Outputs (in ``-o OUTDIR``, default ``./out/<tlog stem>/``):

* ``credibility.csv`` - per grid sample: t, C, Error, S, triggered, evolved, predicted / true state;
* ``summary.json``    - one-step RMSE of the twin with and without evolution next to the persistence and
  constant-velocity baselines on the same samples (physical and normalized), evolution counters, time
  below gamma, the fault ground truth of a sidecar ``<stem>.json`` and the detection latency, timings;
* ``report.png``      - truth vs prediction (pose and motors) and C(t) with gamma and evolution events;
* ``annotated.tlog``  - the input log with the twin's NAMED_VALUE_FLOAT / STATUSTEXT frames interleaved
  (twin frames already in the input - a recording of the daemon - are replaced, not doubled).

The twin runs twice on the same samples: once evolving (inline fine-tunes, deterministic) and once
frozen, so the effect of evolution is measured, not assumed. This module is the command line only; the
work is in ``mdk_mav.offline`` (runner, summary, outputs, realtime).

``--realtime`` (a demo with no drone): after the same offline run, the annotated stream is sent to a GCS
over a pymavlink link (``--gcs``, default ``udpout:127.0.0.1:14550``), paced on the tlog timestamps
(``--speed K`` = K times real time). ``-o -`` streams without writing any file (and runs only the twin
that is streamed, not the frozen comparison). Ctrl-C stops it with a summary line, during the
precompute as well as while streaming.

A fleet (several logs, a directory - recursively - or an ``@LIST`` file, ``sources.inputs.expand``):
each flight's four files in ``OUT/<flight name>/`` and the fleet's table in ``OUT/fleet.csv``,
``fleet.md``, ``fleet.png`` and ``fleet.jsonl``, worst first, on ``--jobs N`` worker processes; the work
is in ``mdk_mav.offline.fleet``. A file that fails is a row with its one-line error; the exit code is 0
when at least one flight was replayed, 2 when none was, 130 on Ctrl-C (the finished rows are written).
"""

from __future__ import annotations

import sys
from pathlib import Path

from mdk_mav import log
from mdk_mav.errors import MdkError
from mdk_mav.offline.realtime import DEFAULT_GCS, DEFAULT_MAX_GAP_S

HELP = ("replay a log through the twin offline (credibility.csv, summary.json, report.png, "
        "annotated.tlog); several logs / a directory / @LIST: a fleet, one row per flight in "
        "OUT/fleet.csv, .md, .png (--jobs N); --realtime also streams one log + the twin's messages to a "
        "GCS at the log's pace")

logger = log.get(__name__)


def add_arguments(p) -> None:
    p.add_argument("logs", nargs="+", metavar="LOG",
                   help="a log (.tlog, DataFlash .bin/.log, ULog .ulg); several, a directory (recursive) or "
                        "@LIST (one path a line) replay a fleet")
    p.add_argument("--model", metavar="CKPT", help="model checkpoint (default: the bundled model)")
    p.add_argument("--no-evolve", action="store_true", help="frozen twin only: no fine-tuning")
    p.add_argument("--gamma", type=float, metavar="G", help="evolution threshold (evolution.gamma)")
    p.add_argument("--window", type=int, metavar="N", help="credibility window, samples (credibility.window)")
    p.add_argument("-o", "--outdir", metavar="OUTDIR",
                   help="output directory (default: ./out/<log stem>/, a fleet ./out/fleet/); with "
                        "--realtime, '-' writes no files (streams only, and skips the frozen-twin "
                        "comparison)")
    p.add_argument("--force", action="store_true",
                   help="overwrite OUTDIR even when it holds the outputs of another flight")
    p.add_argument("--force-rate", action="store_true",
                   help="run the model on the log's grid even when its streams are slower than the model's "
                        "grid rate or state.rate_hz is not the model's (a loud warning; not comparable)")
    p.add_argument("--no-plot", action="store_true", help="skip report.png")
    p.add_argument("--quiet", "-q", action="store_true", help="no progress bars, no table")
    f = p.add_argument_group("fleet (several logs, a directory or @LIST)")
    f.add_argument("--jobs", "-j", type=int, default=1, metavar="N",
                   help="worker processes replaying flights side by side (default 1; one torch thread each)")
    f.add_argument("--resume", action="store_true",
                   help="skip flights OUT/fleet.jsonl already has as replayed (their summary.json still "
                        "there); failed ones are tried again")
    f.add_argument("--flight-timeout", type=float, metavar="S",
                   help="give up on a flight after S seconds of wall time (its row says so; default: none)")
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


def _is_fleet(logs: list[str]) -> bool:
    return len(logs) > 1 or any(a.startswith("@") or Path(a).is_dir() for a in logs)


def run(args, cfg) -> int:
    from mdk_mav.offline import realtime
    from mdk_mav.twin.evolution import limit_torch_threads

    if _is_fleet(args.logs):
        return _fleet(args, cfg)
    args.tlog = args.logs[0]
    speed, max_gap = realtime.check_realtime_args(args)
    progress = not args.quiet and sys.stderr.isatty()
    # The twin's tensors are tiny (one window per fine-tune, batched one-step predictions): one thread is
    # the fastest setting, and with more a fine-tune on a busy 2-core machine ran ~10x slower (measured).
    limit_torch_threads()
    url = args.gcs or DEFAULT_GCS
    conn = realtime.open_gcs(url) if args.realtime else None
    try:
        if conn is None:
            _offline(args, cfg, progress)
            return 0
        return _realtime(args, cfg, progress, conn, url, speed, max_gap)
    finally:
        if conn is not None:
            conn.close()


def _fleet(args, cfg) -> int:
    """Several logs: one worker-process replay per flight, the fleet table, progress over the fleet."""
    from tqdm import tqdm

    from mdk_mav.errors import InputError
    from mdk_mav.offline import fleet, fleet_rows, runner
    from mdk_mav.sources.inputs import expand

    if args.realtime:
        raise InputError("--realtime streams one log: name a single file, not a fleet")
    if args.outdir == "-":
        raise InputError("-o - (no files) is for --realtime; a fleet replay writes OUT/<flight>/ per flight")
    if args.jobs < 1:
        raise InputError(f"--jobs {args.jobs}: must be at least 1")
    if args.flight_timeout is not None and not args.flight_timeout > 0:
        raise InputError(f"--flight-timeout {args.flight_timeout:g}: must be a positive number of seconds")
    paths = expand(args.logs)
    out = Path(args.outdir) if args.outdir else Path("out") / "fleet"
    from mdk_mav.offline import outputs

    outputs.check_outdir(out)
    run_cfg = runner.replay_config(cfg, args.gamma, args.window, args.no_evolve)  # a bad value: now, once
    if not args.model:
        runner.load_model(None)  # no bundled model: one line now, not one failed row per flight
    debug = bool(getattr(args, "debug", False))
    opts = fleet.FleetOptions(model=args.model, gamma=args.gamma, window=args.window,
                              no_evolve=args.no_evolve, plot=not args.no_plot, force=args.force,
                              force_rate=args.force_rate, timeout_s=float(args.flight_timeout or 0.0),
                              log_level="debug" if debug else "error", debug=debug)
    bar = tqdm(total=len(paths), desc="fleet", unit="flight", file=sys.stderr, dynamic_ncols=True,
               disable=args.quiet or not sys.stderr.isatty())
    failed = 0

    def on_row(row: dict, done: int, total: int) -> None:
        nonlocal failed
        failed += row.get("status") != "ok"
        bar.update(1)
        bar.set_postfix(failed=failed)
        if not args.quiet:
            line = fleet_rows.console_line(row, done, total) + (" (resumed)" if row.get("resumed") else "")
            tqdm.write(line, file=sys.stdout)
    try:
        rows, interrupted = fleet.run_fleet(paths, out, cfg, opts, jobs=args.jobs, resume=args.resume,
                                            on_row=on_row, log_json=cfg.log.json)
    finally:
        bar.close()
    gamma = float(run_cfg.evolution.gamma)
    try:
        fleet.write_tables(out, rows, gamma, plot=not args.no_plot)
    except OSError as e:
        raise MdkError(f"{getattr(e, 'filename', None) or out}: {e.strerror or e}") from None
    ok = sum(1 for r in rows if r.get("status") == "ok")
    logger.info("fleet_done", files=len(paths), replayed=ok, failed=len(rows) - ok, out=str(out),
                interrupted=interrupted)
    print(f"fleet: {len(rows)} of {len(paths)} files, {ok} replayed, {len(rows) - ok} failed"
          f"{' (interrupted)' if interrupted else ''}: {out}/fleet.md, fleet.csv, fleet.png, fleet.jsonl")
    if interrupted:
        return 130
    if ok == 0:
        raise MdkError(f"none of the {len(paths)} files could be replayed (their errors are in "
                       f"{out}/fleet.md)")
    return 0


def _outdir(args) -> Path | None:
    if args.outdir == "-":
        return None
    return Path(args.outdir) if args.outdir else Path("out") / Path(args.tlog).stem


def _offline(args, cfg, progress, need_frames: bool = False):
    """The offline run and its files: (Prepared, evolving TwinRun, (frames, dropped) or None)."""
    from mdk_mav.offline import outputs, runner
    from mdk_mav.twin import batch

    outdir = _outdir(args)
    cfg = runner.replay_config(cfg, args.gamma, args.window, args.no_evolve)
    if outdir is not None:
        from mdk_mav.sources.inputs import check_file

        outputs.check_outdir(outdir, check_file(args.tlog), args.force)
    try:
        prep = runner.prepare(args.tlog, cfg, args.model, progress, force_rate=args.force_rate)
        frames = outputs.input_frames(prep) if need_frames else None
        if outdir is None:  # -o -: only the twin that is streamed
            evo = batch.run_twin(prep.model, prep.cfg, prep.series, progress, "twin")
        else:
            evo, frozen = runner.run_twins(prep, progress)
            fr, dropped = frames or (None, 0)
            summary = outputs.write_outputs(prep, outdir, evo, frozen, plot=not args.no_plot, frames=fr,
                                            dropped=dropped)
            if not args.quiet:
                _print_table(prep, summary, outdir)
    except OSError as e:  # e.g. the disk filled up while writing
        raise MdkError(f"{getattr(e, 'filename', None) or 'output'}: {e.strerror or e}") from None
    for w in prep.warnings:
        logger.warning("replay_warning", message=w)
    return prep, evo, frames


def _print_table(prep, summary: dict, outdir: Path) -> None:
    from mdk_mav.sinks import report

    tm = summary["timing_s"]
    from mdk_mav.offline.outputs import terminal_lines

    print(report.format_table(summary))
    print("\n".join(terminal_lines(summary)))
    twin_s = (f"twin {tm['twin_evolving']:.2f} s evolving + {tm['twin_frozen']:.2f} s frozen"
              if prep.cfg.evolution.enabled else f"twin {tm['twin_frozen']:.2f} s (frozen only)")
    print(f"time: parse+assemble {tm['parse_assemble']:.2f} s, {twin_s}, outputs {tm['outputs']:.2f} s")
    print(f"outputs in {outdir}/")


def _realtime(args, cfg, progress, conn, url, speed, max_gap) -> int:
    from mdk_mav.offline import outputs, realtime
    from mdk_mav.sinks import annotate

    try:  # Ctrl-C before the stream starts (the precompute): the same clean stop, nothing sent
        prep, evo, (frames, _) = _offline(args, cfg, progress, need_frames=True)
        stream, sysid = outputs.twin_stream(prep, evo, frames)
        records = list(stream)
    except KeyboardInterrupt:
        print(realtime.format_precompute_stop(url, "the precompute"), flush=True)
        return 130
    with realtime.StopOnSigint() as sig:
        if not args.quiet:
            print(f"realtime: streaming {prep.path.name} (vehicle sysid {sysid}, twin component "
                  f"{annotate.COMPID_TWIN}) to {url} at x{speed:g}; Ctrl-C stops", flush=True)
        st = realtime.stream_records(conn, records, speed, max_gap, progress, stop=sig.stop)
    logger.info("realtime_done", sent=st.sent, twin=st.twin, wall_s=round(st.wall_s, 3),
                late_max_s=round(st.late_s, 4), interrupted=st.interrupted)
    print(realtime.format_stream_line(st, url, speed), flush=True)
    return 0
