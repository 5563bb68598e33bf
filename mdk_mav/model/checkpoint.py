"""Checkpoints: one torch file holding a forecaster's kind, config, weights + normalization buffers, meta.

Layout (a plain dict, loadable with ``torch.load(weights_only=True)``, so a checkpoint cannot run code)::

    {"format": "mdk-mav-checkpoint", "format_version": 1, "mdk_mav_version": "0.1.0",
     "kind": "mdk", "model_config": {...ModelConfig fields...}, "n_motors": 6,
     "state_dict": {name: tensor}, "meta": {...json-like: metrics, val_error_level, rate_hz, data sha256s}}

``n_motors`` is the frame the model is built for (its state has n_motors + 6 channels, mdk_mav.layout);
a checkpoint without it is from before frames other than the quad and loads as 4 (the bundled model).
Anything unreadable or inconsistent is a one-line ``CheckpointError`` naming the file and the problem.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import math
import os
from pathlib import Path

import numpy as np
import torch

from mdk_mav import __version__, layout
from mdk_mav.config import ModelConfig, from_dict
from mdk_mav.errors import CheckpointError, ConfigError

FORMAT = "mdk-mav-checkpoint"
FORMAT_VERSION = 1
# model keys added after the first checkpoints, at the value every model had before they existed: a
# checkpoint without one was built that way, whatever today's default (the extras and the window rollout
# became defaults on 2026-12-24, docs/MODEL.md)
LEGACY_MODEL = {"rollout": "latent", "extras": [], "extras_in": "both", "prior": "last_step"}


def kinds() -> dict[str, type]:
    """Model kind -> Forecaster class (imported lazily: model.py imports torch-heavy modules)."""
    from mdk_mav.model import baselines

    try:
        from mdk_mav.model import mdk as model
    except ImportError:
        model = None
    from mdk_mav.model.generic import Generic

    out = {c.kind: c for c in (baselines.Persistence, baselines.ConstVel, Generic)}
    for name in ("MDK", "KoopmanAE"):
        if hasattr(model, name):
            c = getattr(model, name)
            out[c.kind] = c
    for name in ("LSTM", "GRU", "BiLSTM", "BiGRU", "DMDc"):
        if hasattr(baselines, name):
            c = getattr(baselines, name)
            out[c.kind] = c
    return out


def build(mcfg: ModelConfig, n_motors: int = 4):
    """A fresh (untrained) forecaster of ``mcfg.kind`` for a frame of ``n_motors`` motors."""
    table = kinds()
    if mcfg.kind not in table:
        raise CheckpointError(f"unknown model kind {mcfg.kind!r} (known: {', '.join(sorted(table))})")
    return table[mcfg.kind](mcfg, n_motors=n_motors)


def frame_mismatch(model, n_motors: int, model_name: str = "", data: str = "the log", channels=None,
                   log: str = "LOG") -> str | None:
    """The one-line refusal when ``model`` was built for another frame than the data's ``n_motors``
    (None when they match): names the model, both motor counts, the channels and the fix."""
    have = int(getattr(model, "n_motors", 4))
    if have == int(n_motors):
        return None
    name = f"model {model_name}" if model_name else f"the {getattr(model, 'kind', 'twin')} model"
    where = f" (state.motor_channels {list(channels)})" if channels is not None else ""
    return (f"{name} is for {have} motors, {data} has {int(n_motors)}{where}: train a model for this frame "
            f"with `mdk-mav train {log} -o model.pt`")


def check_frame(model, n_motors: int, model_name: str = "", data: str = "the log", channels=None,
                log: str = "LOG") -> None:
    """Raise the ``frame_mismatch`` line as a CheckpointError (CLI: one line, exit 2)."""
    msg = frame_mismatch(model, n_motors, model_name, data, channels, log)
    if msg is not None:
        raise CheckpointError(msg)


def default_model_path() -> Path:
    """The bundled model trained on the nominal sample flight."""
    return Path(__file__).resolve().parents[1] / "data" / "default_model.pt"


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _plain(x):
    """meta -> only types torch's weights_only loader accepts (dict/list/str/int/float/bool/None)."""
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, (str, bool, int, float)) or x is None:
        return x
    if hasattr(x, "item"):
        return x.item()
    return str(x)


