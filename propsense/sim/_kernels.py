"""numba kernels of the event renderer (hot loops over pixels).

Pixel model (per pixel ``idx``): ``lprev`` the log intensity at the last processed instant,
``lref`` the reference level of the contrast detector, ``con``/``coff`` its ON/OFF
thresholds, ``tlast`` the time of its last event (refractory period). Between two instants
the log intensity is taken as linear in time (a segment); every threshold crossing inside a
segment is an event at the interpolated instant. Times are float µs.

Kernels append to the block's output buffers from entry ``n0`` and return
``(n_events, next_row)`` (``n_events`` counts from the buffer's start): they stop before a
row when the buffer has less than ``margin`` free entries; the caller grows the buffer and
calls again from ``next_row``. ``finish_block`` then adds the latency jitter, rounds to
integer µs and sorts the block straight into the output records.

The per-edge helpers (``segment``, ``phase_at``, ``time_at_phase``, ``texture``) are closures
inside each kernel, capturing the arrays they read and write. A module-level helper taking
array arguments, inlined or not, costs a reference-count increment and decrement per array
per call (measured: about 70 ns per call with four output arrays against 7 ns for the
closure), which made the blade-edge loop about 3x slower than its arithmetic.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numba.cpython.unsafe.numbers import leading_zeros

# Reassociation, contraction and reciprocals, but no finite-math assumption (no kernel relies on
# NaN or inf, yet a wrong one would be silent). With them and numpy's error model (no zero
# check before each division) the kernels run about 20 % faster; the events are the same
# physics, though not the same bits as the strict IEEE build.
_FAST = {"nsz", "arcp", "contract", "afn", "reassoc"}


@numba.njit(cache=True, fastmath=_FAST, error_model="numpy")
def ground_kernel(ray_x, ray_y, Rwc, owc, tex, inv_texel, mx0, mx1, my0, my1, ta, tb, lprev, lref, con, coff,
                  tlast, refr, emit, out_t, out_x, out_y, out_p, n0, start_row, margin):
    """The ground seen at ``tb`` by every pixel outside the rectangle [mx0, mx1) x [my0, my1).

    ``ray_x``, ``ray_y`` (H, W) are the pixels' normalised ray coordinates; ``tex`` is the
    ground tile padded by one wrapped row and column (``padded_tile``), so a texel's right
    and lower neighbours need no wrap. The camera pose (R_world_camera, camera origin in
    world) is that at ``tb``; the intensity is interpolated linearly from the pixel's previous
    sample, taken at the previous pass ``ta`` (for a pixel the target just uncovered, at the
    end of the previous block). Each row is sampled in two branch-free loops: the ray-ground
    intersection (which the compiler vectorises, 16 lanes) and the bilinear texel reads
    (scalar loads: the compiler does not emit gathers for this CPU), then a third lists the
    pixels past a threshold; only those do event work. With ``emit`` false no event is
    produced. Splitting the sampling into the two loops with separate ray planes made it
    about 5x faster than one loop over the interleaved (H, W, 2) rays.
    """
    H = ray_x.shape[0]
    W = ray_x.shape[1]
    cap = out_t.shape[0]
    n = n0
    f32 = np.float32
    # single precision: 16 lanes per vector; 1e-7 of 30 m is far below a texel
    r00, r01, r02 = f32(Rwc[0, 0]), f32(Rwc[0, 1]), f32(Rwc[0, 2])
    r10, r11, r12 = f32(Rwc[1, 0]), f32(Rwc[1, 1]), f32(Rwc[1, 2])
    r20, r21, r22 = f32(Rwc[2, 0]), f32(Rwc[2, 1]), f32(Rwc[2, 2])
    ox, oy, oz = f32(owc[0]), f32(owc[1]), f32(owc[2])
    itx = f32(inv_texel)
    stride = np.int32(tex.shape[1])
    m = np.int32(tex.shape[0] - 2)  # the unpadded size minus one (a power of two minus one)
    texf = tex.ravel()
    lim = f32(-1e-6)
    Lrow = np.empty(W, np.float32)
    frac_u = np.empty(W, np.float32)
    frac_v = np.empty(W, np.float32)
    corner = np.empty(W, np.uint32)
    fire = np.empty(W, np.int64)
    fire_prev = np.empty(W, np.float32)

    def segment(x, y, ta, la, tb, lb, ref, c_on, c_off, tl, n):
        """Events of the linear log-intensity change la→lb over [ta, tb] (ideal DVS + refractory).

        The pixel's state (reference level ``ref``, last event time ``tl``) is passed and
        returned by value: the caller keeps it in locals and stores it once.
        Returns (n, reference level, last event time).
        """
        if lb > la:
            lev = ref + c_on
            if lb < lev:
                return n, ref, tl
            inv = (tb - ta) / (lb - la)
            while lb >= lev:
                te = ta + max(lev - la, 0.0) * inv
                if te - tl >= refr:
                    out_t[n] = te
                    out_x[n] = x
                    out_y[n] = y
                    out_p[n] = 1
                    n += 1
                    tl = te
                ref = lev
                lev = ref + c_on
        elif lb < la:
            lev = ref - c_off
            if lb > lev:
                return n, ref, tl
            inv = (tb - ta) / (la - lb)
            while lb <= lev:
                te = ta + max(la - lev, 0.0) * inv
                if te - tl >= refr:
                    out_t[n] = te
                    out_x[n] = x
                    out_y[n] = y
                    out_p[n] = 0
                    n += 1
                    tl = te
                ref = lev
                lev = ref - c_off
        return n, ref, tl
    for y in range(start_row, H):
        if n > cap - margin:
            return n, y
        for x in range(W):
            xn = ray_x[y, x]
            yn = ray_y[y, x]
            dz = min(r20 * xn + r21 * yn + r22, lim)
            lam = -oz / dz
            u = (ox + lam * (r00 * xn + r01 * yn + r02)) * itx
            v = (oy + lam * (r10 * xn + r11 * yn + r12)) * itx
            fu = np.floor(u)
            fv = np.floor(v)
            frac_u[x] = u - fu
            frac_v[x] = v - fv
            corner[x] = np.uint32((np.int32(fv) & m) * stride + (np.int32(fu) & m))
        for x in range(W):
            k = corner[x]
            au = frac_u[x]
            av = frac_v[x]
            Lrow[x] = ((f32(1) - au) * ((f32(1) - av) * texf[k] + av * texf[k + stride])
                       + au * ((f32(1) - av) * texf[k + 1] + av * texf[k + stride + 1]))
        base = y * W
        # the row outside the target's rectangle: one span, or the two beside the rectangle
        a0, b0, a1, b1 = 0, W, W, W
        if y >= my0 and y < my1:
            a0, b0, a1, b1 = 0, max(0, min(mx0, W)), max(0, min(mx1, W)), W
        for a, b in ((a0, b0), (a1, b1)):
            if emit:
                # the pixels past a threshold, listed (with their previous level) by a branch-free
                # compaction that also stores the new levels: no mispredicted branch per pixel
                fired = 0
                for x in range(a, b):
                    idx = base + x
                    d = Lrow[x] - lref[idx]
                    f = (d >= con[idx]) | (-d >= coff[idx])
                    fire[fired] = x
                    fire_prev[fired] = lprev[idx]
                    fired += f
                    lprev[idx] = Lrow[x]
                for q in range(fired):
                    x = fire[q]
                    idx = base + x
                    n, r_new, tl_new = segment(x, y, ta, fire_prev[q], tb, Lrow[x], lref[idx], con[idx],
                                               coff[idx], tlast[idx], n)
                    lref[idx] = r_new
                    tlast[idx] = tl_new
            else:
                for x in range(a, b):
                    lprev[base + x] = Lrow[x]
    return n, H


def padded_tile(tex: np.ndarray) -> np.ndarray:
    """The (N, N) ground tile with its first row and column repeated after the last: (N+1, N+1)."""
    N = tex.shape[0]
    out = np.empty((N + 1, N + 1), np.float32)
    out[:N, :N] = tex
    out[N, :N] = tex[0]
    out[:, N] = out[:, 0]
    return out


# atan(a) = a·P(a²) on [0, 1]: a degree-9 polynomial in a² fitted to near-minimax (weighted least
# squares on Chebyshev nodes); largest error 9e-10 rad (1e-10 m at a rotor's rim, a blade-edge
# time shift of 2e-12 s), where libm's atan2 costs about twice as much in the ray cast.
_ATAN_POLY = (0.9999999805617396, -0.3333318038179318, 0.19996436866934006, -0.14247222949611263,
              0.10878010624223365, -0.08213762553327608, 0.055028103197580044, -0.028490769903878818,
              0.009567333788304058, -0.0015093012044458537)


@numba.njit(cache=True, inline="always", fastmath=_FAST, error_model="numpy")
def fast_atan2(y, x):
    """atan2(y, x) in (−π, π] to 9e-10 rad (``_ATAN_POLY``); 0 at the origin."""
    ax = abs(x)
    ay = abs(y)
    hi = max(ax, ay)
    if hi == 0.0:
        return 0.0
    a = min(ax, ay) / hi
    a2 = a * a
    c = _ATAN_POLY
    # Estrin's scheme: four independent chains instead of one long Horner chain
    a4 = a2 * a2
    a8 = a4 * a4
    q0 = c[0] + c[1] * a2
    q1 = c[2] + c[3] * a2
    q2 = c[4] + c[5] * a2
    q3 = c[6] + c[7] * a2
    q4 = c[8] + c[9] * a2
    r = a * ((q0 + q1 * a4) + a8 * ((q2 + q3 * a4) + a8 * q4))
    if ay > ax:
        r = 0.5 * math.pi - r
    if x < 0.0:
        r = math.pi - r
    return -r if y < 0.0 else r


@numba.njit(cache=True, inline="always", fastmath=_FAST, error_model="numpy")
def _coverage(u, psi, P, ho, hi, cmax):
    d = u - psi
    d -= P * math.floor(d / P + 0.5)
    d = abs(d)
    if d <= hi:
        return cmax
    if d < ho:
        return cmax * (ho - d) / (ho - hi)
    return 0.0


@numba.njit(cache=True, fastmath=_FAST, error_model="numpy")
def target_kernel(rays, bx0, bx1, by0, by1, t_sub, sub_boxes, Rbc, obc, Rwc, owc,
                  hubs, spins, geo, phase, om, inv_du, dt_us, blur_px, inv_f, tex, inv_texel,
                  lprev, lref, con, coff, tlast, refr, emit, out_t, out_x, out_y, out_p, n0, start_row, margin):
    """Pixels of the target's bounding box [bx0, bx1) x [by0, by1), over sub-slices ``t_sub``.

    ``sub_boxes[k]`` = (x0, x1, y0, y1, bx0, bx1, by0, by1): (x0, x1, y0, y1) bounds the target at
    the end of sub-slice k (a pixel outside it sees only the ground then, and skips the ray
    tracing through the target), (bx0, bx1, by0, by1) the body box alone (a pixel outside it
    skips the box's slab test). Both rectangles carry a margin of several pixels.

    For each sub-slice end the pixel's ray is traced through the target (the solid body box
    from the plate up to ``top_z``, the rotor plane with motor bells, arms and centre plate at
    z = 0) down to the ground, nearest surface first: seen obliquely, the box hides the part
    of a disk behind it (no blade events there) and is the background of a disk in front. A pixel
    inside a rotor disk sees the blades pass: each blade covers the angular interval
    w(ρ) = chord(ρ)/ρ around its angle, blurred by the pixel footprint (a trapezoidal
    coverage in the spin phase u = ∫Ω dt). The blade edges are placed at the phases where the
    coverage changes and their instants found by inverting u(t), so the events carry the
    rotor's true rate at every instant. Intensities mix linearly (blade over background).

    ``tex`` is the padded ground tile (``padded_tile``).
    ``geo`` = [rotor_z, R_prop, r_motor, blades, chord_root, chord_tip, blade_root, top_hx,
    top_hy, top_z, plate_half, arm_hw, log_top, log_plate, log_arm, log_motor, log_blade].
    """
    W = rays.shape[1]
    cap = out_t.shape[0]
    K = t_sub.shape[0] - 1
    rotor_z, R_prop, r_motor, blades = geo[0], geo[1], geo[2], geo[3]
    chord_root, chord_tip, blade_root = geo[4], geo[5], geo[6]
    top_hx, top_hy, top_z, plate_half, arm_hw = geo[7], geo[8], geo[9], geo[10], geo[11]
    log_top, log_plate, log_arm, log_motor, log_blade = geo[12], geo[13], geo[14], geo[15], geo[16]
    P = 2.0 * math.pi / blades
    # reciprocals hoisted out of the pixel loops (divisions are the slow part of the ray cast)
    inv_dt = 1.0 / dt_us
    inv_P = 1.0 / P
    inv_span = 1.0 / (R_prop - blade_root)
    inv_hub2 = np.empty(hubs.shape[0])
    hub_max = 0.0
    for i in range(hubs.shape[0]):
        h2 = hubs[i, 0] * hubs[i, 0] + hubs[i, 1] * hubs[i, 1]
        inv_hub2[i] = 1.0 / h2
        hub_max = max(hub_max, math.sqrt(h2))
    disk_reach2 = (hub_max + R_prop) ** 2  # no disk point lies farther from the body axis
    arm_reach2 = (hub_max + arm_hw) ** 2  # nor any arm point
    I_blade = math.exp(log_blade)
    R2 = R_prop * R_prop
    rm2 = r_motor * r_motor

    def segment(x, y, ta, la, tb, lb, ref, c_on, c_off, tl, n):
        """Events of the linear log-intensity change la→lb over [ta, tb] (ideal DVS + refractory).

        The pixel's state (reference level ``ref``, last event time ``tl``) is passed and
        returned by value: the caller keeps it in locals and stores it once.
        Returns (n, reference level, last event time).
        """
        if lb > la:
            lev = ref + c_on
            if lb < lev:
                return n, ref, tl
            inv = (tb - ta) / (lb - la)
            while lb >= lev:
                te = ta + max(lev - la, 0.0) * inv
                if te - tl >= refr:
                    out_t[n] = te
                    out_x[n] = x
                    out_y[n] = y
                    out_p[n] = 1
                    n += 1
                    tl = te
                ref = lev
                lev = ref + c_on
        elif lb < la:
            lev = ref - c_off
            if lb > lev:
                return n, ref, tl
            inv = (tb - ta) / (la - lb)
            while lb <= lev:
                te = ta + max(la - lev, 0.0) * inv
                if te - tl >= refr:
                    out_t[n] = te
                    out_x[n] = x
                    out_y[n] = y
                    out_p[n] = 0
                    n += 1
                    tl = te
                ref = lev
                lev = ref - c_off
        return n, ref, tl

    def phase_at(i, t):
        """Spin phase of rotor i at t [µs]: Ω linear between physics samples (om in rad/µs)."""
        N = phase.shape[0]
        j = int(t * inv_dt)
        if j > N - 2:
            j = N - 2
        if j < 0:
            j = 0
        tau = t - j * dt_us
        a = (om[j + 1, i] - om[j, i]) * inv_dt
        return phase[j, i] + om[j, i] * tau + 0.5 * a * tau * tau

    def time_at_phase(i, U, j):
        """The instant rotor i reaches phase U, searching forward from physics sample j.

        Linear in phase between physics samples: u is quadratic in t over a 1 ms step, and the
        chord's error, α dt²/8 (0.25 mrad at 2000 rad/s²), is well under a microsecond.
        """
        N = phase.shape[0]
        while j < N - 2 and phase[j + 1, i] < U:
            j += 1
        return j * dt_us + (U - phase[j, i]) * inv_du[j, i], j

    tex_stride = tex.shape[1]
    tex_mask = tex.shape[0] - 2  # the padded tile: the unpadded size minus one
    texf = tex.ravel()

    def texture(gx, gy):
        """Bilinear, wrap-around sample of the (padded) ground tile at world (gx, gy) [m]."""
        u = gx * inv_texel
        v = gy * inv_texel
        fu = math.floor(u)
        fv = math.floor(v)
        au = u - fu
        av = v - fv
        k = (int(fv) & tex_mask) * tex_stride + (int(fu) & tex_mask)
        return ((1 - au) * (1 - av) * texf[k] + au * (1 - av) * texf[k + 1]
                + (1 - au) * av * texf[k + tex_stride] + au * av * texf[k + tex_stride + 1])

    def ground_at(k, xn, yn):
        """Log intensity of the ground along ray (xn, yn) in sub-slice k's camera pose (0 above the horizon)."""
        dz = Rwc[k, 2, 0] * xn + Rwc[k, 2, 1] * yn + Rwc[k, 2, 2]
        if dz < -1e-6:
            lam = -owc[k, 2] / dz
            gx = owc[k, 0] + lam * (Rwc[k, 0, 0] * xn + Rwc[k, 0, 1] * yn + Rwc[k, 0, 2])
            gy = owc[k, 1] + lam * (Rwc[k, 1, 0] * xn + Rwc[k, 1, 1] * yn + Rwc[k, 1, 2])
            return texture(gx, gy)
        return 0.0

    # every pixel's sub-slice k starts at t_sub[k] and ends at t_sub[k + 1]: the rotors' phases
    # there are the same for all pixels
    sub_phase = np.empty((K + 1, hubs.shape[0]))
    for k in range(K + 1):
        for i in range(hubs.shape[0]):
            sub_phase[k, i] = phase_at(i, t_sub[k])

    n = n0
    for y in range(max(start_row, by0), by1):
        if n > cap - margin:
            return n, y
        for x in range(bx0, bx1):
            idx = y * W + x
            # the pixel's detector state lives in registers while its sub-slices are processed
            ref_px = lref[idx]
            tl_px = tlast[idx]
            con_px = con[idx]
            coff_px = coff[idx]
            xn = rays[y, x, 0]
            yn = rays[y, x, 1]
            t_cur = t_sub[0]
            L_cur = lprev[idx]
            prev_rotor = -1
            prev_phi = 0.0
            ground_end = -1  # the last sub-slice of a pending run that sees only the ground
            prev_ground = False  # the previous sub-slice saw only the ground (unknown at the first)
            for k in range(K):
                tb = t_sub[k + 1]
                rotor = -1
                Ls = 0.0
                body = False
                rho = 0.0
                phi = 0.0
                depth = 1.0
                near = (x >= sub_boxes[k, 0] and x < sub_boxes[k, 1] and y >= sub_boxes[k, 2]
                        and y < sub_boxes[k, 3])
                dbz = 0.0
                if near:
                    dbx = Rbc[k, 0, 0] * xn + Rbc[k, 0, 1] * yn + Rbc[k, 0, 2]
                    dby = Rbc[k, 1, 0] * xn + Rbc[k, 1, 1] * yn + Rbc[k, 1, 2]
                    dbz = Rbc[k, 2, 0] * xn + Rbc[k, 2, 1] * yn + Rbc[k, 2, 2]
                    ox, oy, oz = obc[k, 0], obc[k, 1], obc[k, 2]
                if near and dbz < -1e-9:
                    # the body box (battery and electronics, on the plate) is solid: the slab test
                    # gives where the ray enters and leaves [-top_hx, top_hx] x [-top_hy, top_hy] x
                    # [0, top_z]. Seen obliquely it hides what lies behind it, blades included.
                    # (only for pixels inside the box's own image rectangle, a small part of the target's)
                    inv_dz = 1.0 / dbz
                    box = False
                    box_lo = 0.0
                    if (x >= sub_boxes[k, 4] and x < sub_boxes[k, 5] and y >= sub_boxes[k, 6]
                            and y < sub_boxes[k, 7]):
                        box_lo = (top_z - oz) * inv_dz
                        box_hi = -oz * inv_dz
                        if abs(dbx) > 1e-12:
                            inv_d = 1.0 / dbx
                            t1 = (-top_hx - ox) * inv_d
                            t2 = (top_hx - ox) * inv_d
                            box_lo = max(box_lo, min(t1, t2))
                            box_hi = min(box_hi, max(t1, t2))
                        elif abs(ox) >= top_hx:
                            box_hi = -1.0
                        if abs(dby) > 1e-12:
                            inv_d = 1.0 / dby
                            t1 = (-top_hy - oy) * inv_d
                            t2 = (top_hy - oy) * inv_d
                            box_lo = max(box_lo, min(t1, t2))
                            box_hi = min(box_hi, max(t1, t2))
                        elif abs(oy) >= top_hy:
                            box_hi = -1.0
                        box = box_hi > box_lo and box_lo > 0.0
                    lam = (rotor_z - oz) * inv_dz
                    if box and box_lo < lam:
                        # the box stands between the camera and the rotor plane
                        Ls = log_top
                        body = True
                    if not body:
                        if lam > 0.0:
                            px = ox + lam * dbx
                            py = oy + lam * dby
                            # most rays of the box pass beside every disk: one circle test first
                            n_hubs = hubs.shape[0] if px * px + py * py < disk_reach2 else 0
                            for i in range(n_hubs):
                                ddx = px - hubs[i, 0]
                                ddy = py - hubs[i, 1]
                                r2 = ddx * ddx + ddy * ddy
                                if r2 < R2:
                                    if r2 < rm2:
                                        Ls = log_motor
                                        body = True
                                    else:
                                        rotor = i
                                        rho = math.sqrt(r2)
                                        phi = fast_atan2(ddy, ddx)
                                        depth = lam
                                    break
                    if not body and box:
                        # the box behind the rotor plane: what a disk pixel's blades pass over
                        Ls = log_top
                        body = True
                    if not body:
                        lam = -oz * inv_dz
                        if lam > 0.0:
                            px = ox + lam * dbx
                            py = oy + lam * dby
                            if abs(px) < plate_half and abs(py) < plate_half:
                                Ls = log_plate
                                body = True
                            else:
                                n_hubs = hubs.shape[0] if px * px + py * py < arm_reach2 else 0
                                for i in range(n_hubs):
                                    hx, hy = hubs[i, 0], hubs[i, 1]
                                    s = (px * hx + py * hy) * inv_hub2[i]
                                    if s > 0.0 and s < 1.0:
                                        ex = px - s * hx
                                        ey = py - s * hy
                                        if ex * ex + ey * ey < arm_hw * arm_hw:
                                            Ls = log_arm
                                            body = True
                                            break
                if not body and rotor < 0:
                    if prev_ground:
                        # the ground again: extend the pending ground run to this sub-slice's end
                        ground_end = k
                    else:
                        # the block's first sub-slice, or the pixel just left the target: this
                        # sub-slice's ramp is the transition to the ground, rendered on its own
                        L_g = ground_at(k, xn, yn)
                        if emit:
                            n, ref_px, tl_px = segment(x, y, t_cur, L_cur, tb, L_g, ref_px, con_px, coff_px, tl_px,
                                                       n)
                        L_cur = L_g
                        t_cur = tb
                        prev_ground = True
                    prev_rotor = -1
                    continue
                prev_ground = False
                if ground_end >= 0:
                    # the run of ground-only sub-slices before this one as one linear segment
                    t_g = t_sub[ground_end + 1]
                    L_g = ground_at(ground_end, xn, yn)
                    if emit:
                        n, ref_px, tl_px = segment(x, y, t_cur, L_cur, t_g, L_g, ref_px, con_px, coff_px, tl_px, n)
                    L_cur = L_g
                    t_cur = t_g
                    ground_end = -1
                if not body:
                    Ls = ground_at(k, xn, yn)  # behind the blades
                if rotor < 0:
                    if emit:
                        n, ref_px, tl_px = segment(x, y, t_cur, L_cur, tb, Ls, ref_px, con_px, coff_px, tl_px, n)
                    L_cur = Ls
                    t_cur = tb
                    prev_rotor = -1
                    continue
                # the pixel's angle drifts as the target moves: use the slice's middle
                phi_end = phi
                if prev_rotor == rotor:
                    dphi = phi - prev_phi
                    dphi -= 2.0 * math.pi * math.floor(dphi / (2.0 * math.pi) + 0.5)
                    phi = prev_phi + 0.5 * dphi
                prev_rotor = rotor
                prev_phi = phi_end
                # a pixel of rotor `rotor`: blade coverage as a trapezoid in spin phase
                inv_rho = 1.0 / rho
                frac = (rho - blade_root) * inv_span
                if frac < 0.0:
                    frac = 0.0
                chord = chord_root + (chord_tip - chord_root) * frac
                w = chord * inv_rho
                b = blur_px * depth * inv_f * inv_rho
                ho = 0.5 * (w + b)
                if ho > 0.45 * P:
                    ho = 0.45 * P
                hi = 0.5 * abs(w - b)
                if hi > ho - 1e-6:
                    hi = ho - 1e-6
                cmax = w / b if w < b else 1.0
                psi = spins[rotor] * phi
                # intensities mix linearly; a blade wider than the blur covers the pixel whole
                # (cmax = 1), so its peak level is the blade's own and needs no exp/log
                I_bg = math.exp(Ls) if cmax < 1.0 else 0.0
                L_peak = math.log((1.0 - cmax) * I_bg + cmax * I_blade) if cmax < 1.0 else log_blade
                u0 = sub_phase[k, rotor]  # t_cur is t_sub[k] here
                u1 = sub_phase[k + 1, rotor]
                # exact shortcut: if every level this slice visits stays strictly between the
                # pixel's two thresholds, no blade edge can fire it (a low-contrast pixel)
                lo = min(L_cur, min(Ls, L_peak))
                hi_l = max(L_cur, max(Ls, L_peak))
                quiet = lo > ref_px - coff_px and hi_l < ref_px + con_px
                if emit and u1 > u0 and not quiet:
                    j = int(t_cur * inv_dt)
                    if j < 0:
                        j = 0
                    nn = math.floor((u0 - psi - ho) * inv_P)
                    done = False
                    while not done:
                        c = psi + nn * P
                        if c - ho > u1:
                            break
                        if c - ho > u0 and c + ho <= u1:
                            # the whole passage lies in this slice: ramp down to the blade and
                            # back up (the plateau between changes nothing)
                            t0, j = time_at_phase(rotor, c - ho, j)
                            t1, j = time_at_phase(rotor, c - hi, j)
                            t2, j = time_at_phase(rotor, c + hi, j)
                            t3, j = time_at_phase(rotor, c + ho, j)
                            t0 = max(t0, t_cur)
                            t1 = max(t1, t0)
                            t2 = max(t2, t1)
                            t3 = min(max(t3, t2), tb)
                            if L_cur != Ls:
                                n, ref_px, tl_px = segment(x, y, t_cur, L_cur, t0, Ls, ref_px, con_px, coff_px, tl_px,
                                                           n)
                            n, ref_px, tl_px = segment(x, y, t0, Ls, t1, L_peak, ref_px, con_px, coff_px, tl_px, n)
                            n, ref_px, tl_px = segment(x, y, t2, L_peak, t3, Ls, ref_px, con_px, coff_px, tl_px, n)
                            t_cur = t3
                            L_cur = Ls
                            nn += 1
                            continue
                        for q in range(4):
                            if q == 0:
                                U = c - ho
                                cov = 0.0
                            elif q == 1:
                                U = c - hi
                                cov = cmax
                            elif q == 2:
                                U = c + hi
                                cov = cmax
                            else:
                                U = c + ho
                                cov = 0.0
                            if U <= u0:
                                continue
                            if U > u1:
                                done = True
                                break
                            t_b, j = time_at_phase(rotor, U, j)
                            if t_b < t_cur:
                                t_b = t_cur
                            if t_b > tb:
                                t_b = tb
                            L_b = L_peak if cov > 0.0 else Ls
                            if L_b != L_cur:
                                n, ref_px, tl_px = segment(x, y, t_cur, L_cur, t_b, L_b, ref_px, con_px, coff_px,
                                                           tl_px, n)
                            t_cur = t_b
                            L_cur = L_b
                        nn += 1
                cov = _coverage(u1, psi, P, ho, hi, cmax)
                if cov <= 0.0:
                    L_end = Ls
                elif cov >= 1.0:
                    L_end = log_blade
                else:
                    L_end = math.log((1.0 - cov) * math.exp(Ls) + cov * I_blade)
                if emit:
                    n, ref_px, tl_px = segment(x, y, t_cur, L_cur, tb, L_end, ref_px, con_px, coff_px, tl_px, n)
                L_cur = L_end
                t_cur = tb
            if ground_end >= 0:
                t_g = t_sub[ground_end + 1]
                L_g = ground_at(ground_end, xn, yn)
                if emit:
                    n, ref_px, tl_px = segment(x, y, t_cur, L_cur, t_g, L_g, ref_px, con_px, coff_px, tl_px, n)
                L_cur = L_g
            lprev[idx] = L_cur
            lref[idx] = ref_px
            tlast[idx] = tl_px
    return n, by1


