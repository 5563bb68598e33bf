"""Training on a fleet: many logs through the cache, windows streamed in chunks, one or many processes.

``train_files`` is what ``mdk-mav train --stream`` and every torchrun rank run. The logs go through the
segment cache (``state/pool.py``), then ``twin.train.train_segments`` runs exactly as for one log on a
bounded *sample* of the fleet (at most ``train.chunk_samples`` samples of the training and of the
validation pieces, drawn across flights: all of them when the fleet fits): the normalization, the
metrics, the error levels and the baseline comparison come from that sample. Only the gradient loop is
replaced (``fit.train_gradient`` asks ``active()``): ``StreamTrainer`` trains on *every* window of the
fleet, one chunk at a time (``twin/dataset.py``), each rank on its share of every chunk.

What is expected of the numbers (tests/test_distributed.py):
* one process, fleet in one chunk: the same model as ``mdk-mav train``, bit for bit;
* N ranks: every rank takes every N-th window of the same shuffled chunk with ``train.batch_size`` per
  rank, so an epoch is 1/N of the steps with N times the batch: not the single-process model, but close
  in validation error (README, "Training on a fleet", has measured numbers);
* a killed run resumed from its resume file ends with the model of the run that was not killed, bit
  for bit (same world size).
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import sys
import time
from pathlib import Path

import torch

from mdk_mav import __version__, log
from mdk_mav.config import Config
from mdk_mav.errors import InputError
from mdk_mav.twin import checkpoint, dataset, distributed
from mdk_mav.twin import fit as fitting

logger = log.get(__name__)

_ACTIVE: list = []  # the StreamTrainer of the running fleet fit (fit.train_gradient asks active())


def active():
    return _ACTIVE[-1] if _ACTIVE else None


@contextlib.contextmanager
def streaming(trainer):
    _ACTIVE.append(trainer)
    try:
        yield trainer
    finally:
        _ACTIVE.pop()


class StreamTrainer:
    """``fit.train_gradient`` over the fleet's pieces: the same Adam, cosine schedule, early stopping on
    the validation one-step MSE (summed over ranks, so every rank stops at the same epoch) and best epoch
    restored; plus DDP, the chunk stream and the resume file."""

    def __init__(self, entries, train_pieces, val_pieces, chunk_samples: int, ctx: distributed.Context,
                 resume: Path | None = None, fingerprint: str = ""):
        self.entries, self.tr, self.va = entries, train_pieces, val_pieces
        self.chunk_samples, self.ctx, self.resume, self.fingerprint = chunk_samples, ctx, resume, fingerprint
        self.resumed_from = None
        self.samples_seen = 0  # training windows this rank stepped on (bench: samples/s)
        self.train_seconds = 0.0
        self._memo: dict = {}

    def _chunk_cache(self, model, chunk, steps, tag):
        """Network inputs of a chunk; kept between epochs only when the whole set is that one chunk
        (as fit keeps its cache), else rebuilt: memory holds one chunk at a time."""
        key = (tag, steps)
        if key in self._memo:
            return self._memo[key]
        c = fitting.cache(model, dataset.load(self.entries, chunk), steps)
        if sum(p.n for p in (self.va if tag == "val" else self.tr)) <= self.chunk_samples:
            self._memo[key] = c
        return c

    def val_loss(self, model) -> float | None:
        """Mean one-step squared error over every rank's share of the validation windows."""
        sq, n = 0.0, 0
        with torch.no_grad():
            for chunk in dataset.chunks(self.va, self.chunk_samples, 0, epoch=-2):
                vc, vks = self._chunk_cache(model, chunk, 1, "val")
                vks = torch.from_numpy(vks - 1)[self.ctx.rank :: self.ctx.world]
                for a in range(0, len(vks), fitting.CHUNK):
                    k = vks[a : a + fitting.CHUNK]
                    err = model._core(vc["F"][k], vc["u"][k]) - vc["q"][k + 1]
                    sq += torch.sum(err**2).item()
                n += len(vks)
        if self.ctx.world > 1:
            sq, n = distributed.sum_all([sq, float(n)])
        return sq / (n * model.dim) if n else None

    def __call__(self, model, tcfg, progress: bool) -> dict:
        from tqdm import tqdm

        ctx = self.ctx
        steps = tcfg.rollout_steps if model.multistep else 1
        steps = max(1, min(steps, max(p.n for p in self.tr) - model.history - 1))
        gen = torch.Generator().manual_seed(tcfg.seed)
        opt = fitting.optimizer(model, tcfg)
        if tcfg.select_horizon:
            logger.warning("select_horizon_ignored", reason="the fleet trainer selects the epoch on the "
                           "one-step validation loss; train.select_horizon applies to plain `mdk-mav train`")
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(tcfg.epochs, 1),
                                                           eta_min=0.05 * tcfg.lr)
        best, best_state, bad, loss_history, start = float("inf"), None, 0, [], 0
        if ctx.rank:  # its own dropout masks; rank 0 keeps fit's stream, so one process = mdk-mav train
            torch.manual_seed(tcfg.seed + 1_000_003 * ctx.rank)
        state = distributed.load_resume_on_rank0(self.resume, self.fingerprint, ctx)
        if state is not None:
            model.load_state_dict(state["model"])
            opt.load_state_dict(state["optimizer"])
            sched.load_state_dict(state["scheduler"])
            gen.set_state(state["generator"])
            rngs = state["rng"]
            if len(rngs) == ctx.world:
                torch.set_rng_state(rngs[ctx.rank])
            best, bad, loss_history = state["best"], state["bad"], list(state["loss_history"])
            best_state = state["best_state"]
            start = self.resumed_from = int(state["epoch"])
            logger.info("resumed", path=str(self.resume), epoch=start, of=tcfg.epochs)
        net = distributed.wrap(model)
        show = progress and ctx.is_main and sys.stderr.isatty()
        bar = tqdm(range(start, tcfg.epochs), desc=f"train {model.kind} x{ctx.world}", unit="epoch",
                   disable=not show, leave=False)
        epochs_run = start
        for epoch in bar:
            if bad >= tcfg.patience:  # resumed after the epoch that stopped it early
                break
            model.train()
            t0 = time.perf_counter()
            tot, nb = 0.0, 0
            for chunk in dataset.chunks(self.tr, self.chunk_samples, tcfg.seed, epoch):
                tc, ks = self._chunk_cache(model, chunk, steps, "train")
                ks_t = torch.from_numpy(ks)
                perm = ks_t[torch.randperm(len(ks_t), generator=gen)]
                mine = dataset.rank_rows(perm, ctx.rank, ctx.world)
                for b in range(0, len(mine), tcfg.batch_size):
                    bt = fitting.add_input_noise(fitting.batch(tc, mine[b : b + tcfg.batch_size], steps),
                                                 float(tcfg.input_noise), gen)
                    loss = net(bt) if net is not None else model._train_loss(bt)[0]
                    opt.zero_grad(set_to_none=True)
                    loss.backward()
                    opt.step()
                    tot += float(loss.detach())
                    nb += 1
                self.samples_seen += len(mine)
            self.train_seconds += time.perf_counter() - t0
            sched.step()
            model.eval()
            if ctx.world > 1:
                tot, nb = distributed.sum_all([tot, float(nb)])
            train_loss = tot / max(nb, 1)
            v = self.val_loss(model) if self.va else None
            val_loss = v if v is not None else train_loss
            epochs_run = epoch + 1
            best, bad, best_state = fitting.end_epoch(model, bar, loss_history, epochs_run, train_loss,
                                                      val_loss, t0, best, bad, best_state)
            self._save(epochs_run, model, opt, sched, gen, best, best_state, bad, loss_history)
            if bad >= tcfg.patience:
                break
        bar.close()
        if best_state is not None:
            model.load_state_dict(best_state)
        model.eval()
        return {"epochs_run": epochs_run, "best_val_loss": best, "loss_history": loss_history}

    def _save(self, epoch, model, opt, sched, gen, best, best_state, bad, loss_history) -> None:
        rngs = distributed.gather_rng()  # collective: every rank calls it
        if self.resume is None or not self.ctx.is_main:
            return
        distributed.save_resume(self.resume, {
            "fingerprint": self.fingerprint, "epoch": epoch, "world": self.ctx.world,
            "model": model.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
            "generator": gen.get_state(), "rng": rngs, "best": best, "best_state": best_state, "bad": bad,
            "loss_history": loss_history,
        })


