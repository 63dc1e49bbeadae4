"""Annotated MP4 of event frames: detected propellers, their ids and live RPM (paper, Fig. of
the event frame with tracking ids).

One video frame per drawn event chunk (10 ms of events): ON events light blue, OFF events red on a
dark background, each tracked propeller's fitted ellipse with ``P<id>`` and the RPM available
online at the chunk's end (the last ``rpm.csv`` row with ``t_avail_s`` ≤ chunk end), and the
true hubs as small crosses. Capped at a few seconds so it stays cheap; the playback speed
is printed on each frame.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from propsense.errors import PropsenseError
from propsense.events import DEFAULT_CHUNK_US
from propsense.flightlog import FlightLog
from propsense.io.tables import read_table
from propsense.records import DETECTION_DTYPE, RPM_DTYPE, RPM_LATER_COLUMNS

from .metrics import WARMUP_S
from .sequence import SequenceResult
from .truth import GroundTruth

ON_BGR = (255, 200, 80)
OFF_BGR = (70, 70, 255)
BACKGROUND = 25
TRACK_BGR = (80, 255, 80)
PREDICTED_BGR = (160, 160, 160)
HUB_BGR = (0, 215, 255)


def _live_rpm_lookup(rpm: np.ndarray):
    """prop_id -> (t_avail sorted, rpm) of valid rows, for 'latest available' queries."""
    out = {}
    ok = rpm["valid"] & np.isfinite(rpm["rpm"])
    for pid in np.unique(rpm["prop_id"][ok]):
        rows = rpm[ok & (rpm["prop_id"] == pid)]
        order = np.argsort(rows["t_avail_s"], kind="stable")
        out[int(pid)] = (rows["t_avail_s"][order].astype(float), rows["rpm"][order].astype(float))
    return out


def render_video(res: SequenceResult, path: str | Path, detector: str = "cc", max_seconds: float = 3.0,
                 fps: float = 30.0, frame_every_s: float | None = None, min_width: int = 640,
                 max_width: int = 800) -> Path:
    """Write the annotated MP4 of ``res``'s first ``max_seconds`` after the warm-up.

    Each video frame shows one chunk's events; one chunk every ``frame_every_s`` seconds of
    data is drawn (default ``1 / fps``: real-time playback; pass the chunk length for every
    chunk, in slow motion). Frames are scaled to between ``min_width`` (labels legible) and
    ``max_width`` pixels wide: event noise is incompressible, and a full-resolution 1280x720
    clip of every chunk weighs about 16 MB per 60 frames in MPEG-4 Part 2 (the codec
    OpenCV's bundled FFmpeg writes into MP4).
    """
    import cv2

    path = Path(path)
    fdir = res.run_dir / f"frontend_{detector}"
    if not (fdir / "detections.csv").is_file():
        raise PropsenseError(f"no detections.csv for detector {detector}; cannot annotate the video", fdir)
    det = read_table(fdir / "detections.csv", DETECTION_DTYPE)
    rpm = read_table(fdir / "rpm.csv", RPM_DTYPE, RPM_LATER_COLUMNS) if (fdir / "rpm.csv").is_file() else np.zeros(0, RPM_DTYPE)
    live = _live_rpm_lookup(rpm)
    log = FlightLog(res.log_dir)
    gt = GroundTruth(log)
    cam = log.meta.camera
    if cam.width < min_width:
        scale = float(int(np.ceil(min_width / cam.width)))  # whole pixels: events stay crisp squares
    else:
        scale = min(1.0, max_width / cam.width)
    size = (int(round(cam.width * scale)), int(round(cam.height * scale)))
    every_us = int(round((frame_every_s if frame_every_s else 1.0 / fps) * 1e6))
    next_frame_us = None
    # On the frontend's chunk grid (multiples of the chunk length) so detections, stamped at
    # chunk centres, fall inside the frame they were made from.
    t0_us = int(round((res.t_start_s + WARMUP_S) * 1e6)) // DEFAULT_CHUNK_US * DEFAULT_CHUNK_US
    # iter_chunks yields empty windows up to t_end_us: stop at the sequence's end too.
    t1_us = min(t0_us + int(round(max_seconds * 1e6)), int(round(res.t_end_s * 1e6)))
    if t1_us <= t0_us:
        raise PropsenseError("the sequence ends before the warm-up does; nothing to put in the video", res.run_dir)
    det_t = det["t_s"].astype(float)

    path.parent.mkdir(parents=True, exist_ok=True)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, size)
    if not writer.isOpened():
        raise PropsenseError("OpenCV could not open an MP4 writer (mp4v) here", path)
    n_frames = 0
    font = cv2.FONT_HERSHEY_SIMPLEX
    try:
        for chunk in log.iter_chunks(t_start_us=t0_us, t_end_us=t1_us):
            if chunk.t_start_us >= t1_us:
                break
            if next_frame_us is not None and chunk.t_start_us < next_frame_us:
                continue
            next_frame_us = (next_frame_us if next_frame_us is not None else chunk.t_start_us) + every_us
            frame = np.full((cam.height, cam.width, 3), BACKGROUND, np.uint8)
            ev = chunk.events
            on = ev["p"] == 1
            frame[ev["y"][on], ev["x"][on]] = ON_BGR
            frame[ev["y"][~on], ev["x"][~on]] = OFF_BGR
            if scale != 1.0:
                interp = cv2.INTER_NEAREST if scale > 1 else cv2.INTER_AREA
                frame = cv2.resize(frame, size, interpolation=interp)
            t_lo, t_hi = chunk.t_start_us * 1e-6, chunk.t_end_us * 1e-6
            for hub in gt.hubs_px_at([0.5 * (t_lo + t_hi)])[0]:
                if np.isfinite(hub).all():
                    c = (int(hub[0] * scale), int(hub[1] * scale))
                    cv2.drawMarker(frame, c, HUB_BGR, cv2.MARKER_CROSS, int(3 * scale) + 4, 1)
            here = det[(det_t >= t_lo) & (det_t < t_hi)]
            centroid = np.array([np.nanmean(here["u_px"]), np.nanmean(here["v_px"])]) * scale if len(here) else None
            panel = []
            for d in here:
                color = TRACK_BGR if d["valid"] else PREDICTED_BGR
                centre = np.array([float(d["u_px"]), float(d["v_px"])]) * scale
                axes = (max(float(d["semi_major_px"]), 1.0) * scale, max(float(d["semi_minor_px"]), 1.0) * scale)
                if not (np.isfinite(centre).all() and np.isfinite(axes).all()):
                    continue
                cv2.ellipse(frame, (tuple(centre), (2 * axes[0], 2 * axes[1]), float(d["angle_deg"])), color, 2)
                pid = int(d["prop_id"])
                rpm_text = ""
                if pid in live:
                    ta, vals = live[pid]
                    i = np.searchsorted(ta, t_hi, side="right") - 1
                    if i >= 0:
                        rpm_text = f"{vals[i]:.0f} RPM"
                panel.append((pid, rpm_text, color))
                # The id goes outward from the target's centre so neighbouring labels do not collide.
                away = centre - centroid
                away = away / (np.linalg.norm(away) or 1.0)
                (tw, th), _ = cv2.getTextSize(f"P{pid}", font, 0.5, 1)
                anchor = centre + away * (axes[0] + 6 + 0.5 * tw)
                org = (int(anchor[0] - tw / 2), int(anchor[1] + th / 2))
                cv2.putText(frame, f"P{pid}", org, font, 0.5, (0, 0, 0), 3, cv2.LINE_AA)
                cv2.putText(frame, f"P{pid}", org, font, 0.5, color, 1, cv2.LINE_AA)
            for row, (pid, rpm_text, color) in enumerate(sorted(panel)):
                cv2.putText(frame, f"P{pid}  {rpm_text or 'RPM pending'}", (8, 40 + 18 * row), font, 0.45, color, 1,
                            cv2.LINE_AA)
            header = (f"{res.name}  t = {t_lo - res.t_start_s:6.3f} s  {detector.upper()}  "
                      f"{len(ev)} events / {(chunk.t_end_us - chunk.t_start_us) / 1000:.0f} ms  "
                      f"(x{fps * every_us * 1e-6:.2f} speed)")
            cv2.putText(frame, header, (8, 18), font, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
            cv2.putText(frame, "ellipse: tracked propeller (grey: predicted)   +: true hub", (8, size[1] - 8),
                        font, 0.4, (220, 220, 220), 1, cv2.LINE_AA)
            writer.write(frame)
            n_frames += 1
    finally:
        writer.release()
    if n_frames == 0:
        path.unlink(missing_ok=True)
        raise PropsenseError("no event chunk after the warm-up to put in the video", log.events_path)
    return path


__all__ = ["render_video"]
