"""Evolved-checkpoint store: atomic saves, newest-valid load, pruning, reset.

A companion board loses power without warning, so a save must never leave a half-written file where the
loader looks: write a temp file in the same directory, fsync it, rename it over the final name, fsync the
directory (rename is atomic within one file system; the directory fsync makes the new entry durable).
Files are ``evolved-<seq>.pt``; the highest ``seq`` that loads, is finite and fits the base model wins.
Evolved checkpoints record the base model's fingerprint, so a new base model is never shadowed by
checkpoints evolved from an older one.
"""

from __future__ import annotations

import os
import re
import shutil
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from mdk_mav import log
from mdk_mav.errors import CheckpointError, MdkError

logger = log.get(__name__)

_NAME = re.compile(r"^evolved-(\d{6,})\.pt$")
REFERENCE = "reference.npz"  # the vehicle's nominal samples the drift bound is measured on (saver.py)
AUDIT = "audit.jsonl"  # one JSON line per persisted or held evolution (saver.py)
AUDIT_MAX_BYTES = 1 << 20  # audit.jsonl is rotated to audit.jsonl.1 beyond this (two files at most)
LOCK = ".lock"  # held by the one daemon that uses the state dir (StateLock)
TMP_PREFIX = ".evolved-"
TMP_SUFFIX = ".tmp"


def fingerprint(path: str | Path) -> str:
    """sha256 of a file (the base model's identity)."""
    from mdk_mav.model.checkpoint import sha256_file

    return sha256_file(path)


def seq_of(path: Path) -> int | None:
    m = _NAME.match(path.name)
    return int(m.group(1)) if m else None


def fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write(final: Path, write: Callable[[Path], None]) -> Path:
    """Run ``write(tmp_path)`` then make the result appear at ``final`` atomically and durably."""
    final = Path(final)
    fd, tmp_name = tempfile.mkstemp(prefix=TMP_PREFIX, suffix=TMP_SUFFIX, dir=final.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        write(tmp)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, final)
        fsync_dir(final.parent)
    except BaseException:
        # ``write`` may have made its own temp file next to ours (checkpoint.save writes <tmp>.tmp and
        # renames it): on a full disk neither may stay behind.
        for p in final.parent.glob(glob_escape(tmp.name) + "*"):
            p.unlink(missing_ok=True)
        raise
    return final


def glob_escape(name: str) -> str:
    return "".join(f"[{c}]" if c in "*?[" else c for c in name)


def _finite(model) -> bool:
    import torch

    return all(bool(torch.isfinite(p).all()) for p in model.state_dict().values() if torch.is_tensor(p))


def _shapes(model) -> dict:
    return {k: tuple(v.shape) for k, v in model.state_dict().items() if hasattr(v, "shape")}


def _default_save(model, path: Path, meta: dict) -> None:
    from mdk_mav.model import checkpoint

    checkpoint.save(model, path, meta)


def _default_load(path: Path):
    from mdk_mav.model import checkpoint

    return checkpoint.load(path)


class StateLock:
    """One daemon per state dir: an exclusive ``flock`` on ``STATE_DIR/.lock``, held for the daemon's life.

    Two daemons on one state dir wrote the same checkpoint names (one save lost) and pruned each other's
    files. The kernel drops the lock when the process ends however it ends (kill -9, power loss), so a
    stale lock file never blocks a restart; the pid written into it is only for the error line."""

    def __init__(self, state_dir: str | Path):
        import fcntl

        self.path = Path(state_dir).expanduser() / LOCK
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o600)
        except OSError as e:
            raise MdkError(f"persist.state_dir: cannot create {self.path}: {e.strerror or e}") from None
        try:
            fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            other = os.pread(self._fd, 32, 0).decode("ascii", "replace").strip() or "?"
            os.close(self._fd)
            self._fd = None
            raise MdkError(f"persist.state_dir {self.path.parent} is in use by another `mdk-mav run` (pid "
                           f"{other}); give each daemon its own --state-dir") from None
        os.ftruncate(self._fd, 0)
        os.pwrite(self._fd, f"{os.getpid()}\n".encode(), 0)

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing the descriptor drops the flock
            self._fd = None


def rotate_if_big(path: Path, limit: int | None = None) -> bool:
    """``path`` -> ``path.1`` (replacing an older one) once it exceeds ``limit`` bytes (AUDIT_MAX_BYTES);
    True if rotated."""
    try:
        if path.stat().st_size <= (AUDIT_MAX_BYTES if limit is None else limit):
            return False
        os.replace(path, path.with_name(path.name + ".1"))
        return True
    except OSError:
        return False


