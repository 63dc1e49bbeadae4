"""The apparent disk radius sizing the CC morphology: blob size, capped by the hub spacing."""

from pathlib import Path

import numpy as np

from frontend.frontend import apparent_disk_radius_px, radius_over_spacing
from propsense.records import DETECTION_DTYPE


def _rows(uv, b):
    r = np.zeros(len(uv), dtype=DETECTION_DTYPE)
    r["u_px"], r["v_px"] = np.asarray(uv, float).T
    r["semi_minor_px"] = b
    r["semi_major_px"] = b
    return r


def test_ratio_is_radius_over_neighbouring_hub_distance(minimal_meta):
    from propsense.config import parse_meta

    veh = parse_meta(minimal_meta, Path("meta.toml")).vehicle
    p = np.array([m.position_m[:2] for m in veh.motors])
    d = min(np.hypot(*(p[i] - p[j])) for i in range(len(p)) for j in range(len(p)) if i != j)
    assert np.isclose(radius_over_spacing(veh), veh.propeller_radius_m / d)


def test_single_disks_give_their_own_radius():
    square = [(100, 100), (140, 100), (140, 140), (100, 140)]  # spacing 40 px
    rows = _rows(square, 12.0)
    assert np.isclose(apparent_disk_radius_px(rows, rows, 0.36), 12.0)  # cap 0.36 * 40 = 14.4 px


def test_four_merged_disks_are_capped_by_the_spacing():
    # One round blob (b = 35 px) over four disks of ~12 px; the tracker still predicts the four
    # centres 40 px apart: the radius must fall to the spacing's 0.36 * 40 px, not grow to 35.
    merged = _rows([(120, 120)], 35.0)
    tracked = _rows([(100, 100), (140, 100), (140, 140), (100, 140)], 12.0)
    assert np.isclose(apparent_disk_radius_px(merged, tracked, 0.36), 14.4)
    # Alone (no spacing known) the blob's size is all there is.
    assert np.isclose(apparent_disk_radius_px(merged, merged, 0.36), 35.0)
