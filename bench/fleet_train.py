"""Training on a fleet: assembly cold vs warm cache, samples/s on 1 and 2 processes, peak RSS vs logs.

    python3 bench/fleet_train.py [--sizes 5,20,80] [--seconds 30] [--procs 1,2] [--quick] [--keep DIR]

The fleet is generated (tests/mavgen.py: every flight its own seed, so every file its own content hash;
copies of one file would share one cache entry): ``--seconds`` of flight at 20 Hz per log.

1. assembly of the largest fleet into an empty cache with 1 and with 2 processes, then again (warm);
2. training throughput: ``mdk-mav train --stream --epochs 1`` under torchrun with 1 and 2 processes on the
   middle fleet (default MDK); samples/s = the windows all ranks stepped on / rank 0's training seconds;
3. peak RSS of one ``mdk-mav train`` process (getrusage of a launcher's children) for each fleet size,
   in memory (today's path, which parses every log) and streamed with ``train.chunk_samples`` 20000 from
   the cache step 1 filled (the smaller fleets are the first flights of the largest: same seeds, same
   bytes), both 1 epoch of a small MDK with batches of 512 (the memory is the data's);
4. an ESTIMATE for a 16-core node and a 4-node job from the measured per-process rate and the measured
   2-process efficiency (not measured: this box has 2 cores).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]  # this checkout's mdk_mav, and mavgen
PY = sys.executable
# the RSS runs: a small MDK and big batches (the memory is the data's, and this keeps the runs short)
SMALL = "model:\n  latent: 16\n  hidden: 16\ntrain:\n  batch_size: 512\n  chunk_samples: 20000\n"
LAUNCH = ("import resource, subprocess, sys; r = subprocess.run(sys.argv[1:]); "
          "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, r.returncode)")


def make_fleet(d: Path, n: int, seconds: float, first_seed: int = 0) -> list[Path]:
    import mavgen

    d.mkdir(parents=True, exist_ok=True)
    out = []
    for i in range(n):
        p = d / f"flight{i:04d}.tlog"
        if not p.exists():
            mavgen.sample_flight(p, duration_s=seconds, rate_hz=20.0, seed=first_seed + i)
        out.append(p)
    return out


def _env(cache: Path) -> dict:
    return {**os.environ, "XDG_CACHE_HOME": str(cache), "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}


def _port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def assembly(fleet: list[Path], tmp: Path) -> list[tuple[str, float]]:
    from mdk_mav.config import Config
    from mdk_mav.state import pool
    from mdk_mav.state.cache import SegmentCache

    rows = []
    for jobs in (1, 2):
        cache = SegmentCache(tmp / f"cache_j{jobs}")
        shutil.rmtree(cache.root, ignore_errors=True)
        cold = pool.assemble_many(fleet, Config().state, cache, jobs=jobs, progress=False)
        warm = pool.assemble_many(fleet, Config().state, cache, jobs=jobs, progress=False)
        assert cold.parsed == len(fleet) and warm.hits == len(fleet)
        rows += [(f"cold, {jobs} process(es)", cold.seconds), (f"warm, {jobs} process(es)", warm.seconds)]
    return rows


def throughput(logdir: Path, tmp: Path, procs: int, cache: Path) -> dict:
    out = tmp / f"tp{procs}.pt"
    argv = [PY, "-m", "torch.distributed.run", "--nproc_per_node", str(procs), "--master_addr", "127.0.0.1",
            "--master_port", str(_port()), "-m", "mdk_mav", "train", str(logdir), "-o", str(out), "--epochs",
            "1", "--no-progress", "--json", "--fresh"]
    r = subprocess.run(argv, capture_output=True, text=True, env=_env(cache))
    if r.returncode != 0:
        raise SystemExit(r.stderr[-2000:])
    rep = json.loads(r.stdout)
    f = rep["fleet"]
    return {"procs": procs, "samples_s": f["rank_samples_trained"] * procs / f["rank_train_seconds"],
            "val_rmse_pose": (rep["val"] or {}).get("rmse_pose", float("nan")),
            "seconds": f["rank_train_seconds"]}


def peak_rss(logdir: Path, tmp: Path, stream: bool, cache: Path, chunk: int = 20000) -> tuple[float, float]:
    cfg = tmp / "small.yaml"
    cfg.write_text(SMALL.replace("20000", str(chunk))
                   + f"  cache_dir: {tmp / 'cache_j1'}\n")  # warm: step 1 parsed these flights
    exe = [PY, "-m", "mdk_mav", "train", str(logdir), "-o", str(tmp / "rss.pt"), "--epochs", "1",
           "--no-progress", "--json", "-c", str(cfg), "--fresh"]
    exe += ["--stream", "--jobs", "1"] if stream else []
    t0 = time.perf_counter()
    r = subprocess.run([PY, "-c", LAUNCH, *exe], capture_output=True, text=True, env=_env(cache))
    kb, rc = r.stdout.strip().splitlines()[-1].split()
    if rc != "0":
        raise SystemExit(r.stderr[-2000:])
    return int(kb) / 1024.0, time.perf_counter() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="5,20,80")
    ap.add_argument("--seconds", type=float, default=30.0, help="flight seconds per generated log")
    ap.add_argument("--procs", default="1,2")
    ap.add_argument("--quick", action="store_true", help="sizes 3,6, 20 s logs (a smoke run)")
    ap.add_argument("--keep", default=None, help="generate the fleets here and keep them")
    ap.add_argument("--rss-chunk", type=int, default=0,
                    help="only the streamed RSS runs, with this train.chunk_samples (needs --keep of a run)")
    a = ap.parse_args(argv)
    from mdk_mav import process

    process.configure("warning")
    sizes = [3, 6] if a.quick else [int(x) for x in a.sizes.split(",")]
    seconds = 20.0 if a.quick else a.seconds
    tmp = Path(a.keep) if a.keep else Path(tempfile.mkdtemp(prefix="fleet_train_"))
    try:
        fleets = {n: make_fleet(tmp / f"fleet{n}", n, seconds) for n in sizes}
        print(f"fleet_train {time.strftime('%Y-%m-%d')}, {os.cpu_count()} cores, logs of {seconds:g} s "
              f"at 20 Hz (~{int(seconds * 20)} samples each), load average {os.getloadavg()[0]:.1f}")
        big = sizes[-1]
        if a.rss_chunk:
            from mdk_mav.config import Config
            from mdk_mav.state import pool
            from mdk_mav.state.cache import SegmentCache

            pool.assemble_many(fleets[big], Config().state, SegmentCache(tmp / "cache_j1"), 2, False)
            print(f"streamed peak RSS, train.chunk_samples {a.rss_chunk}, warm cache:")
            for n in sizes:
                st, tt = peak_rss(tmp / f"fleet{n}", tmp, True, tmp / "xdg", a.rss_chunk)
                print(f"   {n:4d} logs {n * int(seconds * 20):8d} samples   {st:6.0f} MB {tt:7.1f} s")
            return 0
        print(f"\n1. assembly of {big} logs (state/pool.py, cache state/cache.py):")
        rows = assembly(fleets[big], tmp)
        for what, s in rows:
            print(f"   {what:22s} {s:7.2f} s  ({big / s:7.1f} logs/s)")
        cold1 = rows[0][1]
        print(f"   warm/cold speed-up (1 process): {cold1 / max(rows[1][1], 1e-9):.0f}x")

        mid = sizes[len(sizes) // 2]
        cache = tmp / "xdg"
        print(f"\n2. training throughput, {mid} logs, default MDK, 1 epoch, torchrun + gloo on 127.0.0.1:")
        tps = [throughput(tmp / f"fleet{mid}", tmp, int(p), cache) for p in a.procs.split(",")]
        for t in tps:
            print(f"   {t['procs']} process(es): {t['samples_s']:8.0f} samples/s  "
                  f"(val pose RMSE after 1 epoch {t['val_rmse_pose']:.4f})")
        one = next((t for t in tps if t["procs"] == 1), None)
        two = next((t for t in tps if t["procs"] == 2), None)

        print("\n3. peak RSS of the training process vs number of logs (1 epoch, small MDK):")
        print("   logs  samples   in memory (MB, s)   streamed (MB, s)")
        for n in sizes:
            mem, ts = peak_rss(tmp / f"fleet{n}", tmp, False, cache)
            st, tt = peak_rss(tmp / f"fleet{n}", tmp, True, cache)
            print(f"   {n:4d} {n * int(seconds * 20):8d}   {mem:8.0f} {ts:7.1f}     {st:8.0f} {tt:7.1f}")

        if one and two:
            eff = two["samples_s"] / (2 * one["samples_s"])
            per = one["samples_s"]
            print(f"\n4. ESTIMATE (not measured; from the figures above): per process {per:.0f} samples/s, "
                  f"2-process efficiency {eff:.2f}")
            print(f"   16-core node, 16 ranks:  ~{16 * per * eff:.0f} samples/s (if the efficiency holds)")
            print(f"   4 such nodes, 64 ranks:  ~{64 * per * eff:.0f} samples/s, less the network's share of "
                  "each step's all-reduce (50,701 float32 gradients = 0.2 MB per step)")
        print(f"\nload average at the end: {os.getloadavg()[0]:.1f} (2 cores; other jobs share them)")
    finally:
        if not a.keep:
            shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
