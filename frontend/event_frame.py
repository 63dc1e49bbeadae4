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


@numba.njit(cache=True, nogil=True)
def _accumulate(x, y, cell_px, frame):
    rows, cols = frame.shape
    for i in range(x.shape[0]):
        r = np.int64(y[i]) // cell_px
        c = np.int64(x[i]) // cell_px
        if r < rows and c < cols:
            v = frame[r, c]
            if v < 65535:
                frame[r, c] = v + 1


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
        _accumulate(events["x"], events["y"], np.int64(cell_px), out)
    return out