def fingerprint(entries, val_entries, cfg: Config, kind: str, n_motors: int) -> str:
    ident = {"train": [e.key for e in entries], "val": [e.key for e in val_entries], "kind": kind,
             "n_motors": n_motors, "model": dataclasses.asdict(cfg.model), "mdk_mav": __version__,
             "train_cfg": {k: v for k, v in dataclasses.asdict(cfg.train).items()
                           if k not in ("threads", "jobs", "cache", "cache_dir")}}
    blob = json.dumps(ident, sort_keys=True, default=str).encode()
    return hashlib.blake2b(blob, digest_size=16).hexdigest()


def _n_motors(entries) -> int:
    from mdk_mav import layout

    dims = {e.dim for e in entries if e.dim}
    if len(dims) > 1:
        have = ", ".join(str(d - layout.N_POSE) for d in sorted(dims))
        raise InputError(f"training data mixes frames ({have} motors): train one model per frame")
    return dims.pop() - layout.N_POSE


def _airborne(entries, cfg: Config, first: int) -> tuple[list, dict]:
    """The nominal airborne spans of each entry as (entry index, segment, start, stop), one log loaded at
    a time (``train.airborne_spans``: the same gate as ``mdk-mav train``), and the counts by label."""
    from mdk_mav.state import segments as sg
    from mdk_mav.twin.train import airborne_spans

    spans, counts = [], {}
    for j, e in enumerate(entries):
        sp, c = airborne_spans(e.load_series(), cfg)
        spans += [(first + j, i, a, b) for i, a, b in sp]
        c["margin"] = c[sg.AIRBORNE] - sum(b - a for _, a, b in sp)
        for k, v in c.items():
            counts[k] = counts.get(k, 0) + int(v)
    return spans, counts