# log2(f) on [1, 2) as a degree-8 polynomial in (f − 1.5) (Chebyshev fit; 5e-8 in exact arithmetic,
# 1e-6 absolute on the latency once evaluated in single precision)
_LOG2_POLY = (0.5849624944953493, 0.9617959716674681, -0.3205976658681796, 0.14252637152270528,
              -0.07128301260542735, 0.03746292451590609, -0.02068584558987603, 0.014778755424577239,
              -0.00887471806940696)


@numba.njit(cache=True, fastmath=_FAST, error_model="numpy")
def unit_exponentials(bits, out):
    """Unit-mean exponential draws −ln u from 32 random bits each (uint32 ``bits``), into ``out``.

    u = r / 2³² with r the bits (the lowest forced to 1, so u > 0). With z the leading zeros
    of r and f = r·2^z / 2³¹ in [1, 2): −ln u = ln 2 · (1 + z − log₂ f), log₂ f by
    ``_LOG2_POLY``. Branch-free, so the compiler vectorises it (16 lanes); about 0.7 ns a draw
    against 5 ns for numpy's single-precision ziggurat, and 32 random bits are the cheapest
    draw the generator makes. Largest value 22.2 (r = 1); absolute error below 1e-6.
    """
    f32 = np.float32
    c = _LOG2_POLY
    c0, c1, c2, c3, c4 = f32(c[0]), f32(c[1]), f32(c[2]), f32(c[3]), f32(c[4])
    c5, c6, c7, c8 = f32(c[5]), f32(c[6]), f32(c[7]), f32(c[8])
    ln2 = f32(math.log(2.0))
    for i in range(bits.shape[0]):
        r = np.int64(bits[i]) | np.int64(1)
        z = np.int64(leading_zeros(r)) - np.int64(32)  # r < 2^32 as a 64-bit value
        x = f32(r << z) * f32(1.0 / 2147483648.0) - f32(1.5)
        x2 = x * x
        x4 = x2 * x2
        log2_f = ((c0 + c1 * x) + x2 * (c2 + c3 * x)) + x4 * ((c4 + c5 * x) + x2 * (c6 + c7 * x) + x4 * c8)
        out[i] = ln2 * (f32(z) + f32(1.0) - log2_f)


