"""bench/position_covariance_axes.py sees a covariance whose long axis is off the line of sight."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

_PATH = Path(__file__).resolve().parents[2] / "bench" / "position_covariance_axes.py"
_spec = importlib.util.spec_from_file_location("position_covariance_axes_under_test", _PATH)
axes = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = axes
_spec.loader.exec_module(axes)

N = 20000
SIGMA_LAT, SIGMA_RANGE = 0.01, 0.10  # [m]: ten times longer along the line of sight
TILT_DEG = 6.0


def _flight(rng):
    """Rays within 20° of straight down, errors drawn along them, and the same covariance with its
    long axis turned TILT_DEG off the ray (about an axis across it)."""
    down = np.array([0.0, 0.0, -1.0])
    off = Rotation.from_rotvec(np.column_stack([rng.uniform(-0.35, 0.35, (N, 2)), np.zeros(N)]))
    ray = off.apply(down)
    rr = np.einsum("ni,nj->nij", ray, ray)
    C_true = SIGMA_LAT**2 * (np.eye(3) - rr) + SIGMA_RANGE**2 * rr
    e = np.einsum("nij,nj->ni", np.linalg.cholesky(C_true), rng.standard_normal((N, 3)))
    across = np.cross(ray, [1.0, 0.0, 0.0])
    across /= np.linalg.norm(across, axis=1, keepdims=True)
    R = Rotation.from_rotvec(np.radians(TILT_DEG) * across).as_matrix()
    C_tilted = R @ C_true @ np.transpose(R, (0, 2, 1))
    return e, C_true, C_tilted, ray


def test_the_long_axis_angle_is_the_tilt_and_the_line_of_sight_frame_keeps_an_aligned_covariance():
    e, C_true, C_tilted, ray = _flight(np.random.default_rng(0))
    np.testing.assert_allclose(axes.major_axis_angle_deg(C_true, ray), 0.0, atol=1e-5)
    np.testing.assert_allclose(axes.major_axis_angle_deg(C_tilted, ray), TILT_DEG, atol=1e-6)
    np.testing.assert_allclose(axes.los_aligned_covariance(C_true, ray), C_true, atol=1e-15)


def test_an_aligned_covariance_is_consistent_and_a_tilted_one_has_heavy_tails_that_turning_removes():
    """With the errors' own covariance, 1 % of e'C⁻¹e lie beyond the χ²(3) 99 % point (binomial
    1σ over 20 000 rows: 0.07 %, so 0.6–1.4 % is > 5σ wide) and the median is χ²(3)'s, 2.37 (its
    sampling spread is ~1 %). Tilted 6°, sin 6° of the 10 cm range error (1.0 cm) lands on the
    1 cm thin axis, whose e/σ mean square doubles, and the tail share is many times 1 %; turned
    back about the line of sight the covariance errs wide instead."""
    e, C_true, C_tilted, ray = _flight(np.random.default_rng(1))
    good = axes.axes_report(e, C_true, ray)
    assert 0.6 < good.nis_tail_pct < 1.4, good.nis_tail_pct
    assert abs(good.nis_median / 2.366 - 1.0) < 0.05, good.nis_median
    np.testing.assert_allclose(good.z_rms, 1.0, atol=0.03)
    bad = axes.axes_report(e, C_tilted, ray)
    assert bad.nis_tail_pct > 5.0, bad.nis_tail_pct
    # the two thin directions share one eigenvalue, so the leak is shared between them:
    # mean square (1 + 1 + (sin 6° · 10)²) / 2 = 1.55, and the long axis's 1 (cos² 6° of it)
    np.testing.assert_allclose(np.mean(bad.z_rms[:2] ** 2), 1.0 + (np.sin(np.radians(TILT_DEG)) * 10) ** 2 / 2, rtol=0.05)
    np.testing.assert_allclose(bad.z_rms[2], 1.0, atol=0.03)
    # turned, the lateral variance keeps what the tilt moved off the ray, σ_l² + (σ_r² − σ_l²) sin² 6° / 2
    # = 1.54 σ_l²: wide, not over-confident (fewer than 1 % beyond the 99 % point)
    assert bad.nis_tail_pct_los < 1.0, bad.nis_tail_pct_los
    lat = SIGMA_LAT**2 + (SIGMA_RANGE**2 - SIGMA_LAT**2) * np.sin(np.radians(TILT_DEG)) ** 2 / 2
    C_turned = axes.los_aligned_covariance(C_tilted, ray)
    np.testing.assert_allclose(np.trace(C_turned, axis1=1, axis2=2) - np.einsum("ni,nij,nj->n", ray, C_turned, ray),
                               2 * lat, rtol=1e-9)


def test_a_missing_frontend_output_is_a_one_line_error():
    out = subprocess.run([sys.executable, str(_PATH), "/nonexistent/log", "/nonexistent/fe"], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 2
    assert "measurements.csv: no such file" in out.stderr and "Traceback" not in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1
