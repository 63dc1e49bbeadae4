"""Which way each propeller turns in the image, from the order of its events.

A blade edge sweeping the disk fires pixels in the order of their angle about the hub: seen
in the image, the edge angle is ``ψ(t) = ψ₀ + s ω t`` (mod ``2π/B``, ``B`` blades), with
``ω`` the rotor speed (known from the RPM estimate, unsigned) and ``s = ±1`` the sense of
rotation in the image. The events of one disk are therefore phase-coherent at harmonic ``B``
in the co-rotating frame of the right sense and incoherent in the other:

    S_s = Σ_i w_i · exp(i B (ψ_i − s ω t_i))                                       (S1)

summed over the disk's events (``ψ_i`` their angle about the hub after mapping the disk's
ellipse to a circle, ``t_i`` their time), once with ``w_i = 1`` and once with ``w_i = ±1``
by polarity (a blade's leading and trailing edges have opposite polarity and may cancel in
the plain sum). The coherent power ``C_s = |S_s|²``, both weightings added, normalised by ``2N`` for ``N``
events:

    c_s = (|S_s,plain|² + |S_s,polarity|²) / (2N)                                   (S2)

is about 1 for incoherent events (each ``|S|²/N`` is then exponentially distributed with
mean 1) and of order ``N`` for a blade-edge pattern: with a leading and a trailing edge
``Δ`` apart in angle, the two weightings give ``|1 + e^{iBΔ}|² + |1 − e^{iBΔ}|² = 4``
whatever the blade's width. The evidence for the sense ``+1`` over ``−1`` is taken as

    e = clip((c₊ − c₋) / 2, −e_max, e_max)                                         (S3)

nats: about ±1 for an incoherent disk (no contrast behind the blades, or an RPM estimate far
off), capped at ``e_max`` because neighbouring events are not independent (a clipped score,
not a calibrated likelihood ratio).

The sense in the image follows from the motor's spin about the body z axis (+1: counter-
clockwise seen from above) and the body z axis in the camera frame ``b_c``: a body-plane
rotation maps to the image with orientation ``sign(b_c,z)`` (the z component of
``R_camera_body[:, 0] × R_camera_body[:, 1]``), so

    s_image = spin · sign(b_c,z)                                                   (S4)

(the camera looking down on the target sees ``b_c,z < 0``: a counter-clockwise rotor turns
towards decreasing ``atan2(v, u)`` in pixel coordinates, whose y axis points down).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .geometry import nearest_centre


@numba.njit(cache=True)
def _coherence_kernel(t_us, x, y, p, t0_us, centres, inv_shape, gates2, omega, blades, rho_min, rho_max, stride):
    n_c = centres.shape[0]
    # per centre, sense (+1, −1) × weighting (plain, polarity) × (re, im)
    acc = np.zeros((n_c, 2, 2, 2))
    count = np.zeros(n_c, np.int64)
    # the phase's cosine and sine per centre at the last timestamp seen: events come in bursts
    # sharing a microsecond, and the same argument gives the same values
    last_t = np.full(n_c, -(2**63), np.int64)  # no timestamp yet
    last_c = np.zeros(n_c)
    last_s = np.zeros(n_c)
    for i in range(0, len(t_us), stride):
        xi = np.float64(x[i])
        yi = np.float64(y[i])
        k, best = nearest_centre(xi, yi, centres)
        if k < 0 or not (best < gates2[k]):
            continue
        dx = xi - centres[k, 0]
        dy = yi - centres[k, 1]
        qx = inv_shape[k, 0, 0] * dx + inv_shape[k, 0, 1] * dy
        qy = inv_shape[k, 1, 0] * dx + inv_shape[k, 1, 1] * dy
        rho = math.sqrt(qx * qx + qy * qy)
        if rho < rho_min or rho > rho_max:
            continue
        count[k] += 1
        # exp(i B ψ) as ((qx + i qy) / ρ)^B, no trigonometry
        ux = qx / rho
        uy = qy / rho
        zr = 1.0
        zi = 0.0
        for _ in range(blades):
            zr, zi = zr * ux - zi * uy, zr * uy + zi * ux
        if t_us[i] == last_t[k]:
            c = last_c[k]
            sn = last_s[k]
        else:
            ph = blades * omega[k] * (t_us[i] - t0_us) * 1e-6
            c = math.cos(ph)
            sn = math.sin(ph)
            last_t[k], last_c[k], last_s[k] = t_us[i], c, sn
        # sense +1: exp(iBψ) exp(−iBωt); sense −1: exp(iBψ) exp(+iBωt)
        pr = zr * c + zi * sn
        pi = zi * c - zr * sn
        mr = zr * c - zi * sn
        mi = zi * c + zr * sn
        w = 1.0 if p[i] else -1.0
        acc[k, 0, 0, 0] += pr
        acc[k, 0, 0, 1] += pi
        acc[k, 0, 1, 0] += w * pr
        acc[k, 0, 1, 1] += w * pi
        acc[k, 1, 0, 0] += mr
        acc[k, 1, 0, 1] += mi
        acc[k, 1, 1, 0] += w * mr
        acc[k, 1, 1, 1] += w * mi
    power = np.zeros((n_c, 2))
    for k in range(n_c):
        if count[k] == 0:
            continue
        for si in range(2):
            power[k, si] = (acc[k, si, 0, 0] ** 2 + acc[k, si, 0, 1] ** 2 + acc[k, si, 1, 0] ** 2
                            + acc[k, si, 1, 1] ** 2) / (2.0 * count[k])
    return power, count


def ellipse_whitening(semi_major: np.ndarray, semi_minor: np.ndarray, angle_rad: np.ndarray) -> np.ndarray:
    """(K, 2, 2) maps taking image offsets from a disk's centre to the unit circle:
    ``diag(1/a, 1/b) R(−α)`` for semi-axes ``a, b`` and major-axis angle ``α``. It has a
    positive determinant, so it keeps the image's sense of rotation."""
    a = np.asarray(semi_major, float)
    b = np.asarray(semi_minor, float)
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    M = np.empty((len(a), 2, 2))
    M[:, 0, 0], M[:, 0, 1] = c / a, s / a
    M[:, 1, 0], M[:, 1, 1] = -s / b, c / b
    return M


