import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
REAL_DATA = ROOT.parent / "shared" / "data" / "real"

# Headless plotting everywhere in the tests.
os.environ.setdefault("MPLBACKEND", "Agg")


@pytest.fixture(scope="session")
def real_data() -> Path:
    """The real recordings beside the project (../shared/data/real); skip when absent."""
    if not REAL_DATA.is_dir():
        pytest.skip(f"real recordings not found at {REAL_DATA} (they live beside the project, not in a clone)")
    return REAL_DATA


def _minimal_meta_dict():
    """A complete, valid meta.toml mapping (X500-like vehicle, downward 1280x720 camera)."""
    from propsense.frames import R_FCU_CAMERA_DOWNWARD, rotmat_to_quat

    q = [float(v) for v in rotmat_to_quat(R_FCU_CAMERA_DOWNWARD)]
    motors = [
        {"id": 1, "position_m": [0.177, -0.177, 0.0], "spin": "ccw"},
        {"id": 2, "position_m": [-0.177, 0.177, 0.0], "spin": "ccw"},
        {"id": 3, "position_m": [0.177, 0.177, 0.0], "spin": "cw"},
        {"id": 4, "position_m": [-0.177, -0.177, 0.0], "spin": "cw"},
    ]
    return {
        "format_version": 1,
        "events": {"file": "events.raw", "format": "evt3"},
        "camera": {"width": 1280, "height": 720, "fx": 1000.0, "fy": 1000.0, "cx": 640.0, "cy": 360.0,
                   "distortion": [0.0, 0.0, 0.0, 0.0, 0.0]},
        "extrinsics": {"t_fcu_camera": [0.0, 0.0, -0.08], "q_fcu_camera": q},
        "vehicle": {"mass_kg": 2.0, "thrust_coefficient": 1.1e-5, "torque_coefficient": 1.6e-7,
                    "k_roll": -1e-3, "k_pitch": 1e-3, "hub_diagonal_m": 0.5, "propeller_radius_m": 0.127,
                    "blades": 2, "motors": motors},
    }



@pytest.fixture
def minimal_meta() -> dict:
    return _minimal_meta_dict()
