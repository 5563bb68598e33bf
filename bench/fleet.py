"""Fleet scale: fleet-replay throughput with --jobs 1 and 2, ingest MB/s against a bare pymavlink scan, and
an estimate (labelled as one) of what a 16-core node and a 4-node job would give.

    python3 bench/fleet.py [--quick] [--jobs 1,2] [LOG_OR_DIR ...]

The fixed set: tlogs/*.tlog (the project's simulated flights) and, when ../shared is there, the Erle
DataFlash logs in ../shared/logs/ardupilot_erle; ``--quick``: the three 60 s sample flights and the two
smallest Erle logs. Each --jobs value runs the real command, ``mdk-mav replay SET -o TMP --jobs N -q``, in
a fresh process and times it end to end (worker start-up and torch import included); fleet.jsonl gives
the per-flight seconds inside the workers. Ingest: ``state.logs.assemble_log`` vs the bare pymavlink
``recv_match`` scan of the state messages (bench/ingest.py's ``bare_scan`` / ``bare_scan_bin``) over every
file of the set, once each after a warm-up read, in CPU seconds (MB per CPU-second: on a shared machine
wall time mostly measures the neighbours). Throughput is reported in wall time and in CPU seconds; the
16-core / 4-node estimate is built from CPU seconds per flight. When bench/fleet_train.py exists it is
run and its output printed. Nothing here is a pass/fail target; the numbers depend on the machine and its
load.
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
ERLE = ROOT.parent / "shared" / "logs" / "ardupilot_erle"
EXE = Path(sys.executable).parent / "mdk-mav"


def fleet_set(quick: bool) -> list[Path]:
    tl = sorted((ROOT / "tlogs").glob("*.tlog"))
    erle = sorted((p for p in ERLE.glob("*") if p.suffix.lower() == ".bin"), key=lambda p: p.stat().st_size) \
        if ERLE.is_dir() else []
    if quick:
        return [p for p in tl if p.stem.startswith("sample_")] + erle[:2]
    return tl + sorted(erle)


def run_fleet(paths: list[Path], jobs: int) -> dict:
    out = Path(tempfile.mkdtemp(prefix=f"fleet_j{jobs}_"))
    cmd = [str(EXE), "replay", *map(str, paths), "-o", str(out), "--jobs", str(jobs), "-q", "--no-plot"]
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)  # the command and its (joined) workers
    cpu = (ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime)
    rows = [json.loads(x) for x in (out / "fleet.jsonl").read_text().splitlines() if x.strip()]
    ok = [r for r in rows if r["status"] == "ok"]
    return {"jobs": jobs, "rc": proc.returncode, "wall_s": wall, "files": len(rows), "ok": len(ok),
            "worker_s": sum(r["wall_s"] for r in rows), "flight_s": sum(r.get("duration_s") or 0 for r in ok),
            "cpu_s": cpu, "flight_cpu_s": sum(r.get("cpu_s") or 0 for r in rows),
            "out": out, "stderr": proc.stderr.strip().splitlines()[-1:] if proc.returncode else []}


def ingest(paths: list[Path]) -> dict:
    from ingest import bare_scan, bare_scan_bin

    from mdk_mav.config import Config
    from mdk_mav.sources.detect import detect
    from mdk_mav.state.logs import assemble_log

    cfg = Config().state
    tot = {"tlog": [0.0, 0.0, 0.0], "dataflash": [0.0, 0.0, 0.0]}  # MB, scan s, assemble s
    for p in paths:
        kind = detect(p).kind
        if kind not in tot:
            continue
        scan = bare_scan if kind == "tlog" else bare_scan_bin
        scan(p)  # page cache and imports warm for both
        # CPU seconds of this (single-threaded) process: on a shared box wall time measures the neighbours
        t = time.process_time()
        scan(p)
        ts = time.process_time() - t
        t = time.process_time()
        assemble_log(p, cfg)
        ta = time.process_time() - t
        acc = tot[kind]
        acc[0] += p.stat().st_size / 1e6
        acc[1] += ts
        acc[2] += ta
    return tot


def main() -> None:
    from mdk_mav import process

    process.configure("warning")
    args = sys.argv[1:]
    quick = "--quick" in args
    jobs = [1, 2]
    if "--jobs" in args:
        i = args.index("--jobs")
        jobs = [int(x) for x in args[i + 1].split(",")]
        del args[i:i + 2]
    named = [a for a in args if not a.startswith("--")]
    if named:
        from mdk_mav.sources.inputs import expand

        paths = expand(named)
    else:
        paths = fleet_set(quick)
    mb = sum(p.stat().st_size for p in paths) / 1e6
    print(f"set: {len(paths)} files, {mb:.1f} MB ({'quick' if quick else 'full'}; {os.cpu_count()} CPUs, "
          f"load average {os.getloadavg()[0]:.1f} at start)")
    results = {}
    for j in jobs:
        r = run_fleet(paths, j)
        results[j] = r
        print(f"[fleet --jobs {j}] {r['files']} files ({r['ok']} replayed) in {r['wall_s']:.1f} s = "
              f"{60 * r['files'] / r['wall_s']:.2f} flights/min; {r['flight_s']:.0f} s of flight = "
              f"{r['flight_s'] / r['wall_s']:.1f}x real time; CPU {r['cpu_s']:.1f} s in all, "
              f"{r['flight_cpu_s']:.1f} s of it in the flights (the rest: start-up, imports, model load)"
              + (f"; exit {r['rc']}: {r['stderr']}" if r["rc"] else ""))
    tot = ingest(paths)
    for kind, (m, ts, ta) in tot.items():
        if m:
            print(f"[ingest {kind}] {m:.1f} MB: assemble_log {m / ta:.2f} MB per CPU-second, bare pymavlink "
                  f"scan {m / ts:.2f} MB per CPU-second (ratio scan/assemble {ts / ta:.2f})")
    ft = ROOT / "bench" / "fleet_train.py"
    if ft.is_file():
        print(f"--- {ft.relative_to(ROOT)} ---", flush=True)
        p = subprocess.run([sys.executable, str(ft)], capture_output=True, text=True)
        print((p.stdout + p.stderr).rstrip())
        print(f"--- (exit {p.returncode}) ---")
    else:
        print("bench/fleet_train.py: not there (fleet training is another helper's bench)")
    if 1 in results:
        estimate(results)


def estimate(results: dict) -> None:
    """From the measured per-process figures: CPU seconds per flight (load-independent, unlike wall time
    on a shared box) and the 2-process wall-clock efficiency."""
    r1 = results[1]
    n = r1["files"]
    per_flight = r1["cpu_s"] / n  # start-up amortised over this set, as a fleet run pays it
    core_rate = 60.0 / per_flight
    print(f"per process (measured, --jobs 1): {per_flight:.1f} CPU s per flight incl. start-up "
          f"({r1['flight_cpu_s'] / n:.1f} s in the flight itself) = {core_rate:.2f} flights per core-minute")
    eff = None
    if 2 in results:
        eff = (results[1]["wall_s"] / results[2]["wall_s"]) / 2.0
        print(f"2-process wall-clock efficiency measured here: {eff:.2f} (load average "
              f"{os.getloadavg()[0]:.1f} now; on a shared 2-core box this is the box, not the code)")
    node = 16 * core_rate
    print(f"ESTIMATE (not measured): a 16-core node, one worker per core, CPU-bound flights: "
          f"~{node:.0f} flights/min if workers scale linearly; ~{node * min(eff or 1.0, 1.0):.0f} "
          "flights/min at the 2-process efficiency measured here. A 4-node job: "
          f"~{4 * node:.0f} flights/min (flights are independent, so nodes add up). Assumes ~0.4 GB RSS "
          "per worker fits (6.4 GB per node) and the logs are on local disk.")


if __name__ == "__main__":
    main()
