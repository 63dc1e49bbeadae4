"""Propeller detectors (paper Sec. III-B.1 and III-B.2), both producing ``DETECTION_DTYPE`` rows.

A detection is a propeller disk seen as a blob of events. Both detectors describe a blob by the
events that fall in it: centroid μ_j, and the PCA ellipse of the spatial covariance (paper eq. 3)

    Σ_j = 1/(n_j − 1) Σ_i (r_i − μ_j)(r_i − μ_j)ᵀ,

whose eigenvalues λ₁ ≥ λ₂ give the semi-axes. A spinning blade edge fires every pixel it
crosses the same number of times whatever its radius, so a disk's events are uniform over its
area, and for a uniform ellipse with semi-axis a the variance along it is a²/4: the semi-axes
are a = 2√λ₁, b = 2√λ₂. The angle is the major axis' direction from the image x axis towards
+y, in degrees in [0, 180). Rows come out with ``prop_id`` 0 (the tracker numbers them),
``t_s`` the chunk's centre and ``valid`` True.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numba
import numpy as np

from propsense.records import DETECTION_DTYPE


def ellipse_from_moments(n, sx, sy, sxx, sxy, syy):
    """Centre, semi-axes (a ≥ b) and angle [deg] from event sums (n, Σx, Σy, Σx², Σxy, Σy²).

    Vectorised over blobs. Uses the unbiased covariance of eq. (3) (n − 1 in the denominator).
    """
    n = np.asarray(n, float)
    mx, my = sx / n, sy / n
    d = np.maximum(n - 1.0, 1.0)
    cxx = (sxx - n * mx * mx) / d
    cyy = (syy - n * my * my) / d
    cxy = (sxy - n * mx * my) / d
    half_tr = 0.5 * (cxx + cyy)
    disc = np.sqrt(np.maximum(0.25 * (cxx - cyy) ** 2 + cxy**2, 0.0))
    lam1 = np.maximum(half_tr + disc, 0.0)
    lam2 = np.maximum(half_tr - disc, 0.0)
    angle = np.degrees(0.5 * np.arctan2(2.0 * cxy, cxx - cyy)) % 180.0
    return mx, my, 2.0 * np.sqrt(lam1), 2.0 * np.sqrt(lam2), angle


@numba.njit(cache=True, nogil=True)
def _fill_rows(out, t_s, mom, area_px, bbox, area_from_axes):
    """Detection rows from event sums ``mom[j]`` = (n, Σx, Σy, Σx², Σxy, Σy²): the arithmetic
    of :func:`ellipse_from_moments` (the same float64 operations in the same order, so the
    same values) stored in ``out``'s float32 fields. ``area_from_axes``: the area is π a b
    from the stored float32 semi-axes (in float32, as numpy computes it), else ``area_px``."""
    pi32 = np.float32(np.pi)
    for j in range(out.shape[0]):
        n = mom[j, 0]
        mx = mom[j, 1] / n
        my = mom[j, 2] / n
        d = max(n - 1.0, 1.0)
        cxx = (mom[j, 3] - n * mx * mx) / d
        cyy = (mom[j, 5] - n * my * my) / d
        cxy = (mom[j, 4] - n * mx * my) / d
        half_tr = 0.5 * (cxx + cyy)
        dd = cxx - cyy
        disc = np.sqrt(max(0.25 * (dd * dd) + cxy * cxy, 0.0))
        lam1 = max(half_tr + disc, 0.0)
        lam2 = max(half_tr - disc, 0.0)
        angle = (0.5 * np.arctan2(2.0 * cxy, cxx - cyy)) * (180.0 / np.pi) % 180.0
        r = out[j]
        r.t_s = t_s
        r.u_px = mx
        r.v_px = my
        r.semi_major_px = 2.0 * np.sqrt(lam1)
        r.semi_minor_px = 2.0 * np.sqrt(lam2)
        r.angle_deg = angle
        if area_from_axes:
            r.area_px = pi32 * r.semi_major_px * r.semi_minor_px
        else:
            r.area_px = area_px[j]
        r.n_events = np.int32(n)
        r.bbox_x0 = bbox[j, 0]
        r.bbox_y0 = bbox[j, 1]
        r.bbox_x1 = bbox[j, 2]
        r.bbox_y1 = bbox[j, 3]
        r.valid = True


def _rows(t_s, n, sx, sy, sxx, sxy, syy, area_px, bbox) -> np.ndarray:
    out = np.zeros(len(n), dtype=DETECTION_DTYPE)
    if len(n) == 0:
        return out
    mom = np.ascontiguousarray(np.stack([np.asarray(v, float) for v in (n, sx, sy, sxx, sxy, syy)], axis=1))
    _fill_rows(out, float(t_s), mom, np.asarray(area_px, np.float64), np.asarray(bbox, np.int64), False)
    return out


@numba.njit(cache=True, nogil=True)
def _blob_of_cell(labels, ly, lx, rows, cols, keep_lut, grow, cell_box):
    """(image, r0, c0): the blob (1-based kept label, 0: none) each cell's events go to, over the
    union of the blobs' grown cell boxes whose top-left cell is (r0, c0). The frame is ``rows``
    x ``cols`` cells; ``labels`` covers its cells from (``ly``, ``lx``) on (label 0 beyond it).
    A cell's blob is its own kept label or, when the erosion took it (or it never had one),
    the first kept label within ``grow`` cells in row-major order: the dilation that gives the
    rim back. Cells outside every blob's grown box belong to none (most events of a textured
    scene lie far from any blob). Computed once per cell, not per event."""
    lh, lw = labels.shape
    n_blobs = cell_box.shape[0]
    r0, c0, r1, c1 = rows, cols, -1, -1
    for j in range(n_blobs):
        c0, r0 = min(c0, max(cell_box[j, 0], 0)), min(r0, max(cell_box[j, 1], 0))
        c1, r1 = max(c1, min(cell_box[j, 2], cols - 1)), max(r1, min(cell_box[j, 3], rows - 1))
    if r1 < r0 or c1 < c0:
        return np.zeros((0, 0), np.int32), 0, 0
    out = np.zeros((r1 - r0 + 1, c1 - c0 + 1), np.int32)
    # Kept-label counts summed over the cells [pr0, pr0 + i) x [pc0, pc0 + j): a window without
    # any kept label is known empty without searching it (most cells of the boxes lie away
    # from every blob; the search below then only runs in the rims).
    pr0, pc0 = max(r0 - grow, 0), max(c0 - grow, 0)
    pr1, pc1 = min(r1 + grow, rows - 1), min(c1 + grow, cols - 1)
    ps = np.zeros((pr1 - pr0 + 2, pc1 - pc0 + 2), np.int32)
    for r in range(pr0, pr1 + 1):
        run = 0
        for c in range(pc0, pc1 + 1):
            if 0 <= r - ly < lh and 0 <= c - lx < lw and keep_lut[labels[r - ly, c - lx]] != 0:
                run += 1
            ps[r - pr0 + 1, c - pc0 + 1] = ps[r - pr0, c - pc0 + 1] + run
    for r in range(r0, r1 + 1):
        for c in range(c0, c1 + 1):
            near = False
            for j in range(n_blobs):
                if cell_box[j, 0] <= c <= cell_box[j, 2] and cell_box[j, 1] <= r <= cell_box[j, 3]:
                    near = True
                    break
            if not near:
                continue
            lab = 0
            if 0 <= r - ly < lh and 0 <= c - lx < lw:
                lab = keep_lut[labels[r - ly, c - lx]]
            if lab == 0 and grow > 0:
                wa, wb = max(r - grow, 0) - pr0, min(r + grow, rows - 1) - pr0 + 1
                ca, cb = max(c - grow, 0) - pc0, min(c + grow, cols - 1) - pc0 + 1
                if ps[wb, cb] - ps[wa, cb] - ps[wb, ca] + ps[wa, ca] == 0:
                    continue
                for dr in range(-grow, grow + 1):
                    rr = r + dr
                    if rr < 0 or rr >= rows:
                        continue
                    for dc in range(-grow, grow + 1):
                        cc = c + dc
                        if cc < 0 or cc >= cols:
                            continue
                        if 0 <= rr - ly < lh and 0 <= cc - lx < lw:
                            lab = keep_lut[labels[rr - ly, cc - lx]]
                        if lab != 0:
                            break
                    if lab != 0:
                        break
            out[r - r0, c - c0] = lab
    return out, r0, c0


@numba.njit(cache=True, nogil=True)
def _label_moments(ev, col_of_x, row_of_y, fr0, fc0, rows, cols, labels, ly, lx, keep_lut, grow, cell_box, mom,
                   bbox):
    """Per-blob event sums (n, Σx, Σy, Σx², Σxy, Σy²) and event bounding boxes, each event going
    to the blob of its cell (:func:`_blob_of_cell`). The cell lookups are the whole frame's; the
    detector's frame is its ``rows`` x ``cols`` cells from cell (``fr0``, ``fc0``) on."""
    blob, r0, c0 = _blob_of_cell(labels, ly, lx, rows, cols, keep_lut, grow, cell_box)
    h = np.uint64(blob.shape[0])
    w = np.uint64(blob.shape[1])
    if blob.size == 0:
        return
    flat = blob.reshape(-1)
    # Sums in integers (exact, as the float sums of integer coordinates below 2^53 are) and
    # every event added to some row, row 0 for the events of no blob: no branch on which
    # blob an event belongs to.
    acc = np.zeros((mom.shape[0], 6), dtype=np.int64)
    box = bbox.copy()
    for i in range(ev.shape[0]):
        x = np.int64(ev[i].x)
        y = np.int64(ev[i].y)
        rf = np.int64(row_of_y[y])
        cf = np.int64(col_of_x[x])
        r = np.uint64(rf - fr0 - r0)  # wraps to a huge value above / left of the blob image
        c = np.uint64(cf - fc0 - c0)
        inside = (rf >= 0) & (cf >= 0) & (r < h) & (c < w)
        k = r * w + c if inside else np.uint64(0)
        lab = np.int64(flat[k]) * np.int64(inside)
        acc[lab, 0] += 1
        acc[lab, 1] += x
        acc[lab, 2] += y
        acc[lab, 3] += x * x
        acc[lab, 4] += x * y
        acc[lab, 5] += y * y
        box[lab, 0] = min(box[lab, 0], x)
        box[lab, 1] = min(box[lab, 1], y)
        box[lab, 2] = max(box[lab, 2], x)
        box[lab, 3] = max(box[lab, 3], y)
    for j in range(1, mom.shape[0]):
        for q in range(6):
            mom[j, q] += np.float64(acc[j, q])
        bbox[j, 0] = min(bbox[j, 0], box[j, 0])
        bbox[j, 1] = min(bbox[j, 1], box[j, 1])
        bbox[j, 2] = max(bbox[j, 2], box[j, 2])
        bbox[j, 3] = max(bbox[j, 3], box[j, 3])