def rotation_sense_powers(
    events: np.ndarray,
    centres_px: np.ndarray,
    whitening: np.ndarray,
    omega_rad_s: np.ndarray,
    blades: int,
    gate_px: np.ndarray,
    rho_range: tuple[float, float] = (0.35, 1.1),
    max_events: int = 20_000,
) -> tuple[np.ndarray, np.ndarray]:
    """Normalised coherent powers ``(c₊, c₋)`` (S2) of each disk, shape (K, 2), and the number
    of events that entered.

    ``events`` (EVENT_DTYPE, time-sorted) are assigned to the nearest of ``centres_px`` (K, 2)
    within ``gate_px``; those whose whitened radius lies in ``rho_range`` (the blades' span,
    clear of the hub and the motor bell) enter (S1) with ``ω = omega_rad_s[k]``. Sense ``+1``
    turns towards increasing ``atan2(v − v₀, u − u₀)``. A disk with no finite ω or no events
    gets zero powers (no evidence either way). Of a chunk with more than ``max_events`` events
    every k-th enters (a blade pattern's power grows as N², far above the incoherent N, so a
    few thousand events per disk decide the sense).
    """
    centres = np.ascontiguousarray(centres_px, dtype=np.float64).reshape(-1, 2)
    omega = np.asarray(omega_rad_s, dtype=np.float64).reshape(-1)
    inv = np.ascontiguousarray(whitening, dtype=np.float64).reshape(-1, 2, 2)
    gates2 = np.asarray(gate_px, dtype=np.float64).reshape(-1) ** 2
    usable = (np.isfinite(omega) & np.all(np.isfinite(inv.reshape(len(inv), -1)), axis=1)
              & np.all(np.isfinite(centres), axis=1) & np.isfinite(gates2))
    if len(events) == 0 or len(centres) == 0:
        return np.zeros((len(centres), 2)), np.zeros(len(centres), np.int64)
    t0 = int(events["t"][0])
    return _coherence_kernel(events["t"], events["x"], events["y"], events["p"], t0,
                             np.where(usable[:, None], centres, 0.0), np.where(usable[:, None, None], inv, 0.0),
                             np.where(usable, gates2, 0.0), np.where(usable, omega, 0.0), int(blades),
                             float(rho_range[0]), float(rho_range[1]), max(1, -(-len(events) // max_events)))


def sense_evidence(powers: np.ndarray, cap_nats: float = 4.0) -> np.ndarray:
    """Evidence [nats] (S3) for sense +1 over −1 from the powers of :func:`rotation_sense_powers`."""
    powers = np.asarray(powers, float).reshape(-1, 2)
    return np.clip(0.5 * (powers[:, 0] - powers[:, 1]), -cap_nats, cap_nats)


def image_rotation_sense(spin_sign: np.ndarray, bz_camera: np.ndarray) -> np.ndarray:
    """Expected sense of rotation in the image (S4) of rotors spinning ``spin_sign`` (+1 ccw
    about body z) on a body whose z axis is ``bz_camera`` in the camera frame."""
    return np.asarray(spin_sign, float) * (1.0 if float(bz_camera[2]) >= 0 else -1.0)
