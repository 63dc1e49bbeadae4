"""How the measurement noise reaches the estimators: b_z σ from the frontend's own covariance
with a floor, the lateral position floor and covariance scale, and the KF's thrust-direction
process noise (the NoiseParams tuned on the validation scenario)."""

import re
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
import synthetic_flight as sf  # noqa: E402

from factors import EstimatorInput, NoiseParams, empty_measurement  # noqa: E402
from factors.inputs import InputConditioner  # noqa: E402
from factors.kf import PaperKF  # noqa: E402
from propsense.records import set_cov_upper  # noqa: E402


def _measurement(cov_bz_diag, cov_p=np.diag([1e-6, 4e-6, 0.01])):
    m = empty_measurement(0.0)
    m["px"], m["py"], m["pz"] = 0.1, -0.2, -5.0
    m["ray_x"], m["ray_y"], m["ray_z"], m["depth_m"] = 0.0, 0.0, -1.0, 5.0
    rec = np.zeros(1, m.dtype)
    rec[0] = m
    set_cov_upper(rec, "cov_p_", cov_p)
    rec["bz_x"], rec["bz_y"], rec["bz_z"] = 0.1, 0.0, 1.0
    rec["cov_bz_xx"], rec["cov_bz_yy"], rec["cov_bz_zz"] = cov_bz_diag
    rec["cov_bz_xy"] = rec["cov_bz_xz"] = rec["cov_bz_yz"] = 0.0
    rec["pos_valid"] = rec["bz_valid"] = True
    return rec[0]


def test_bz_sigma_is_the_frontends_with_a_floor():
    """σ_m = max(σ_floor, √(s · tr C_bz / 2)): a tangent-plane covariance diag(σ², σ², 0) gives σ."""
    veh = sf.x500_vehicle()
    cond = InputConditioner(veh, sf.synthetic_noise(bz_cov_scale=1.0, sigma_bz=0.12))
    ok, zb, sigma = cond.bz(_measurement((0.3**2, 0.3**2, 0.0)))
    assert ok and np.isclose(np.linalg.norm(zb), 1.0)
    assert np.isclose(sigma, 0.3)
    assert np.isclose(cond.bz(_measurement((0.05**2, 0.05**2, 0.0)))[2], 0.12)  # the floor
    assert np.isclose(cond.bz(_measurement((np.nan, np.nan, np.nan)))[2], 0.12)  # no covariance
    scaled = InputConditioner(veh, sf.synthetic_noise(bz_cov_scale=4.0, sigma_bz=0.12))
    assert np.isclose(scaled.bz(_measurement((0.3**2, 0.3**2, 0.0)))[2], 0.6)
    paper = InputConditioner(veh, sf.synthetic_noise(bz_cov_scale=0.0, sigma_bz=0.087))
    assert np.isclose(paper.bz(_measurement((0.3**2, 0.3**2, 0.0)))[2], 0.087)


def test_position_covariance_floor_across_the_ray_then_scale():
    """R = s · (C + σ_floor² (I − r rᵀ)): the floor adds only across the camera ray."""
    veh = sf.x500_vehicle()
    C = np.diag([1e-6, 4e-6, 0.01])
    cond = InputConditioner(veh, sf.synthetic_noise(pos_cov_scale=40.0, sigma_lat_floor_m=0.014))
    ok, z, R, s_lat, s_depth = cond.position(_measurement((0.01, 0.01, 0.0), C).item())
    assert ok
    expected = 40.0 * (C + 0.014**2 * np.diag([1.0, 1.0, 0.0]))
    np.testing.assert_allclose(R, expected, rtol=1e-12)
    assert np.isclose(s_depth, np.sqrt(40.0 * 0.01))
    assert np.isclose(s_lat, np.sqrt(0.5 * (expected[0, 0] + expected[1, 1])))