def read_tail(path: Path, limit: int) -> list[str]:
    """The complete lines in the last ``limit`` bytes of ``path`` ([] when missing)."""
    try:
        with open(path, "rb") as f:
            size = f.seek(0, os.SEEK_END)
            f.seek(max(0, size - limit))
            data = f.read(limit)
    except OSError:
        return []
    lines = data.decode("utf-8", "replace").splitlines()
    return lines[1:] if size > limit and lines else lines  # the first one may be cut


class CheckpointStore:
    """Evolved checkpoints of one base model in ``state_dir``."""

    def __init__(
        self,
        state_dir: str | Path,
        keep: int = 3,
        base_fingerprint: str = "",
        save_fn: Callable[[object, Path, dict], None] | None = None,
        load_fn: Callable[[Path], object] | None = None,
    ):
        self.dir = Path(state_dir).expanduser()
        self.keep = max(1, int(keep))
        self.base_fingerprint = base_fingerprint
        self._save = save_fn or _default_save
        self._load = load_fn or _default_load
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise MdkError(f"persist.state_dir: cannot create {self.dir}: {e.strerror or e}") from None
        if not os.access(self.dir, os.W_OK | os.X_OK):
            raise MdkError(f"persist.state_dir: {self.dir} is not writable")
        self._clean_temp()

    def _clean_temp(self) -> None:
        # Leftovers of a save that was killed before its rename: never loadable, safe to drop.
        for p in self.dir.glob(TMP_PREFIX + "*" + TMP_SUFFIX):
            p.unlink(missing_ok=True)
            logger.info("checkpoint_temp_removed", path=str(p))

    def checkpoints(self) -> list[Path]:
        """Evolved checkpoints, newest first."""
        found = [(seq_of(p), p) for p in self.dir.iterdir() if seq_of(p) is not None]
        return [p for _, p in sorted(found, reverse=True)]

    def next_seq(self) -> int:
        existing = self.checkpoints()
        return (seq_of(existing[0]) + 1) if existing else 1

    def save(self, model, meta: dict | None = None) -> Path | None:
        """Save atomically; returns the path, or None when the model is not finite (never persisted)."""
        if not _finite(model):
            logger.error("checkpoint_not_saved", reason="non-finite weights")
            return None
        meta = dict(meta or {})
        meta["base_fingerprint"] = self.base_fingerprint
        meta["saved_unix"] = time.time()
        final = self.dir / f"evolved-{self.next_seq():06d}.pt"
        atomic_write(final, lambda tmp: self._save(model, tmp, meta))
        self.prune()
        return final

    def prune(self) -> list[Path]:
        removed = []
        for p in self.checkpoints()[self.keep :]:
            p.unlink(missing_ok=True)
            removed.append(p)
        if removed:
            fsync_dir(self.dir)
        return removed

    def compatible(self, model, base) -> str | None:
        """None if ``model`` may replace ``base``; else the reason it may not."""
        meta = getattr(model, "meta", {}) or {}
        fp = meta.get("base_fingerprint")
        if self.base_fingerprint and fp != self.base_fingerprint:
            return "evolved from a different base model"
        if type(model) is not type(base):
            return f"model type {type(model).__name__} differs from base {type(base).__name__}"
        if _shapes(model) != _shapes(base):
            return "weight shapes differ from the base model"
        if not _finite(model):
            return "non-finite weights"
        return None

    def load_latest(self, base) -> tuple[object, Path | None]:
        """The newest valid, compatible evolved model, else ``(base, None)``."""
        for p in self.checkpoints():
            try:
                model = self._load(p)
            except CheckpointError as e:
                logger.warning("checkpoint_skipped", path=str(p), reason=str(e))
                continue
            except Exception as e:  # a truncated or foreign file must not stop the daemon
                logger.warning("checkpoint_skipped", path=str(p), reason=f"{type(e).__name__}: {e}")
                continue
            why = self.compatible(model, base)
            if why:
                logger.warning("checkpoint_skipped", path=str(p), reason=why)
                continue
            logger.info("checkpoint_loaded", path=str(p))
            return model, p
        return base, None

    def reset(self) -> Path | None:
        """Move every evolved checkpoint, the reference set and the audit log aside (into
        ``reset-<time>/``) so the next start uses the base model and collects a fresh reference; nothing
        is deleted, in case the evolved twin is wanted for analysis."""
        found = self.checkpoints() + [p for p in (self.dir / REFERENCE, self.dir / AUDIT) if p.exists()]
        if not found:
            return None
        aside = self.dir / time.strftime("reset-%Y%m%dT%H%M%S")
        n = 1
        while aside.exists():
            n += 1
            aside = self.dir / (time.strftime("reset-%Y%m%dT%H%M%S") + f"-{n}")
        aside.mkdir()
        for p in found:
            shutil.move(str(p), aside / p.name)
        fsync_dir(self.dir)
        logger.info("checkpoints_reset", moved=len(found), to=str(aside))
        return aside
