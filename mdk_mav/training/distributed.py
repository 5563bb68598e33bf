"""torch.distributed for fleet training: who we are under torchrun, the process group, the reductions the
training stream needs, the DDP wrapper and the resume file.

torchrun (``python -m torch.distributed.run``) sets RANK, WORLD_SIZE, LOCAL_RANK, MASTER_ADDR/PORT; with
them ``from_env`` returns the rank's ``Context`` and ``init`` joins the group over gloo. gloo, also when a
GPU is present: every model here trains on CPU tensors (the batches come from numpy), and NCCL only
reduces CUDA tensors. Without those variables ``mdk-mav train`` is the single process it always was.

The resume file (``<checkpoint>.resume.pt``) is written by rank 0 after every epoch, atomically (tmp +
fsync + rename): weights, Adam and the learning-rate schedule, the shuffling generator, every rank's
dropout RNG, the early-stopping state and the loss history, and a fingerprint of the run (data, model
and training config). A run started again with the same command and data continues from it; one with
another fingerprint is refused (the fix: ``--fresh``, or delete the file).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path

import torch

from mdk_mav import log
from mdk_mav.errors import CheckpointError

logger = log.get(__name__)

# A rank waits this long for the others, e.g. while local rank 0 assembles a fleet nobody has cached yet.
TIMEOUT = timedelta(hours=6)
RESUME_FORMAT = "mdk-mav-resume"


@dataclass(frozen=True)
class Context:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    torchrun: bool = False

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def from_env(env=None) -> Context:
    """This process's place in a torchrun job (a plain single process when not started by torchrun)."""
    env = os.environ if env is None else env
    if "RANK" not in env or "WORLD_SIZE" not in env:
        return Context()
    return Context(int(env["RANK"]), int(env["WORLD_SIZE"]), int(env.get("LOCAL_RANK", env["RANK"])), True)


def init(ctx: Context) -> None:
    """Join the torchrun job's process group (env:// rendezvous); nothing for a single process."""
    import torch.distributed as dist

    if ctx.torchrun and not dist.is_initialized():
        dist.init_process_group("gloo", timeout=TIMEOUT)
        logger.info("distributed_init", rank=ctx.rank, world=ctx.world, local_rank=ctx.local_rank,
                    backend="gloo", master=f"{os.environ.get('MASTER_ADDR')}:{os.environ.get('MASTER_PORT')}")


def active() -> bool:
    import torch.distributed as dist

    return dist.is_available() and dist.is_initialized()


def barrier() -> None:
    if active():
        import torch.distributed as dist

        dist.barrier()


def shutdown() -> None:
    if active():
        import torch.distributed as dist

        dist.destroy_process_group()


def sum_all(values: list[float]) -> list[float]:
    """Element-wise sum over ranks (float64); the values themselves on a single process."""
    if not active():
        return list(values)
    import torch.distributed as dist

    t = torch.tensor(values, dtype=torch.float64)
    dist.all_reduce(t, op=dist.ReduceOp.SUM)
    return t.tolist()


def gather_rng() -> list[torch.Tensor]:
    """Every rank's torch RNG state (dropout), in rank order; [own] on a single process."""
    own = torch.get_rng_state()
    if not active():
        return [own]
    import torch.distributed as dist

    out = [torch.empty_like(own) for _ in range(dist.get_world_size())]
    dist.all_gather(out, own)
    return out


def from_rank0(obj):
    """Rank 0's ``obj`` on every rank (pickled; rank 0's files need not be visible to the other nodes)."""
    if not active():
        return obj
    import torch.distributed as dist

    box = [obj]
    dist.broadcast_object_list(box, src=0)
    return box[0]


def load_resume_on_rank0(path: Path | None, fingerprint: str, ctx: Context) -> dict | None:
    """``load_resume`` on rank 0, its result (or its one-line refusal) on every rank."""
    got: tuple = (None, None)
    if ctx.is_main and path is not None:
        try:
            got = (load_resume(path, fingerprint), None)
        except CheckpointError as e:
            got = (None, str(e))
    state, err = from_rank0(got)
    if err:
        raise CheckpointError(err)
    return state


class _Loss(torch.nn.Module):
    """DDP synchronizes gradients of what its module's forward computes; a forecaster's training loss
    is ``_train_loss``, so this forward is that."""

    def __init__(self, model: torch.nn.Module):
        super().__init__()
        self.model = model

    def forward(self, b: dict) -> torch.Tensor:
        return self.model._train_loss(b)[0]


def wrap(model: torch.nn.Module):
    """``model``'s training loss under DistributedDataParallel (gradients averaged over ranks), or None
    on a single process (the caller then calls ``_train_loss`` itself, exactly as ``fit`` does)."""
    if not active():
        return None
    from torch.nn.parallel import DistributedDataParallel

    # normalization buffers are fitted identically on every rank and never change while training
    return DistributedDataParallel(_Loss(model), broadcast_buffers=False)


def resume_path(checkpoint: str | Path) -> Path:
    p = Path(checkpoint)
    return p.with_name(p.name + ".resume.pt")


def save_resume(path: Path, state: dict) -> None:
    """``state`` to ``path`` atomically (rank 0 only calls this)."""
    from mdk_mav.model.checkpoint import write_atomic

    write_atomic(path, {"format": RESUME_FORMAT, **state}, "resume file", tmp_suffix=f".tmp{os.getpid()}")


def load_resume(path: Path, fingerprint: str) -> dict | None:
    """The resume state at ``path`` (None when there is none); a CheckpointError when it is unreadable or
    from another run, naming the fix."""
    if not path.exists():
        return None
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 -- whatever torch raises for a damaged file
        raise CheckpointError(f"resume file {path}: unreadable ({type(e).__name__}); "
                              "delete it or pass --fresh") from None
    if not isinstance(state, dict) or state.get("format") != RESUME_FORMAT:
        raise CheckpointError(f"resume file {path}: not an mdk-mav resume file; delete it or pass --fresh")
    if state.get("fingerprint") != fingerprint:
        raise CheckpointError(f"resume file {path} is from another run (other data, model or training "
                              "config); delete it or pass --fresh to start over")
    return state


def drop_resume(path: Path) -> None:
    """The run finished and its checkpoint is written: nothing to resume any more."""
    path.unlink(missing_ok=True)
