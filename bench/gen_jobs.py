"""bench/generalise.py's work: train one model per seed (cached checkpoints) and evaluate each on each
held-out flight, ``jobs`` processes at a time, every step through the product's code.

A trained checkpoint is cached under ``cache/models`` by a key over the training and validation files'
bytes, the whole config, the seed and the source of mdk_mav/twin and mdk_mav/state: a changed model, config
or flight retrains, a rerun of the same recipe reuses it (training is deterministic for a machine and
thread count, so the cached file is what a fresh run would write).
"""

from __future__ import annotations

import hashlib
import json
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import flights as fl  # bench/flights.py
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
ROLLOUT_S = 0.5


def _worker_setup() -> None:
    import torch

    from mdk_mav import process

    fl.nice10()
    process.configure("warning")
    torch.set_num_threads(1)


def _sha(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _source_hash() -> str:
    h = hashlib.sha256()
    for sub in ("twin", "state"):
        for p in sorted((ROOT / "mdk_mav" / sub).glob("*.py")):
            h.update(p.name.encode() + p.read_bytes())
    return h.hexdigest()


def model_key(train: list[Path], val: list[Path], cfg, seed: int) -> str:
    from mdk_mav import config

    key = {"train": [_sha(p) for p in train], "val": [_sha(p) for p in val], "seed": seed,
           "cfg": config.to_dict(cfg), "src": _source_hash()}
    return hashlib.sha256(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()[:16]


def train_job(job: tuple) -> dict:
    """Train one seed with ``training.pipeline.train_files``; write the checkpoint and its report."""
    train, val, cfg, seed, ckpt = job
    _worker_setup()
    from mdk_mav.model import checkpoint
    from mdk_mav.training.pipeline import train_files

    t0 = time.perf_counter()
    model, report = train_files([str(p) for p in train], cfg.replace("train", seed=seed),
                                val_paths=[str(p) for p in val], progress=False)
    report["train_wall_s"] = time.perf_counter() - t0
    checkpoint.save(model, ckpt)
    side = Path(ckpt).with_suffix(".json")
    tmp = side.with_name(side.name + ".part")
    tmp.write_text(json.dumps(report, indent=1, default=float) + "\n")
    tmp.replace(side)
    return report


def train_all(train: list[Path], val: list[Path], cfg, seeds: list[int], cache: Path, jobs: int,
              say=print) -> list[tuple[Path, dict]]:
    """[(checkpoint, training report)] per seed, trained only where the cache has none."""
    folder = cache / "models"
    folder.mkdir(parents=True, exist_ok=True)
    ckpts = [folder / f"{cfg.model.kind}-s{s}-{model_key(train, val, cfg, s)}.pt" for s in seeds]
    todo = [(train, val, cfg, s, c) for s, c in zip(seeds, ckpts, strict=True) if not c.is_file()]
    if todo:
        say(f"training {len(todo)} model(s) ({jobs} at a time): {', '.join(c.name for *_, c in todo)}")
        with ProcessPoolExecutor(max_workers=max(1, jobs)) as pool:
            for (*_, s, _ck), rep in zip(todo, pool.map(train_job, todo), strict=True):
                say(f"  seed {s}: {rep['train_wall_s']:.0f} s wall, {rep.get('epochs_run')} epochs at "
                    f"{rep['rate_hz']:g} Hz, beats the baselines on val: {rep['vs_baselines']['ok']}")
    return [(c, json.loads(c.with_suffix(".json").read_text())) for c in ckpts]


def evaluate(model, cfg, tlog: Path) -> dict:
    """One model on one held-out flight: pose RMSE of the model and both baselines on the same airborne
    rows (``model.metrics.compare``), and the share of the frozen twin's scored samples with C >= gamma."""
    from mdk_mav.model import features as ft
    from mdk_mav.model.metrics import compare
    from mdk_mav.offline.runner import prepare
    from mdk_mav.training.data import airborne_parts
    from mdk_mav.training.pipeline import baselines_like
    from mdk_mav.twin.batch import run_twin

    # the replay's grid rule (state.checks.grid_rate): the model's own grid when the streams are at least
    # that fast; slower streams are refused there unless --force-rate, which the bench always passes (the
    # streams' rate, a warning, "forced" in the table) so that a slow family is scored rather than dropped
    prep = prepare(tlog, cfg, model=model, force_rate=True)
    parts, _ = airborne_parts(prep.series, prep.cfg)
    horizon = ft.horizon_samples(ROLLOUT_S, prep.series.rate_hz)
    table = compare({"model": model, **baselines_like(model, parts)}, parts, horizon, ref=model)
    run = run_twin(model, prep.cfg.replace("evolution", enabled=False), prep.series)
    scored = np.array([e is None for e in run.excluded], dtype=bool) & np.isfinite(run.C)
    gamma = prep.cfg.evolution.gamma
    return {"rate_hz": prep.series.rate_hz, "n": table["model"]["n"], "horizon": horizon,
            "one": {k: v.get("rmse_pose") for k, v in table.items()},
            "roll": {k: v.get("roll_rmse_pose") for k, v in table.items()},
            "c_ok": float(np.mean(run.C[scored] >= gamma)) if scored.any() else float("nan"),
            "n_c": int(scored.sum()), "warnings": prep.warnings, "forced": bool(prep.rates.get("forced"))}


def eval_job(job: tuple) -> dict:
    ckpt, cfg, tlog = job
    _worker_setup()
    from mdk_mav.model import checkpoint

    t0 = time.perf_counter()
    r = evaluate(checkpoint.load(ckpt), cfg, tlog)
    r["wall_s"] = time.perf_counter() - t0
    return r


def eval_all(ckpts: list[Path], cfg, held: dict[str, Path], jobs: int, say=print) -> dict[str, list[dict]]:
    """{family: [result per checkpoint]}."""
    todo = [(c, cfg, held[fam]) for c in ckpts for fam in held]
    names = [(i, fam) for i in range(len(ckpts)) for fam in held]
    out: dict[str, list[dict]] = {fam: [] for fam in held}
    with ProcessPoolExecutor(max_workers=max(1, jobs)) as pool:
        for (i, fam), r in zip(names, pool.map(eval_job, todo), strict=True):
            out[fam].append(r)
            say(f"  model {i} on {fam}: 1-step {r['one']['model']:.4f} (persistence "
                f"{r['one']['persistence']:.4f}, const. vel. {r['one']['constvel']:.4f}), 0.5 s "
                f"{r['roll']['model']:.4f}, C >= gamma {100 * r['c_ok']:.1f} % ({r['wall_s']:.0f} s)")
    return out
