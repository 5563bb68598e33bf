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
import os
from pathlib import Path

import torch

from mdk_mav import __version__, layout
from mdk_mav.config import ModelConfig, from_dict
from mdk_mav.errors import CheckpointError, ConfigError

FORMAT = "mdk-mav-checkpoint"
FORMAT_VERSION = 1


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


def load(path: str | Path):
    """Read a checkpoint -> Forecaster in eval mode, with ``meta`` restored."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path}: no such file")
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
        mcfg = from_dict({"model": blob["model_config"]}).model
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
    f.eval()
    return f
