"""TUM trajectory files (``t x y z qx qy qz qw``), for evo and similar tools.

Orientation is written from roll and pitch with yaw set to 0 (yaw is not estimated).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..frames import rotmat_from_rpy, rotmat_to_quat


def write_tum(path: str | Path, estimates: np.ndarray) -> None:
    """Write ESTIMATE_DTYPE rows as a TUM trajectory (one line per state, space separated)."""
    roll = np.radians(estimates["roll_deg"])
    pitch = np.radians(estimates["pitch_deg"])
    R = np.stack([rotmat_from_rpy(r, p, 0.0) for r, p in zip(roll, pitch)]) if len(estimates) else np.zeros((0, 3, 3))
    q = rotmat_to_quat(R) if len(estimates) else np.zeros((0, 4))
    table = np.column_stack([estimates["t_s"], estimates["px"], estimates["py"], estimates["pz"], q])
    np.savetxt(path, table, fmt="%.9f", header="t x y z qx qy qz qw", comments="# ")
