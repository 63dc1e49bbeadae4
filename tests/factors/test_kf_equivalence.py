"""The paper's KF, step by step against its equations, and the factor graph run as a pure
filter on the same linear models reproducing it to numerical precision."""

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
import synthetic_flight as sf  # noqa: E402

from factors import BatchEstimator, FixedLagEstimator, GraphModel, KFEstimator  # noqa: E402
from factors.inputs import InputConditioner  # noqa: E402
from factors.kf import PaperKF  # noqa: E402
from factors.models import yaw_free_attitude  # noqa: E402

G = np.array([0.0, 0.0, -9.81])


@pytest.fixture(scope="module")
def flight():
    fl = sf.make_flight(duration_s=3.0, seed=2, yaw_amp_rad=0.5)
    m = fl.measurements.copy()
    m["pos_valid"][50:80] = False  # a position gap
    m["bz_valid"][100:130] = False  # an orientation gap
    m["pos_valid"][200] = m["bz_valid"][200] = False  # a chunk with nothing valid
    fl.measurements = m
    return fl


def test_kf_prediction_is_the_papers(flight):
    """One predict: x ← F x + u with a = (T/m) b̂ + g, P ← F P Fᵀ + Q Δt; b̂ ← normalise(b̂ + (R(b̂) ω × b̂) Δt)."""
    noise = sf.synthetic_noise()
    cond = InputConditioner(flight.vehicle, noise)
    inp = flight.inputs()
    kf = PaperKF(flight.vehicle, noise)
    kf.step(cond(inp[0]))
    x0, P0, b0, Pb0 = kf.x.copy(), kf.P.copy(), kf.b.copy(), kf.Pb.copy()
    s1 = cond(inp[1])
    dt = s1.t_s - inp[0].t_s
    kf.predict(s1, dt)

    T = flight.vehicle.thrust_coefficient * np.sum(np.asarray(inp[1].omega_rad_s) ** 2)
    a = T / flight.vehicle.mass_kg * b0 + G
    F = np.block([[np.eye(3), np.eye(3) * dt], [np.zeros((3, 3)), np.eye(3)]])
    u = np.r_[0.5 * a * dt**2, a * dt]
    Q = np.diag([noise.q_pos] * 3 + [noise.q_vel] * 3)
    np.testing.assert_allclose(kf.x, F @ x0 + u, atol=1e-12)
    np.testing.assert_allclose(kf.P, F @ P0 @ F.T + Q * dt, atol=1e-12)

    v = flight.vehicle
    om2 = np.asarray(inp[1].omega_rad_s) ** 2
    right = [i for i, m in enumerate(v.motors) if m.id in v.right_motor_ids()]
    left = [i for i, m in enumerate(v.motors) if m.id in v.left_motor_ids()]
    front = [i for i, m in enumerate(v.motors) if m.id in v.front_motor_ids()]
    rear = [i for i, m in enumerate(v.motors) if m.id in v.rear_motor_ids()]
    w_body = np.array([v.k_roll * (om2[right].sum() - om2[left].sum()), v.k_pitch * (om2[front].sum() - om2[rear].sum()), 0])
    w_world = yaw_free_attitude(b0, inp[1].yaw_rad) @ w_body
    b = b0 + np.cross(w_world, b0) * dt
    np.testing.assert_allclose(kf.b, b / np.linalg.norm(b), atol=1e-12)
    np.testing.assert_allclose(kf.Pb, Pb0 + np.eye(3) * noise.q_bz * dt, atol=1e-15)


