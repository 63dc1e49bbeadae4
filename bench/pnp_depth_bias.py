"""The range bias of planar PnP (IPPE) on a square hub layout seen nearly face-on.

With pixel noise on the four hubs, the tilt of the layout to the line of sight is poorly
observed near face-on (the keystone it would make is tiny at these ranges), so the solver
returns a spurious tilt of the order of √(σ/r) rad (σ the hub noise, r the hubs' mean image
distance from their centre, both in pixels). A tilted layout images smaller, so the range that
reproduces the observed span is short: the solution's range is biased short by about 0.6 σ/r
for a level target, about one standard deviation of its own spread. The bias fades as the true
tilt θ grows and the tilt becomes observable. Over θ, σ and range it collapses onto one curve

    E[|t̂| / |t| − 1] = ρ g(θ / √ρ),   ρ = σ / r,

which this script samples by Monte Carlo (true pose, Gaussian hub noise, ``solve_planar_pnp``,
the solution nearest the true tilt as the Measurer's ellipse normal picks it) and fits with
g(x) = −a / (1 + (x / c)^p) (least squares). ``frontend.geometry.pnp_range_bias`` holds the fit.

Usage::

    .venv/bin/python bench/pnp_depth_bias.py [--samples 30000] [--seed 1]
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import cv2
import numpy as np
from scipy.optimize import curve_fit

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from frontend import geometry as geo  # noqa: E402
from propsense.config import CameraConfig  # noqa: E402

CAMERA = CameraConfig(640, 360, 515.25, 514.6, 320.4, 178.95, (-0.085, 0.045, 0.0003, -0.0002, 0.0))
HALF = 0.5 / (2 * math.sqrt(2))
HUBS_BODY = np.array([[HALF, -HALF, 0.045], [HALF, HALF, 0.045], [-HALF, HALF, 0.045], [-HALF, -HALF, 0.045]])


def sample(n: int, rng: np.random.Generator) -> np.ndarray:
    """Rows (θ_true [rad], ρ, relative range error) of ``n`` noisy planar-PnP solves."""
    rows = []
    for _ in range(n):
        Z = rng.uniform(3.0, 9.0)
        sigma = rng.choice([0.25, 0.5, 1.0])
        tilt = math.radians(rng.uniform(0.0, 35.0))
        az = rng.uniform(0.0, 2 * math.pi)
        R = np.diag([1.0, -1.0, -1.0]) @ cv2.Rodrigues(np.array([math.cos(az), math.sin(az), 0.0]) * tilt)[0]
        t = np.array([rng.uniform(-0.1, 0.1) * Z, rng.uniform(-0.06, 0.06) * Z, Z])
        uv = cv2.projectPoints(HUBS_BODY, cv2.Rodrigues(R)[0], t, CAMERA.K, CAMERA.dist_coeffs)[0].reshape(-1, 2)
        c = uv.mean(axis=0)
        order = np.argsort(np.arctan2(uv[:, 1] - c[1], uv[:, 0] - c[0]))
        uv, body = uv[order], HUBS_BODY[order]
        r_px = float(np.linalg.norm(uv - c, axis=1).mean())
        sols = geo.solve_planar_pnp(CAMERA, uv + rng.normal(0.0, sigma, uv.shape), body)
        if not sols:
            continue
        sol = max(sols, key=lambda s: float(s.bz_camera @ R[:, 2]))
        ray = t / np.linalg.norm(t)
        theta = math.acos(min(1.0, abs(float(R[:, 2] @ ray))))
        rows.append((theta, sigma / r_px, np.linalg.norm(sol.t) / np.linalg.norm(t) - 1.0))
    return np.array(rows)


def bias_curve(x, a, c, p):
    return -a / (1.0 + (x / c) ** p)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--samples", type=int, default=30000, help="noisy PnP solves (default 30000, ~20 s)")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args(argv)
    A = sample(args.samples, np.random.default_rng(args.seed))
    theta, rho, err = A.T
    x, y = theta / np.sqrt(rho), err / rho
    (a, c, p), _ = curve_fit(bias_curve, x, y, p0=(0.6, 1.1, 2.0))
    print(f"{len(A)} solves; fit g(x) = -{a:.3f} / (1 + (x / {c:.3f})^{p:.2f}); geometry.pnp_range_bias uses "
          f"a = {geo.PNP_RANGE_BIAS_A}, c = {geo.PNP_RANGE_BIAS_C}, p = {geo.PNP_RANGE_BIAS_P}")
    print("   x = θ/√ρ     n   mean (err/ρ)   ± s.e.   fit   geometry   spread (sd/ρ)")
    for lo in np.arange(0.0, 5.0, 0.5):
        k = (x >= lo) & (x < lo + 0.5)
        if k.sum() < 30:
            continue
        xm = float(x[k].mean())
        print(f"  {lo:3.1f}–{lo + 0.5:3.1f}  {k.sum():6d}   {y[k].mean():+.3f}      {y[k].std() / math.sqrt(k.sum()):.3f}"
              f"   {float(np.mean(bias_curve(x[k], a, c, p))):+.3f}   "
              f"{float(np.mean(geo.pnp_range_bias(theta[k], rho[k]) / rho[k])):+.3f}    {y[k].std():.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
