"""configs/robot.toml loading: the default file is valid, and every kind of broken file gives one
ConfigError, on one line, naming the offending key (or the line of a TOML syntax error)."""

from __future__ import annotations

import copy
import math
import re
import tomllib
from pathlib import Path
from typing import Any

import pytest

from rtcontrol import Robot
from rtcontrol.core.geometry import RobotParams
from rtcontrol.core.validate import ConfigError

ROBOT_TOML = Path(__file__).resolve().parents[1] / "configs" / "robot.toml"
BASE = tomllib.loads(ROBOT_TOML.read_text())


def to_toml(data: dict[str, Any]) -> str:
    """Minimal TOML writer for the robot file's shape (tables of scalars and lists)."""
    def val(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, list):
            return "[" + ", ".join(val(x) for x in v) + "]"
        if isinstance(v, float) and math.isinf(v):
            return "inf" if v > 0 else "-inf"
        if isinstance(v, float) and math.isnan(v):
            return "nan"
        return repr(v)

    out = []
    for name, table in data.items():
        if isinstance(table, dict):
            out.append(f"[{name}]")
            out += [f"{k} = {val(v)}" for k, v in table.items()]
        else:
            out.insert(0, f"{name} = {val(table)}")
    return "\n".join(out) + "\n"


def edited(path: str, value: Any = ..., delete: bool = False) -> dict[str, Any]:
    data = copy.deepcopy(BASE)
    *tables, key = path.split(".")
    t = data
    for name in tables:
        t = t[name]
    if delete:
        del t[key]
    else:
        t[key] = value
    return data


def load_error(tmp_path: Path, data: dict[str, Any] | str) -> ConfigError:
    p = tmp_path / "robot.toml"
    p.write_text(data if isinstance(data, str) else to_toml(data))
    with pytest.raises(ConfigError) as info:
        Robot.from_toml(p)
    msg = str(info.value)
    assert "\n" not in msg, msg
    assert msg.startswith(str(p)), msg
    return info.value


def test_default_file_is_valid_and_matches_robot_md() -> None:
    robot = Robot.from_toml(ROBOT_TOML)
    p = robot.params
    assert p.drive_axes[0] == (0.30, 0.30) and p.l1 == (0.30,) * 4 and p.l2 == (0.30,) * 4
    assert math.hypot(*p.attachments[0]) == pytest.approx(0.05)
    assert p.sigma == (1, 1, 1, 1)
    assert p.drive.counts_per_rev == 80_000
    assert p.drive.rad_per_count == pytest.approx(2 * math.pi / 80_000)
    assert p.drive.reflected_inertia == pytest.approx(1e-3)
    assert p.inertia.proximal_inertia_axis == pytest.approx(1.5e-2)
    # the toml writer used below round-trips the default file
    assert tomllib.loads(to_toml(BASE)) == BASE


def test_writer_round_trip_loads(tmp_path: Path) -> None:
    p = tmp_path / "robot.toml"
    p.write_text(to_toml(BASE))
    assert Robot.from_toml(p).params == RobotParams.from_dict(BASE)


@pytest.mark.parametrize("path", [
    "geometry.drive_axes", "geometry.proximal_length", "geometry.distal_length", "geometry.platform_radius",
    "geometry.attachment_angles_deg", "geometry.working_mode", "workspace.x", "workspace.psi",
    "inertia.platform_mass", "drive.gear_ratio", "encoder.lines", "friction.viscous",
    "limits.min_leg_singularity",
])
def test_missing_key_is_named(tmp_path: Path, path: str) -> None:
    err = load_error(tmp_path, edited(path, delete=True))
    assert err.key == path
    assert "missing" in str(err)


TABLES = ["geometry", "workspace", "inertia", "drive", "encoder", "friction", "limits"]


@pytest.mark.parametrize("table", TABLES)
def test_missing_table_is_named(tmp_path: Path, table: str) -> None:
    data = copy.deepcopy(BASE)
    del data[table]
    err = load_error(tmp_path, data)
    assert err.key.startswith(table + ".") or err.key == table