def test_kf_staleness_term_adds_the_acceleration_change_the_causal_rpm_has_not_shown(flight):
    """With causal RPM d = rpm_delay_s old, each predict adds c δa δaᵀ d Δt to P_vv, δa the
    acceleration used now minus the one used at t − d; nothing before a d-old one exists, and
    nothing at all when d is 0 (centre-stamped RPM) or c is 0 (the paper)."""
    noise = sf.synthetic_noise(rpm_staleness_scale=0.3)
    d = 0.05
    inp = flight.inputs()
    for x in inp:
        x.rpm_delay_s = d
    cond = InputConditioner(flight.vehicle, noise)
    on, off = PaperKF(flight.vehicle, noise), PaperKF(flight.vehicle, replace(noise, rpm_staleness_scale=0.0))
    used = {}  # t -> the acceleration the prediction into t used
    for k in range(40):
        s = cond(inp[k])
        if k > 0:
            used[s.t_s] = s.specific_thrust * on.b + G
            dt = s.t_s - on.t
            # the same predict without the term, from the same state
            off.x, off.P, off.xb, off.Pb_full, off.t = on.x.copy(), on.P.copy(), on.xb.copy(), on.Pb_full.copy(), on.t
            off.predict(s, dt)
            on.predict(s, dt)
            older = [t for t in used if t <= s.t_s - d + 1e-9]
            extra = on.P - off.P
            if older:
                da = used[s.t_s] - used[max(older)]
                want = np.zeros_like(on.P)
                want[3:6, 3:6] = noise.rpm_staleness_scale * np.outer(da, da) * d * dt
                np.testing.assert_allclose(extra, want, atol=1e-15, err_msg=f"step {k}")
            else:
                assert np.all(extra == 0.0), f"step {k}: no acceleration {d} s old yet"
            on.t = s.t_s
            on.update(s)
        else:
            on.step(s)
    assert len(used) >= 30 and any(np.any(np.abs(used[t] - used[min(used)]) > 1e-3) for t in used)
    for delay, scale in ((0.0, 0.3), (d, 0.0)):
        a, b = PaperKF(flight.vehicle, replace(noise, rpm_staleness_scale=scale)), PaperKF(
            flight.vehicle, replace(noise, rpm_staleness_scale=0.0))
        ca, cb = InputConditioner(flight.vehicle, noise), InputConditioner(flight.vehicle, noise)
        for x in inp[:40]:
            x.rpm_delay_s = delay
            np.testing.assert_array_equal(a.step(ca(x)).tolist(), b.step(cb(x)).tolist())


def test_kf_starts_at_hover_and_updates_with_the_papers_R(flight):
    noise = sf.synthetic_noise()
    cond = InputConditioner(flight.vehicle, noise)
    m = flight.measurements[0].copy()
    m["bz_valid"] = False
    s = cond(sf.EstimatorInput(t_s=0.0, omega_rad_s=flight.omega_meas[0], measurement=m))
    kf = PaperKF(flight.vehicle, noise)
    kf.step(s)
    np.testing.assert_allclose(kf.b, [0, 0, 1])  # hover default before the first orientation
    # the position update used R = diag(σ_lat², σ_lat², σ_depth²) on the wide prior P₀:
    # posterior (R⁻¹ + P₀⁻¹)⁻¹, at the measurement (the prior is centred on it)
    R = np.diag([s.sigma_lat**2, s.sigma_lat**2, s.sigma_depth**2])
    P0 = np.eye(3) * noise.init_sigma_pos_m**2
    np.testing.assert_allclose(kf.P[:3, :3], np.linalg.inv(np.linalg.inv(R) + np.linalg.inv(P0)), rtol=1e-10, atol=1e-15)
    np.testing.assert_allclose(kf.x[:3], s.z_pos, atol=1e-12)


def test_graph_as_a_filter_reproduces_the_kf(flight):
    """iSAM2 fixed-lag on the KF's linear models: every newest-state estimate and σ equals the KF's."""
    _assert_graph_filter_is_the_kf(flight, sf.synthetic_noise())


def test_kf_prediction_with_drag_and_the_graph_filter_agree(flight):
    """With linear drag κ (a = (T/m) b̂ + g − κ v): F = [[I, (Δt − κΔt²/2) I], [0, (1 − κΔt) I]],
    u = [½ a₀ Δt², a₀ Δt] with a₀ the thrust and gravity; and the graph run as a filter still
    reproduces the KF (the drag is in both models, so KF vs smoother stays one model)."""
    kappa = 0.3
    noise = sf.synthetic_noise(drag_per_s=kappa)
    cond = InputConditioner(flight.vehicle, noise)
    inp = flight.inputs()
    kf = PaperKF(flight.vehicle, noise)
    kf.step(cond(inp[0]))
    kf.step(cond(inp[1]))  # a non-zero velocity to drag
    x0, P0, b0 = kf.x.copy(), kf.P.copy(), kf.b.copy()
    s2 = cond(inp[2])
    dt = s2.t_s - inp[1].t_s
    kf.predict(s2, dt)
    T = flight.vehicle.thrust_coefficient * np.sum(np.asarray(inp[2].omega_rad_s) ** 2)
    a0 = T / flight.vehicle.mass_kg * b0 + G
    F = np.block([[np.eye(3), np.eye(3) * (dt - 0.5 * kappa * dt**2)], [np.zeros((3, 3)), np.eye(3) * (1 - kappa * dt)]])
    Q = np.diag([noise.q_pos] * 3 + [noise.q_vel] * 3)
    assert np.linalg.norm(x0[3:6]) > 1e-3
    np.testing.assert_allclose(kf.x, F @ x0 + np.r_[0.5 * a0 * dt**2, a0 * dt], atol=1e-12)
    np.testing.assert_allclose(kf.P, F @ P0 @ F.T + Q * dt, atol=1e-12)
    _assert_graph_filter_is_the_kf(flight, noise)