class ConnectedComponentsDetector:
    """Binary density map → morphological erosion → connected components with stats → area gate.

    The cell frame (see :mod:`frontend.event_frame`), averaged over a (2r+1)² window of cells
    (r = ``density_radius_cells``, 0 for none), is thresholded at ``min_events_per_cell``;
    an erosion of radius ``erosion_cells`` separates blobs joined by a thin bridge (two disks
    seen touching, or a disk and an arm), 8-connected components are labelled, and components
    whose eroded area (in image px²) lies outside [``min_area_px``, ``max_area_px``] are dropped.
    The events of a disk's eroded rim are given back to it (a dilation by the same radius, done
    per event), and the ellipse is fitted to the blob's events as in the module docstring.

    The arms and body that join the disks are thinner than a disk in proportion (arm width ≈
    a quarter of the propeller radius), whatever the distance, so with ``erosion_fraction`` > 0
    the erosion radius follows the disks' apparent size: ``max(erosion_cells,
    round(erosion_fraction · r / cell_px))`` with r = :attr:`disk_radius_px`, which the caller
    sets from the tracked disks, never below ``min_disk_radius_px`` (the smallest disk in range;
    r is that floor before any disk was tracked; the fixed radius when both are unset). Before
    the erosion, a closing of radius ``round(closing_fraction · r / cell_px)`` fills the holes
    of a disk whose blades did not contrast with the ground behind everywhere.
    """

    def __init__(self, cell_px: int, min_events_per_cell: float = 2.0, erosion_cells: int = 1,
                 min_area_px: float = 150.0, max_area_px: float = 60000.0, density_radius_cells: int = 0,
                 erosion_fraction: float = 0.0, closing_fraction: float = 0.0, kernel_shape: str = "ellipse",
                 min_disk_radius_px: float = 0.0):
        self.cell_px = int(cell_px)
        self.min_events_per_cell = float(min_events_per_cell)
        self.density_k = 2 * int(density_radius_cells) + 1
        self._frame_f = None
        self.min_area_px, self.max_area_px = float(min_area_px), float(max_area_px)
        self.erosion_cells = int(erosion_cells)
        self.erosion_fraction = float(erosion_fraction)
        self.closing_fraction = float(closing_fraction)
        # Square elements are separable (two 1-D passes): 3-4x faster than discs at radius 3-5.
        self._shape = cv2.MORPH_RECT if kernel_shape == "rect" else cv2.MORPH_ELLIPSE
        self.disk_radius_px: float | None = None
        self.min_disk_radius_px = float(min_disk_radius_px)
        self._kernels: dict[int, np.ndarray] = {}
        self._binary = None

    def sizing_radius_px(self) -> float | None:
        """The disk radius the morphology is sized by: :attr:`disk_radius_px`, never below
        :attr:`min_disk_radius_px` (the smallest disk looked for: sizing for a smaller one only
        fragments the disks, whose radius then reads smaller still); None when neither is known."""
        r = self.disk_radius_px
        r = r if r is not None and np.isfinite(r) else None
        if self.min_disk_radius_px > 0:
            return max(r, self.min_disk_radius_px) if r is not None else self.min_disk_radius_px
        return r

    def erosion_radius_cells(self) -> int:
        g = self.erosion_cells
        r = self.sizing_radius_px()
        if self.erosion_fraction > 0 and r is not None:
            g = max(g, int(round(self.erosion_fraction * r / self.cell_px)))
        return g

    def closing_radius_cells(self) -> int:
        r = self.sizing_radius_px()
        if self.closing_fraction > 0 and r is not None:
            return int(round(self.closing_fraction * r / self.cell_px))
        return 0

    def _kernel(self, g: int):
        if g not in self._kernels:
            self._kernels[g] = cv2.getStructuringElement(self._shape, (2 * g + 1, 2 * g + 1))
        return self._kernels[g]

    def detect(self, frame: np.ndarray, events: np.ndarray, t_s: float, crop=None) -> np.ndarray:
        """Detections of one chunk; ``crop`` = (row0, row1, col0, col1) in cells restricts the
        work to that part of the frame (the caller's region around the tracked propellers)."""
        from .event_frame import cell_lookup

        rows, cols = frame.shape
        if getattr(self, "_full_shape", None) != frame.shape:
            self._full_shape = frame.shape
            self._luts_full = (cell_lookup(cols * self.cell_px, self.cell_px), cell_lookup(rows * self.cell_px, self.cell_px))
        fr0 = fc0 = 0
        if crop is not None:
            fr0, r1, fc0, c1 = (int(max(crop[0], 0)), int(min(crop[1], rows)), int(max(crop[2], 0)), int(min(crop[3], cols)))
            if r1 <= fr0 or c1 <= fc0:
                return np.zeros(0, dtype=DETECTION_DTYPE)
            frame = frame[fr0:r1, fc0:c1]
        if self._binary is None or self._binary.shape != frame.shape:
            self._binary = np.empty(frame.shape, dtype=np.bool_)
        # OpenCV's worker threads: the morphology and labelling of a few hundred thousand cells
        # cost more CPU on two busy cores than on one (measured 1.7x for the labelling).
        n_threads = cv2.getNumThreads()
        cv2.setNumThreads(1)
        try:
            binary = self._binary_map(frame)
            # Labelling only the on cells' bounding box: components and their raster-order
            # numbering are those of the whole map, at the cost of the box.
            bx, by, bw, bh = cv2.boundingRect(binary)
            if bw == 0 or bh == 0:
                return np.zeros(0, dtype=DETECTION_DTYPE)
            n_labels, labels, stats, _ = cv2.connectedComponentsWithStats(binary[by:by + bh, bx:bx + bw],
                                                                          connectivity=8, ltype=cv2.CV_32S)
        finally:
            cv2.setNumThreads(n_threads)
        if n_labels <= 1:
            return np.zeros(0, dtype=DETECTION_DTYPE)
        g = self.erosion_radius_cells()
        cell_area = float(self.cell_px * self.cell_px)
        area_px = stats[:, cv2.CC_STAT_AREA].astype(float) * cell_area
        keep = (area_px >= self.min_area_px) & (area_px <= self.max_area_px)
        keep[0] = False
        if not keep.any():
            return np.zeros(0, dtype=DETECTION_DTYPE)
        kept = np.flatnonzero(keep)
        keep_lut = np.zeros(n_labels, dtype=np.int32)
        keep_lut[kept] = np.arange(1, len(kept) + 1, dtype=np.int32)
        m = len(kept) + 1
        mom = np.zeros((m, 6))
        bbox = np.empty((m, 4), dtype=np.int64)
        bbox[:, :2] = np.iinfo(np.int64).max
        bbox[:, 2:] = -1
        st = stats[kept]
        left, top = st[:, cv2.CC_STAT_LEFT] + bx, st[:, cv2.CC_STAT_TOP] + by
        cell_box = np.stack([left - g, top - g, left + st[:, cv2.CC_STAT_WIDTH] - 1 + g,
                             top + st[:, cv2.CC_STAT_HEIGHT] - 1 + g], axis=1).astype(np.int64)
        if len(events):
            _label_moments(events, self._luts_full[0], self._luts_full[1], fr0, fc0, frame.shape[0], frame.shape[1],
                           labels, by, bx, keep_lut, g, cell_box, mom, bbox)
        ok = mom[1:, 0] >= 3
        mom, bbox, area = mom[1:][ok], bbox[1:][ok], area_px[kept][ok]
        out = np.zeros(len(mom), dtype=DETECTION_DTYPE)
        _fill_rows(out, float(t_s), np.ascontiguousarray(mom), np.ascontiguousarray(area), np.ascontiguousarray(bbox),
                   False)
        return out

    def _binary_map(self, frame: np.ndarray) -> np.ndarray:
        """The on cells (uint8 0/1) of ``frame`` after the density threshold, the closing and the erosion."""
        if self.density_k > 1:
            # Density = mean count over a (2r+1)² cell window: a disk whose blades fired only where
            # they contrast with the ground behind them becomes one solid blob, a thin arm does not.
            if self._frame_f is None or self._frame_f.shape != frame.shape:
                self._frame_f = np.empty(frame.shape, dtype=np.float32)
            np.copyto(self._frame_f, frame)
            density = cv2.blur(self._frame_f, (self.density_k, self.density_k))
            np.greater_equal(density, self.min_events_per_cell, out=self._binary)
        else:
            # Integer counts against the threshold rounded up (the same cells): a float
            # threshold would make numpy convert every count.
            t = math.ceil(self.min_events_per_cell)
            if t > np.iinfo(frame.dtype).max:
                self._binary.fill(False)
            else:
                np.greater_equal(frame, frame.dtype.type(max(t, 0)), out=self._binary)
        binary = self._binary.view(np.uint8)
        c = self.closing_radius_cells()
        if c > 0:  # fill the holes a disk has where its blades did not contrast with the ground
            binary = cv2.morphologyEx(binary, cv2.MORPH_CLOSE, self._kernel(c))
        g = self.erosion_radius_cells()
        if g > 0:
            binary = cv2.erode(binary, self._kernel(g))
        return binary


