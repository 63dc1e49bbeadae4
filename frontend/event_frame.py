"""Event-frame accumulation (paper Sec. III-B): one count image per chunk.

The frame counts the chunk's (filtered) events on a grid of ``cell_px`` x ``cell_px`` pixel
cells: cell (r, c) holds the events with ``y // cell_px == r`` and ``x // cell_px == c``.
A 2-px cell keeps a 13-px propeller radius (0.127 m at 10 m with f = 1030 px) six cells across
while dividing the work of the morphology and the labelling by four.
"""

from __future__ import annotations

import numba
import numpy as np


def frame_shape(width: int, height: int, cell_px: int) -> tuple[int, int]:
    """(rows, cols) of the cell grid covering a ``width`` x ``height`` sensor."""
    return (-(-height // cell_px), -(-width // cell_px))


def cell_lookup(n_px: int, cell_px: int) -> np.ndarray:
    """Cell index of every pixel coordinate 0..65535 (a table lookup instead of a division per
    event); coordinates at or beyond ``n_px`` map to -1."""
    lut = np.full(65536, -1, dtype=np.int32)
    lut[:n_px] = np.arange(n_px, dtype=np.int32) // cell_px
    return lut


@numba.njit(cache=True, nogil=True)
def _accumulate(ev, col_of_x, row_of_y, frame):
    for i in range(ev.shape[0]):
        r = row_of_y[ev[i].y]
        c = col_of_x[ev[i].x]
        if r >= 0 and c >= 0:
            v = frame[r, c]
            if v < 65535:
                frame[r, c] = v + 1


_LUTS: dict = {}


def _luts(width: int, height: int, cell_px: int):
    key = (width, height, cell_px)
    if key not in _LUTS:
        _LUTS[key] = (cell_lookup(width, cell_px), cell_lookup(height, cell_px))
    return _LUTS[key]


def accumulate_frame(events: np.ndarray, width: int, height: int, cell_px: int, out: np.ndarray | None = None) -> np.ndarray:
    """Count image (uint16, saturating) of ``events`` on the ``cell_px`` grid.

    ``out`` (of :func:`frame_shape`) is zeroed and reused when given, so a stream of chunks
    allocates one frame.
    """
    shape = frame_shape(width, height, cell_px)
    if out is None:
        out = np.zeros(shape, dtype=np.uint16)
    else:
        out.fill(0)
    if len(events):
        col_of_x, row_of_y = _luts(width, height, cell_px)
        _accumulate(events, col_of_x, row_of_y, out)
    return out
