"""The one gradient loop: Adam (AdamW with train.weight_decay) on the model's own loss, for every run.

    windows = Windows.of_segments(train, val)                       # in memory (tests, benches, one log)
    windows = Windows(entries, train_pieces, val_pieces, chunk, ctx)  # a fleet streamed from the cache
    info = train(model, windows, tcfg, progress, resume=path, fingerprint=fp)

Per epoch: the training windows in shuffled mini-batches (a chunk at a time: memory holds one chunk; a run
that fits in one chunk keeps its cached inputs between epochs), cosine learning-rate decay to 5 %, early
stopping on the validation loss - the one-step loss in the model's own weighted units (``Forecaster._sq``),
or with ``train.select_horizon`` the H-step rollout pose MSE on the validation segments given - and the
best epoch restored. ``train.input_noise`` adds Gaussian noise to the batches' inputs.

Branches of the same loop, not other loops: under torchrun (``ctx.world`` > 1) each rank steps on its share
of every permutation, DistributedDataParallel averages the gradients and the losses are summed over ranks;
with ``resume`` rank 0 writes the resume file after every epoch and a run started again continues from it.
One process draws exactly what one rank of one would: the same run gives the same weights either way.
"""

from __future__ import annotations

import copy
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from mdk_mav import log
from mdk_mav.model import batches
from mdk_mav.training import dataset, distributed
from mdk_mav.training.gate import pose_mse

logger = log.get(__name__)


class ArrayEntry:
    """An in-memory segment seen through the cache entry's interface (``dataset.load`` reads ``load_X``)."""

    def __init__(self, X: np.ndarray):
        self.X = X

    def load_X(self, i: int) -> np.ndarray:
        return self.X

    load_rows = load_X  # the arrays are the model's rows already


@dataclass
class Windows:
    """Where a run's windows come from: entries (cached logs, or arrays) and the pieces of them to train
    and validate on, grouped into chunks of at most ``chunk_samples`` samples (None: all in one)."""

    entries: list
    train: list  # dataset.Piece
    val: list
    chunk_samples: int | None = None
    ctx: distributed.Context = field(default_factory=distributed.Context)
    val_segments: list = field(default_factory=list)  # for train.select_horizon (arrays, bounded)
    rows: bool = False  # load the state and its extras (a model that reads them)
    _memo: dict = field(default_factory=dict, repr=False)

    @classmethod
    def of_segments(cls, train: list[np.ndarray], val: list[np.ndarray]) -> Windows:
        entries = [ArrayEntry(X) for X in list(train) + list(val)]
        tr = [dataset.Piece(i, 0, 0, len(X)) for i, X in enumerate(train)]
        va = [dataset.Piece(len(train) + j, 0, 0, len(X)) for j, X in enumerate(val)]
        return cls(entries, tr, va, None, val_segments=list(val))

    def _limit(self, pieces) -> int:
        return self.chunk_samples if self.chunk_samples is not None else max(1, sum(p.n for p in pieces))

    def chunks(self, which: str, seed: int, epoch: int) -> list[list]:
        pieces = self.train if which == "train" else self.val
        return dataset.chunks(pieces, self._limit(pieces), seed, epoch)

    def cached(self, model, which: str, chunk, steps: int):
        """Network inputs of a chunk (``batches.cache``); kept between epochs only when its whole set is
        that one chunk, else rebuilt: memory holds one chunk at a time."""
        key = (which, steps)
        if key in self._memo:
            return self._memo[key]
        arrays = dataset.load(self.entries, chunk, self.rows)
        c = batches.cache(model, [model.check_states(X) for X in arrays], steps)
        pieces = self.train if which == "train" else self.val
        if sum(p.n for p in pieces) <= self._limit(pieces):
            self._memo[key] = c
        return c

    def steps(self, model, tcfg) -> int:
        """The multi-step loss length: train.rollout_steps (MDK/Koopman), fewer on short flights."""
        steps = tcfg.rollout_steps if model.multistep else 1
        return max(1, min(steps, max(p.n for p in self.train) - model.history - 1))