@pytest.mark.parametrize(("path", "value", "key"), [
    ("geometry.proximal_length", "0.3", "geometry.proximal_length[0]"),
    ("geometry.distal_length", [0.3, 0.3, 0.3], "geometry.distal_length"),
    ("geometry.platform_radius", True, "geometry.platform_radius"),
    ("geometry.drive_axes", [[0.3, 0.3], [-0.3, 0.3], [-0.3, -0.3]], "geometry.drive_axes"),
    ("geometry.drive_axes", [[0.3, 0.3], [-0.3, 0.3], [-0.3, -0.3], [0.3, "x"]], "geometry.drive_axes[3]"),
    ("geometry.working_mode", [1, 1, 0, 1], "geometry.working_mode"),
    ("encoder.lines", 2000.5, "encoder.lines"),
    ("encoder.zero_counts", [0, 0, 0], "encoder.zero_counts"),
    ("workspace.x", [0.1, -0.1], "workspace.x"),
    ("workspace.home", [0.0, 0.0], "workspace.home"),
    ("inertia.platform_mass", math.nan, "inertia.platform_mass"),
    ("drive.torque_limit", math.inf, "drive.torque_limit"),
    ("geometry", 3, "geometry"),
])
def test_wrong_type_or_shape_is_named(tmp_path: Path, path: str, value: Any, key: str) -> None:
    err = load_error(tmp_path, edited(path, value))
    # an element of a nested list may be named more precisely than the expected key
    assert err.key == key or err.key.startswith((key + ".", key + "[")), str(err)


@pytest.mark.parametrize(("path", "value", "key"), [
    ("geometry.proximal_length", -0.3, "geometry.proximal_length[0]"),
    ("geometry.distal_length", [0.3, 0.3, -0.3, 0.3], "geometry.distal_length[2]"),
    ("geometry.proximal_length", 0.0, "geometry.proximal_length[0]"),
    ("inertia.distal_mass", -0.3, "inertia.distal_mass"),
    ("drive.gear_ratio", -10.0, "drive.gear_ratio"),
    ("friction.smoothing_velocity", 0.0, "friction.smoothing_velocity"),
    ("limits.min_leg_singularity", 1.5, "limits.min_leg_singularity"),
])
def test_negative_or_zero_lengths_and_values(tmp_path: Path, path: str, value: Any, key: str) -> None:
    err = load_error(tmp_path, edited(path, value))
    assert err.key == key, str(err)
    assert re.search(r"must be (>|<)", str(err))


def test_zero_platform_radius_is_refused(tmp_path: Path) -> None:
    """r = 0 joins all distal arms at one point: psi would be unobservable and uncontrollable."""
    err = load_error(tmp_path, edited("geometry.platform_radius", 0.0))
    assert err.key == "geometry.platform_radius"
    assert "> 0" in str(err)


def test_unreachable_home_pose(tmp_path: Path) -> None:
    """Arms of 0.1 m cannot reach the platform at the centre (0.375 m away from each drive)."""
    data = edited("geometry.proximal_length", 0.1)
    data["geometry"]["distal_length"] = 0.1
    err = load_error(tmp_path, data)
    assert err.key == "workspace.home"
    assert "unreachable" in str(err)


def test_home_outside_the_workspace_box(tmp_path: Path) -> None:
    err = load_error(tmp_path, edited("workspace.home", [0.2, 0.0, 0.0]))
    assert err.key == "workspace.home"


def test_home_too_close_to_a_leg_singularity(tmp_path: Path) -> None:
    """Arms just long enough to reach the centre: the legs are nearly stretched there."""
    data = edited("geometry.proximal_length", 0.19)
    data["geometry"]["distal_length"] = 0.19
    err = load_error(tmp_path, data)
    assert err.key == "workspace.home"
    assert "singularity" in str(err)


def test_toml_syntax_error_names_the_line(tmp_path: Path) -> None:
    text = to_toml(BASE).replace("gear_ratio = 10.0", "gear_ratio = = 10.0")
    line = next(i for i, s in enumerate(text.splitlines(), 1) if "gear_ratio" in s)
    err = load_error(tmp_path, text)
    assert err.key == f"line {line}"
    assert "syntax" in str(err)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        Robot.from_toml(tmp_path / "nope.toml")


def test_not_utf8(tmp_path: Path) -> None:
    p = tmp_path / "robot.toml"
    p.write_bytes(b"[geometry]\nname = \"\xff\xfe\"\n")
    with pytest.raises(ConfigError, match="UTF-8"):
        Robot.from_toml(p)
