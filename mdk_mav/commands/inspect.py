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
    from mdk_mav.state.inspect import format_report, inspect_log

    report = inspect_log(args.file, cfg.state, cfg.credibility)
    if args.json:
        json.dump(report, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        print(format_report(report))
    return 0