@numba.njit(cache=True, nogil=True, inline="always")
def _in_window(win, j, x, dv):
    """Pixel x of the row at dv = y − v inside elliptical window j (the exact test)."""
    du = np.float64(x) - win[j, 0]
    return win[j, 2] * du * du + 2.0 * win[j, 3] * du * dv + win[j, 4] * dv * dv <= 1.0


@numba.njit(cache=True, nogil=True)
def _paint_windows(win, ox, oy, owner):
    """owner[y − oy, x − ox] = j + 1 for the first elliptical window ``win[j] = (u, v, A, B, C,
    x0, y0, x1, y1)`` holding pixel (x, y): x0 <= x <= x1, y0 <= y <= y1 and
    A du² + 2B du dv + C dv² <= 1 with (du, dv) = (x − u, y − v); 0 elsewhere.

    Along a row the form is A (du − m)² + c with m = −B dv / A: the window's pixels are
    |du − m| <= h, h = √(B² dv² − A (C dv² − 1)) / A. Pixels 2 px or more inside that interval
    are painted without the test (there the form is below 1 − 4 A (h − 1), far beyond its
    rounding error), pixels 2 px or more outside it are skipped (above 1 + 4 A (h + 1)); the
    pixels between, and every pixel of a row with h < 3, get the exact test: the same pixels
    as testing all of them."""
    owner[:, :] = 0
    h, w = owner.shape
    for j in range(win.shape[0] - 1, -1, -1):  # backwards: the first window holding a pixel paints it last
        xa = max(np.int64(np.ceil(win[j, 5])), ox)
        xb = min(np.int64(np.floor(win[j, 7])), ox + w - 1)
        ya = max(np.int64(np.ceil(win[j, 6])), oy)
        yb = min(np.int64(np.floor(win[j, 8])), oy + h - 1)
        A, B, C = win[j, 2], win[j, 3], win[j, 4]
        for y in range(ya, yb + 1):
            dv = np.float64(y) - win[j, 1]
            disc = B * B * dv * dv - A * (C * dv * dv - 1.0)
            half = np.sqrt(disc) / A if disc > 0.0 and A > 0.0 else 0.0
            if not (half >= 3.0 and np.isfinite(half)):
                for x in range(xa, xb + 1):
                    if _in_window(win, j, x, dv):
                        owner[y - oy, x - ox] = j + 1
                continue
            m = win[j, 0] - B * dv / A
            lo_out = max(np.int64(np.ceil(m - half - 2.0)), xa)
            lo_in = max(np.int64(np.ceil(m - half + 2.0)), xa)
            hi_in = min(np.int64(np.floor(m + half - 2.0)), xb)
            hi_out = min(np.int64(np.floor(m + half + 2.0)), xb)
            for x in range(lo_out, min(lo_in, hi_out + 1)):
                if _in_window(win, j, x, dv):
                    owner[y - oy, x - ox] = j + 1
            if hi_in >= lo_in:
                owner[y - oy, lo_in - ox : hi_in + 1 - ox] = j + 1
            for x in range(max(hi_in + 1, lo_in, lo_out), hi_out + 1):
                if _in_window(win, j, x, dv):
                    owner[y - oy, x - ox] = j + 1