def _assert_graph_filter_is_the_kf(flight, noise) -> np.ndarray:
    """Run the KF and the fixed-lag graph on the KF's linear models over ``flight``; assert
    that every newest-state row (flags, estimates, σ, covariances) agrees; return the KF's rows."""
    inputs = flight.inputs()
    kf = KFEstimator(flight.vehicle, noise)
    graph = FixedLagEstimator(flight.vehicle, noise, lag_s=0.2, model=GraphModel(rotation="paper", kf_linear=True))
    a = np.concatenate([kf.push(i) for i in inputs])
    b = np.concatenate([graph.push(i) for i in inputs])
    assert len(a) == len(b) == len(inputs)
    np.testing.assert_array_equal(a["flag"], b["flag"])
    for c in a.dtype.names:
        if c == "flag":
            continue
        scale = max(1.0, float(np.max(np.abs(a[c]))))
        # Double precision through two different factorisations of a problem whose first
        # prior is 100 m wide: agreement to ~1e-9 relative is numerical precision here.
        np.testing.assert_allclose(b[c], a[c], rtol=0, atol=1e-8 * scale, err_msg=c)
    return a


def _bias_noise():
    return sf.synthetic_noise(pos_bias_scale=0.5, pos_bias_tau_s=0.7, bz_bias_scale=0.4, bz_bias_tau_s=0.1,
                              pos_bias_slow_scale=0.0)


def test_kf_bias_states_follow_the_gauss_markov_model(flight):
    """With measurement biases the KF predicts β ← φ β, P_ββ ← φ² P_ββ + (1 − φ²) Σ_β
    (φ = exp(−Δt/τ)) beside the paper's prediction, and updates with H = [I 0 I] / [I I]."""
    noise = _bias_noise()
    cond = InputConditioner(flight.vehicle, noise)
    inp = flight.inputs()
    kf = PaperKF(flight.vehicle, noise)
    for i in range(20):
        kf.step(cond(inp[i]))
    x0, P0, xb0, Pb0 = kf.x.copy(), kf.P.copy(), kf.xb.copy(), kf.Pb_full.copy()
    s = cond(inp[20])
    dt = s.t_s - inp[19].t_s
    kf.predict(s, dt)
    phi = np.exp(-dt / noise.pos_bias_tau_s)
    np.testing.assert_allclose(kf.x[6:9], phi * x0[6:9], atol=1e-15)
    np.testing.assert_allclose(kf.P[6:9, 6:9], phi**2 * P0[6:9, 6:9] + np.diag((1 - phi**2) * s.bias_pos_var_kf),
                               rtol=1e-12, atol=1e-18)
    F = np.eye(6)
    F[0:3, 3:6] = np.eye(3) * dt
    np.testing.assert_allclose(kf.P[0:6, 6:9], F @ P0[0:6, 6:9] * phi, rtol=1e-12, atol=1e-18)
    phi_b = np.exp(-dt / noise.bz_bias_tau_s)
    np.testing.assert_allclose(kf.xb[3:6], phi_b * xb0[3:6], atol=1e-15)
    np.testing.assert_allclose(kf.Pb_full[3:6, 3:6], phi_b**2 * Pb0[3:6, 3:6] + np.eye(3) * (1 - phi_b**2) * s.bias_bz_var,
                               rtol=1e-12, atol=1e-18)
    # the update: the innovation is z − (p + β)
    x_pred, P_pred = kf.x.copy(), kf.P.copy()
    kf.update(s)
    H = np.hstack([np.eye(3), np.zeros((3, 3)), np.eye(3)])
    R = np.diag([s.sigma_lat**2, s.sigma_lat**2, s.sigma_depth**2])
    K = P_pred @ H.T @ np.linalg.inv(H @ P_pred @ H.T + R)
    np.testing.assert_allclose(kf.x, x_pred + K @ (s.z_pos - H @ x_pred), atol=1e-10)
    np.testing.assert_allclose(kf.P, (np.eye(9) - K @ H) @ P_pred, atol=1e-10)


