"""RPM accuracy and detection recall of the frontend against the simulator's ground truth.

For every row of ``rpm.csv`` the tracked propeller is matched to a motor by the nearest hub in
``gt_hubs_px.csv`` at the row's time (gate: half the smallest hub-to-hub distance), so IDs stay
honest when the target yaws; the truth is ``gt_rpm.csv`` interpolated at

* ``t_s``       the instant the estimate describes (FFT window centre)        -> "centre" figures
* ``t_avail_s`` the instant it exists online (window end, latency = half window) -> "online" figures

Metrics as the paper's Tables I and II: MAE, RMSE, MAPE and Pearson correlation, overall and per
propeller ID, with the paper's numbers beside ours. The first 300 ms are excluded (the paper's
warm-up). Detection recall: per chunk and motor whose hub is inside the image, a valid detection
within the gate, binned by observer–target distance.

    .venv/bin/python bench/frontend_accuracy.py --scenarios validation --duration 20 --detector cc
    .venv/bin/python bench/frontend_accuracy.py --logs DIR [DIR ...] --detector cc hdbscan --rpm-method paper

Logs named by ``--scenarios`` are simulated (``propsense simulate``, default noise, seed 1) into
``--cache`` once and reused. This script reads ground truth; the frontend never does.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

PAPER_TABLE_I = {  # MAE, RMSE, MAPE %, corr
    "cc": (136.2, 360.9, 2.75, 0.442), "hdbscan": (135.3, 360.6, 2.73, 0.445),
}
PAPER_TABLE_II_MAE = {"cc": (117.6, 171.7, 127.2, 128.2), "hdbscan": (117.1, 172.3, 122.8, 129.1)}
PAPER_TABLE_II_CORR = {"cc": (0.372, 0.281, 0.461, 0.655), "hdbscan": (0.373, 0.281, 0.471, 0.655)}
TEST_SCENARIOS = ("hover_gusts", "lateral_sweep", "aggressive_lateral", "climb_descent", "yaw_turns")
WARMUP_S = 0.3


@dataclass
class Matched:
    prop_id: np.ndarray
    motor: np.ndarray
    est: np.ndarray
    raw: np.ndarray
    truth_centre: np.ndarray
    truth_online: np.ndarray
    n_rows: int = 0
    n_unmatched: int = 0
    recall: dict = field(default_factory=dict)


def metrics(est, truth) -> dict:
    ok = np.isfinite(est) & np.isfinite(truth)
    e, t = est[ok], truth[ok]
    if len(e) == 0:
        return {"n": 0, "mae": np.nan, "rmse": np.nan, "mape": np.nan, "corr": np.nan}
    err = e - t
    corr = float(np.corrcoef(e, t)[0, 1]) if len(e) > 2 and np.std(e) > 0 and np.std(t) > 0 else np.nan
    return {"n": int(len(e)), "mae": float(np.mean(np.abs(err))), "rmse": float(np.sqrt(np.mean(err**2))),
            "mape": float(100 * np.mean(np.abs(err) / t)), "corr": corr}


def _interp_cols(t_q, t, cols):
    return np.stack([np.interp(t_q, t, c, left=np.nan, right=np.nan) for c in cols.T], axis=-1)


def match_rows(log_dir: Path, rpm: np.ndarray, det: np.ndarray) -> Matched:
    from propsense.flightlog import FlightLog

    log = FlightLog(log_dir)
    rt = log.rpm_truth()
    hubs = log.hubs_truth()
    if hubs is None:
        raise SystemExit(f"{log_dir}: no gt_hubs_px.csv; cannot match propellers to motors")
    rows = rpm[rpm["valid"] & np.isfinite(rpm["rpm"]) & (rpm["t_s"] >= rpm["t_s"].min() + WARMUP_S)] \
        if len(rpm) else rpm
    t = rows["t_s"]
    n_m = len(hubs.motor_ids)
    uv = np.stack([_interp_cols(t, hubs.t_s, hubs.uv[:, m, :]) for m in range(n_m)], axis=1)  # (N, M, 2)
    d = np.hypot(uv[..., 0] - rows["u_px"][:, None], uv[..., 1] - rows["v_px"][:, None])
    pair = np.hypot(uv[:, :, None, 0] - uv[:, None, :, 0], uv[:, :, None, 1] - uv[:, None, :, 1])
    pair[:, np.arange(n_m), np.arange(n_m)] = np.inf
    gate = 0.5 * np.nanmin(pair.reshape(len(t), -1), axis=1) if len(t) else np.zeros(0)
    d_f = np.where(np.isfinite(d), d, np.inf)
    motor = np.argmin(d_f, axis=1) if len(t) else np.zeros(0, int)
    ok = d_f[np.arange(len(t)), motor] <= gate if len(t) else np.zeros(0, bool)
    rpm_c = _interp_cols(t, rt.t_s, rt.rpm)
    rpm_o = _interp_cols(rows["t_avail_s"], rt.t_s, rt.rpm)
    idx = np.arange(len(t))
    m = Matched(rows["prop_id"][ok].astype(int), motor[ok], rows["rpm"][ok], rows["rpm_raw"][ok],
                rpm_c[idx, motor][ok], rpm_o[idx, motor][ok], n_rows=len(rows), n_unmatched=int((~ok).sum()))
    m.recall = recall_by_distance(log, det, hubs)
    return m


def recall_by_distance(log, det: np.ndarray, hubs, bin_m: float = 1.0) -> dict:
    """{distance bin start [m]: (hits, chances)} over chunk times and motors inside the image."""
    tt = log.target_truth()
    obs = log.observer()
    t_chunks = np.unique(det["t_s"]) if len(det) else np.zeros(0)
    if len(t_chunks) == 0:
        return {}
    dt = np.median(np.diff(t_chunks)) if len(t_chunks) > 1 else 0.01
    t_grid = np.arange(t_chunks[0], t_chunks[-1] + 0.5 * dt, dt)
    cam = log.meta.camera
    dist = np.linalg.norm(_interp_cols(t_grid, tt.t_s, tt.p) - obs.position_at(t_grid), axis=1)
    out: dict = {}
    valid = det[det["valid"]]
    for k, t in enumerate(t_grid):
        sel = valid[np.abs(valid["t_s"] - t) < 0.25 * dt]
        uv = np.array([[np.interp(t, hubs.t_s, hubs.uv[:, m, 0]), np.interp(t, hubs.t_s, hubs.uv[:, m, 1])]
                       for m in range(len(hubs.motor_ids))])
        inside = np.isfinite(uv).all(axis=1) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
        if not inside.any() or not np.isfinite(dist[k]):
            continue
        pair = np.hypot(*(uv[:, None, :] - uv[None, :, :]).transpose(2, 0, 1))
        pair[np.arange(len(uv)), np.arange(len(uv))] = np.inf
        gate = 0.5 * np.nanmin(pair)
        b = float(np.floor(dist[k] / bin_m) * bin_m)
        hits, chances = out.get(b, (0, 0))
        for m in np.flatnonzero(inside):
            chances += 1
            if len(sel) and np.min(np.hypot(sel["u_px"] - uv[m, 0], sel["v_px"] - uv[m, 1])) <= gate:
                hits += 1
        out[b] = (hits, chances)
    return out


def run_log(log_dir: Path, out_dir: Path, detector: str, method: str, force: bool, params: dict) -> tuple:
    from frontend import FrontendConfig
    from propsense.flightlog import FlightLog
    from propsense.io.tables import read_table
    from propsense.pipeline import run_frontend
    from propsense.records import DETECTION_DTYPE, RPM_DTYPE

    out_dir.mkdir(parents=True, exist_ok=True)
    if force or not (out_dir / "rpm.csv").is_file():
        params = dict(params)
        if method == "paper":
            params.setdefault("rpm_roi", "outer_quadrant")
        cfg = FrontendConfig(detector=detector, rpm_method=method, **params)
        run = run_frontend(FlightLog(log_dir), out_dir, cfg, progress=False, measure=False)
        (out_dir / "mev_per_s.txt").write_text(f"{run.mev_per_s:.3f}\n")
    return read_table(out_dir / "rpm.csv", RPM_DTYPE), read_table(out_dir / "detections.csv", DETECTION_DTYPE)


def _fmt(m: dict) -> str:
    return f"MAE {m['mae']:7.1f}  RMSE {m['rmse']:7.1f}  MAPE {m['mape']:5.2f}%  corr {m['corr']:.3f}  (n={m['n']})"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--logs", nargs="*", type=Path, default=[], help="flight-log directories with ground truth")
    ap.add_argument("--scenarios", nargs="*", default=[], help="simulate these scenarios ('test' = the five test ones)")
    ap.add_argument("--duration", type=float, default=20.0, help="simulated length per scenario [s] (default: 20)")
    ap.add_argument("--seed", type=int, default=1, help="simulation seed (default: 1)")
    ap.add_argument("--cache", type=Path, default=Path("/tmp/propsense-frontend-accuracy"),
                    help="where simulated logs and frontend outputs are kept (default: %(default)s)")
    ap.add_argument("--detector", nargs="+", default=["cc"], choices=["cc", "hdbscan"])
    ap.add_argument("--rpm-method", nargs="+", default=["refined"], choices=["refined", "paper"])
    ap.add_argument("--param", action="append", default=[], metavar="NAME=VALUE", help="FrontendConfig override")
    ap.add_argument("--tag", default="", help="suffix of the frontend output directories (for parameter sweeps)")
    ap.add_argument("--force", action="store_true", help="re-run the frontend even when outputs exist")
    args = ap.parse_args(argv)

    params = {}
    for item in args.param:
        k, _, v = item.partition("=")
        params[k] = int(v) if v.lstrip("-").isdigit() else (float(v) if v.replace(".", "", 1).replace("e-", "").isdigit() else v)
    scen = []
    for s in args.scenarios:
        scen += list(TEST_SCENARIOS) if s == "test" else [s]
    logs = list(args.logs)
    for s in scen:
        d = args.cache / "logs" / f"{s}_{args.duration:g}s_seed{args.seed}"
        if not (d / "meta.toml").is_file():
            subprocess.run([sys.executable, "-m", "propsense", "simulate", str(d), "--scenario", s, "--duration",
                            str(args.duration), "--seed", str(args.seed)], check=True, stdout=subprocess.DEVNULL)
        logs.append(d)
    if not logs:
        ap.error("give --logs or --scenarios")

    for det in args.detector:
        for method in args.rpm_method:
            allm: list[Matched] = []
            print(f"== detector {det}, rpm method {method}" + (f", params {params}" if params else ""))
            for log_dir in logs:
                out = args.cache / "runs" / log_dir.name / f"{det}_{method}{args.tag}"
                rpm, dets = run_log(log_dir, out, det, method, args.force, params)
                m = match_rows(log_dir, rpm, dets)
                allm.append(m)
                mc, mo = metrics(m.est, m.truth_centre), metrics(m.est, m.truth_online)
                mr = metrics(m.raw, m.truth_centre)
                speed = (out / "mev_per_s.txt").read_text().strip() if (out / "mev_per_s.txt").is_file() else "?"
                print(f"  {log_dir.name:32s} centre: {_fmt(mc)}")
                print(f"  {'':32s} online: {_fmt(mo)}")
                print(f"  {'':32s} raw FFT (centre): MAPE {mr['mape']:.2f}%; unmatched rows {m.n_unmatched}/{m.n_rows}; "
                      f"{speed} Mev/s")
            cat = lambda f: np.concatenate([getattr(m, f) for m in allm])  # noqa: E731
            est, tc, to, pid = cat("est"), cat("truth_centre"), cat("truth_online"), cat("prop_id")
            seq_mae = [metrics(m.est, m.truth_centre)["mae"] for m in allm]
            seq_rmse = [metrics(m.est, m.truth_centre)["rmse"] for m in allm]
            pm = PAPER_TABLE_I[det]
            print(f"  overall (centre): {_fmt(metrics(est, tc))}; MAE {np.nanmean(seq_mae):.1f}±{np.nanstd(seq_mae):.1f}, "
                  f"RMSE {np.nanmean(seq_rmse):.1f}±{np.nanstd(seq_rmse):.1f} across logs")
            print(f"  overall (online): {_fmt(metrics(est, to))}")
            print(f"  paper Table I {det}: MAE {pm[0]}  RMSE {pm[1]}  MAPE {pm[2]}%  corr {pm[3]}")
            for p in (1, 2, 3, 4):
                sel = pid == p
                mp = metrics(est[sel], tc[sel])
                print(f"  prop {p} (centre): {_fmt(mp)}   paper MAE {PAPER_TABLE_II_MAE[det][p - 1]}, "
                      f"corr {PAPER_TABLE_II_CORR[det][p - 1]}")
            rec: dict = {}
            for m in allm:
                for b, (h, c) in m.recall.items():
                    H, C = rec.get(b, (0, 0))
                    rec[b] = (H + h, C + c)
            if rec:
                print("  detection recall by observer-target distance: " + ", ".join(
                    f"{b:.0f}-{b + 1:.0f} m {h / c:.3f} ({c})" for b, (h, c) in sorted(rec.items())))
    return 0


if __name__ == "__main__":
    sys.exit(main())