def _calibrate(model, cfg: Config, allent, ventries, vpaths, tail_pieces):
    """``mdk-mav train``'s calibration (offline/calibration.after_training): the held-out flights are
    loaded one at a time as the replay reaches them, the time-split tails are the validation pieces."""
    from mdk_mav.offline.calibration import after_training

    series = (e.load_series() for e in ventries) if ventries else []
    tails = []
    for p in tail_pieces:
        seg = allent[p.entry].load_series().segments[p.seg]
        tails.append((seg.t[p.start : p.stop], seg.X[p.start : p.stop]))
    return after_training(model, cfg, series, [Path(p).name for p in vpaths], tails)


def train_files(paths, cfg: Config, kind: str | None = None, val_paths=None, progress: bool = True,
                output: str | Path | None = None, fresh: bool = False,
                ctx: distributed.Context | None = None):
    """Assemble (cached, pooled), train streaming, return (model, report); see the module docstring."""
    from mdk_mav.state import pool
    from mdk_mav.state.cache import SegmentCache
    from mdk_mav.twin.train import build, pick_val_flights, train_segments

    ctx = ctx or distributed.from_env()
    distributed.init(ctx)
    tcfg = cfg.train
    store = SegmentCache(tcfg.cache_dir or None)
    jobs = tcfg.jobs if ctx.local_rank == 0 else 1

    def assemble():
        got = pool.assemble_many(paths, cfg.state, store, jobs, progress and ctx.is_main, tcfg.cache)
        vscfg = cfg.state if got.rate_hz is None else dataclasses.replace(cfg.state, rate_hz=got.rate_hz)
        vgot = pool.assemble_many(val_paths or [], vscfg, store, jobs, False, tcfg.cache)
        return got, vgot

    if ctx.local_rank == 0:  # one assembler per node; the other ranks then find every entry cached
        got, vgot = assemble()
    distributed.barrier()
    if ctx.local_rank != 0:
        got, vgot = assemble()
    if not got.entries:
        why = got.skipped[0][1] if len(got.skipped) == 1 else f"none of the {len(paths)} logs is usable"
        raise InputError(why)
    entries, ventries = list(got.entries), list(vgot.entries)
    tpaths, vpaths = list(got.paths), list(vgot.paths)
    held = [] if val_paths or tcfg.val_split != "flights" else pick_val_flights(
        [str(p) for p in tpaths], tcfg.val_fraction, tcfg.seed)  # as train.train_files: whole flights
    if held:
        ventries, vpaths = [entries[i] for i in held], [tpaths[i] for i in held]
        entries = [e for i, e in enumerate(entries) if i not in held]
        tpaths = [p for i, p in enumerate(tpaths) if i not in held]
    n_motors = _n_motors(entries + ventries)
    fitting.seed_everything(tcfg.seed, tcfg.threads)
    model = build(cfg, kind, n_motors)
    overlap = model.history + tcfg.rollout_steps + 1
    allent = entries + ventries
    tspans, tcounts = _airborne(entries, cfg, 0)
    vspans, vcounts = _airborne(ventries, cfg, len(entries))
    tr_p = dataset.pieces(tspans, tcfg.chunk_samples, overlap)
    va_p = dataset.pieces(vspans, tcfg.chunk_samples, overlap)
    if not tr_p:
        raise InputError("no nominal airborne samples to train on in "
                         f"{len(entries)} log(s) (all on the ground, tipped or after position jumps; see "
                         "`mdk-mav inspect`, or set train.airborne_only: false)")
    split = "given" if (val_paths and not held) else ("flights" if held else "time")
    if not va_p:
        tr_p, va_p = dataset.split_by_time(tr_p, tcfg.val_fraction)
    tr_p = [p for p in tr_p if p.n > model.history + 1]
    va_p = [p for p in va_p if p.n > model.history + 1]
    if not tr_p:
        n = max((e.n_samples for e in entries), default=0)
        raise InputError(f"training data too short: the longest log has {n} samples, "
                         f"the {model.kind} model needs more than {model.history + 1}")
    fp = fingerprint(entries, ventries, cfg, model.kind, n_motors)
    res = None if output is None else distributed.resume_path(output)
    if res is not None and fresh and ctx.is_main:
        distributed.drop_resume(res)
    distributed.barrier()
    trainer = StreamTrainer(allent, tr_p, va_p, tcfg.chunk_samples, ctx, res, fp)
    tr_s = dataset.sample(allent, tr_p, tcfg.chunk_samples, tcfg.seed)
    va_s = dataset.sample(allent, va_p, tcfg.chunk_samples, tcfg.seed)
    with streaming(trainer):
        report = train_segments(model, tr_s, va_s, cfg, got.rate_hz, progress and ctx.is_main)
    checkpoint.store_reference(model, va_s)  # the daemon's trusted reference (daemon/saver.py)
    tails = []  # as bounded as the sample: one chunk of the validation pieces
    if split == "time":
        tails = (dataset.chunks(va_p, tcfg.chunk_samples, tcfg.seed, epoch=-1) or [[]])[0]
    cal = _calibrate(model, cfg, allent, ventries, vpaths, tails)
    if cal is not None:
        report["calibration"] = cal
    report["validation"] = {"split": split, "flights": [Path(p).name for p in vpaths]}
    report["excluded"] = {"train": tcounts, "val": vcounts, "rate_hz": got.rate_hz}
    if split == "time":
        report.setdefault("notes", []).append(
            "validation is the last part of each training flight (one flight, or train.val_split time): it "
            "shares the flight's conditions, so it flatters the model; give two or more flights")
    model.meta["validation"] = report["validation"]
    model.meta["excluded"] = report["excluded"]
    report["fleet"] = {
        "logs": len(got.entries), "skipped": [{"log": p, "reason": r} for p, r in got.skipped],
        "cached": got.hits, "parsed": got.parsed, "assemble_seconds": round(got.seconds + vgot.seconds, 3),
        "world_size": ctx.world, "train_samples": int(sum(p.n for p in tr_p)),
        "chunks": len(dataset.chunks(tr_p, tcfg.chunk_samples, tcfg.seed, 0)),
        "resumed_from_epoch": trainer.resumed_from, "rank_samples_trained": trainer.samples_seen,
        "rank_train_seconds": round(trainer.train_seconds, 3),
    }
    model.meta["data"] = {
        "train": [{"file": Path(p).name, "cache_key": e.key} for p, e in zip(tpaths, entries, strict=True)],
        "val": [{"file": Path(p).name, "cache_key": e.key} for p, e in zip(vpaths, ventries, strict=True)],
        "position_source": sorted({e.position_source for e in allent}),
        "warnings": [w for e in allent for w in e.warnings][:20],
        "skipped": len(got.skipped) + len(vgot.skipped),
    }
    model.meta["mdk_mav_version"] = __version__
    model.meta["world_size"] = ctx.world
    model.meta["fleet"] = {**report["fleet"], "skipped": report["fleet"]["skipped"][:20]}
    return model, report