def optimizer(model, tcfg) -> torch.optim.Optimizer:
    """Adam at train.lr, AdamW with train.weight_decay > 0."""
    if tcfg.weight_decay > 0:
        return torch.optim.AdamW(model.parameters(), lr=tcfg.lr, weight_decay=tcfg.weight_decay)
    return torch.optim.Adam(model.parameters(), lr=tcfg.lr)


def add_input_noise(bt: dict, noise: float, gen: torch.Generator) -> dict:
    """train.input_noise: fresh Gaussian noise on the network inputs of both windows of a batch."""
    if noise > 0:
        for key in ("F0", "F1"):
            bt[key] = bt[key] + noise * torch.randn(bt[key].shape, generator=gen)
    return bt


def val_loss(model, windows: Windows) -> float | None:
    """Mean one-step loss in the model's weighted target units over every rank's share of the validation
    windows (None without any)."""
    ctx = windows.ctx
    sq, n = 0.0, 0
    with torch.no_grad():
        for chunk in windows.chunks("val", 0, epoch=-2):
            vc, vks = windows.cached(model, "val", chunk, 1)
            vks = torch.from_numpy(vks - 1)[ctx.rank :: ctx.world]  # also the first full window (no q0)
            for a in range(0, len(vks), batches.CHUNK):
                k = vks[a : a + batches.CHUNK]
                err = model._core(vc["F"][k], vc["u"][k]) - vc["q"][k + 1]
                sq += model._sq(err).item() * len(k)
            n += len(vks)
    if ctx.world > 1:
        sq, n = distributed.sum_all([sq, float(n)])
    return sq / n if n else None


def val_rollout(model, val: list[np.ndarray], horizon: int) -> float:
    """train.select_horizon: the validation pose MSE (state z-scores, summed over the pose channels) at the
    last step of ``horizon``-step rollouts from every sample with a full window."""
    segs = [X for X in val if len(X) > model.history + horizon]
    with torch.no_grad():
        return float(np.sum(pose_mse(model, segs, horizon)[1]))


@dataclass
class _Progress:
    """Early stopping's state and the loss history (what the resume file carries besides the weights)."""

    best: float = float("inf")
    best_state: dict | None = None
    bad: int = 0
    history: list = field(default_factory=list)

    def end_epoch(self, model, bar, epoch: int, train_loss: float, val: float, t0: float) -> None:
        self.history.append({"epoch": epoch, "train_loss": train_loss, "val_loss": val,
                             "seconds": time.perf_counter() - t0})
        bar.set_postfix(train=f"{train_loss:.4g}", val=f"{val:.4g}")
        if val < self.best - 1e-12:
            self.best, self.bad, self.best_state = val, 0, copy.deepcopy(model.state_dict())
        else:
            self.bad += 1