def test_kf_thrust_direction_noise_reaches_velocity():
    """P_vv grows by (T/m)² P_b τ Δt over the paper's F P Fᵀ + Q Δt; τ = 0 is the paper's KF."""
    fl = sf.make_flight(duration_s=0.5, seed=1)
    inp = fl.inputs()
    P = {}
    for tau in (0.0, 0.2):
        noise = sf.synthetic_noise(thrust_dir_corr_s=tau)
        cond = InputConditioner(fl.vehicle, noise)
        kf = PaperKF(fl.vehicle, noise)
        kf.step(cond(inp[0]))
        Pb0 = kf.Pb.copy()
        s1 = cond(inp[1])
        dt = s1.t_s - inp[0].t_s
        kf.predict(s1, dt)
        P[tau] = kf.P.copy()
    extra = P[0.2] - P[0.0]
    np.testing.assert_allclose(extra[3:6, 3:6], s1.specific_thrust**2 * 0.2 * dt * Pb0, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(extra[0:3, :], 0.0, atol=1e-15)
    assert isinstance(inp[0], EstimatorInput)


def test_measurement_bias_covariance_follows_the_measurement_and_is_held_through_gaps():
    """Σ_βp = pos_bias_scale · (C + σ_floor² (I − r rᵀ)) (the white part's base, unscaled by
    pos_cov_scale), Σ_βb = bz_bias_scale · σ_m² I; a chunk without a usable measurement keeps
    the last ones (the bias persists while unobserved)."""
    veh = sf.x500_vehicle()
    C = np.diag([1e-6, 4e-6, 0.01])
    noise = sf.synthetic_noise(pos_cov_scale=0.6, sigma_lat_floor_m=0.014, pos_bias_scale=0.5, bz_bias_scale=0.4,
                               bz_cov_scale=1.0, sigma_bz=0.12)
    cond = InputConditioner(veh, noise)
    m = _measurement((0.3**2, 0.3**2, 0.0), C)
    s = cond(EstimatorInput(0.0, np.full(4, 500.0), m))
    base = C + 0.014**2 * np.diag([1.0, 1.0, 0.0])
    np.testing.assert_allclose(s.R_pos, 0.6 * base, rtol=1e-12)
    np.testing.assert_allclose(s.bias_pos_cov, 0.5 * base, rtol=1e-12)
    lat2 = 0.5 * (base[0, 0] + base[1, 1])
    np.testing.assert_allclose(s.bias_pos_var_kf, 0.5 * np.array([lat2, lat2, base[2, 2]]), rtol=1e-12)
    assert np.isclose(s.bias_bz_var, 0.4 * 0.3**2)
    gap = cond(EstimatorInput(0.01, np.full(4, 500.0), empty_measurement(0.01)))
    assert not gap.pos_ok and not gap.bz_ok
    np.testing.assert_allclose(gap.bias_pos_cov, s.bias_pos_cov)
    assert gap.bias_bz_var == s.bias_bz_var


def test_motor_speed_far_off_the_others_counts_as_unknown():
    """A spectral peak at the band floor (Ω ≈ 0.3 of the other motors, Ω² ratio ≈ 0.09) is
    treated as unknown: held at the motor's last speed and flagged. Speeds within the physical
    spread of an attitude-controlled quadrotor (here ±15 % in Ω², inside the gate's factor 2)
    pass unchanged; the paper's conditioning (``paper()``) takes every speed as given."""
    from factors import FLAG_RPM_INCOMPLETE, NoiseParams

    veh = sf.x500_vehicle()
    hover = np.full(4, 4850 * 2 * np.pi / 60)
    spread = hover * np.sqrt([1.15, 0.85, 1.0, 1.05])
    floor_peak = spread.copy()
    floor_peak[1] = 0.3 * hover[1]

    def run(noise, speeds):
        cond = InputConditioner(veh, noise)
        return [cond(EstimatorInput(t_s=0.01 * k, omega_rad_s=om, measurement=empty_measurement(0.01 * k)))
                for k, om in enumerate(speeds)]

    gated = run(NoiseParams(), [spread, floor_peak])
    np.testing.assert_allclose(gated[0].omega_sq, spread**2, rtol=1e-12)
    assert not gated[0].flag & FLAG_RPM_INCOMPLETE
    np.testing.assert_allclose(gated[1].omega_sq, spread**2, rtol=1e-12)  # motor 2 held at its last speed
    assert gated[1].flag & FLAG_RPM_INCOMPLETE
    assert np.isclose(gated[1].specific_thrust, gated[0].specific_thrust)
    paper = run(NoiseParams().paper(), [spread, floor_peak])
    np.testing.assert_allclose(paper[1].omega_sq, floor_peak**2, rtol=1e-12)
    assert not paper[1].flag & FLAG_RPM_INCOMPLETE


def test_lateral_scale_multiplies_only_the_block_across_the_ray():
    """R = s · (C + (k − 1) Π C Π), Π = I − r rᵀ: the variance along the camera ray (and its
    correlation with the lateral axes) is the frontend's, the lateral block is k times its."""
    veh = sf.x500_vehicle()
    ray = np.array([0.0, 0.6, -0.8])
    m = _measurement((0.01, 0.01, 0.0))
    m["ray_x"], m["ray_y"], m["ray_z"] = ray
    Q = np.column_stack([[1.0, 0.0, 0.0], np.cross(ray, [1.0, 0.0, 0.0]), ray])  # camera axes in the world
    C_cam = np.array([[4e-6, 1e-6, 2e-6], [1e-6, 9e-6, -3e-6], [2e-6, -3e-6, 0.01]])
    rec = np.zeros(1, m.dtype)
    rec[0] = m
    set_cov_upper(rec, "cov_p_", Q @ C_cam @ Q.T)
    for k in (1.0, 1.5, 3.0):
        cond = InputConditioner(veh, sf.synthetic_noise(pos_cov_scale=0.5, pos_cov_lateral_scale=k))
        ok, _, R, _, _ = cond.position(rec[0].item())
        R_cam = Q.T @ R @ Q
        want = 0.5 * C_cam.copy()
        want[:2, :2] *= k
        assert ok
        np.testing.assert_allclose(R_cam, want, rtol=1e-9, atol=1e-15)


def _scatter_stream(noise_sigma_m, stated_sigma_m, n=2000, seed=0, burst=None):
    """Positions along a smooth manoeuvre (0.5 m at 0.2 Hz, a climb at 0.3 m/s) every 10 ms,
    with white errors of ``noise_sigma_m`` per axis while stating ``stated_sigma_m``;
    ``burst`` = (k0, k1, factor) multiplies the errors of chunks k0..k1−1."""
    rng = np.random.default_rng(seed)
    t = 0.01 * np.arange(n)
    truth = np.column_stack([0.5 * np.sin(2 * np.pi * 0.2 * t), 0.3 * np.cos(2 * np.pi * 0.2 * t), -5.0 + 0.3 * t])
    err = rng.standard_normal((n, 3)) * noise_sigma_m
    if burst is not None:
        err[burst[0]:burst[1]] *= burst[2]
    rec = np.zeros(n, _measurement((0.01, 0.01, 0.0)).dtype)
    for k in range(n):
        rec[k] = _measurement((0.01, 0.01, 0.0), np.eye(3) * stated_sigma_m**2)
    rec["t_s"] = t
    rec["px"], rec["py"], rec["pz"] = (truth + err).T
    return rec


def _scales(noise, rec):
    cond = InputConditioner(sf.x500_vehicle(), noise)
    out = np.empty(len(rec))
    for k in range(len(rec)):
        ok, _, R, _, _ = cond.position(rec[k].item())
        assert ok
        out[k] = R[0, 0] / (noise.pos_cov_scale * rec["cov_p_xx"][k])
    return out


def test_scatter_scale_is_one_when_the_covariance_is_the_error_s():
    """White errors with exactly the stated covariance along a manoeuvring, climbing track:
    the local scatter ŝ (a quadratic fitted over 0.3 s, 3 (n − 3) degrees of freedom) averages 1.
    Each window of 31 positions gives ŝ with a standard deviation √(2 / 84) ≈ 0.15; the
    windows overlap, so the 2000 chunks hold ~65 independent ones: the mean is 1 within
    4 × 0.15 / √65 ≈ 0.08, a track the quadratic did not follow would add to it."""
    noise = sf.synthetic_noise(pos_scatter_window_s=0.3, pos_scatter_min_scale=0.0)
    s = _scales(noise, _scatter_stream(0.01, 0.01))
    assert np.all(s[:7] == 1.0)  # fewer than pos_scatter_min_points: the frontend's own
    assert abs(np.mean(s[30:]) - 1.0) < 0.08
    assert 0.1 < np.std(s[30:]) < 0.25


def test_scatter_scale_follows_errors_larger_than_stated_and_only_from_the_past():
    """Errors twice their stated σ give ŝ ≈ 4 (within the same 0.08 relative); a burst of
    errors five times larger raises the scale only from its first chunk (the rule is causal)
    and for one window after it (0.3 s); errors half their stated σ give ŝ ≈ 1/4, and the
    floor ``pos_scatter_min_scale`` holds (0.2 by default, 1 never shrinks the frontend's
    covariance)."""
    noise = sf.synthetic_noise(pos_scatter_window_s=0.3, pos_scatter_min_scale=0.0)
    s = _scales(noise, _scatter_stream(0.02, 0.01))
    assert abs(np.mean(s[30:]) / 4.0 - 1.0) < 0.08
    calm = _scales(noise, _scatter_stream(0.01, 0.01, seed=3))
    burst = _scales(noise, _scatter_stream(0.01, 0.01, seed=3, burst=(1000, 1050, 5.0)))
    np.testing.assert_array_equal(burst[:1000], calm[:1000])
    assert np.min(burst[1020:1050]) > 4.0  # 25× the variance in most of the window
    np.testing.assert_array_equal(burst[1081:], calm[1081:])  # the burst has left the window
    half = _scales(noise, _scatter_stream(0.005, 0.01))
    assert abs(np.mean(half[30:]) * 4.0 - 1.0) < 0.08
    default_floor = NoiseParams().pos_scatter_min_scale
    quarter = _scales(sf.synthetic_noise(pos_scatter_window_s=0.3, pos_scatter_min_scale=default_floor),
                      _scatter_stream(0.0025, 0.01))  # ŝ ≈ 1/16, below the floor
    assert np.all(quarter >= default_floor) and np.mean(quarter[30:]) < 1.05 * default_floor
    floored = _scales(sf.synthetic_noise(pos_scatter_window_s=0.3, pos_scatter_min_scale=1.0),
                      _scatter_stream(0.005, 0.01))
    assert np.all(floored >= 1.0) and np.mean(floored[30:]) < 1.05


def test_the_slow_position_bias_is_widened_by_the_scatter_but_never_shrunk():
    """The scatter sees the error above a quadratic over 0.3 s, not a bias slower than that: the
    slow bias's shape is Σ_βp / ŝ while ŝ < 1 (the frontend's own, before the shrink) and Σ_βp
    itself when ŝ ≥ 1; the fast bias follows ŝ both ways."""
    noise = sf.synthetic_noise(pos_scatter_window_s=0.3, pos_scatter_min_scale=0.2, pos_bias_scale=1.0,
                               pos_bias_tau_s=0.05, pos_bias_slow_scale=0.02, pos_bias_slow_tau_s=1.0)
    for noise_sigma, shrinks in ((0.005, True), (0.02, False)):
        rec = _scatter_stream(noise_sigma, 0.01)
        cond = InputConditioner(sf.x500_vehicle(), noise)
        seen = 0
        for k in range(len(rec)):
            inp = EstimatorInput(t_s=float(rec["t_s"][k]), omega_rad_s=None, measurement=rec[k])
            s = cond(inp)
            scale = cond.last_scatter_scale
            if k < 40 or not s.pos_ok:
                continue
            assert (scale < 1.0) == shrinks
            if shrinks:
                np.testing.assert_allclose(s.bias_pos_slow_cov, s.bias_pos_cov / scale, rtol=1e-12)
                np.testing.assert_allclose(s.bias_pos_slow_var_kf, s.bias_pos_var_kf / scale, rtol=1e-12)
            else:
                # None: the slow shape is Σ_βp itself (what the graphs' bias arrays test for)
                assert s.bias_pos_slow_cov is None and s.bias_pos_slow_var_kf is None
                assert s.slow_bias_cov is s.bias_pos_cov and s.slow_bias_var_kf is s.bias_pos_var_kf
            seen += 1
        assert seen > 1500


def test_unknown_motor_speed_follows_the_collective_and_keeps_its_offset():
    """While motor 2 is unknown the other three speed up by 10 % in Ω²: its substituted Ω² is
    its last one times 1.1 (the change of the motors known both then and now), so the thrust
    follows the manoeuvre; with every speed unknown nothing is known to scale by: each is held
    at its latest value, the rescaled one included."""
    from factors import NoiseParams

    veh = sf.x500_vehicle()
    hover = np.full(4, 4850 * 2 * np.pi / 60)
    start = hover * np.sqrt([1.05, 0.95, 1.0, 1.02])
    faster = start * np.sqrt(1.1)
    one_unknown = faster.copy()
    one_unknown[1] = np.nan
    cond = InputConditioner(veh, NoiseParams())
    speeds = [start, one_unknown, np.full(4, np.nan)]
    steps = [cond(EstimatorInput(t_s=0.01 * k, omega_rad_s=om, measurement=empty_measurement(0.01 * k)))
             for k, om in enumerate(speeds)]
    np.testing.assert_allclose(steps[1].omega_sq, faster**2, rtol=1e-12)
    assert steps[1].rpm_substituted == 1
    np.testing.assert_allclose(steps[1].specific_thrust, 1.1 * steps[0].specific_thrust, rtol=1e-12)
    np.testing.assert_allclose(steps[2].omega_sq, steps[1].omega_sq, rtol=1e-12)
    assert steps[2].rpm_substituted == 4
    # the substituted thrust's noise: none while every speed is known, one density while some
    # are, a larger one when none is
    noise = cond.noise
    assert steps[0].thrust_noise_density == 0.0
    assert steps[1].thrust_noise_density == noise.q_thrust_partial
    assert steps[2].thrust_noise_density == noise.q_thrust_blind


def test_kf_velocity_noise_of_a_substituted_thrust_is_along_the_thrust_direction():
    """One KF prediction with a thrust noise density q_h on the step adds q_h Δt b̂ b̂ᵀ to the
    velocity covariance, b̂ the filter's thrust direction, on top of the step without it."""
    from dataclasses import replace

    veh = sf.x500_vehicle()
    noise = NoiseParams()
    cond = InputConditioner(veh, noise)
    om = np.full(4, 4850 * 2 * np.pi / 60)
    s0 = cond(EstimatorInput(t_s=0.0, omega_rad_s=om, measurement=empty_measurement(0.0)))
    s1 = cond(EstimatorInput(t_s=0.02, omega_rad_s=om, measurement=empty_measurement(0.02)))
    covs = []
    for q in (0.0, 0.3):
        kf = PaperKF(veh, noise)
        kf.step(s0)
        kf.xb[0:3] = np.array([0.3, -0.2, 0.93]) / np.linalg.norm([0.3, -0.2, 0.93])
        kf.step(replace(s1, thrust_noise_density=q))
        covs.append(kf.P[3:6, 3:6].copy())
        b = kf.xb[0:3].copy()
    b_prev = np.array([0.3, -0.2, 0.93]) / np.linalg.norm([0.3, -0.2, 0.93])
    np.testing.assert_allclose(covs[1] - covs[0], 0.3 * 0.02 * np.outer(b_prev, b_prev), rtol=1e-9, atol=1e-15)
    assert np.allclose(b, b_prev, atol=0.05)  # the prediction barely turns b̂ (no measurement)


def test_body_rates_take_the_blind_density_where_the_differential_is_unknown():
    """A substituted speed zeroes the torque (the differential is unknown), so the graph's rate
    rows then carry the vehicle's own angular acceleration as noise: their whitening is
    1/√(q_rate_blind c) instead of 1/√(q_rate c), c = (1 − φ²)/(2β) of the step, and nothing
    else in the step's block changes. The compiled step (what the fixed-lag runs) agrees."""
    from dataclasses import replace

    from factors import GraphModel
    from factors.graph import StepArrays, one_step, step_blocks
    from factors.graph_factors import W, rate_transition, state_layout
    from factors.params import FLAG_RPM_INCOMPLETE

    veh = sf.x500_vehicle()
    noise = replace(NoiseParams(), q_rate=0.5, q_rate_blind=2.0, rate_damping_per_s=1.0)
    model = GraphModel()
    lay = state_layout(model, noise)
    cond = InputConditioner(veh, noise)
    om = np.full(4, 4850 * 2 * np.pi / 60)
    known = cond(EstimatorInput(t_s=0.01, omega_rad_s=om, measurement=empty_measurement(0.01)))
    om_hole = om.copy()
    om_hole[2] = np.nan
    blind = cond(EstimatorInput(t_s=0.02, omega_rad_s=om_hole, measurement=empty_measurement(0.02)))
    assert blind.flag & FLAG_RPM_INCOMPLETE and not known.flag & FLAG_RPM_INCOMPLETE
    np.testing.assert_array_equal(blind.torque_accel, 0.0)
    same = replace(blind, flag=blind.flag & ~FLAG_RPM_INCOMPLETE)  # the same step, differential "known"
    rng = np.random.default_rng(1)
    x_prev = rng.normal(size=lay.dim) * 0.1
    x_prev[6:9] = [0.05, -0.1, 1.0]
    x_next = x_prev + rng.normal(size=lay.dim) * 0.01
    dt = 0.01
    c = rate_transition(np.array([dt]), noise.rate_damping_per_s)[2][0]
    rows = {}
    for label, s in (("blind", blind), ("known", same)):
        st = StepArrays.from_steps([s], s.t_s - dt)
        blk = step_blocks(model, noise, x_prev[None], x_next[None], st)
        _, fast = one_step(model, noise, x_prev, s, dt, x_next)
        np.testing.assert_allclose(fast.A_next, blk.A_next[0], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(fast.b, blk.b[0], rtol=1e-12, atol=1e-12)
        rows[label] = blk.A_next[0]
    # the motion prior has 6 rows, the rotational prior's rates are its rows 3 and 4
    rate_rows = [6 + 3, 6 + 4]
    for r, j in zip(rate_rows, np.arange(lay.dim)[W]):
        assert np.isclose(rows["known"][r, j], 1.0 / np.sqrt(noise.q_rate * c), rtol=1e-12)
        assert np.isclose(rows["blind"][r, j], 1.0 / np.sqrt(noise.q_rate_blind * c), rtol=1e-12)
    others = np.ones(rows["known"].shape[0], bool)
    others[rate_rows] = False
    np.testing.assert_array_equal(rows["blind"][others], rows["known"][others])


def test_a_measurement_row_of_another_dtype_is_refused_with_the_dtype_named():
    """The compiled conditioning reads a row by its byte layout: a row of any other dtype (a
    reader's own, fields reordered) must be refused, not read at the wrong offsets."""
    cond = InputConditioner(sf.x500_vehicle(), NoiseParams())
    wrong = np.zeros(1, [("t_s", float), ("px", float), ("pos_valid", bool)])[0]
    with pytest.raises(ValueError, match="MEASUREMENT_DTYPE"):
        cond(EstimatorInput(t_s=0.0, omega_rad_s=None, measurement=wrong))
    s = cond(EstimatorInput(t_s=0.0, omega_rad_s=None, measurement=_measurement((0.01, 0.01, 0.0)).item()))
    assert s.pos_ok and s.bz_ok  # the row's item() tuple is still taken


@pytest.mark.parametrize("field,value,says", [
    ("q_vel", -1e-3, "> 0"), ("q_vel", 0.0, "> 0"), ("pos_cov_scale", float("nan"), "> 0"), ("sigma_bz", 0.0, "> 0"),
    ("init_sigma_pos_m", -1.0, "> 0"), ("sigma_depth_per_m2", 0.0, "> 0"), ("pos_scatter_min_points", 0, "integer >= 1"),
    ("pos_scatter_min_points", 2.5, "integer >= 1"), ("drag_per_s", -0.1, ">= 0"), ("rpm_gate_ratio", -1.0, ">= 0"),
    ("q_bz", "3", "a number"), ("q_bz", True, "a number")])
def test_noise_params_refuse_values_no_model_can_use(field, value, says):
    """A negative density or σ, NaN, a zero divisor (a process-noise density the graphs whiten
    by), a fractional count or a non-number is refused when the parameters are made, naming the
    field, instead of reaching the filters as a crash or silent garbage; 0 stays allowed where it
    switches a term off, drag None means the vehicle's, and numpy numbers are stored plainly."""
    with pytest.raises(ValueError, match=f"NoiseParams.{field} must be .*{re.escape(says)}"):
        NoiseParams(**{field: value})
    off = NoiseParams(q_thrust_partial=0.0, accel_bias_sigma=0.0, robust_huber_k=0.0, pos_bias_scale=0.0, drag_per_s=None,
                      pos_scatter_min_points=np.int64(1), q_vel=np.float32(0.5))
    assert type(off.pos_scatter_min_points) is int and type(off.q_vel) is float