@numba.njit(cache=True, error_model="numpy")
def finish_block(tf, jitter, jitter_scale, x, y, p, n, carry_t, carry_x, carry_y, carry_p, limit,
                 out_t, out_x, out_y, out_p):
    """The block's events as integer-µs records sorted by time, into the ``out`` field arrays.

    Entries ``[0, n)`` of ``tf`` (float µs), ``x``, ``y``, ``p`` are the block's events;
    ``jitter`` (n unit-mean exponential draws, or empty) times ``jitter_scale`` [µs] is the
    latency added before rounding down. The carried events (integer µs, already sorted) follow
    them. A stable counting sort by time: events of the same microsecond keep that order.
    Returns how many sorted events lie before ``limit``.
    """
    m = n + carry_t.shape[0]
    if m == 0:
        return 0
    ti = np.empty(m, np.int64)
    big = np.int64(1) << 62
    t0 = big
    t1 = -big
    if jitter.shape[0] > 0:
        for i in range(n):
            v = np.int64(math.floor(tf[i] + jitter_scale * jitter[i]))
            ti[i] = v
            t0 = min(t0, v)
            t1 = max(t1, v)
    else:
        for i in range(n):
            v = np.int64(math.floor(tf[i]))
            ti[i] = v
            t0 = min(t0, v)
            t1 = max(t1, v)
    for i in range(carry_t.shape[0]):
        v = carry_t[i]
        ti[n + i] = v
        t0 = min(t0, v)
        t1 = max(t1, v)
    nb = t1 - t0 + 1
    counts = np.zeros(nb + 1, np.int64)
    for i in range(m):
        counts[ti[i] - t0 + 1] += 1
    for b in range(nb):
        counts[b + 1] += counts[b]
    if limit <= t0:
        split = 0
    elif limit > t1:
        split = m
    else:
        split = counts[limit - t0]
    for i in range(n):
        k = ti[i] - t0
        j = counts[k]
        counts[k] = j + 1
        out_t[j] = ti[i]
        out_x[j] = x[i]
        out_y[j] = y[i]
        out_p[j] = p[i]
    for i in range(carry_t.shape[0]):
        k = ti[n + i] - t0
        j = counts[k]
        counts[k] = j + 1
        out_t[j] = ti[n + i]
        out_x[j] = carry_x[i]
        out_y[j] = carry_y[i]
        out_p[j] = carry_p[i]
    return split
