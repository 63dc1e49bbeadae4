"""The event renderer: target, ground and sensor noise, streamed in time-sorted blocks.

Time advances in blocks of 5–150 ms (shorter when the ground moves fast in the image, so
the ground, sampled once per block, moves at most 5 px between samples; its texture has
no detail finer than about 12 px). In each block:

- the target's bounding box over the block is traced pixel by pixel in sub-slices short
  enough that the target moves at most 4 px per sub-slice (a pixel's angle in a rotor disk
  is taken at the sub-slice's middle) (``target_kernel``: body,
  arms, motor bells, blade edges from each rotor's integrated spin phase, ground behind);
- every other pixel samples the ground at the block's end (``ground_kernel``): with the
  observer still the ground produces nothing, with ego-motion it produces real
  background events;
- background activity and hot pixels are added, latency jitter applied, events merged
  and sorted; events pushed past the block's end by the jitter are carried into the next.

All sources append to one reusable block buffer (grown when a block needs more, never
shrunk), which ``finish_block`` jitters, rounds and counting-sorts straight into the
block's event records: no per-part copies, concatenations or intermediate sort arrays.

Pixel state (reference levels, last event times) persists across blocks, so memory is
bounded by the sensor size and one block of events.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..config import CameraConfig
from ..events import EVENT_DTYPE
from ..frames import RigidTransform
from . import _kernels as K
from .camera import pixel_rays, project
from .dynamics import FlightTrajectory
from .ground import GroundTexture
from .observer import ObserverMotion
from .sensor import SensorNoise
from .vehicle import QuadrotorParams

BLUR_PX = 1.3  # optical blur plus pixel integration, in pixels
TARGET_SUBSLICE_PX = 4.0
GROUND_STEP_PX = 5.0
BLOCK_MIN_US = 5_000
BLOCK_MAX_US = 150_000
_BUFFER = 1 << 19  # events; the buffer of one block, doubled when a block needs more


@dataclass
class RenderStats:
    target_events: int = 0
    ground_events: int = 0
    noise_events: int = 0
    blocks: int = 0


class EventRenderer:
    def __init__(self, camera: CameraConfig, T_fcu_camera: RigidTransform, params: QuadrotorParams,
                 trajectory: FlightTrajectory | None, observer: ObserverMotion, ground: GroundTexture,
                 noise: SensorNoise, rng: np.random.Generator):
        self.cam = camera
        self.T_fc = T_fcu_camera
        self.params = params
        self.traj = trajectory
        self.observer = observer
        self.ground = ground
        self.noise = noise
        self.rng = rng
        self.stats = RenderStats()
        W, H = camera.width, camera.height
        self.rays = pixel_rays(camera)
        self.ray_x = np.ascontiguousarray(self.rays[..., 0], dtype=np.float32)
        self.ray_y = np.ascontiguousarray(self.rays[..., 1], dtype=np.float32)
        self.ground_tile = K.padded_tile(ground.log_intensity)
        npx = W * H
        self.lprev = np.zeros(npx, np.float32)
        self.lref = np.zeros(npx, np.float32)
        self.con = np.clip(rng.normal(noise.c_on, noise.c_sigma, npx), 0.06, None).astype(np.float32)
        self.coff = np.clip(rng.normal(noise.c_off, noise.c_sigma, npx), 0.06, None).astype(np.float32)
        self.tlast = np.full(npx, -1e12)
        n_hot = int(round(noise.hot_pixel_fraction * npx))
        self.hot_idx = rng.choice(npx, size=n_hot, replace=False) if n_hot else np.zeros(0, np.int64)
        lo, hi = noise.hot_pixel_rate_hz
        self.hot_rate = np.exp(rng.uniform(np.log(lo), np.log(hi), n_hot))
        self.hot_pol = rng.integers(0, 2, n_hot).astype(np.uint8)
        self._out_t = np.empty(_BUFFER, np.float64)
        self._out_x = np.empty(_BUFFER, np.uint16)
        self._out_y = np.empty(_BUFFER, np.uint16)
        self._out_p = np.empty(_BUFFER, np.uint8)
        g = params.geometry
        self.geo = np.array([
            g.rotor_z, params.propeller_radius_m, g.motor_radius, float(params.blades), g.blade_chord_root,
            g.blade_chord_tip, g.blade_root, g.top_half_x, g.top_half_y, g.top_z, g.plate_half, g.arm_half_width,
            g.log_top, g.log_plate, g.log_arm, g.log_motor, g.log_blade,
        ])
        self.hubs = np.ascontiguousarray(np.asarray(params.motor_positions)[:, :2], dtype=np.float64)
        self.spins = np.asarray(params.motor_spins, np.float64)
        self._outline = self._target_outline()
        if trajectory is not None:
            self.phase = np.ascontiguousarray(trajectory.phase)
            self.om_us = np.ascontiguousarray(trajectory.omega * 1e-6)
            self.dt_us = trajectory.dt_s * 1e6
            self.inv_du = np.ascontiguousarray(self.dt_us / np.maximum(np.diff(self.phase, axis=0), 1e-12))
        self._initialised = False
        self._flow_memo = (None, 0.0)
        self._latency = np.empty(_BUFFER, np.float32)

    # ------------------------------------------------------------------ geometry

    def _target_outline(self) -> np.ndarray:
        """Body-frame points bounding what the target shows (rotor rims, plate, the body box's corners)."""
        g, R = self.params.geometry, self.params.propeller_radius_m
        a = np.linspace(0, 2 * np.pi, 16, endpoint=False)
        pts = []
        for hx, hy in self.hubs:
            pts.append(np.stack([hx + R * np.cos(a), hy + R * np.sin(a), np.full_like(a, g.rotor_z)], axis=1))
        c = g.plate_half
        pts.append(np.array([[c, c, 0], [c, -c, 0], [-c, c, 0], [-c, -c, 0]], float))
        sx, sy, sz = np.meshgrid([-1, 1], [-1, 1], [0, 1])
        pts.append(np.stack([sx.ravel() * g.top_half_x, sy.ravel() * g.top_half_y, sz.ravel() * g.top_z], axis=1))
        return np.concatenate(pts)

    def camera_pose(self, t_s) -> tuple[np.ndarray, np.ndarray]:
        """R_world_camera (N, 3, 3) and the camera origin in world (N, 3)."""
        p, R_wf = self.observer.pose(t_s)
        R_wc = R_wf @ self.T_fc.R
        o_wc = p + R_wf @ self.T_fc.t
        return R_wc, o_wc

    def target_pose(self, t_s) -> tuple[np.ndarray, np.ndarray]:
        """R_world_body (N, 3, 3) and the body origin (geometric centre) in world (N, 3)."""
        from ..frames import quat_to_rotmat

        tr = self.traj
        t = np.atleast_1d(np.asarray(t_s, float))
        x = np.clip(t / tr.dt_s, 0, len(tr.t_s) - 1.000001)
        j = x.astype(np.int64)
        f = (x - j)[:, None]
        p = tr.p[j] * (1 - f) + tr.p[j + 1] * f
        q0, q1 = tr.q_xyzw[j], tr.q_xyzw[j + 1].copy()
        q1[np.sum(q0 * q1, axis=1) < 0] *= -1
        q = q0 * (1 - f) + q1 * f
        R = quat_to_rotmat(q)
        com = np.asarray(self.params.com_offset_m, float)
        return R, p - R @ com

    def _target_pixels(self, t_s: np.ndarray) -> np.ndarray:
        """Pixel positions (T, M, 2) of the outline points at times ``t_s``."""
        R_wc, o_wc = self.camera_pose(t_s)
        R_wb, p_wb = self.target_pose(t_s)
        T, M = len(R_wc), len(self._outline)
        Pw = np.einsum("kij,mj->kmi", R_wb, self._outline) + p_wb[:, None, :]
        Pc = np.einsum("kmi,kij->kmj", Pw - o_wc[:, None, :], R_wc)
        uv, front = project(self.cam, Pc.reshape(T * M, 3))
        uv = uv.reshape(T, M, 2)
        uv[~front.reshape(T, M).all(axis=1)] = np.nan
        return uv

    def _ground_flow_px_per_s(self, t_s: float, dt_s: float = 0.005) -> float:
        key = (t_s, dt_s)
        if self._flow_memo[0] == key:  # a block's length and its render ask for the same instant
            return self._flow_memo[1]
        flow = self._ground_flow(t_s, dt_s)
        self._flow_memo = (key, flow)
        return flow

    def _ground_flow(self, t_s: float, dt_s: float) -> float:
        W, H = self.cam.width, self.cam.height
        px = np.array([[0, 0], [W - 1, 0], [0, H - 1], [W - 1, H - 1], [W // 2, H // 2]])
        rays = self.rays[px[:, 1], px[:, 0]]
        d_c = np.concatenate([rays, np.ones((5, 1), np.float32)], axis=1).astype(float)
        R0, o0 = self.camera_pose([t_s])
        R1, o1 = self.camera_pose([t_s + dt_s])
        d_w = d_c @ R0[0].T
        lam = -o0[0, 2] / d_w[:, 2]
        G = o0[0] + lam[:, None] * d_w
        uv, _ = project(self.cam, (G - o1[0]) @ R1[0])
        return float(np.nanmax(np.linalg.norm(uv - px, axis=1)) / dt_s)

    # ------------------------------------------------------------------ kernels

    def _grow(self, size: int, keep: int) -> None:
        """Make the block buffer at least ``size`` long, keeping its first ``keep`` events."""
        size = max(size, 2 * len(self._out_t))
        for name, dtype in (("_out_t", np.float64), ("_out_x", np.uint16), ("_out_y", np.uint16),
                            ("_out_p", np.uint8)):
            new = np.empty(size, dtype)
            new[:keep] = getattr(self, name)[:keep]
            setattr(self, name, new)

    def _ground(self, ta_us, tb_us, mask, emit, n):
        """Append the ground's events to the block buffer from entry ``n``; returns the new fill."""
        t_s = tb_us * 1e-6
        R_wc, o_wc = self.camera_pose([t_s])
        args = (self.ray_x, self.ray_y, np.ascontiguousarray(R_wc[0]), np.ascontiguousarray(o_wc[0]), self.ground_tile,
                1.0 / self.ground.texel_m, mask[0], mask[1], mask[2], mask[3], float(ta_us), float(tb_us),
                self.lprev, self.lref, self.con, self.coff, self.tlast,
                float(self.noise.refractory_us), emit)
        margin = self.cam.width * 8
        row = 0
        while True:
            if len(self._out_t) - n < 2 * margin:
                self._grow(n + 2 * margin, n)
            n, row = K.ground_kernel(*args, self._out_t, self._out_x, self._out_y, self._out_p, n, row, margin)
            if row >= self.cam.height:
                return n

    def _target(self, t_sub_us, bbox, emit, n):
        """Append the target's events to the block buffer from entry ``n``; returns the new fill.

        The target (and camera) are posed at each sub-slice's midpoint: the pose is held over the
        sub-slice, and holding its end pose put the rendered outline up to a sub-slice
        (``TARGET_SUBSLICE_PX``) ahead of the truth, on average half of one."""
        t_s = 0.5 * (t_sub_us[1:] + t_sub_us[:-1]) * 1e-6
        R_wc, o_wc = self.camera_pose(t_s)
        R_wb, p_wb = self.target_pose(t_s)
        R_bw = np.transpose(R_wb, (0, 2, 1))
        R_bc = np.ascontiguousarray(R_bw @ R_wc)
        o_bc = np.ascontiguousarray(np.einsum("kij,kj->ki", R_bw, o_wc - p_wb))
        x0, x1, y0, y1 = bbox
        sub_boxes = np.empty((len(t_s), 8), np.int64)
        uv = self._target_pixels(t_s)
        W, H = self.cam.width, self.cam.height
        for k in range(len(t_s)):
            b = self._bbox(uv[k])
            sub_boxes[k, :4] = b if b is not None else (0, 0, 0, 0)
            # the body box's rectangle: its 8 corners, the outline's last points (see _target_outline).
            # A box seen partly behind the camera (NaN corners) keeps the whole image.
            box = self._bbox(uv[k, -8:]) if not np.isnan(uv[k, -8:]).any() else (0, W, 0, H)
            sub_boxes[k, 4:] = box if box is not None else (0, 0, 0, 0)
        args = (self.rays, x0, x1, y0, y1, np.ascontiguousarray(t_sub_us, dtype=np.float64), sub_boxes, R_bc, o_bc,
                np.ascontiguousarray(R_wc), np.ascontiguousarray(o_wc), self.hubs, self.spins, self.geo, self.phase,
                self.om_us, self.inv_du, self.dt_us, BLUR_PX, 1.0 / self.cam.focal_px, self.ground_tile,
                1.0 / self.ground.texel_m, self.lprev, self.lref, self.con, self.coff, self.tlast,
                float(self.noise.refractory_us), emit)
        margin = max(1, x1 - x0) * 300  # a row's worst case (every pixel of a disk, 150 ms of passages)
        row = y0
        while True:
            if len(self._out_t) - n < 2 * margin:
                self._grow(n + 2 * margin, n)
            n, row = K.target_kernel(*args, self._out_t, self._out_x, self._out_y, self._out_p, n, row, margin)
            if row >= y1:
                return n

    def _bbox(self, uv: np.ndarray) -> tuple[int, int, int, int] | None:
        if np.isnan(uv).any():
            return None
        m = 3.0 + BLUR_PX
        x0 = int(np.floor(uv[..., 0].min() - m))
        x1 = int(np.ceil(uv[..., 0].max() + m)) + 1
        y0 = int(np.floor(uv[..., 1].min() - m))
        y1 = int(np.ceil(uv[..., 1].max() + m)) + 1
        x0, x1 = max(x0, 0), min(x1, self.cam.width)
        y0, y1 = max(y0, 0), min(y1, self.cam.height)
        if x1 <= x0 or y1 <= y0:
            return None
        return x0, x1, y0, y1

    def _noise(self, ta_us, tb_us, n0):
        """Append background activity and hot-pixel events from entry ``n0``; returns the new fill."""
        nz, rng = self.noise, self.rng
        W, H = self.cam.width, self.cam.height
        dt_s = (tb_us - ta_us) * 1e-6
        n_ba = rng.poisson(nz.background_hz * W * H * dt_s) if nz.background_hz > 0 else 0
        counts = rng.poisson(self.hot_rate * dt_s) if len(self.hot_idx) else np.zeros(0, np.int64)
        n_hot = int(counts.sum())
        n = n_ba + n_hot
        if n == 0:
            return n0
        if len(self._out_t) < n0 + n:
            self._grow(n0 + n, n0)
        t = rng.uniform(ta_us, tb_us, n)
        idx = np.concatenate([rng.integers(0, W * H, n_ba), np.repeat(self.hot_idx, counts)])
        p = np.concatenate([rng.integers(0, 2, n_ba).astype(np.uint8), np.repeat(self.hot_pol, counts)])
        end = n0 + n
        self._out_t[n0:end] = t
        self._out_x[n0:end] = idx % W
        self._out_y[n0:end] = idx // W
        self._out_p[n0:end] = p
        return end

    # ------------------------------------------------------------------ streaming

    def initialise(self, t_us: int = 0) -> None:
        """Set every pixel's level to the scene at ``t_us`` and its reference just around it."""
        bbox = None
        if self.traj is not None:
            bbox = self._bbox(self._target_pixels(np.array([t_us * 1e-6])))
        self._ground(t_us, t_us, (0, 0, 0, 0), False, 0)
        if bbox is not None:
            self._target(np.array([t_us, t_us], float), bbox, False, 0)
        u = self.rng.uniform(-1.0, 1.0, self.lprev.shape)
        self.lref[:] = self.lprev + np.where(u < 0, u * self.con, u * self.coff) * 0.98
        self._initialised = True

    def render_block(self, ta_us: int, tb_us: int) -> int:
        """Render [ta_us, tb_us) into the block buffer; returns its event count.

        Entries ``[0, n)`` of ``_out_t`` (float µs, before jitter), ``_out_x``, ``_out_y``,
        ``_out_p`` are the block's events, target first, then ground, then noise; they are
        valid until the next call.
        """
        if not self._initialised:
            self.initialise(ta_us)
        n = 0
        bbox = None
        mask = (0, 0, 0, 0)
        if self.traj is not None:
            ts = np.array([ta_us, 0.5 * (ta_us + tb_us), tb_us]) * 1e-6
            uv = self._target_pixels(ts)
            bbox = self._bbox(uv)
            if bbox is not None:
                disp = np.nanmax(np.linalg.norm(uv[1] - uv[0], axis=1)) + np.nanmax(
                    np.linalg.norm(uv[2] - uv[1], axis=1))
                k = int(np.clip(np.ceil(disp / TARGET_SUBSLICE_PX), 1, 250))
                t_sub = np.linspace(ta_us, tb_us, k + 1)
                n = self._target(t_sub, bbox, True, n)
                self.stats.target_events += n
                mask = bbox
        flow = self._ground_flow_px_per_s(ta_us * 1e-6)
        n_ground = int(max(1, np.ceil(flow * (tb_us - ta_us) * 1e-6 / GROUND_STEP_PX)))
        edges = np.linspace(ta_us, tb_us, n_ground + 1)
        for a, b in zip(edges[:-1], edges[1:]):
            n_before = n
            n = self._ground(a, b, mask, True, n)
            self.stats.ground_events += n - n_before
        n_before = n
        n = self._noise(ta_us, tb_us, n)
        self.stats.noise_events += n - n_before
        self.stats.blocks += 1
        return n

    def block_length_us(self, t_us: int) -> int:
        flow = self._ground_flow_px_per_s(t_us * 1e-6)
        if flow <= 1e-9:
            return BLOCK_MAX_US
        dt = GROUND_STEP_PX / flow * 1e6
        return int(np.clip(dt // 1000 * 1000, BLOCK_MIN_US, BLOCK_MAX_US))

    def stream(self, duration_us: int, progress=None):
        """Yield time-sorted EVENT_DTYPE arrays covering [0, duration_us), back to back."""
        carry = np.zeros(0, EVENT_DTYPE)
        no_jitter = np.zeros(0, np.float32)
        t = 0
        jitter = self.noise.jitter_us
        while t < duration_us:
            tb = min(t + self.block_length_us(t), duration_us)
            n = self.render_block(t, tb)
            # unit exponentials from 32 raw random bits each (a compiled, vectorised transform, about
            # 2x cheaper than numpy's draws), into a reused buffer, scaled in finish_block
            lat = no_jitter
            if n and jitter > 0:
                if len(self._latency) < n:
                    self._latency = np.empty(max(n, 2 * len(self._latency)), np.float32)
                lat = self._latency[:n]
                K.unit_exponentials(self.rng.bit_generator.random_raw((n + 1) // 2).view(np.uint32)[:n], lat)
            ev = np.empty(n + len(carry), EVENT_DTYPE)
            split = K.finish_block(self._out_t, lat, float(jitter), self._out_x, self._out_y, self._out_p, n,
                                   carry["t"], carry["x"], carry["y"], carry["p"], tb, ev["t"], ev["x"], ev["y"],
                                   ev["p"])
            out, carry = ev[:split], ev[split:]
            if tb >= duration_us:
                carry = carry[:0]
            if len(out):
                yield out
            if progress is not None:
                progress(tb)
            t = tb