def train(model, windows: Windows, tcfg, progress: bool, resume: Path | None = None,
          fingerprint: str = "") -> dict:
    """Fit ``model``'s parameters on ``windows`` (module docstring). Returns epochs run, the best validation
    loss, the loss history, for a resumed run the epoch it resumed after, and this rank's training windows
    and seconds (bench: samples/s)."""
    from tqdm import tqdm

    ctx = windows.ctx
    model.configure_loss(tcfg)
    steps = windows.steps(model, tcfg)
    gen = torch.Generator().manual_seed(tcfg.seed)
    noise = float(tcfg.input_noise)
    select = int(tcfg.select_horizon)
    if select and not any(len(X) > model.history + select for X in windows.val_segments):
        select = 0  # validation too short for that rollout: the one-step loss
    opt = optimizer(model, tcfg)
    # cosine decay to 5 % of lr over the epoch budget: the last epochs polish instead of jittering
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(tcfg.epochs, 1), eta_min=0.05 * tcfg.lr)
    if ctx.rank:  # its own dropout masks; rank 0 keeps the process's stream, so one rank = one process
        torch.manual_seed(tcfg.seed + 1_000_003 * ctx.rank)
    pr, start, resumed = _Progress(), 0, None
    state = distributed.load_resume_on_rank0(resume, fingerprint, ctx)
    if state is not None:
        start = resumed = _restore(state, model, opt, sched, gen, pr, ctx)
        logger.info("resumed", path=str(resume), epoch=start, of=tcfg.epochs)
    net = distributed.wrap(model)
    show = progress and ctx.is_main and sys.stderr.isatty()
    desc = f"train {model.kind}" + (f" x{ctx.world}" if ctx.world > 1 else "")
    bar = tqdm(range(start, tcfg.epochs), desc=desc, unit="epoch", disable=not show, leave=False)
    epochs_run, seen, seconds = start, 0, 0.0
    for epoch in bar:
        if pr.bad >= tcfg.patience:  # resumed after the epoch that stopped it early
            break
        model.train()
        t0 = time.perf_counter()
        tot, nb = 0.0, 0
        for chunk in windows.chunks("train", tcfg.seed, epoch):
            tc, ks = windows.cached(model, "train", chunk, steps)
            ks_t = torch.from_numpy(ks)
            perm = ks_t[torch.randperm(len(ks_t), generator=gen)]
            mine = dataset.rank_rows(perm, ctx.rank, ctx.world)
            for b in range(0, len(mine), tcfg.batch_size):
                bt = add_input_noise(batches.batch(tc, mine[b : b + tcfg.batch_size], steps), noise, gen)
                loss = net(bt) if net is not None else model._train_loss(bt)[0]
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                tot += float(loss.detach())
                nb += 1
            seen += len(mine)
        seconds += time.perf_counter() - t0
        sched.step()
        model.eval()
        if ctx.world > 1:
            tot, nb = distributed.sum_all([tot, float(nb)])
        train_loss = tot / max(nb, 1)
        v = val_rollout(model, windows.val_segments, select) if select else val_loss(model, windows)
        epochs_run = epoch + 1
        pr.end_epoch(model, bar, epochs_run, train_loss, v if v is not None else train_loss, t0)
        _save(resume, ctx, fingerprint, epochs_run, model, opt, sched, gen, pr)
        if pr.bad >= tcfg.patience:
            break
    bar.close()
    if pr.best_state is not None:
        model.load_state_dict(pr.best_state)
    model.eval()
    return {"epochs_run": epochs_run, "best_val_loss": pr.best, "loss_history": pr.history,
            "resumed_from_epoch": resumed, "rank_samples_trained": seen,
            "rank_train_seconds": round(seconds, 3)}


def _restore(state: dict, model, opt, sched, gen, pr: _Progress, ctx) -> int:
    model.load_state_dict(state["model"])
    opt.load_state_dict(state["optimizer"])
    sched.load_state_dict(state["scheduler"])
    gen.set_state(state["generator"])
    rngs = state["rng"]
    if len(rngs) == ctx.world:
        torch.set_rng_state(rngs[ctx.rank])
    pr.best, pr.bad, pr.history = state["best"], state["bad"], list(state["loss_history"])
    pr.best_state = state["best_state"]
    return int(state["epoch"])


def _save(resume, ctx, fingerprint, epoch, model, opt, sched, gen, pr: _Progress) -> None:
    if resume is None:
        return
    rngs = distributed.gather_rng()  # collective: every rank calls it
    if not ctx.is_main:
        return
    distributed.save_resume(resume, {
        "fingerprint": fingerprint, "epoch": epoch, "world": ctx.world,
        "model": model.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
        "generator": gen.get_state(), "rng": rngs, "best": pr.best, "best_state": pr.best_state,
        "bad": pr.bad, "loss_history": pr.history,
    })
