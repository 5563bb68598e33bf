#!/bin/sh
# Reproduces the bundled twin model mdk_mav/data/default_model.pt (+ its report default_model.json)
# from the nominal sample flights. Deterministic for a given machine and thread count (1 here).
# 8 epochs, not 20: trained longer on these closed-loop flights the twin learns its motors with the wrong
# sign (20 epochs: a roll-right differential predicts a roll left on 98 % of validation windows; 12: pitch
# right on 90 %; 8: 100 / 100 %; training/response.py, 2026-12-23), and a motor fault is seen through them.
set -e
cd "$(dirname "$0")/.."
MDK_MAV=${MDK_MAV:-.venv/bin/mdk-mav}   # the venv's console script by path: no activated venv needed
PY=${PY:-.venv/bin/python}
"$MDK_MAV" train tlogs/train_nominal.tlog --val tlogs/val_nominal.tlog \
    --model mdk --epochs 8 --seed 0 --threads 1 --no-progress \
    -o "${OUT:-mdk_mav/data/default_model.pt}" --json > "${OUT_JSON:-mdk_mav/data/default_model.json}"
"$PY" -c "import json; import os; r = json.load(open(os.environ.get('OUT_JSON', 'mdk_mav/data/default_model.json'))); \
from mdk_mav.training.report import format_report; print(format_report(r))"
