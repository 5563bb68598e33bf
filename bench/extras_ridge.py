"""What the control loop's signals explain, linearly, on real flights (issue 21 item 1): ridge regressions of
the next one-step change of roll / pitch (deg) and of x / y / z (m) from nested input sets, split by flight.

    nice -n 10 python3 bench/extras_ridge.py [--set cuav|erle|both] [--lags 4] [--ridge 1e-3]

Flights: the product assembles each log (``state.logs.assemble_log``, airborne parts as ``train`` cuts
them); the extras come from bench/extras_io.py (the research reader, not the product's). Protocol: CUAV -
leave one of the four healthy flights out in turn (train on the other three), and the two damaged flights
with a model of all four; Erle - bench/realflight.py's three splits. The rows are the same for every
input set and the priors (persistence: no change; constant velocity: the last change; "rate": the change
the body rates / EKF velocity give over one step, p q r mapped to Euler rates).

Input sets (each adds to the one before): attitude history (the last ``lags`` changes of roll, pitch, yaw
rate and the tilt), + motors (the outputs at k, the last change), + body rates (p q r at k), + desired
attitude (des - actual at k, and its last change), + EKF velocity (body-frame v at k, position targets).
Prints RMSE per target and the mean signed roll / pitch residual per flight (a damaged propeller is a
persistent bias).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.append(str(ROOT / "bench"))

import extras_io as xio  # noqa: E402  (bench/extras_io.py)

SHARED = Path("/work/shared/logs")
CUAV_GOOD = ("hover_good_1.BIN", "hover_good_2.BIN", "line_good_1.BIN", "line_good_2.BIN")
CUAV_BAD = ("hover_cut20mm_1.BIN", "line_cut20mm_1.BIN")
ERLE_SPLITS = {
    "A": ("15-12-2014_16.BIN", "6-11-2014_Loiter_RTL.bin", "10-11-2014_105.BIN"),
    "B": ("5-12-2014_218.BIN", "6-11-2014_GPS_issues2.BIN", "22-12-2014_37.BIN"),
    "C": ("10-11-2014_104.BIN", "6-3-2014_7.BIN", "6-11-2014_GPS_issues1.BIN", "6-3-2014_6.BIN"),
}
SETS = ("att history", "+ motors", "+ body rates", "+ desired attitude", "+ EKF velocity")


def load(folder: Path, names) -> dict[str, list[tuple[np.ndarray, np.ndarray, float]]]:
    """{flight: [(X, E, rate_hz) per airborne part]}, every log on its own grid."""
    from mdk_mav.config import Config
    from mdk_mav.state.logs import assemble_log
    from mdk_mav.training.pipeline import airborne_parts

    cfg = Config()
    out = {}
    for n in names:
        p = folder / n
        s = assemble_log(p, cfg.state)
        E = xio.attach(p, s)
        parts, _ = airborne_parts(s, cfg)
        segs = []
        for pt in parts:
            for seg, e in zip(s.segments, E, strict=True):
                i0 = np.searchsorted(seg.t, pt.t[0] - 1e-9)
                if i0 < len(seg.t) and abs(seg.t[i0] - pt.t[0]) < 1e-9:
                    segs.append((pt.X, e[i0:i0 + len(pt.t)], s.rate_hz))
                    break
        out[n] = segs
    return out


def wrap(a):
    return np.arctan2(np.sin(a), np.cos(a))


def euler_rates(roll, pitch, p, q, r):
    """Body rates (FRD) -> ZYX Euler angle rates (roll, pitch, yaw)."""
    sr, cr, tp, cp = np.sin(roll), np.cos(roll), np.tan(pitch), np.cos(pitch)
    return p + (q * sr + r * cr) * tp, q * cr - r * sr, (q * sr + r * cr) / cp


def rows(X: np.ndarray, E: np.ndarray, rate: float, lags: int) -> dict:
    """Features and targets for samples k with ``lags`` past changes and a next one (NaN rows dropped)."""
    dt = 1.0 / rate
    k = np.arange(lags, len(X) - 1)
    att = X[:, -3:]
    d = np.diff(att, axis=0)
    d[:, 2] = wrap(d[:, 2])
    pos = X[:, -6:-3]
    dp = np.diff(pos, axis=0)
    yaw = att[:, 2]
    c, s = np.cos(yaw), np.sin(yaw)

    def body(v):  # NED horizontal -> heading frame (forward, right), z kept
        return np.stack([c * v[:, 0] + s * v[:, 1], -s * v[:, 0] + c * v[:, 1], v[:, 2]], axis=1)

    dpb = body(np.vstack([dp, dp[-1:]]))  # change k -> k+1 in the heading frame of k
    hist = [d[k - j - 1] for j in range(lags)]  # the last changes of roll pitch yaw
    tilt = [att[k, :2]]
    mot = X[:, :-6]
    m_feat = [mot[k], mot[k] - mot[k - 1]]
    rates = E[:, 3:6]
    er = np.stack(euler_rates(att[:, 0], att[:, 1], rates[:, 0], rates[:, 1], rates[:, 2]), axis=1)
    des = E[:, 0:3] - att
    des[:, 2] = wrap(des[:, 2])
    vel = E[:, 9:12]
    vb = body(vel)
    pos_hist = [dpb[k - j - 1] for j in range(min(lags, 2))]
    feats = {
        "att history": hist + tilt + pos_hist,
        "+ motors": m_feat,
        "+ body rates": [rates[k], er[k] * dt],
        "+ desired attitude": [des[k], des[k] - des[k - 1]],
        "+ EKF velocity": [vb[k] * dt],
    }
    Y = np.concatenate([np.degrees(d[k, :2]), dpb[k]], axis=1)  # roll, pitch (deg), x y z (m, heading)
    prior = {"persistence": np.zeros_like(Y),
             "const. velocity": np.concatenate([np.degrees(d[k - 1, :2]), dpb[k - 1]], axis=1),
             "rates / EKF velocity": np.concatenate([np.degrees(er[k, :2] * dt), vb[k] * dt], axis=1)}
    blocks = [np.concatenate(feats[name], axis=1) for name in SETS]
    ok = np.isfinite(Y).all(1) & np.all([np.isfinite(b).all(1) for b in blocks], axis=0)
    ok &= np.isfinite(prior["rates / EKF velocity"]).all(1)
    return {"blocks": [b[ok] for b in blocks], "Y": Y[ok], "prior": {n: v[ok] for n, v in prior.items()}}


def stack(flights: dict, names, lags: int) -> dict:
    rs = [rows(X, E, r, lags) for n in names for X, E, r in flights[n] if len(X) > lags + 2]
    rs = [r for r in rs if len(r["Y"])]
    return {"blocks": [np.concatenate([r["blocks"][i] for r in rs]) for i in range(len(SETS))],
            "Y": np.concatenate([r["Y"] for r in rs]),
            "prior": {n: np.concatenate([r["prior"][n] for r in rs]) for n in rs[0]["prior"]}}


def fit_predict(train: dict, test: dict, upto: int, ridge: float) -> np.ndarray:
    """Ridge on z-scored inputs (the first ``upto`` + 1 sets), targets as residual on constant velocity."""
    A = np.concatenate(train["blocks"][: upto + 1], axis=1)
    B = np.concatenate(test["blocks"][: upto + 1], axis=1)
    mu, sd = A.mean(0), A.std(0) + 1e-9
    A, B = (A - mu) / sd, (B - mu) / sd
    A, B = np.hstack([A, np.ones((len(A), 1))]), np.hstack([B, np.ones((len(B), 1))])
    G = A.T @ A
    W = np.linalg.solve(G + ridge * np.trace(G) / len(G) * np.eye(len(G)), A.T @ train["Y"])
    return B @ W


def rmse(e):
    return np.sqrt(np.mean(e**2, axis=0))


def evaluate(flights: dict, folds: list[tuple[str, list[str], list[str]]], lags: int, ridge: float) -> dict:
    out = {"rows": 0, "models": {}, "bias": {}}
    errs: dict[str, list] = {}
    for fold, train_n, test_n in folds:
        tr = stack(flights, train_n, lags)
        # the damped prior (the last change x beta per channel) and its mix with the measured rates: per
        # channel least squares on the training rows, no intercept (what features.fit_damping fits)
        last_tr, rate_tr = tr["prior"]["const. velocity"], tr["prior"]["rates / EKF velocity"]
        beta = np.sum(last_tr * tr["Y"], 0) / np.maximum(np.sum(last_tr**2, 0), 1e-12)
        mix = [np.linalg.lstsq(np.stack([last_tr[:, c], rate_tr[:, c]], 1), tr["Y"][:, c], rcond=None)[0]
               for c in range(tr["Y"].shape[1])]
        out.setdefault("mix", []).append(np.array(mix))
        for n in test_n:
            te = stack(flights, [n], lags)
            out["rows"] += len(te["Y"])
            last, rate = te["prior"]["const. velocity"], te["prior"]["rates / EKF velocity"]
            te["prior"]["damped prior"] = last * beta
            te["prior"]["damped + measured rates prior"] = np.stack(
                [mix[c][0] * last[:, c] + mix[c][1] * rate[:, c] for c in range(last.shape[1])], 1)
            for name, P in te["prior"].items():
                errs.setdefault(name, []).append(te["Y"] - P)
            for i, name in enumerate(SETS):
                e = te["Y"] - fit_predict(tr, te, i, ridge)
                errs.setdefault(name, []).append(e)
                if i == len(SETS) - 2:  # + desired attitude: the signed roll / pitch residual of the flight
                    out["bias"][n] = (fold, e[:, 0].mean(), e[:, 1].mean())
    for name, es in errs.items():
        out["models"][name] = rmse(np.concatenate(es))
    return out


def table(title: str, res: dict) -> list[str]:
    lines = [f"**{title}** ({res['rows']} rows)", "",
             "| inputs | roll deg | pitch deg | roll+pitch deg | x m | y m | z m |",
             "|---|---|---|---|---|---|---|"]
    for name, r in res["models"].items():
        rp = math.sqrt((r[0] ** 2 + r[1] ** 2) / 2)
        lines.append(f"| {name} | {r[0]:.3f} | {r[1]:.3f} | {rp:.3f} | {r[2]:.4f} | {r[3]:.4f} | "
                     f"{r[4]:.4f} |")
    if res.get("mix"):
        m = np.mean(res["mix"], axis=0)
        names = ("roll", "pitch", "x", "y", "z")
        coef = ", ".join(f"{n} ({a:.2f}, {b:.2f})" for n, (a, b) in zip(names, m, strict=True))
        lines += ["", "mixed prior, coefficients (last change, measured rate x dt) per target, mean over "
                  f"folds: {coef}"]
    lines += ["", "| flight (fold) | mean signed roll residual deg | pitch deg |", "|---|---|---|"]
    for n, (fold, br, bp) in res["bias"].items():
        lines.append(f"| {n} ({fold}) | {br:+.3f} | {bp:+.3f} |")
    return lines + [""]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--set", choices=("cuav", "erle", "both", "sim"), default="both")
    ap.add_argument("--sim-dir", default="/tmp/veh/flights", help="--set sim: bench/flights.py VEHICLE tlogs")
    ap.add_argument("--lags", type=int, default=4)
    ap.add_argument("--ridge", type=float, default=1e-3)
    args = ap.parse_args(argv)
    from mdk_mav import process

    process.configure("warning")
    t0 = time.time()
    out = []
    if args.set in ("cuav", "both"):
        fl = load(SHARED / "ardupilot_cuav", CUAV_GOOD + CUAV_BAD)
        folds = [(f"-{n}", [m for m in CUAV_GOOD if m != n], [n]) for n in CUAV_GOOD]
        out += table("CUAV, healthy flights, leave one out", evaluate(fl, folds, args.lags, args.ridge))
        out += table("CUAV, damaged flights (model of the four healthy)",
                     evaluate(fl, [("all healthy", list(CUAV_GOOD), list(CUAV_BAD))], args.lags, args.ridge))
    if args.set == "sim":  # one manoeuvre in (the Lissajous flights), the others out
        import glob

        paths = {Path(f).name.split("-")[0]: Path(f) for f in glob.glob(f"{args.sim_dir}/*.tlog")}
        fl = {}
        for n, pth in paths.items():
            fl[n] = load(pth.parent, [pth.name])[pth.name]
        train = [n for n in fl if n.startswith("lissajous")]
        test = [n for n in fl if n not in train and "rotor" not in n]
        out += table("sim, trained on the Lissajous flights", evaluate(fl, [("lissajous", train, test)],
                                                                        args.lags, args.ridge))
    if args.set in ("erle", "both"):
        names = sorted(p.name for p in (SHARED / "ardupilot_erle").iterdir() if p.suffix.lower() == ".bin")
        fl = load(SHARED / "ardupilot_erle", names)
        folds = [(s, [n for n in names if n not in test and fl[n]], list(test))
                 for s, test in ERLE_SPLITS.items()]
        out += table("Erle, three splits by flight", evaluate(fl, folds, args.lags, args.ridge))
    print(f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, `python3 bench/extras_ridge.py "
          f"{' '.join(argv if argv is not None else sys.argv[1:])}`, {time.time() - t0:.0f} s\n")
    print("\n".join(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
