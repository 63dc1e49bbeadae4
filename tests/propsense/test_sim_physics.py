"""Physics of the simulated target: hover thrust balance, Newton's law in the ground truth, RPM range."""

import inspect

import numpy as np
import pytest

from propsense.frames import GRAVITY, quat_to_rotmat
from propsense.sim import SCENARIOS, build_flight, fly_scenario, rate_gains_from_physics, simulate
from propsense.sim.scenarios import Scenario
from propsense.sim.vehicle import x500

CALM = dict(turbulence_mps=0.0, mean_wind_mps=(0.0, 0.0, 0.0), torque_turbulence_nm=0.0)


def _calm(name: str) -> Scenario:
    base = SCENARIOS[name]
    return Scenario(f"{name}_calm", base.summary, base.path, base.observer, **CALM)


def test_hover_rpm_balances_weight():
    """In still air the settled hover satisfies m g = c_f Σ Ω² (paper, T = c_f Σ Ω_i²)."""
    params = x500()
    flight = build_flight(_calm("hover_gusts"), duration_s=3.0, seed=1, resolution=(64, 36), noise="none")
    tr = flight.trajectory
    late = tr.t_s > 2.0
    thrust = params.thrust_coefficient * (tr.omega[late] ** 2).sum(axis=1)
    weight = params.mass_kg * GRAVITY
    assert np.allclose(thrust, weight, rtol=1e-4)
    rpm = tr.rpm[late]
    hover_rpm = params.hover_omega * 60 / (2 * np.pi)
    assert np.allclose(rpm, hover_rpm, rtol=1e-3)
    # and it is the paper's range: blade passage 143-197 Hz for 2 blades
    assert 143.0 < params.blades * hover_rpm / 60 < 197.0


def test_ground_truth_obeys_newton_with_rotor_thrust():
    """Finite-difference acceleration of gt = R e3 c_f ΣΩ²/m + g − k_d v/m (no wind): the RPMs are what the motion needs."""
    params = x500()
    flight = build_flight(_calm("validation"), duration_s=8.0, seed=2, resolution=(64, 36), noise="none")
    tr = flight.trajectory
    dt = tr.dt_s
    a_fd = (tr.v[2:] - tr.v[:-2]) / (2 * dt)
    R = quat_to_rotmat(tr.q_xyzw[1:-1])
    T = params.thrust_coefficient * (tr.omega[1:-1] ** 2).sum(axis=1)
    a_model = R[:, :, 2] * (T / params.mass_kg)[:, None] + np.array([0, 0, -GRAVITY]) \
        - params.drag_linear * tr.v[1:-1] / params.mass_kg
    assert np.abs(a_model - a_fd).max() < 0.02
    # the manoeuvre really accelerates the target, and the motors really change speed
    assert np.abs(a_fd).max() > 1.0
    assert np.ptp(tr.rpm[tr.t_s > 2.0], axis=0).min() > 200.0


DEFAULT_DURATION_S = inspect.signature(simulate).parameters["duration_s"].default


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_blade_passage_stays_in_papers_range_over_the_default_flight(name):
    """Blade passage B·Ω/2π of every motor within the paper's 143–197 Hz over a whole default-length flight.

    Dynamics only (no rendering), 'paper' wind, two seeds: the manoeuvres' RPM transients
    included, the extremes must stay inside the range the paper flew.
    """
    assert DEFAULT_DURATION_S >= 20.0
    for seed in (0, 1):
        tr = fly_scenario(name, duration_s=DEFAULT_DURATION_S, seed=seed, noise="paper")
        bp = tr.omega / (2 * np.pi) * (SCENARIOS[name].vehicle or x500)().blades
        assert 143.0 <= bp.min() and bp.max() <= 197.0, (name, seed, bp.min(), bp.max())
        assert np.ptp(bp) > 3.0  # not constant: transients of the manoeuvre or the gusts


def test_rate_gains_signs_follow_flu_physics():
    """More thrust on the right (y < 0) raises the right side: ω_x < 0; more in front raises the nose: ω_y < 0."""
    k_roll, k_pitch = rate_gains_from_physics(x500())
    assert k_roll < 0 and k_pitch < 0
    p = x500()
    A = p.allocation_matrix()
    d = np.zeros(4)
    right = [i for i, pos in enumerate(p.motor_positions) if pos[1] < 0]
    d[right] = 1.0
    assert A[1] @ d < 0  # roll torque of a right-side surplus
    front = [i for i, pos in enumerate(p.motor_positions) if pos[0] > 0]
    d[:] = 0
    d[front] = 1.0
    assert A[2] @ d < 0  # pitch torque of a front surplus
