"""How `mdk-mav train` reports: the model next to persistence and constant velocity, in words."""

from __future__ import annotations

from mdk_mav.model.metrics import BASELINE_LABELS
from mdk_mav.settings.model import ModelConfig
from mdk_mav.training.response import response_line


def format_report(report: dict) -> str:
    """Human-readable summary: model vs persistence vs constant velocity, one step and 0.5 s."""
    lines = []
    nan = float("nan")
    t, v = report.get("train") or {}, report.get("val") or {}
    lines.append(
        f"{report['kind']} ({report['formulation']}, {report.get('n_motors', 4)} motors) at "
        f"{report['rate_hz']:g} Hz, "
        f"{report.get('epochs_run')} epochs, {report.get('fit_seconds', 0):.1f} s"
    )
    lines.append(
        f"train RMSE (normalized): pose {t.get('rmse_pose', nan):.4f}  all {t.get('rmse_all', nan):.4f}"
    )
    if v:
        lines.append(
            f"val   RMSE (normalized): pose {v.get('rmse_pose', nan):.4f}  all {v.get('rmse_all', nan):.4f}"
        )
    horizon = next(iter(report["comparison"].values())).get("horizon")
    lines.append(f"on {report['evaluated_on']} data, same rows, model z-scores "
                 f"(1 step | {report['rollout_s']:g} s = {horizon} steps rollout):")
    hdr = ("model", "pose 1-step", "all 1-step", "pose 0.5s", "all 0.5s")
    lines.append(f"  {hdr[0]:12s} {hdr[1]:>12s} {hdr[2]:>11s} {hdr[3]:>10s} {hdr[4]:>9s}")
    for name, r in report["comparison"].items():
        lines.append(
            f"  {name:12s} {r.get('rmse_pose', nan):12.4f} {r.get('rmse_all', nan):11.4f} "
            f"{r.get('roll_rmse_pose', nan):10.4f} {r.get('roll_rmse_all', nan):9.4f}"
        )
    lines.extend(verdict_lines(report))
    val = report.get("validation")
    if val:
        what = {"flights": f"held-out flights {', '.join(val['flights'])}",
                "given": f"--val {', '.join(val['flights'])}",
                "time": "the last part of each flight (time split)"}[val["split"]]
        lines.append(f"validation: {what}")
    ex = report.get("excluded")
    if ex:
        from mdk_mav.state.segments import describe

        for part in ("train", "val"):
            c = {k: v for k, v in ex[part].items() if k != "margin"}
            if sum(c.values()):
                m = ex[part].get("margin", 0)
                more = f", {m / ex['rate_hz']:.1f} s before tip-overs/jumps" if m else ""
                lines.append(f"{part}: {describe(c, ex['rate_hz'])}{more}")
    if report.get("calibration"):
        from mdk_mav.training.calibrate import describe as describe_calibration

        lines += describe_calibration(report["calibration"])
    lines += [f"note: {n}" for n in report.get("notes", [])]
    return "\n".join(lines)


SLOW_LOG_HZ = 12.0  # logs on a grid this slow or slower: the defaults' delays (set for 30 Hz) span seconds


def verdict_lines(report: dict) -> list[str]:
    """The comparison's verdict in words: a WARNING line for one step and for the rollout if the model
    loses to a baseline there, what could not be compared, or that it beats both where compared."""
    v = report.get("vs_baselines")
    if not v:
        return []
    out = [f"WARNING: {line}" for line in v["worse"]]
    out += [f"not compared: {line}" for line in v["not_checked"]]
    slow = float(report.get("rate_hz") or 0) <= SLOW_LOG_HZ
    if v["worse"] and slow and report.get("kind") == "mdk" and report.get("taus") == list(ModelConfig().taus):
        out.append(f"hint: on logs at {report['rate_hz']:g} Hz, `-c configs/real_10hz.yaml` (recipe W: "
                   "delays for 10 Hz, docs/MODEL.md) trained an MDK that beats both baselines on held-out "
                   "real ArduCopter flights where these defaults lose")
    resp = response_line(report.get("motor_response"))
    if resp:
        out.append(resp)
    if v["ok"] and v["checks"]:
        baselines = " and ".join(dict.fromkeys(BASELINE_LABELS[c["baseline"]] for c in v["checks"]))
        at = " and at ".join(dict.fromkeys(c["at"] for c in v["checks"]))
        out.append(f"{report['kind']} beats {baselines} (pose RMSE) at {at}")
    return out


def fleet_line(f: dict) -> str:
    """One line on a streamed run: logs used, skipped, cached, ranks, resume."""
    out = (f"fleet: {f['logs']} logs ({f['cached']} from the cache, {f['parsed']} parsed in "
           f"{f['assemble_seconds']:.1f} s), {len(f['skipped'])} skipped, "
           f"{f['train_samples']} training samples in {f['chunks']} chunk(s), {f['world_size']} process(es)")
    if f.get("resumed_from_epoch") is not None:
        out += f", resumed after epoch {f['resumed_from_epoch']}"
    return out
