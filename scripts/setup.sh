#!/usr/bin/env bash
# Fresh machine -> working .venv with mdk-mav and everything its tests need.
# torch is pinned first on purpose: 2.13.0 is the CPU wheel; a looser request would pull a multi-GB CUDA build.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q torch==2.13.0
.venv/bin/python -m pip install -q -e '.[dev,sim]'
# MAVProxy is the real GCS the daemon test talks to. Its declared deps pull vtk and opencv (~650 MB) for
# map/3-D modules the test never loads, so its runtime deps are installed first and MAVProxy itself last
# with --no-deps: in the other order pip's post-install check prints an "ERROR: ... dependency conflicts"
# block about the missing vtk/opencv. `pip check` reports the same three on purpose; nothing here runs it.
.venv/bin/python -m pip install -q pyserial defusedxml pynmeagps
.venv/bin/python -m pip install -q --no-deps --no-warn-conflicts MAVProxy
.venv/bin/python -c "import mdk_mav, torch, pymavlink; print('mdk-mav ready: torch', torch.__version__)"