@numba.njit(cache=True, nogil=True)
def _sum_windows(ev, owner, ox, oy, acc, box):
    """Add every event of ``ev`` to its re-detection window: ``owner[y − oy, x − ox]`` is 1 +
    the index of the first window holding pixel (x, y) (0: none; see :func:`_paint_windows`),
    ``acc[j]`` the integer event sums (n, Σx, Σy, Σx², Σxy, Σy²) and ``box[j]`` the event
    bounding box of window j − 1; row 0 takes the events outside every window, so that each
    event is added somewhere without a branch (which propeller an event belongs to is a coin
    flip for the branch predictor). The noise filter's pass counts its kept events per pixel
    instead (:func:`frontend.noise_filter._count_in_box`, :func:`_fold_window_hist`)."""
    oh = np.uint64(owner.shape[0])
    ow = np.uint64(owner.shape[1])
    flat = owner.reshape(-1)
    for i in range(ev.shape[0]):
        x = np.int64(ev[i].x)
        y = np.int64(ev[i].y)
        xx = np.uint64(x - ox)  # wraps to a huge value left of / above the box
        yy = np.uint64(y - oy)
        inside = (xx < ow) & (yy < oh)
        k = yy * ow + xx if inside else np.uint64(0)  # a select, then a load that is always in bounds
        j = np.int64(flat[k]) * np.int64(inside)
        acc[j, 0] += 1
        acc[j, 1] += x
        acc[j, 2] += y
        acc[j, 3] += x * x
        acc[j, 4] += x * y
        acc[j, 5] += y * y
        box[j, 0] = min(box[j, 0], x)
        box[j, 1] = min(box[j, 1], y)
        box[j, 2] = max(box[j, 2], x)
        box[j, 3] = max(box[j, 3], y)