def save(f, path: str | Path, meta: dict | None = None) -> Path:
    """Write ``f`` (and ``f.meta`` updated with ``meta``) to ``path`` atomically (tmp file + rename)."""
    path = Path(path)
    m = dict(f.meta)
    if meta:
        m.update(meta)
    blob = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "mdk_mav_version": __version__,
        "kind": f.kind,
        "model_config": dataclasses.asdict(f.mcfg),
        "n_motors": int(f.n_motors),
        "state_dict": {k: v.detach().clone().contiguous() for k, v in f.state_dict().items()},
        "meta": _plain(m),
    }
    write_atomic(path, blob, "checkpoint")
    return path


def write_atomic(path: Path, obj, what: str, tmp_suffix: str = ".tmp") -> None:
    """torch.save ``obj`` to ``path`` through a synced temporary file and a rename: a crash leaves the old
    file or the new one, never half of one. ``what`` names the file in the one-line error."""
    buf = io.BytesIO()
    torch.save(obj, buf)
    tmp = path.with_name(path.name + tmp_suffix)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(tmp, "wb") as fh:
            fh.write(buf.getvalue())
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as e:
        raise CheckpointError(f"{what} {path}: cannot write: {e.strerror or e}") from None


# ---- the poisoning guard's trusted reference (issue 23) -----------------------------------------------

REFERENCE_KEY = "reference"
REFERENCE_SAMPLES = 600  # scored samples (persist.reference_samples' default)
REFERENCE_SCORED = 100  # scored samples per stored window (each also carries the model's history before it)


