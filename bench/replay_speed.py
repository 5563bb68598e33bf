"""A whole replay against a bare pymavlink scan of the same three streams (issue 22 item 6).

    nice -n 10 python3 bench/replay_speed.py [--minutes 60] [--tlog LONG.tlog] [--repeat 1]

The flight: ``--tlog``, else a synthetic one written once (tests/mavgen.py's smooth flight at 40 Hz, then
LOCAL_POSITION_NED thinned to 20 Hz and SERVO_OUTPUT_RAW to 25 Hz: attitude / position / motors at
40 / 20 / 25 Hz, as the issue measured) under tmp/replay_speed/. Timed, alternating so that load changes
hit both alike, best of ``--repeat``:

* the bare scan: pymavlink ``mavutil.mavlink_connection`` + ``recv_match`` over the three messages (what
  a script reading the log does, nothing else);
* ``python -m mdk_mav replay LOG --no-evolve --force-rate -o OUT`` (the CLI, report.png and annotated tlog
  included; the import of torch counted, as a user waits for it), and its own ``time:`` line (parse +
  assemble, twin, outputs).

Printed: seconds and the ratio scan / replay (target >= 0.8: the replay at least 0.8x as fast as scanning).
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]


def make_flight(path: Path, minutes: float) -> Path:
    """mavgen's smooth flight at 40 Hz with position thinned to 20 Hz and motors to 25 Hz."""
    import mavgen

    recs = mavgen.flight_records(duration_s=minutes * 60.0, rate_hz=40.0)
    out, n_pos, n_srv = [], 0, 0
    for t, msg in recs:
        name = msg.get_type()
        if name == "LOCAL_POSITION_NED":
            n_pos += 1
            if n_pos % 2:
                continue  # 40 -> 20 Hz
        elif name == "SERVO_OUTPUT_RAW":
            n_srv += 1
            if n_srv % 8 not in (0, 2, 4, 5, 7):
                continue  # 40 -> 25 Hz (5 of 8)
        elif name == "GLOBAL_POSITION_INT":
            continue
        out.append((t, msg))
    path.parent.mkdir(parents=True, exist_ok=True)
    return mavgen.write_tlog(path, out)


def bare_scan(path: Path) -> float:
    from pymavlink import mavutil

    t0 = time.perf_counter()
    conn = mavutil.mavlink_connection(str(path))
    while conn.recv_match(type=["ATTITUDE", "LOCAL_POSITION_NED", "SERVO_OUTPUT_RAW"]) is not None:
        pass
    conn.close()
    return time.perf_counter() - t0


def replay(path: Path, out: Path) -> tuple[float, str]:
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "mdk_mav", "replay", str(path), "--no-evolve", "--force-rate",
                        "--force", "-o", str(out)], capture_output=True, text=True,
                       env={**os.environ, "PYTHONPATH": str(ROOT)})
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise SystemExit(f"replay_speed: replay failed: {(p.stderr.strip().splitlines() or ['?'])[-1]}")
    line = next((x for x in p.stdout.splitlines() if x.startswith("time:")), "")
    return wall, line


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--minutes", type=float, default=60.0)
    ap.add_argument("--tlog")
    ap.add_argument("--repeat", type=int, default=1)
    a = ap.parse_args(argv)
    work = ROOT / "tmp" / "replay_speed"
    path = Path(a.tlog) if a.tlog else work / f"flight_{a.minutes:g}min.tlog"
    if not path.exists():
        print(f"writing {path} ({a.minutes:g} min, 40 / 20 / 25 Hz) ...", flush=True)
        make_flight(path, a.minutes)
    print(f"bench/replay_speed.py - {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, "
          f"{platform.machine()} {os.cpu_count()} cores, load average "
          f"{' '.join(f'{x:.1f}' for x in os.getloadavg())}; {path.name} {path.stat().st_size / 1e6:.1f} MB")
    scans, replays, line = [], [], ""
    for _ in range(a.repeat):
        scans.append(bare_scan(path))
        wall, line = replay(path, work / "out")
        replays.append(wall)
    s, r = min(scans), min(replays)
    print(f"bare pymavlink scan of the 3 streams: {s:.2f} s")
    print(f"mdk-mav replay --no-evolve --force-rate: {r:.2f} s ({line})")
    print(f"ratio scan / replay: {s / r:.2f} (target >= 0.8)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