@numba.njit(cache=True, nogil=True)
def _fold_window_hist(win, owner, hist, ox, oy, acc, box):
    """Add the per-pixel event counts ``hist`` (flat over ``owner``'s pixels, one slot more for
    the events of no pixel) to the windows' integer sums and boxes, as :func:`_sum_windows`
    would have added the events one by one (the same integers), visiting each window's own
    pixel box; then zero ``hist`` (reused by the next chunk)."""
    oh, ow = owner.shape
    big = np.iinfo(np.int64).max
    for j in range(win.shape[0]):
        xa = max(np.int64(np.ceil(win[j, 5])), ox)
        xb = min(np.int64(np.floor(win[j, 7])), ox + ow - 1)
        ya = max(np.int64(np.ceil(win[j, 6])), oy)
        yb = min(np.int64(np.floor(win[j, 8])), oy + oh - 1)
        lab = j + 1
        # Integer sums row by row (exact, so in any order): per row Σh, Σh x, Σh x², then the
        # row's y factors; without a branch per pixel (h is 0 off the window's own pixels).
        s0 = s1 = s2 = s3 = s4 = s5 = np.int64(0)
        bx0, by0, bx1, by1 = big, big, np.int64(-1), np.int64(-1)
        if xb < xa:
            continue
        for y in range(ya, yb + 1):
            base = (y - oy) * ow - ox
            hrow = hist[base + xa : base + xb + 1]
            orow = owner[y - oy, xa - ox : xb + 1 - ox]
            r0 = r1 = r2 = np.int64(0)
            rx0, rx1 = big, np.int64(-1)
            for i in range(hrow.shape[0]):
                x = xa + i
                h = np.int64(hrow[i]) * np.int64(orow[i] == lab)
                r0 += h
                r1 += h * x
                r2 += h * x * x
                rx0 = min(rx0, x if h != 0 else big)
                rx1 = max(rx1, x if h != 0 else np.int64(-1))
            if r0 != 0:
                s0 += r0
                s1 += r1
                s2 += y * r0
                s3 += r2
                s4 += y * r1
                s5 += y * y * r0
                bx0, bx1 = min(bx0, rx0), max(bx1, rx1)
                by0, by1 = min(by0, y), max(by1, y)
        acc[lab, 0] += s0
        acc[lab, 1] += s1
        acc[lab, 2] += s2
        acc[lab, 3] += s3
        acc[lab, 4] += s4
        acc[lab, 5] += s5
        box[lab, 0] = min(box[lab, 0], bx0)
        box[lab, 1] = min(box[lab, 1], by0)
        box[lab, 2] = max(box[lab, 2], bx1)
        box[lab, 3] = max(box[lab, 3], by1)
    hist[:] = 0


