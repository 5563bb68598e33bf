#!/usr/bin/env bash
# Regenerate the simulated flights in tlogs/ (rotorpy + pymavlink; `pip install mdk-mav[sim]`).
# Same commands, same seeds -> same bytes (on the same numpy/scipy/rotorpy versions).
#   scripts/make_flights.sh            all flights, two at a time
#   JOBS=1 scripts/make_flights.sh     one at a time
#   scripts/make_flights.sh sample_short fault_wind    only these
#   MDK_MAV=/path/to/mdk-mav scripts/make_flights.sh   another install (default .venv/bin/mdk-mav)
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-tlogs}
JOBS=${JOBS:-2}
# the project's own venv (scripts/setup.sh) unless MDK_MAV names another; no venv has to be activated
MDK_MAV=${MDK_MAV:-$([ -x .venv/bin/mdk-mav ] && echo .venv/bin/mdk-mav || echo mdk-mav)}
mkdir -p "$OUT"
# the autopilot's setpoints (ATTITUDE_TARGET 50 Hz, NAV_CONTROLLER_OUTPUT 10 Hz): the bundled model reads
# them (model.extras, docs/MODEL.md); the other messages are the same bytes as without them
CTRL="--control-rates 50,10"

declare -A CMD=(
  [train_nominal]="--scenario nominal --duration 660 --seed 101 --trajectory mixed"
  [val_nominal]="--scenario nominal --duration 240 --seed 202 --trajectory mixed"
  [fault_motor]="--scenario motor-degradation --duration 150 --seed 303 --trajectory mixed"
  [fault_battery]="--scenario battery-sag --duration 150 --seed 404 --trajectory mixed"
  [fault_wind]="--scenario wind --duration 150 --seed 505 --trajectory mixed"
  [fault_motor_abrupt]="--scenario motor-degradation --duration 150 --seed 707 --trajectory mixed --fault-profile abrupt"
  [fault_payload]="--scenario payload-change --duration 150 --seed 808 --trajectory mixed"
  [fault_stuck]="--scenario stuck-motor --duration 110 --seed 909 --trajectory mixed --fault-onset 75.0"
  [sample_short]="--scenario nominal --duration 60 --seed 606 --trajectory mixed"
  [sample_hexa]="--frame hexa --scenario nominal --duration 60 --seed 814 --trajectory mixed"
  [sample_octa]="--frame octa --scenario nominal --duration 60 --seed 909 --trajectory mixed"
)
ORDER=(train_nominal val_nominal fault_motor fault_battery fault_wind fault_motor_abrupt sample_short
       sample_hexa sample_octa fault_payload fault_stuck)
[ $# -gt 0 ] && ORDER=("$@")

start=$(date +%s)
running=0
fail=0
for name in "${ORDER[@]}"; do
  [ -n "${CMD[$name]:-}" ] || { echo "make_flights: unknown flight $name (known: ${!CMD[*]})" >&2; exit 2; }
  (
    t0=$(date +%s)
    # shellcheck disable=SC2086
    "$MDK_MAV" simulate ${CMD[$name]} $CTRL -o "$OUT/$name.tlog" --no-progress 2>"$OUT/.$name.log" \
      || { cat "$OUT/.$name.log" >&2; exit 1; }
    rm -f "$OUT/.$name.log"
    echo "$name: $(( $(date +%s) - t0 )) s wall"
  ) &
  running=$((running + 1))
  if [ "$running" -ge "$JOBS" ]; then wait -n || fail=1; running=$((running - 1)); fi
done
while [ "$running" -gt 0 ]; do wait -n || fail=1; running=$((running - 1)); done
echo "all flights: $(( $(date +%s) - start )) s wall"
[ "$fail" -eq 0 ] || exit "$fail"

# tlogs/README.md: the table is rebuilt from the sidecars, so it always matches the files.
python3 - "$OUT" <<'PY'
import json, sys
from pathlib import Path
out = Path(sys.argv[1])
rows = []
for side in sorted(out.glob("*.json")):
    d = json.loads(side.read_text())
    if d.get("format") != "mdk-mav-sim/1":
        continue
    tlog = out / d["tlog"]
    f = d.get("fault")
    mag = "" if not f or f.get("magnitude") is None else f", magnitude {f['magnitude']:.2f}"
    fault = "-" if not f else (f"{f['kind']} at {f['onset_s']:.1f} s{mag}, {f['profile']}"
                               + (f", motor {f['rotor']['ardupilot_motor']}" if f.get("rotor") else ""))
    frame = f"{d.get('frame', 'quad')} ({d.get('motors', 4)})"
    rows.append(f"| `{tlog.name}` | {frame} | {d['duration_s']:g} s | {tlog.stat().st_size / 1e6:.2f} MB "
                f"| {fault} | `{d['command']}` |")
text = (out / "README.md").read_text() if (out / "README.md").exists() else ""
start, end = "<!-- flights:begin -->", "<!-- flights:end -->"
table = "\n".join([start, "| file | frame (motors) | duration | size | fault | command |", "|---|---|---|---|---|---|",
                   *rows, end])
if start in text and end in text:
    text = text[: text.index(start)] + table + text[text.index(end) + len(end):]
else:
    text = text + "\n" + table + "\n"
(out / "README.md").write_text(text)
PY
