"""`mdk-mav inspect FILE [--json]`: what is in a flight log and how it would be assembled.

FILE is a .tlog, an ArduPilot DataFlash .bin / .log or a PX4 .ulg; the format is found by content.
"""

from __future__ import annotations

import json
import sys

HELP = ("show format, message types, rates, vehicle and frame, armed time, available state fields and damage "
        "of a log (.tlog, DataFlash .bin/.log, PX4 .ulg)")


def add_arguments(parser) -> None:
    parser.add_argument("file", help="flight log: .tlog, DataFlash .bin/.log or PX4 .ulg (format by content)")
    parser.add_argument("--json", action="store_true", help="machine-readable JSON instead of a table")


def run(args, cfg) -> int:
    from mdk_mav.sources.detect import detect
    from mdk_mav.sources.frame import is_auto
    from mdk_mav.state.inspect import format_report, inspect_log
    from mdk_mav.state.logs import tlog_channels

    state = cfg.state
    motors = None
    if is_auto(state) and detect(args.file).kind == "tlog":  # onboard readers resolve auto themselves
        state, motors = tlog_channels(args.file, state, strict=False)
    report = inspect_log(args.file, state, cfg.credibility)
    for w in (motors or {}).get("warning"), (motors or {}).get("refusal"):
        if w:
            report["warnings"].append(w)
    if args.json:
        json.dump(report, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        print(format_report(report))
    return 0
