"""``replay --realtime``: the annotated stream sent to a GCS at the log's pace (a demo with no drone).

The twin is precomputed (the stream is the frames of annotated.tlog: deterministic, inline evolution), so
the pacing never waits for a fine-tune. :func:`pace_offsets` is the pure schedule, :func:`stream_records`
the sender; :class:`StopOnSigint` turns Ctrl-C into a clean stop: the sender checks a flag between frames
and sleeps in short slices, so a stop is prompt however long the next gap in the log is.
"""

from __future__ import annotations

import math
import signal
import threading
import time
from dataclasses import dataclass

from mdk_mav.errors import MdkError

DEFAULT_GCS = "udpout:127.0.0.1:14550"
DEFAULT_MAX_GAP_S = 5.0  # a log with a pause between two flights should not make the demo sit idle
SLEEP_SLICE_S = 0.05  # the longest the sender sleeps before looking at the stop flag again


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


class StopOnSigint:
    """While active (main thread only), the first SIGINT sets ``stop`` instead of raising; a second one
    raises KeyboardInterrupt as usual (the user insists)."""

    def __init__(self) -> None:
        self.stop = threading.Event()
        self._old = None

    def _handler(self, signum, frame) -> None:
        if self.stop.is_set():
            raise KeyboardInterrupt
        self.stop.set()

    def __enter__(self) -> StopOnSigint:
        if threading.current_thread() is threading.main_thread():
            self._old = signal.signal(signal.SIGINT, self._handler)
        return self

    def __exit__(self, *exc) -> None:
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)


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
                   clock=time.monotonic, sleep=time.sleep,
                   stop: threading.Event | None = None) -> StreamStats:
    """Send every framed record (``"junk"`` bytes are skipped) with ``conn.write`` at its scheduled time.

    Each frame's due time is the stream start + its :func:`pace_offsets` entry - absolute, not "sleep
    the interval since the last frame", so send and sleep overheads do not add up; a late frame
    (a loaded machine) goes out at once and the ones after it are on time again. ``stop`` set, or a
    KeyboardInterrupt, ends the stream cleanly: the stats say how far it got.
    """
    from tqdm import tqdm

    recs = [r for r in records if r.kind != "junk"]
    off = pace_offsets([r.t_us for r in recs], speed, max_gap_s)
    st = StreamStats(total=len(recs))
    total_log = float(off[-1]) * speed if len(off) else 0.0
    bar = tqdm(total=round(total_log, 1), desc="streaming", unit="s flight", disable=not progress,
               leave=False, bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} s flight [{elapsed}<{remaining}]")
    stopped = stop.is_set if stop is not None else (lambda: False)
    t0 = clock()
    shown = 0.0
    try:
        for rec, o in zip(recs, off.tolist(), strict=True):
            wait = t0 + o - clock()
            if wait <= 0:
                st.late_s = max(st.late_s, -wait)
            while wait > 0 and not stopped():
                sleep(min(wait, SLEEP_SLICE_S))
                wait = t0 + o - clock()
            if stopped():
                st.interrupted = True
                break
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


def format_precompute_stop(url: str, stage: str) -> str:
    return f"realtime: stopped by Ctrl-C during {stage}, before streaming: 0 frames sent to {url}"