@dataclass
class RedetectWindows:
    """The re-detection windows of the tracked rows and their event sums, filled by
    :func:`_sum_windows` (the frontend does it in the noise filter's pass over the events).

    ``win`` (m, 9): centre, quadratic form and pixel box of each window; ``owner`` its first
    window (1-based, 0: none) of each pixel of the windows' union box, whose top-left pixel is
    (``ox``, ``oy``); ``acc`` (m + 1, 6) the integer event sums and ``box`` (m + 1, 4) the event
    boxes, row 0 for the events outside every window (exact: a chunk's sums stay far below
    2⁵³, so the float moments from them equal float accumulation). ``mom`` (m, 6) and ``bbox``
    (m, 4): the windows' rows.
    """

    win: np.ndarray
    owner: np.ndarray
    ox: int
    oy: int
    acc: np.ndarray
    box: np.ndarray

    @property
    def mom(self) -> np.ndarray:
        return self.acc[1:].astype(np.float64)

    @property
    def bbox(self) -> np.ndarray:
        return self.box[1:]


@numba.njit(cache=True, nogil=True)
def _window_params(u, v, semi_major, semi_minor, angle_deg, scale, margin_px):
    """(m, 9) windows (u, v, A, B, C, x0, y0, x1, y1) of the finite rows (see :func:`redetect_windows`)."""
    n = u.shape[0]
    win = np.empty((n, 9))
    m = 0
    for i in range(n):
        a = scale * max(np.float64(semi_major[i]), 1.0) + margin_px
        b = scale * max(np.float64(semi_minor[i]), 1.0) + margin_px
        th = np.float64(angle_deg[i]) * (np.pi / 180.0)
        c, s = np.cos(th), np.sin(th)
        uu, vv = np.float64(u[i]), np.float64(v[i])
        ext_x = np.sqrt((a * c) ** 2 + (b * s) ** 2)
        ext_y = np.sqrt((a * s) ** 2 + (b * c) ** 2)
        row = (uu, vv, c * c / a**2 + s * s / b**2, c * s * (1.0 / a**2 - 1.0 / b**2), s * s / a**2 + c * c / b**2,
               uu - ext_x, vv - ext_y, uu + ext_x, vv + ext_y)
        ok = True
        for k in range(9):
            if not np.isfinite(row[k]):
                ok = False
        if ok and m < 255:
            for k in range(9):
                win[m, k] = row[k]
            m += 1
    return win[:m]