def pick_reference(segments, history: int, n: int = REFERENCE_SAMPLES,
                   scored: int = REFERENCE_SCORED, dim: int | None = None) -> list[np.ndarray]:
    """About ``n`` samples to score a model on, from ``segments`` (held-out flights: Segment objects or
    (rows, channels) arrays): windows of ``history + scored`` contiguous rows, spread evenly over every
    segment long enough (deterministic: the same data give the same windows). ``dim``: the state's columns
    when the arrays also carry a model's extras (those may be NaN: a missing signal reads its mean)."""
    length = int(history) + int(scored)
    arrays = [np.asarray(getattr(s, "X", s), dtype=np.float64) for s in segments]
    arrays = [x for x in arrays if x.ndim == 2 and len(x) >= length and np.isfinite(x[:, :dim]).all()]
    if not arrays:
        return []
    k = max(1, -(-int(n) // int(scored)))
    starts = [(i, j) for i, x in enumerate(arrays) for j in range(0, len(x) - length + 1, length)]
    pick = [starts[round(q)] for q in np.linspace(0, len(starts) - 1, min(k, len(starts)))]
    return [arrays[i][j:j + length].copy() for i, j in sorted(set(pick))]


def store_reference(model, segments, n: int = REFERENCE_SAMPLES) -> int:
    """Put ``n`` held-out samples (``pick_reference``) into ``model.meta["reference"]``: the data the
    daemon's poisoning guard scores an evolution on (daemon/saver.py), trusted because they come from the
    training run, not from a link a spoofer may share. Returns the samples stored (0: none long enough)."""
    dim = int(getattr(model, "dim", int(getattr(model, "n_motors", 4)) + 6))
    arrays = []
    for s in segments:
        x = np.asarray(getattr(s, "X", s), dtype=np.float64)
        e = getattr(s, "E", None)
        if e is not None and x.ndim == 2:
            x = np.hstack([x, np.asarray(e, dtype=np.float64)])
        if x.ndim != 2:
            continue
        if getattr(model, "n_extra", 0):  # a model that reads extras keeps them: its own rows
            try:
                x = model.check_states(x)
            except ValueError:
                continue
        arrays.append(x[:, : int(getattr(model, "width", dim))])
    wins = pick_reference(arrays, int(getattr(model, "history", 1)), n, dim=dim)
    if not wins:
        return 0
    model.meta[REFERENCE_KEY] = {"version": 1, "source": "held-out training samples",
                                 "history": int(getattr(model, "history", 1)),
                                 "windows": [w.tolist() for w in wins]}
    return int(sum(len(w) for w in wins))


def stored_reference(model) -> list | None:
    """The windows ``store_reference`` put in a checkpoint, as float64 arrays of the model's width (the
    state, and the extras of a model that reads them: NaN where the flight had none);
    None when there are none (an older checkpoint) or they do not fit the model."""
    ref = (getattr(model, "meta", None) or {}).get(REFERENCE_KEY)
    if not isinstance(ref, dict) or not isinstance(ref.get("windows"), list):
        return None
    dim = int(getattr(model, "n_motors", 4)) + 6
    width = int(getattr(model, "width", dim))  # the state, and the extras of a model that reads them
    try:
        wins = [np.asarray(w, dtype=np.float64) for w in ref["windows"]]
    except (TypeError, ValueError):
        return None
    wins = [w for w in wins if w.ndim == 2 and w.shape[1] == width and np.isfinite(w[:, :dim]).all()]
    return wins or None


# ---- checks at load (issue 23): a damaged or absurd checkpoint is refused with one line ---------------

CHECKSUM_SUFFIX = ".sha256"  # the bundled model's checksum file, next to it (mdk_mav/data/)
MAX_RATE_HZ = 1000.0  # state.max_rate_hz's own bound (settings/state.py)


def bundled_checksum_path() -> Path:
    p = default_model_path()
    return p.with_name(p.name + CHECKSUM_SUFFIX)


def verify_file(path: Path) -> None:
    """Before torch reads it: the zip members' CRC-32s (torch.load does not check them, so a flipped bit
    in a weight loaded as a different number), and for the bundled model its recorded sha256."""
    import zipfile

    try:
        with zipfile.ZipFile(path) as z:
            bad = z.testzip()
    except (zipfile.BadZipFile, OSError, EOFError, ValueError, RuntimeError):
        bad = None  # not a zip (a legacy or foreign file): torch.load decides, with its own line
    except Exception:  # zlib.error and kin: a damaged member
        bad = "a member"
    if bad is not None:
        raise CheckpointError(f"checkpoint {path}: damaged (CRC mismatch in {bad}): restore or retrain it")
    try:
        bundled = path.resolve() == default_model_path().resolve()
    except (OSError, RuntimeError):
        bundled = False
    if bundled:
        want = bundled_checksum_path()
        try:
            recorded = want.read_text(encoding="ascii", errors="replace").split()[0].lower()
        except (OSError, IndexError):
            raise CheckpointError(f"the bundled model's checksum file {want} is missing: reinstall mdk-mav"
                                  ) from None
        if sha256_file(path) != recorded:
            raise CheckpointError(f"the bundled model {path} does not match its recorded sha256 "
                                  f"({want.name}): the installed file is damaged or was replaced; "
                                  "reinstall mdk-mav, or run with --model CKPT")


def _finite_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def weights_problem(f) -> str | None:
    """Why the weights and buffers cannot be used (NaN or inf anywhere), or None."""
    bad, total, first = 0, 0, None
    for name, t in f.state_dict().items():
        if not torch.is_tensor(t) or not (t.is_floating_point() or t.is_complex()):
            continue
        n = int(t.numel())
        nf = n - int(torch.isfinite(t).sum())
        total += n
        if nf:
            bad += nf
            first = first or name
    if not bad:
        return None
    what = "all" if bad == total else f"{bad} of"
    return (f"{what} {total} weights are not finite (NaN/inf; first in {first!r}): damaged, or from a "
            "training that diverged; retrain or restore it")


def meta_problem(meta: dict) -> str | None:
    """Why the meta cannot drive a twin (a grid rate of 0, NaN or "fast", a non-positive error level), or
    None. Keys a model may lack are not required; those present must make sense."""
    if "rate_hz" in meta and meta["rate_hz"] is not None:
        r = meta["rate_hz"]
        if not _finite_number(r) or not 0 < r <= MAX_RATE_HZ:
            return f"meta rate_hz {r!r} is not a rate (a number in (0, {MAX_RATE_HZ:g}] Hz)"
    for key in ("val_error_level", "val_horizon_error_level"):
        levels = meta.get(key)
        if levels is None:
            continue
        if not isinstance(levels, dict):
            return f"meta {key} is not a mapping"
        stack = [(key, levels)]
        while stack:
            where, d = stack.pop()
            for k, v in d.items():
                if isinstance(v, dict):
                    stack.append((f"{where}.{k}", v))
                elif k == "mean" and (not _finite_number(v) or v <= 0):
                    return f"meta {where}.mean {v!r} is not a positive error level"
                elif k in ("p95", "p99") and v is not None and (not _finite_number(v) or v < 0):
                    return f"meta {where}.{k} {v!r} is not an error level"
    return None


def check_loaded(f, path: Path) -> None:
    """A loaded model that cannot run a twin is refused here, not discovered as a constant C later."""
    why = weights_problem(f) or meta_problem(f.meta)
    if why:
        raise CheckpointError(f"checkpoint {path}: {why}")


def load(path: str | Path):
    """Read a checkpoint -> Forecaster in eval mode, with ``meta`` restored."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path}: no such file")
    verify_file(path)
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception:  # torch raises many types for garbage/truncated/pickled-code files
        raise CheckpointError(
            f"checkpoint {path}: unreadable (corrupt, truncated or not a torch weights file)"
        ) from None
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise CheckpointError(f"checkpoint {path}: not an mdk-mav checkpoint")
    if blob.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(
            f"checkpoint {path}: format version {blob.get('format_version')!r} is not supported "
            f"(this mdk-mav {__version__} reads version {FORMAT_VERSION})"
        )
    if not isinstance(blob.get("model_config"), dict):
        raise CheckpointError(f"checkpoint {path}: model config missing")
    try:
        mcfg = from_dict({"model": {**LEGACY_MODEL, **blob["model_config"]}}).model
    except ConfigError as e:
        raise CheckpointError(f"checkpoint {path}: bad model config: {e}") from None
    if blob.get("kind") != mcfg.kind:
        raise CheckpointError(
            f"checkpoint {path}: kind {blob.get('kind')!r} does not match its config {mcfg.kind!r}"
        )
    n_motors = blob.get("n_motors", 4)
    if not isinstance(n_motors, int) or not layout.MIN_MOTORS <= n_motors <= layout.MAX_MOTORS:
        raise CheckpointError(
            f"checkpoint {path}: n_motors {n_motors!r} is not in {layout.MIN_MOTORS}..{layout.MAX_MOTORS}")
    f = build(mcfg, n_motors)
    sd = blob.get("state_dict")
    if not isinstance(sd, dict):
        raise CheckpointError(f"checkpoint {path}: weights missing")
    try:
        f.load_state_dict(sd, strict=True)
    except RuntimeError as e:
        first = str(e).strip().splitlines()
        detail = first[1].strip() if len(first) > 1 else first[0]
        raise CheckpointError(
            f"checkpoint {path}: weights do not fit a {mcfg.kind} model ({detail[:160]})"
        ) from None
    f.meta = dict(blob.get("meta") or {})
    f.meta.setdefault("mdk_mav_version", blob.get("mdk_mav_version"))
    check_loaded(f, path)
    f.eval()
    return f
