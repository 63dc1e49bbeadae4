"""Accuracy of the geometry measurements (frontend.measure) on simulated flights, span vs PnP.

For each scenario: simulate a flight log (``propsense.sim.simulator.simulate``, cached in
``--work``), stream it through the frontend (noise filter, detection, tracking) and measure
every chunk with several :class:`frontend.measure.Measurer` configurations. Against
``gt_target.csv`` it reports, over the valid rows:

- the b_z error [deg] (angle between the measured and the true body z-axis), median and 95th
  percentile, and the fraction of rows whose error is inside 3σ on every axis;
- the position error per world axis [m], median and 95th percentile of |e|, and the 3σ
  coverage;
- the fraction of chunks with a valid measurement;
- the hub-centre error [px] of the detections against ``gt_hubs_px.csv`` (what span and PnP
  are fed).

``--synthetic`` runs the same statistics on cv2-projected filled event disks instead (no
simulator needed).

Usage::

    .venv/bin/python bench/bench_geometry.py --scenarios hover_gusts lateral_sweep --duration 5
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

from frontend import geometry as geo  # noqa: E402
from frontend.measure import Measurer  # noqa: E402
from propsense.frames import quat_to_rotmat, slerp_quat  # noqa: E402
from propsense.records import cov_from_upper  # noqa: E402

TEST_SCENARIOS = ["hover_gusts", "lateral_sweep", "aggressive_lateral", "climb_descent", "yaw_turns"]
CONFIGS_ALL = {
    "span/main": dict(position_method="span", bz_method="main"),
    "pnp/main": dict(position_method="pnp", bz_method="main"),
    "span/fused": dict(position_method="span", bz_method="fused"),
    "pnp/fused": dict(position_method="pnp", bz_method="fused"),
    "span/detect": dict(position_method="span", bz_method="main", hub_source="detection"),
}
CONFIGS = dict(CONFIGS_ALL)


def _stats(rows: np.ndarray, truth_p: np.ndarray, truth_bz: np.ndarray) -> dict:
    out = {"n": len(rows)}
    pv = rows["pos_valid"].astype(bool)
    bv = rows["bz_valid"].astype(bool)
    out["pos_valid"] = float(pv.mean()) if len(rows) else math.nan
    out["bz_valid"] = float(bv.mean()) if len(rows) else math.nan
    if bv.any():
        bz = np.column_stack([rows["bz_x"], rows["bz_y"], rows["bz_z"]])[bv]
        tb = truth_bz[bv]
        err = np.degrees(np.arctan2(np.linalg.norm(np.cross(bz, tb), axis=1), np.sum(bz * tb, axis=1)))
        C = cov_from_upper(rows[bv], "cov_bz_")
        sig = np.sqrt(np.stack([np.diag(c) for c in C]))
        out["bz_med"], out["bz_p95"] = float(np.median(err)), float(np.percentile(err, 95))
        out["bz_in3s"] = float(np.mean(np.all(np.abs(bz - tb) <= 3 * sig, axis=1)))
    if pv.any():
        p = np.column_stack([rows["px"], rows["py"], rows["pz"]])[pv]
        e = np.abs(p - truth_p[pv])
        C = cov_from_upper(rows[pv], "cov_p_")
        sig = np.sqrt(np.stack([np.diag(c) for c in C]))
        out["p_med"] = np.median(e, axis=0)
        out["p_p95"] = np.percentile(e, 95, axis=0)
        out["p_in3s"] = float(np.mean(np.all(e <= 3 * sig, axis=1)))
    return out


def _print(name: str, st: dict) -> None:
    def f(x, fmt="{:.2f}"):
        return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else fmt.format(x)

    line = f"  {name:11s} valid pos {f(st.get('pos_valid'))} bz {f(st.get('bz_valid'))} | "
    line += f"bz err med {f(st.get('bz_med'))}° p95 {f(st.get('bz_p95'))}° in3σ {f(st.get('bz_in3s'))} | "
    if "p_med" in st:
        line += "pos |e| med x/y/z " + "/".join(f"{v:.3f}" for v in st["p_med"])
        line += " p95 " + "/".join(f"{v:.3f}" for v in st["p_p95"])
        line += f" m in3σ {st['p_in3s']:.2f}"
        if "p_bias" in st:
            line += " bias " + "/".join(f"{v:+.3f}" for v in st["p_bias"])
    line += f" | main branch right {f(st.get('branch_ok'))} | {st.get('ms_per_chunk', math.nan):.0f} ms/chunk"
    print(line, flush=True)


def run_scenario(name: str, duration: float, work: Path, seed: int, rotor_z_fix: bool = False) -> dict:
    from frontend import Frontend
    from propsense.flightlog import FlightLog
    from propsense.sim.simulator import simulate

    log_dir = work / name
    if not (log_dir / "meta.toml").is_file():
        t0 = time.perf_counter()
        simulate(log_dir, name, duration, seed=seed, force=True, progress=False)
        print(f"[{name}] simulated {duration:.1f} s in {time.perf_counter() - t0:.0f} s", flush=True)
    log = FlightLog(log_dir)
    meta = log.meta
    observer = log.observer()
    truth = log.target_truth()
    hubs = log.hubs_truth()  # the project's CSV reader: empty (NaN) fields for hubs outside the image
    hubs_t = np.column_stack([hubs.t_s, hubs.uv.reshape(len(hubs.t_s), -1)])
    vehicle = meta.vehicle
    if rotor_z_fix and "simulation" in meta.extra:
        # The simulator draws the rotors rotor_z above the body origin, but writes the motors
        # at z = 0 in meta.toml: with the true hub heights the layout is what the camera sees.
        import dataclasses

        from propsense.sim.vehicle import BodyGeometry

        rz = BodyGeometry().rotor_z
        vehicle = dataclasses.replace(vehicle, motors=tuple(
            dataclasses.replace(m, position_m=(m.position_m[0], m.position_m[1], rz)) for m in vehicle.motors))
    fe = Frontend(meta.camera, meta.vehicle)
    measurers = {k: Measurer(meta.camera, vehicle, meta.T_fcu_camera, **v) for k, v in CONFIGS.items()}
    branch_ok = {k: [] for k in CONFIGS}
    rows = {k: [] for k in CONFIGS}
    times, hub_err = [], []
    t_meas = {k: 0.0 for k in CONFIGS}
    for chunk in log.iter_chunks():
        res = fe.process(chunk)
        pose = observer.transform_at(res.t_s) if observer.covers(res.t_s) else None
        bz_true_w = quat_to_rotmat(slerp_quat(res.t_s, truth.t_s, truth.q_xyzw))[0][:, 2]
        for k, M in measurers.items():
            t0 = time.perf_counter()
            rows[k].append(M.measure(res.t_s, res.events, res.detections, pose))
            t_meas[k] += time.perf_counter() - t0
            main = next((f for f in M.last.fits if f.prop_id == M.last.main_prop_id and f.circles), None)
            if main is not None and M.last.bz_alternative is not None and pose is not None:
                bz_true_c = (pose.R @ meta.T_fcu_camera.R).T @ bz_true_w
                chosen_err = geo.angle_between(M.last.bz_alternative, bz_true_c)
                best = min(geo.angle_between(c.normal, bz_true_c) for c in main.circles)
                best = min(best, min(geo.angle_between(-c.normal, bz_true_c) for c in main.circles))
                # right branch: the rejected solution is not the one nearer the truth
                branch_ok[k].append(chosen_err > best + 1e-9)
        times.append(res.t_s)
        d = res.detections[res.detections["valid"].astype(bool)] if len(res.detections) else res.detections
        if len(d):
            i = int(np.argmin(np.abs(hubs_t[:, 0] - res.t_s)))
            gt = hubs_t[i, 1:].reshape(-1, 2)
            for u, v in zip(d["u_px"], d["v_px"]):
                dist = np.linalg.norm(gt - [u, v], axis=1)
                if np.any(np.isfinite(dist)):
                    hub_err.append(float(np.nanmin(dist)))
    t = np.asarray(times)
    truth_p = np.column_stack([np.interp(t, truth.t_s, truth.p[:, k]) for k in range(3)])
    truth_bz = quat_to_rotmat(slerp_quat(t, truth.t_s, truth.q_xyzw))[:, :, 2]
    print(f"[{name}] {len(t)} chunks; detection hub-centre error vs gt_hubs_px: median "
          f"{np.median(hub_err):.2f} px, p95 {np.percentile(hub_err, 95):.2f} px", flush=True)
    out = {}
    for k in CONFIGS:
        st = _stats(np.concatenate(rows[k]), truth_p, truth_bz)
        st["ms_per_chunk"] = 1e3 * t_meas[k] / max(len(t), 1)
        st["branch_ok"] = float(np.mean(branch_ok[k])) if branch_ok[k] else math.nan
        valid = np.concatenate(rows[k])["pos_valid"].astype(bool)
        if valid.any():
            p = np.column_stack([np.concatenate(rows[k])[c] for c in ("px", "py", "pz")])[valid]
            st["p_bias"] = np.mean(p - truth_p[valid], axis=0)
        out[k] = st
        _print(k, st)
    return out


def run_synthetic(n: int, seed: int) -> dict:
    """Filled event disks and exact-plus-noise hub centres from cv2.projectPoints (see tests)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("_tm", ROOT / "tests" / "frontend" / "test_measure.py")
    tm = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tm)
    rng = np.random.default_rng(seed)
    measurers = {k: Measurer(tm.CAMERA, tm.VEHICLE, tm.T_FCU_CAMERA, **v) for k, v in CONFIGS.items()}
    rows = {k: [] for k in CONFIGS}
    tp, tb = [], []
    for _ in range(n):
        T_world_fcu, T_wb, T_cb = tm.random_scene(rng, 25)
        ev, dets = tm.render(T_cb, rng, noise_events=3000, hub_sigma_px=0.5)
        for k, M in measurers.items():
            M.reset()
            rows[k].append(M.measure(0.0, ev, dets, T_world_fcu))
        tp.append(T_wb.t)
        tb.append(T_wb.R[:, 2])
    print(f"[synthetic] {n} independent scenes: depth 2-10 m, tilt 0-25°, hub noise 0.5 px, no history")
    out = {}
    for k in CONFIGS:
        out[k] = _stats(np.concatenate(rows[k]), np.array(tp), np.array(tb))
        valid = np.concatenate(rows[k])["pos_valid"].astype(bool)
        p = np.column_stack([np.concatenate(rows[k])[c] for c in ("px", "py", "pz")])
        out[k]["p_bias"] = np.mean(p[valid] - np.array(tp)[valid], axis=0)
        _print(k, out[k])
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--scenarios", nargs="+", default=TEST_SCENARIOS, help="simulator scenarios to run")
    ap.add_argument("--duration", type=float, default=5.0, help="seconds simulated per scenario")
    ap.add_argument("--seed", type=int, default=1, help="simulator seed")
    ap.add_argument("--work", type=Path, default=Path("/tmp/propsense_bench_geometry"),
                    help="directory caching the simulated logs")
    ap.add_argument("--configs", nargs="+", default=list(CONFIGS_ALL), choices=list(CONFIGS_ALL),
                    help="Measurer configurations (position/bz method; span/detect = the paper's hubs)")
    ap.add_argument("--rotor-z-fix", action="store_true",
                    help="simulated logs: give the motors the rotor plane's height (meta.toml says z = 0)")
    ap.add_argument("--synthetic", type=int, default=0, metavar="N",
                    help="instead, N synthetic cv2-projected scenes")
    args = ap.parse_args(argv)
    CONFIGS.clear()
    CONFIGS.update({k: CONFIGS_ALL[k] for k in args.configs})
    if args.synthetic:
        run_synthetic(args.synthetic, args.seed)
        return 0
    args.work.mkdir(parents=True, exist_ok=True)
    for name in args.scenarios:
        run_scenario(name, args.duration, args.work, args.seed, args.rotor_z_fix)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