def redetect_windows(tracked: np.ndarray, scale: float = 1.25, margin_px: float = 4.0,
                     sensor: tuple[int, int] = (65536, 65536), max_axis_px: float = math.inf) -> RedetectWindows:
    """The re-detection windows of the ``tracked`` rows (see :func:`redetect_in_windows`), their
    pixel-owner image clipped to the ``sensor`` (width, height), and zeroed sums.

    Window j is row j's ellipse with semi-axes a = ``scale``·max(semi-major, 1) + ``margin_px``,
    b likewise, same angle θ; as the quadratic form (du c + dv s)²/a² + (−du s + dv c)²/b² <= 1:
    A = c²/a² + s²/b², B = c s (1/a² − 1/b²), C = s²/a² + c²/b² (c, s = cos θ, sin θ), and its
    pixel box ± (√((a c)² + (b s)²), √((a s)² + (b c)²)) around the centre. The row's semi-axes
    are first capped at ``max_axis_px`` (the caller's largest radius one disk can have): a
    window that caught part of a neighbouring disk would otherwise grow with the axes it
    measured, catch more of it on the next chunk, and end on both disks.
    """
    major, minor = tracked["semi_major_px"], tracked["semi_minor_px"]
    if math.isfinite(max_axis_px):
        cap = np.float32(max_axis_px)
        major, minor = np.minimum(major, cap), np.minimum(minor, cap)
    win, owner, ox, oy, acc, box = _windows_and_owner(
        tracked["u_px"], tracked["v_px"], major, minor, tracked["angle_deg"],
        float(scale), float(margin_px), int(sensor[0]), int(sensor[1]))
    return RedetectWindows(win, owner, int(ox), int(oy), acc, box)


@numba.njit(cache=True, nogil=True)
def _windows_and_owner(u, v, semi_major, semi_minor, angle_deg, scale, margin_px, width, height):
    """:func:`redetect_windows` in one compiled call: (win, owner, ox, oy, acc, box)."""
    win = _window_params(u, v, semi_major, semi_minor, angle_deg, scale, margin_px)
    m = win.shape[0]
    acc = np.zeros((m + 1, 6), dtype=np.int64)
    box = np.empty((m + 1, 4), dtype=np.int64)
    box[:, :2] = np.iinfo(np.int64).max
    box[:, 2:] = -1
    ox = oy = 0
    owner = np.zeros((0, 0), dtype=np.uint8)
    if m:
        xmin, ymin, xmax, ymax = win[0, 5], win[0, 6], win[0, 7], win[0, 8]
        for j in range(1, m):
            xmin, ymin = min(xmin, win[j, 5]), min(ymin, win[j, 6])
            xmax, ymax = max(xmax, win[j, 7]), max(ymax, win[j, 8])
        ox, oy = max(np.int64(np.ceil(xmin)), 0), max(np.int64(np.ceil(ymin)), 0)
        x1 = min(np.int64(np.floor(xmax)), width - 1)
        y1 = min(np.int64(np.floor(ymax)), height - 1)
        if x1 >= ox and y1 >= oy:
            owner = np.empty((y1 - oy + 1, x1 - ox + 1), dtype=np.uint8)
            _paint_windows(win, ox, oy, owner)
    return win, owner, ox, oy, acc, box


def rows_from_window_moments(mom: np.ndarray, bbox: np.ndarray, t_s: float, min_events: int = 0,
                             min_major_px: float = 0.0) -> np.ndarray:
    """Detections from the windows' event sums (see :func:`redetect_in_windows`); the area is
    π a b of the ellipse."""
    ok = mom[:, 0] >= max(3, min_events)
    mom, bbox = np.ascontiguousarray(mom[ok], dtype=np.float64), np.ascontiguousarray(bbox[ok], dtype=np.int64)
    rows = np.zeros(len(mom), dtype=DETECTION_DTYPE)
    _fill_rows(rows, float(t_s), mom, _NO_AREA, bbox, True)
    return rows[rows["semi_major_px"] >= np.float32(min_major_px)]


_NO_AREA = np.zeros(0)


def rows_from_windows(windows: RedetectWindows, t_s: float, min_events: int = 0, min_major_px: float = 0.0) -> np.ndarray:
    """:func:`rows_from_window_moments` of ``windows`` (their integer sums) in one compiled call."""
    rows = np.zeros(max(len(windows.acc) - 1, 0), dtype=DETECTION_DTYPE)
    k = _window_rows(rows, windows.acc, windows.box, float(t_s), max(3, int(min_events)), np.float32(min_major_px))
    return rows[:k]


@numba.njit(cache=True, nogil=True)
def _window_rows(rows, acc, box, t_s, min_n, min_major):
    """Rows of the windows j (acc[j + 1]) with at least ``min_n`` events and a semi-major axis of
    at least ``min_major`` (float32), in window order, written to the front of ``rows``; returns
    their number. The same arithmetic as :func:`rows_from_window_moments`."""
    mom = np.empty((1, 6))
    bb = np.empty((1, 4), dtype=np.int64)
    no_area = np.zeros(0)
    k = 0
    for j in range(1, acc.shape[0]):
        if acc[j, 0] < min_n:
            continue
        for q in range(6):
            mom[0, q] = np.float64(acc[j, q])
        for q in range(4):
            bb[0, q] = box[j, q]
        _fill_rows(rows[k : k + 1], t_s, mom, no_area, bb, True)
        if rows[k].semi_major_px >= min_major:
            k += 1
    return k


