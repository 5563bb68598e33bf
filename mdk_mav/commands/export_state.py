"""`mdk-mav export-state FILE -o state.csv|state.npz`: the assembled state series of a .tlog, DataFlash
.bin/.log or PX4 .ulg (format by content)."""

from __future__ import annotations

import sys
from pathlib import Path

from mdk_mav.errors import InputError

HELP = "assemble the state of a log (.tlog, DataFlash .bin/.log, PX4 .ulg) on the fixed grid as CSV or NPZ"


def add_arguments(parser) -> None:
    parser.add_argument("file", help="flight log: .tlog, DataFlash .bin/.log or PX4 .ulg (format by content)")
    parser.add_argument("-o", "--output", required=True, help="output file: .csv or .npz")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def fields_of(series) -> tuple[str, ...]:
    """Column names for the series' N motors (mdk_mav.layout.state_fields)."""
    from mdk_mav import layout

    seg = next((s for s in series.segments if len(s)), None)
    return layout.state_fields(layout.n_motors_of(seg.X.shape[1]) if seg is not None else 4)


def extra_columns(series) -> tuple[list[str], list[int]]:
    """The extra signals' column names and their indices in E: the groups the log has (series.extras)."""
    from mdk_mav import layout

    names, idx = [], []
    for g in series.extras:
        sl = layout.extra_slice(g)
        names += list(layout.EXTRA_GROUPS[g])
        idx += list(range(sl.start, sl.stop))
    return names, idx


def write_csv(path: Path, series) -> None:
    t, X, seg = series.concat()
    names, idx = extra_columns(series)
    E = series.concat_extras()[:, idx] if idx else None
    with open(path, "w") as f:
        f.write("t,segment," + ",".join([*fields_of(series), *names]) + "\n")
        for k, (ti, si, row) in enumerate(zip(t, seg, X, strict=True)):
            tail = ("," + ",".join(f"{v:.9g}" for v in E[k])) if E is not None else ""  # NaN: "nan"
            f.write(f"{ti:.6f},{si}," + ",".join(f"{v:.9g}" for v in row) + tail + "\n")


def write_npz(path: Path, series) -> None:
    import numpy as np

    t, X, seg = series.concat()
    with open(path, "wb") as f:  # an open file keeps numpy from appending .npz to the name
        from mdk_mav import layout

        np.savez(f, t=t, X=X, segment=seg, fields=np.array(fields_of(series)),
                 rate_hz=np.float64(series.rate_hz), position_source=np.array(series.position_source),
                 motor_channels=np.array(series.motor_channels or [], dtype=np.int64),
                 motors_from=np.array(series.motors_from or ""),
                 E=series.concat_extras(), extra_fields=np.array(layout.EXTRA_FIELDS),
                 extras=np.array(list(series.extras), dtype=str),
                 missing=np.array(list(series.missing), dtype=str))


def run(args, cfg) -> int:
    from mdk_mav.state.logs import assemble_log

    out = Path(args.output)
    ext = out.suffix.lower()
    if ext not in (".csv", ".npz"):
        raise InputError(f"{out}: unknown output type {ext or '(none)'!r}; use .csv or .npz")
    if out.is_dir():
        raise InputError(f"{out}: is a directory")
    if not out.parent.exists():
        raise InputError(f"{out.parent}: no such directory")
    progress = not args.no_progress and sys.stderr.isatty()
    series = assemble_log(args.file, cfg.state, progress=progress)
    for w in series.warnings:
        print(f"mdk-mav: warning: {w}", file=sys.stderr)
    tmp = out.with_name(out.name + ".part")
    try:
        (write_csv if ext == ".csv" else write_npz)(tmp, series)
        tmp.replace(out)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise InputError(f"{out}: cannot write: {e.strerror or e}") from None
    print(f"{out}: {series.n_samples} samples in {len(series.segments)} segment(s) at {series.rate_hz:g} Hz, "
          f"position from {series.position_source}, {len(fields_of(series)) - 6} motors"
          + (f" ({series.motors_from})" if series.motors_from else "")
          + (f"; extras: {', '.join(series.extras)}" if series.extras else "; no extra signals"),
          file=sys.stderr)
    return 0