@pytest.mark.parametrize("slow", [False, True, "scatter"], ids=["one-bias", "with-slow-bias", "slow-bias-scatter"])
def test_graph_as_a_filter_reproduces_the_kf_with_measurement_biases(flight, slow):
    """The same equivalence with the Gauss–Markov bias states in both (the default model):
    the graph's bias factors are the KF's augmented filters, to numerical precision; also
    with the second, slow position bias (H = [I 0 I I]), and with the local-scatter scale on,
    which the slow bias does not follow below 1."""
    from dataclasses import replace

    noise = _bias_noise()
    if slow:
        noise = replace(noise, pos_bias_slow_tau_s=2.0, pos_bias_slow_scale=0.25)
    if slow == "scatter":
        noise = replace(noise, pos_scatter_window_s=0.3, pos_scatter_min_scale=0.2)
    a = _assert_graph_filter_is_the_kf(flight, noise)
    without = replace(noise, pos_bias_slow_scale=0.0) if slow else noise.paper()
    other = np.concatenate([KFEstimator(flight.vehicle, without).push(i) for i in flight.inputs()])
    assert np.max(np.abs(other["px_sigma"] - a["px_sigma"])) > 1e-3  # the (slow) biases do change the KF


def test_compiled_kf_update_is_the_textbook_update():
    """The compiled in-place update equals K = P Hᵀ S⁻¹, x + K (z − H x), P − K S Kᵀ (numpy,
    :func:`kalman_update_block` / :func:`kalman_update_sum`) for H = [I 0], H = [I 0 I] and,
    with the slow position bias, H = [I 0 I I]."""
    from factors.kf import _update3, kalman_update_block, kalman_update_sum

    rng = np.random.default_rng(5)
    for n, bias, slow in ((6, -1, -1), (9, 6, -1), (3, -1, -1), (6, 3, -1), (12, 6, 9)):
        A = rng.normal(size=(n, n))
        P = A @ A.T + np.eye(n)
        x, z = rng.normal(size=n), rng.normal(size=3)
        B = rng.normal(size=(3, 3))
        R = B @ B.T + 0.1 * np.eye(3)
        if bias < 0:
            x_ref, P_ref = kalman_update_block(x, P, z, slice(0, 3), R)
        else:
            x_ref, P_ref = kalman_update_sum(x, P, z, slice(0, 3), slice(bias, bias + 3), R,
                                             slice(slow, slow + 3) if slow >= 0 else None)
        x2, P2 = x.copy(), P.copy()
        _update3(x2, P2, z, R, 0, bias, slow)
        np.testing.assert_allclose(x2, x_ref, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(P2, P_ref, rtol=1e-10, atol=1e-12)


def test_estimators_take_the_vehicles_drag_unless_the_parameters_set_one(flight):
    """``NoiseParams.drag_per_s`` None (the default) is the vehicle's k / m in every back-end;
    a value given is kept (0 is the paper's model)."""
    veh = replace(flight.vehicle, linear_drag_n_s_m=0.3)
    kappa = 0.3 / veh.mass_kg
    for make in (KFEstimator, FixedLagEstimator, BatchEstimator):
        assert make(veh, sf.synthetic_noise(drag_per_s=None)).noise.drag_per_s == pytest.approx(kappa)
        assert make(veh, sf.synthetic_noise(drag_per_s=0.0)).noise.drag_per_s == 0.0
    assert PaperKF(veh, sf.synthetic_noise(drag_per_s=None)).noise.drag == pytest.approx(kappa)
    assert PaperKF(flight.vehicle, sf.synthetic_noise(drag_per_s=None)).noise.drag == 0.0
