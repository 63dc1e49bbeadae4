"""Occlusion of a propeller disk by the target's body, seen through an oblique camera."""

import numpy as np

from propsense.sim import SCENARIOS, build_flight
from propsense.sim.scenarios import OBSERVER_ALTITUDE_M, Scenario
from propsense.sim.vehicle import x500, x500_with_payload

RES = (960, 540)
CALM = dict(turbulence_mps=0.0, mean_wind_mps=(0.0, 0.0, 0.0), torque_turbulence_nm=0.0)
DURATION_S = 0.12


def _held(t):
    """Hold the body_occlusion geometry: 3.9 m ahead, 3 m below, yawed so motor 1 is behind the body."""
    p = np.tile([3.9, 0.0, OBSERVER_ALTITUDE_M - 3.0], (len(t), 1))
    return p, np.full_like(t, np.deg2rad(45.0))


def _flight(vehicle):
    sc = Scenario("occlusion_probe", "", _held, SCENARIOS["body_occlusion"].observer, camera_pitch_deg=45.0,
                  vehicle=vehicle, **CALM)
    return build_flight(sc, duration_s=DURATION_S, seed=2, resolution=RES, noise="none", observer_still=True)


def _disk_pixels(flight, t_s, motor):
    """Pixels whose ray meets rotor ``motor``'s disk (outside the bell), and whether the payload box lies in front.

    An independent ray cast in the body frame: the rotor plane z = rotor_z, and the slab test
    of the payload box [-hx, hx] x [-hy, hy] x [0, top_z] of ``x500_with_payload``.
    """
    r = flight.renderer
    R_wc, o_wc = r.camera_pose([t_s])
    R_wb, p_wb = r.target_pose([t_s])
    R_bc = R_wb[0].T @ R_wc[0]
    o = R_wb[0].T @ (o_wc[0] - p_wb[0])
    rays = r.rays.reshape(-1, 2).astype(float)
    d = np.column_stack([rays, np.ones(len(rays))]) @ R_bc.T
    g = x500_with_payload().geometry
    params = flight.params
    lam = (g.rotor_z - o[2]) / d[:, 2]
    hit = o[None, :2] + lam[:, None] * d[:, :2]
    rho = np.linalg.norm(hit - np.asarray(params.motor_positions)[motor, :2], axis=1)
    in_disk = (lam > 0) & (rho > g.motor_radius + 0.01) & (rho < params.propeller_radius_m - 0.01)
    lo = np.full(len(d), 0.0)
    hi = np.full(len(d), np.inf)
    for axis, half in ((0, g.top_half_x), (1, g.top_half_y)):
        t1 = (-half - o[axis]) / d[:, axis]
        t2 = (half - o[axis]) / d[:, axis]
        lo, hi = np.maximum(lo, np.minimum(t1, t2)), np.minimum(hi, np.maximum(t1, t2))
    t1, t2 = (g.top_z - o[2]) / d[:, 2], -o[2] / d[:, 2]
    lo, hi = np.maximum(lo, np.minimum(t1, t2)), np.minimum(hi, np.maximum(t1, t2))
    behind_box = (hi > lo) & (lo < lam)
    W = r.cam.width
    return in_disk, behind_box, W


def test_payload_box_hides_the_blade_events_of_the_disk_behind_it():
    counts = {}
    for name, vehicle in (("payload", x500_with_payload), ("plain", x500)):
        flight = _flight(vehicle)
        ev = np.concatenate(list(flight.renderer.stream(int(DURATION_S * 1e6))))
        counts[name] = np.bincount(ev["y"].astype(np.int64) * RES[0] + ev["x"], minlength=RES[0] * RES[1])
    in_disk, behind_box, _ = _disk_pixels(flight, DURATION_S / 2, motor=0)
    hidden = in_disk & behind_box
    visible = in_disk & ~behind_box
    # the geometry really puts a sizeable part of motor 1's disk behind the box, not all of it
    assert hidden.sum() > 60 and visible.sum() > 2 * hidden.sum(), (hidden.sum(), visible.sum())
    # at 162 Hz blade passage, 0.12 s is about 19 passages: an unoccluded disk pixel fires on most of them
    for name in ("payload", "plain"):
        assert np.median(counts[name][visible]) >= 10, name
    assert np.median(counts["plain"][hidden]) >= 10
    # behind the box: no blade events at all (the box is still, uniform and the observer still)
    assert counts["payload"][hidden].sum() == 0, counts["payload"][hidden].sum()
