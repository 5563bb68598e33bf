"""Make a trained checkpoint the bundled model: the thrust test's calibration taken out, the checksum written.

    .venv/bin/python scripts/bundle_model.py mdk_mav/data/default_model.pt

`mdk-mav train` calibrates everything on its held-out flights: the credibility scales, the CUSUM's h, the
thrust test and the healthy reference of the verdict. The bundled model's one held-out flight
(tlogs/val_nominal.tlog, 4 airborne minutes of the simulator) is enough for the scales and the CUSUM, not for
the thrust test: calibrated on it, the twin sent a WARNING 2.3 s before the fault onset of the quick-start
demo naming the wrong motor (2026-12-24, docs/CREDIBILITY.md "Detectors in the twin"), as the same test
calibrated on 4.7 minutes did for the previous bundled model on three of six fault flights. So the bundled
model ships with the thrust test off, as it always has; `mdk-mav calibrate MODEL LOG...` on hours of a real
vehicle's healthy flights turns it on. Writes the checksum file next to the checkpoint (the bundled model
is verified against it at every load).
"""

from __future__ import annotations

import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print(__doc__.strip().splitlines()[2].strip(), file=sys.stderr)
        return 2
    from mdk_mav.model import checkpoint

    path = Path(argv[0])
    model = checkpoint.load(path) if path.resolve() != checkpoint.default_model_path().resolve() else None
    if model is None:  # the bundled path is checked against its checksum at load: read it as a plain file
        import shutil
        import tempfile

        with tempfile.TemporaryDirectory() as d:
            tmp = Path(d) / "model.pt"
            shutil.copyfile(path, tmp)
            model = checkpoint.load(tmp)
    cal = model.meta.get("calibration") or {}
    det = cal.get("detector") or {}
    removed = det.pop("thrust", None) is not None
    if removed:
        cal.setdefault("notes", []).append(
            "bundled: the thrust test's calibration removed (scripts/bundle_model.py): one 4-minute "
            "simulated flight does not calibrate it; `mdk-mav calibrate` on hours of healthy flights does")
    checkpoint.save(model, path)
    digest = checkpoint.sha256_file(path)
    path.with_name(path.name + checkpoint.CHECKSUM_SUFFIX).write_text(f"{digest}  {path.name}\n")
    print(f"{path}: thrust test calibration {'removed' if removed else 'absent'}; sha256 {digest}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
