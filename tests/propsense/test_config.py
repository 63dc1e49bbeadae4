"""meta.toml: the loader accepts the documented schema and names the field it rejects."""

import numpy as np
import pytest

from propsense.config import load_meta, meta_to_dict, parse_meta, write_meta
from propsense.errors import ConfigError
from propsense.frames import R_FCU_CAMERA_DOWNWARD


def test_round_trip_through_toml(tmp_path, minimal_meta):
    meta = parse_meta(minimal_meta, tmp_path / "meta.toml")
    write_meta(meta, tmp_path / "meta.toml")
    again = load_meta(tmp_path)
    assert again.camera == meta.camera
    assert again.vehicle == meta.vehicle
    np.testing.assert_allclose(again.T_fcu_camera.R, R_FCU_CAMERA_DOWNWARD, atol=1e-12)
    assert meta_to_dict(again)["vehicle"]["motors"][0]["spin"] == "ccw"


def test_motor_sides_follow_flu_body_frame(tmp_path, minimal_meta):
    v = parse_meta(minimal_meta, tmp_path / "m.toml").vehicle
    assert sorted(v.right_motor_ids()) == [1, 4]  # y < 0 is the right side in FLU
    assert sorted(v.left_motor_ids()) == [2, 3]
    assert sorted(v.front_motor_ids()) == [1, 3]


@pytest.mark.parametrize(
    "mutate, field",
    [
        (lambda d: d["vehicle"].pop("mass_kg"), "vehicle.mass_kg"),
        (lambda d: d["camera"].__setitem__("fx", "wide"), "camera.fx"),
        (lambda d: d["camera"].__setitem__("width", 12.5), "camera.width"),
        (lambda d: d["vehicle"]["motors"][1].__setitem__("spin", "left"), "vehicle.motors[1].spin"),
        (lambda d: d["extrinsics"].__setitem__("t_fcu_camera", [0, 0]), "extrinsics.t_fcu_camera"),
        (lambda d: d.pop("events"), "events"),
        (lambda d: d["vehicle"].__setitem__("linear_drag_n_s_m", -0.1), "vehicle.linear_drag_n_s_m"),
        (lambda d: d["vehicle"].__setitem__("linear_drag_n_s_m", "some"), "vehicle.linear_drag_n_s_m"),
        (lambda d: d["vehicle"]["motors"].pop(), "vehicle.motors' has 3"),  # once a traceback in `run`
    ],
)
def test_bad_field_is_named(tmp_path, minimal_meta, mutate, field):
    d = minimal_meta
    mutate(d)
    with pytest.raises(ConfigError) as err:
        parse_meta(d, tmp_path / "meta.toml")
    assert field in str(err.value) and "meta.toml" in str(err.value)
    assert "\n" not in str(err.value)


def test_missing_and_invalid_toml_files(tmp_path):
    with pytest.raises(ConfigError, match="no meta.toml"):
        load_meta(tmp_path)
    (tmp_path / "meta.toml").write_text("[camera\nwidth=")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_meta(tmp_path)


def test_linear_drag_is_optional_and_round_trips(tmp_path, minimal_meta):
    """Absent: not known, and the estimators' drag κ is 0 (the paper's model); given: κ = k / m,
    written back by meta_to_dict."""
    v = parse_meta(minimal_meta, tmp_path / "meta.toml").vehicle
    assert v.linear_drag_n_s_m is None and v.drag_per_s == 0.0
    minimal_meta["vehicle"]["linear_drag_n_s_m"] = 0.25
    meta = parse_meta(minimal_meta, tmp_path / "meta.toml")
    assert meta.vehicle.drag_per_s == pytest.approx(0.25 / meta.vehicle.mass_kg)
    write_meta(meta, tmp_path / "meta.toml")
    assert load_meta(tmp_path).vehicle.linear_drag_n_s_m == 0.25
