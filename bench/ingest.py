"""Ingest speed: mdk-mav's assembly of a flight's state (with the extra signals and the health records)
side by side with the fastest decoders on the package index, and a bare pymavlink scan.

    python3 bench/ingest.py [FLIGHT.tlog ...] [--long LONG.tlog] [--real] [--bin FLIGHT.bin] [--repeat N]

The tlogs: the FLIGHT.tlog arguments, else tlogs/train_nominal.tlog when it exists, else a generated
10-minute 50 Hz flight (tests/mavgen.py); ``--long``: a 60-minute flight, simulated first when the file does
not exist (``mdk-mav simulate --scenario nominal --duration 3600 --rates 40,20,25``: attitude / position /
motors at 40 / 20 / 25 Hz, as issue 22 measured; ~40 min on a loaded 2-core machine); ``--real``: also every
tlog in ../shared/tlogs/real. For each tlog, best of N, alternating so that load changes hit all alike:

* ``fasttlogparser.parseTLog`` (PyPI, C++: every message into numpy columns) - the reference;
* the bare scan (pymavlink's ``mavmmaplog`` + ``recv_match`` over the 3 state messages);
* ``assemble_log``: read + plan + assembly of the state, the extras and the health events.

Printed: seconds, MB/s and the ratio assemble / fasttlogparser (issue 22 item 6: target <= 2).

The DataFlash log: --bin, else the largest Erle flight in ../shared/logs (6-3-2014_7.BIN, 3.4 MB; 50 / 50 /
10 Hz); ``mavparser.parse`` (PyPI, C: every record into dicts) against ``assemble_log`` and pymavlink's
type-filtered ``recv_match`` over ATT, the EKF record and RCOU. A decoder that is not installed is reported
and skipped (pip install fasttlogparser --no-build-isolation; pip install mavparser).
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
ERLE = ROOT.parent / "shared" / "logs" / "ardupilot_erle"
DEFAULT_BIN = ERLE / "6-3-2014_7.BIN"  # 50 / 50 / 10 Hz, the largest of the set
REAL = ROOT.parent / "shared" / "tlogs" / "real"


def bare_scan(path: Path) -> int:
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(str(path))
    n = 0
    while conn.recv_match(type=["ATTITUDE", "LOCAL_POSITION_NED", "SERVO_OUTPUT_RAW"]) is not None:
        n += 1
    conn.close()
    return n


def bare_scan_bin(path: Path) -> int:
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(str(path))
    types = ["ATT", "RCOU", *(t for t in ("XKF1", "NKF1", "EKF1") if t in conn.name_to_id)]
    n = 0
    while conn.recv_match(type=types) is not None:
        n += 1
    conn.close()
    return n


def best(fn, repeat: int) -> tuple[float, object]:
    out, b = None, float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        b = min(b, time.perf_counter() - t)
    return b, out


def competitor(kind: str):
    """(name, fn(path)) of the package-index decoder for ``kind``, or (name, None) when not installed."""
    try:
        if kind == "tlog":
            import fasttlogparser

            return "fasttlogparser", lambda p: fasttlogparser.parseTLog(str(p))
        import mavparser

        return "mavparser", lambda p: mavparser.parse(str(p))
    except Exception as e:  # noqa: BLE001 -- missing or broken: say so, measure the rest
        name = "fasttlogparser" if kind == "tlog" else "mavparser"
        print(f"[{kind}] {name} unavailable: {type(e).__name__}: {e}")
        return name, None


def best_alternating(fns: dict, repeat: int) -> dict:
    """Best wall time of each function over ``repeat`` rounds, one call of each per round."""
    out = {k: float("inf") for k in fns}
    res = {}
    for _ in range(repeat):
        for k, fn in fns.items():
            t = time.perf_counter()
            res[k] = fn()
            out[k] = min(out[k], time.perf_counter() - t)
    return out, res


def measure(path: Path, scan, label: str, repeat: int, decoding: bool = False) -> None:
    from mdk_mav.config import Config
    from mdk_mav.errors import InputError
    from mdk_mav.state.logs import assemble_log, assemble_mavlink

    cfg = Config().state
    mb = path.stat().st_size / 1e6
    name, comp = competitor("tlog" if label == "tlog" else "bin")
    scan(path)  # warm the page cache and the readers' imports for all
    try:
        assemble_log(path, cfg)
    except InputError as e:
        print(f"[{label}] {path.name}: {e}")
        return
    fns = {"scan": lambda: scan(path), "assemble": lambda: assemble_log(path, cfg)}
    if comp is not None:
        comp(path)
        fns[name] = lambda: comp(path)
    t, res = best_alternating(fns, repeat)
    s = res["assemble"]
    print(f"[{label}] file  {path} ({mb:.2f} MB, {res['scan']} state messages)")
    print(f"[{label}] series {s.n_samples} samples, {len(s.segments)} segment(s), {s.rate_hz:g} Hz, "
          f"{s.duration_s:.0f} s, position {s.position_source}; extras {', '.join(s.extras) or '-'}; "
          f"{len(s.health)} health events")
    if comp is not None:
        print(f"[{label}] {name:<14}{t[name]:.3f} s  {mb / t[name]:6.2f} MB/s  (best of {repeat})")
    print(f"[{label}] bare scan     {t['scan']:.3f} s  {mb / t['scan']:6.2f} MB/s  (recv_match over the "
          f"state messages, best of {repeat})")
    print(f"[{label}] assemble_log  {t['assemble']:.3f} s  {mb / t['assemble']:6.2f} MB/s  (read + plan + "
          f"state + extras + health, best of {repeat})")
    if decoding:
        t_old, _ = best(lambda: assemble_mavlink(path, cfg, fast=False), 1)
        print(f"[{label}] decoding path {t_old:.3f} s  {mb / t_old:6.2f} MB/s  "
              "(assemble_mavlink(fast=False), every frame decoded by pymavlink, once)")
    if comp is not None:
        print(f"[{label}] ratio assemble/{name} time = {t['assemble'] / t[name]:.2f}  (target <= 2)")
    print(f"[{label}] ratio assemble/bare-scan speed = {t['scan'] / t['assemble']:.2f}")


def long_flight(path: Path) -> Path:
    if not path.exists():
        print(f"simulating a 60-minute flight: {path} (takes minutes)", flush=True)
        exe = Path(sys.executable).parent / "mdk-mav"
        subprocess.run([str(exe), "simulate", "--scenario", "nominal", "--duration", "3600", "--rates",
                        "40,20,25", "--no-progress", "-o", str(path)], check=True)
    return path


def _option(args: list[str], name: str) -> str | None:
    if name not in args:
        return None
    i = args.index(name)
    value = args[i + 1]
    del args[i:i + 2]
    return value


def main() -> None:
    from mdk_mav import process

    process.configure("warning")  # as the CLI sets up the process: MAVLink 2 for both readers, logging

    args = sys.argv[1:]
    repeat = int(_option(args, "--repeat") or 3)
    bin_arg = _option(args, "--bin")
    long_arg = _option(args, "--long")
    real = "--real" in args
    args = [a for a in args if a != "--real"]
    bin_path = Path(bin_arg) if bin_arg else (DEFAULT_BIN if DEFAULT_BIN.exists() else None)
    tlogs = [Path(a) for a in args]
    if not tlogs and long_arg is None:
        if (ROOT / "tlogs" / "train_nominal.tlog").exists():
            tlogs = [ROOT / "tlogs" / "train_nominal.tlog"]
        else:
            import mavgen

            path = Path(tempfile.mkdtemp()) / "flight_600s.tlog"
            print(f"generating a 10-minute 50 Hz flight: {path}")
            tlogs = [mavgen.sample_flight(path, duration_s=600, rate_hz=50)]
    if long_arg is not None:
        tlogs.append(long_flight(Path(long_arg)))
    if real:
        tlogs += sorted(REAL.glob("*.tlog"))
    for path in tlogs:
        measure(path, bare_scan, "tlog", repeat, decoding=True)
    if bin_path is not None:
        measure(bin_path, bare_scan_bin, ".bin", repeat)
    else:
        print("[.bin] no DataFlash log (pass --bin FILE.bin)")


if __name__ == "__main__":
    main()