def redetect_in_windows(events: np.ndarray, tracked: np.ndarray, t_s: float, scale: float = 1.25,
                        margin_px: float = 4.0, min_events: int = 0, min_major_px: float = 0.0) -> np.ndarray:
    """ROI-local re-detection around tracked propellers (the chunks between two full detections).

    For each tracked row (its centre already predicted to this chunk by the tracker) the window
    is its ellipse grown to semi-axes ``scale``·a + ``margin_px`` and ``scale``·b + ``margin_px``
    (same angle); the events inside it give the detection's centroid and PCA ellipse as in the
    module docstring (eq. 3). A disk moves a few pixels per chunk, far less than the margin the
    window leaves, so its events all fall inside; sparse clutter inside the window biases the
    axes little. Windows with fewer than ``min_events`` events or a semi-major axis below
    ``min_major_px`` give no row. (The frontend sums the windows inside the noise filter's pass,
    :meth:`frontend.noise_filter.NoiseFilter.filter`, then calls :func:`rows_from_window_moments`.)
    """
    if len(tracked) == 0:
        return np.zeros(0, dtype=DETECTION_DTYPE)
    if len(events) == 0:
        return np.zeros(0, dtype=DETECTION_DTYPE)
    w = redetect_windows(tracked, scale, margin_px, (int(events["x"].max()) + 1, int(events["y"].max()) + 1))
    if w.owner.size:
        _sum_windows(events, w.owner, w.ox, w.oy, w.acc, w.box)
    return rows_from_windows(w, t_s, min_events, min_major_px)


class HdbscanDetector:
    """HDBSCAN on subsampled event coordinates, PCA ellipse per cluster (paper Sec. III-B.2).

    Every k-th event is kept so that at most ``max_points`` reach HDBSCAN (a deterministic
    stride, so runs repeat exactly). Clusters with a semi-major axis below ``min_major_px`` or
    fewer than ``min_events`` events (the subsample count times the stride) are rejected.
    The minimum spanning tree is built with ``algorithm`` (HDBSCAN's Borůvka on a k-d tree by
    default: the fastest for 2-D points), on one thread.

    Between full detections (every ``hdbscan_full_every``-th chunk) the frontend re-detects the
    tracked propellers with :func:`redetect_in_windows` instead.
    """

    def __init__(self, max_points: int = 1500, min_cluster_size: int = 40, min_samples: int = 10,
                 min_major_px: float = 6.0, min_events: int = 200, algorithm: str = "boruvka_kdtree"):
        import hdbscan  # slow to import: only when this detector is chosen

        self._hdbscan = hdbscan
        self.max_points = int(max_points)
        self.min_cluster_size, self.min_samples = int(min_cluster_size), int(min_samples)
        self.min_major_px, self.min_events = float(min_major_px), int(min_events)
        self.algorithm = algorithm

    def detect(self, frame: np.ndarray | None, events: np.ndarray, t_s: float) -> np.ndarray:
        n = len(events)
        if n < max(self.min_cluster_size, 3):
            return np.zeros(0, dtype=DETECTION_DTYPE)
        stride = max(1, math.ceil(n / self.max_points))
        sub = events[::stride]
        pts = np.stack([sub["x"].astype(np.float64), sub["y"].astype(np.float64)], axis=1)
        if len(pts) < self.min_cluster_size:
            return np.zeros(0, dtype=DETECTION_DTYPE)
        clusterer = self._hdbscan.HDBSCAN(
            min_cluster_size=self.min_cluster_size, min_samples=self.min_samples, core_dist_n_jobs=1,
            algorithm=self.algorithm,
        )
        labels = clusterer.fit_predict(pts)
        n_clusters = int(labels.max()) + 1 if len(labels) else 0
        if n_clusters <= 0:
            return np.zeros(0, dtype=DETECTION_DTYPE)
        good = labels >= 0
        lab = labels[good]
        x, y = pts[good, 0], pts[good, 1]
        cnt = np.bincount(lab, minlength=n_clusters).astype(float)
        sx = np.bincount(lab, x, n_clusters)
        sy = np.bincount(lab, y, n_clusters)
        sxx = np.bincount(lab, x * x, n_clusters)
        sxy = np.bincount(lab, x * y, n_clusters)
        syy = np.bincount(lab, y * y, n_clusters)
        bbox = np.empty((n_clusters, 4), dtype=np.int64)
        for j in range(n_clusters):
            sel = lab == j
            bbox[j] = (x[sel].min(), y[sel].min(), x[sel].max(), y[sel].max())
        _, _, a, b, _ = ellipse_from_moments(cnt, sx, sy, sxx, sxy, syy)
        keep = (a >= self.min_major_px) & (cnt * stride >= self.min_events)
        area = np.pi * a * b
        rows = _rows(t_s, cnt[keep], sx[keep], sy[keep], sxx[keep], sxy[keep], syy[keep], area[keep], bbox[keep])
        rows["n_events"] = (cnt[keep] * stride).astype(np.int32)
        return rows
