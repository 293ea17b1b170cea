"""The flight configuration: CFG-1 (rejecting bad values with key, expected and actual),
CFG-2 (rejecting thruster layouts that cannot push in every direction) and CFG-3
(the shipped defaults are Table 4.1 of the thesis).

The thesis numbers are copied here as literals: nothing outside the repository is read.
Bad configurations are made by editing the shipped TOML text, or by editing its data
and writing it back with the small TOML writer below.
"""

from __future__ import annotations

import dataclasses
import math
import pickle
import re
import subprocess
import sys
import typing

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from flightsw.tick.allocation import LayoutError, ThrusterAllocator, ThrusterLayout
from flightsw import schema
from flightsw.cli import main as flightsw_main
from flightsw.config import (RUN_DURATION_MAX_S, ConfigError, FlightConfig, as_dict,
                             check_duration, default_config, default_config_text,
                             load_config, load_config_text, with_overrides)
from flightsw.tick.control.sac import SAC
from flightsw.tick.record import GROUPS

SOURCE = "platform.toml"
DEFAULT_TEXT = default_config_text()

PREFIX_LAYOUT = ("platform.toml: thrusters.nozzle: expected a layout that can push the "
                 "body in every direction (force and torque), got one that cannot push "
                 "along (fx, fy, tau) = ")


# ----------------------------------------------------------------------------------
# Helpers


def edit(old: str, new: str, count: int = 1, text: str = DEFAULT_TEXT) -> str:
    """The shipped text with ``old`` (which must occur exactly ``count`` times) replaced."""
    assert text.count(old) == count, f"{old!r} occurs {text.count(old)} times"
    return text.replace(old, new)


def message(text: str, source: str = SOURCE) -> str:
    with pytest.raises(ConfigError) as e:
        load_config_text(text, source=source)
    return str(e.value)


def errors(text: str, source: str = SOURCE) -> list[str]:
    """Every message of the ConfigError that loading ``text`` raises."""
    with pytest.raises(ConfigError) as e:
        load_config_text(text, source=source)
    assert str(e.value) == "\n".join(e.value.errors)
    return e.value.errors


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} as TOML")


def toml_dumps(data: dict, prefix: str = "") -> str:
    """A tiny TOML writer: scalars, lists, tables and arrays of tables."""
    lines, tables = [], []
    for k, v in data.items():
        if isinstance(v, dict):
            tables.append((k, v, False))
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            tables.append((k, v, True))
        else:
            lines.append(f"{k} = {_toml_value(v)}")
    for k, v, is_array in tables:
        name = f"{prefix}{k}"
        for item in (v if is_array else [v]):
            lines.append(f"\n[[{name}]]" if is_array else f"\n[{name}]")
            lines.append(toml_dumps(item, name + "."))
    return "\n".join(lines) + "\n"


def default_data() -> dict:
    return as_dict(default_config())


def with_nozzles(nozzles: list[dict]) -> str:
    """The default configuration with other nozzles (and a GPIO pin for each)."""
    from flightsw.config import GPIO_BOARD_PINS

    data = default_data()
    data["thrusters"]["nozzle"] = nozzles
    data["actuator"]["gpio"]["pins"] = list(GPIO_BOARD_PINS[:len(nozzles)])
    data["actuator"]["gpio"]["air_bearing_pin"] = 0
    return toml_dumps(data)


def nozzle(name, position, direction, thrust=0.25) -> dict:
    return {"name": name, "position_m": [float(p) for p in position],
            "direction": [float(d) for d in direction], "max_thrust_n": thrust}


def blocked_direction(msg: str) -> np.ndarray:
    m = re.fullmatch(re.escape(PREFIX_LAYOUT) + r"\(([^,]+), ([^,]+), ([^)]+)\)", msg)
    assert m, msg
    return np.array([float(g) for g in m.groups()])


def wrenches(nozzles: list[dict]) -> np.ndarray:
    """(3, n): (dx, dy, px dy - py dx) of each nozzle."""
    return np.array([[n["direction"][0], n["direction"][1],
                      n["position_m"][0] * n["direction"][1]
                      - n["position_m"][1] * n["direction"][0]] for n in nozzles]).T


def assert_really_blocked(msg: str, nozzles: list[dict]) -> None:
    """The direction the message names is one no nozzle pushes along."""
    u = blocked_direction(msg)
    assert np.abs(u).max() == pytest.approx(1.0)
    assert (u @ wrenches(nozzles) <= 1e-3).all(), (u, u @ wrenches(nozzles))


def test_toml_writer_round_trips_the_defaults():
    assert load_config_text(toml_dumps(default_data()), source=SOURCE) == default_config()


# ----------------------------------------------------------------------------------
# CFG-3: the shipped defaults are Table 4.1 of the thesis.


def test_cfg3_platform():
    c = default_config()
    assert isinstance(c, FlightConfig)
    assert c.schema == 1
    assert c.platform.mass_kg == 17.24
    assert c.platform.inertia_zz_kgm2 == 0.30
    assert c.platform.side_m == 0.30


def test_cfg3_table():
    c = default_config()
    # The thesis gives a 2.4 m x 3.7 m table; the config stores the extents along
    # table x (down) and y (right).
    assert sorted(c.table.size_m) == [2.4, 3.7]
    assert c.table.size_m == (3.7, 2.4)
    assert c.table.slope_acceleration_mps2 == (-0.0003, 0.001)


def test_cfg3_thrusters():
    c = default_config()
    assert c.thrusters.duty_max_percent == 100.0
    assert len(c.thrusters.nozzle) == 8
    assert [n.max_thrust_n for n in c.thrusters.nozzle] == [0.25] * 8
    assert len({n.name for n in c.thrusters.nozzle}) == 8
    # Two nozzles pushing along each of +x, -x, +y, -y.
    dirs = sorted(n.direction for n in c.thrusters.nozzle)
    assert dirs == sorted([(1.0, 0.0)] * 2 + [(-1.0, 0.0)] * 2
                          + [(0.0, 1.0)] * 2 + [(0.0, -1.0)] * 2)


def test_cfg3_loop_and_run():
    c = default_config()
    assert c.loop.rate_hz == 500.0
    assert c.period_s == 0.002
    assert c.run.duration_s == 180.0


def test_cfg3_guidance():
    g = default_config().guidance
    assert g.kind == "circle"
    assert g.center_m == (1.752, 1.206)
    assert g.radius_m == 0.8
    assert g.period_s == 180.0
    assert g.direction == "ccw"
    assert g.start == "initial-bearing"


def test_cfg3_control_pd_and_attitude():
    ctl = default_config().control
    assert ctl.gain_length_unit_m == 0.001
    assert ctl.pd.kp == 0.023
    assert ctl.pd.kd == 0.065
    assert ctl.attitude.kp == 0.33
    assert ctl.attitude.kd == 0.56


def test_cfg3_control_sac():
    sac = default_config().control.sac
    assert sac.settling_time_s == 12.0
    assert sac.damping_ratio == 0.9
    assert sac.alpha_m == 1.0
    assert sac.gamma_p_e == 1e-5
    assert sac.gamma_p_x == 8e-9
    assert sac.gamma_p_u == 8e-9
    assert sac.gamma_i_e == 1e-5
    assert sac.gamma_i_x == 1e-11
    assert sac.gamma_i_u == 1e-11
    assert sac.sigma_e == 0.4
    assert sac.sigma_x == 0.4
    assert sac.sigma_u == 0.4


def test_cfg3_sac_natural_frequency():
    c = default_config()
    sac = SAC(c.control.sac, c.control.gain_length_unit_m, [0.0] * 6, [0.0] * 6,
              [0.0] * 2, [0.0] * len(GROUPS["sac"]))
    # omega_n = 4 / (ts zeta) = 4 / (12 * 0.9), eq. (3.5)
    assert sac.omega_n == pytest.approx(0.37037, abs=5e-6)
    assert sac.omega_n == pytest.approx(4.0 / (12.0 * 0.9), rel=1e-12)


def test_cfg3_default_config_is_the_shipped_text_and_cached():
    assert load_config_text(DEFAULT_TEXT, source=SOURCE) == default_config()
    assert default_config() is default_config()
    assert load_config(None) == default_config()


# ----------------------------------------------------------------------------------
# CFG-1: unknown keys, wrong types, missing and non-physical values.

TOP_KEYS = ("schema, platform, table, thrusters, loop, estimator, guidance, control, run, "
            "pose, actuator, telemetry, safety")

CFG1_CASES = [
    pytest.param(
        "schema = 1", "schema = 1\nfoo = 2",
        f"platform.toml: foo: unknown key (expected one of: {TOP_KEYS}), got 'foo'",
        id="unknown-top-level"),
    pytest.param(
        "[platform]", "[platformx]",
        [f"platform.toml: platformx: unknown key (expected one of: {TOP_KEYS}), "
         "got 'platformx'",
         "platform.toml: platform: expected a table, got nothing (the key is missing)"],
        id="unknown-section"),
    pytest.param(
        "kp = 0.023", "kpp = 0.023",
        ["platform.toml: control.pd.kpp: unknown key (expected one of: kp, kd), got 'kpp'",
         "platform.toml: control.pd.kp: expected a number in [0, 1000] (N per gain length "
         "unit), got nothing (the key is missing)"],
        id="unknown-nested"),
    pytest.param(
        "[control.pd]", "[control.pdd]",
        ["platform.toml: control.pdd: unknown key (expected one of: position, "
         "gain_length_unit_m, pd, sac, attitude), got 'pdd'",
         "platform.toml: control.pd: expected a table, got nothing (the key is missing)"],
        id="unknown-nested-section"),
    pytest.param(
        "mass_kg = 17.24", 'mass_kg = "17.24"',
        "platform.toml: platform.mass_kg: expected a number in [0.1, 1000] (kg), got '17.24'",
        id="string-for-number"),
    pytest.param(
        "mass_kg = 17.24", "mass_kg = true",
        "platform.toml: platform.mass_kg: expected a number in [0.1, 1000] (kg), got True",
        id="bool-for-number"),
    pytest.param(
        "size_m = [3.7, 2.4]", "size_m = [3.7, 2.4, 1.0]",
        "platform.toml: table.size_m: expected a list of 2 numbers, each in [0.5, 50] "
        "(m, extent along table x and y), got [3.7, 2.4, 1.0]",
        id="vector-too-long"),
    pytest.param(
        "slope_acceleration_mps2 = [-0.0003, 0.001]", "slope_acceleration_mps2 = [-0.0003]",
        "platform.toml: table.slope_acceleration_mps2: expected a list of 2 numbers, "
        "each in [-1, 1] (m/s^2), got [-0.0003]",
        id="vector-too-short"),
    pytest.param(
        "size_m = [3.7, 2.4]", "size_m = 3.7",
        "platform.toml: table.size_m: expected a list of 2 numbers, each in [0.5, 50] "
        "(m, extent along table x and y), got 3.7",
        id="scalar-for-vector"),
    pytest.param(
        "size_m = [3.7, 2.4]", 'size_m = [3.7, "a"]',
        "platform.toml: table.size_m: expected a list of 2 numbers, each in [0.5, 50] "
        "(m, extent along table x and y), got [3.7, 'a']",
        id="string-in-vector"),
    pytest.param(
        "size_m = [3.7, 2.4]", "size_m = [3.7, -2.4]",
        "platform.toml: table.size_m: expected a list of 2 numbers, each in [0.5, 50] "
        "(m, extent along table x and y), got [3.7, -2.4]",
        id="negative-in-vector"),
    pytest.param(
        "kp = 0.023", "# kp removed",
        "platform.toml: control.pd.kp: expected a number in [0, 1000] "
        "(N per gain length unit), got nothing (the key is missing)",
        id="missing-pd-kp"),
    pytest.param(
        "schema = 1", "",
        "platform.toml: schema: expected an integer in [1, 1], got nothing (the key is missing)",
        id="missing-schema"),
    pytest.param(
        "mass_kg = 17.24", "mass_kg = -17.24",
        "platform.toml: platform.mass_kg: expected a number in [0.1, 1000] (kg), got -17.24",
        id="negative-mass"),
    pytest.param(
        "mass_kg = 17.24", "mass_kg = inf",
        "platform.toml: platform.mass_kg: expected a number in [0.1, 1000] (kg), got inf",
        id="infinite-mass"),
    pytest.param(
        "mass_kg = 17.24", "mass_kg = nan",
        "platform.toml: platform.mass_kg: expected a number in [0.1, 1000] (kg), got nan",
        id="nan-mass"),
    pytest.param(
        "radius_m = 0.8", "radius_m = 0",
        "platform.toml: guidance.radius_m: expected a number in [0.01, 25] (m), got 0",
        id="zero-radius"),
    pytest.param(
        "duty_max_percent = 100.0", "duty_max_percent = 120",
        "platform.toml: thrusters.duty_max_percent: expected a number in [1, 100] (%), got 120",
        id="duty-120"),
    pytest.param(
        "duty_max_percent = 100.0", "duty_max_percent = 0",
        "platform.toml: thrusters.duty_max_percent: expected a number in [1, 100] (%), got 0",
        id="duty-0"),
    pytest.param(
        "kd = 0.065", "kd = -0.065",
        "platform.toml: control.pd.kd: expected a number in [0, 1000] "
        "(N per gain length unit per s), got -0.065",
        id="negative-pd-gain"),
    pytest.param(
        "kp = 0.33", "kp = -0.33",
        "platform.toml: control.attitude.kp: expected a number in [0, 100] (N m/rad), "
        "got -0.33",
        id="negative-attitude-gain"),
    pytest.param(
        "gamma_p_e = 1.0e-5", "gamma_p_e = -1.0e-5",
        "platform.toml: control.sac.gamma_p_e: expected a number in [0, 1000000], "
        "got -1e-05",
        id="negative-sac-gain"),
    pytest.param(
        "rate_hz = 500.0              # timestep", "rate_hz = 20000.0 # timestep",
        "platform.toml: loop.rate_hz: expected a number in [1, 10000] (Hz), got 20000.0",
        id="rate-too-high"),
    pytest.param(
        'position = "sac"', 'position = "lqr"',
        "platform.toml: control.position: expected one of 'pd', 'sac', got 'lqr'",
        id="choice-lqr"),
    pytest.param(
        'kind = "circle"', 'kind = "square"',
        "platform.toml: guidance.kind: expected one of 'circle', 'hold', got 'square'",
        id="choice-square"),
    pytest.param(
        "schema = 1", "schema = 2",
        "platform.toml: schema: expected an integer in [1, 1], got 2",
        id="schema-2"),
    pytest.param(
        "schema = 1", "schema = 1.0",
        "platform.toml: schema: expected an integer in [1, 1], got 1.0",
        id="schema-float"),
    pytest.param(
        'name = "+x@-y"', 'name = 5',
        "platform.toml: thrusters.nozzle[1].name: expected a string, got 5",
        id="nozzle-name-not-string"),
    pytest.param(
        'name = "+x@-y"', 'name = "+x@+y"',
        "platform.toml: thrusters.nozzle[1].name: expected a name not used by another "
        "nozzle, got '+x@+y'",
        id="duplicate-nozzle-name"),
]


@pytest.mark.parametrize("old, new, expected", CFG1_CASES)
def test_cfg1_rejects_with_exact_message(old, new, expected):
    expected = [expected] if isinstance(expected, str) else expected
    assert errors(edit(old, new)) == expected
    assert message(edit(old, new)) == "\n".join(expected)


def test_cfg1_source_name_is_used():
    assert message(edit("mass_kg = 17.24", "mass_kg = -1"), source="lab.toml") == (
        "lab.toml: platform.mass_kg: expected a number in [0.1, 1000] (kg), got -1")


def test_cfg1_table_of_wrong_type():
    data = default_data()
    data["platform"] = 3
    assert message(toml_dumps(data)) == "platform.toml: platform: expected a table, got 3"
    text = edit("[control.pd]", "[[control.pd]]")
    assert message(text) == "platform.toml: control.pd: expected a table, got an array of tables"


def test_cfg1_nozzle_direction_not_a_unit_vector():
    data = default_data()
    data["thrusters"]["nozzle"][3]["direction"] = [0.6, 0.6]
    assert message(toml_dumps(data)) == (
        "platform.toml: thrusters.nozzle[3].direction: expected a unit vector "
        "(length 1 within 0.001), got [0.6, 0.6] (length 0.8485)")
    data["thrusters"]["nozzle"][3]["direction"] = [-1.002, 0.0]
    assert message(toml_dumps(data)) == (
        "platform.toml: thrusters.nozzle[3].direction: expected a unit vector "
        "(length 1 within 0.001), got [-1.002, 0.0] (length 1.002)")
    data["thrusters"]["nozzle"][3]["direction"] = [0.0, 0.0]
    assert message(toml_dumps(data)) == (
        "platform.toml: thrusters.nozzle[3].direction: expected a unit vector "
        "(length 1 within 0.001), got [0.0, 0.0] (length 0)")


def test_cfg1_nearly_unit_direction_is_accepted():
    data = default_data()
    data["thrusters"]["nozzle"][3]["direction"] = [-0.9995, 0.0]
    cfg = load_config_text(toml_dumps(data), source=SOURCE)
    assert cfg.thrusters.nozzle[3].direction == (-0.9995, 0.0)
    # The layout plans with the normalised direction.
    layout = ThrusterLayout.from_config(cfg.thrusters)
    assert layout.directions[3] == pytest.approx([-1.0, 0.0], abs=1e-15)


def test_cfg1_duplicate_nozzle_name_later_in_the_list():
    data = default_data()
    data["thrusters"]["nozzle"][5]["name"] = "-x@-y"
    assert message(toml_dumps(data)) == (
        "platform.toml: thrusters.nozzle[5].name: expected a name not used by another "
        "nozzle, got '-x@-y'")


@pytest.mark.parametrize("count", [0, 1, 2, 3])
def test_cfg1_fewer_than_four_nozzles(count):
    nozzles = default_data()["thrusters"]["nozzle"][:count]
    assert message(with_nozzles(nozzles)) == (
        "platform.toml: thrusters.nozzle: expected at least 4 nozzles (one more than the "
        f"3 degrees of freedom: nozzles only push), got {count}")


def test_cfg1_missing_nozzle_list():
    data = default_data()
    del data["thrusters"]["nozzle"]
    assert message(toml_dumps(data)) == (
        "platform.toml: thrusters.nozzle: expected an array of tables, got nothing "
        "(the key is missing)")


def test_cfg1_integers_are_accepted_as_numbers_and_stored_as_floats():
    cfg = load_config_text(edit("mass_kg = 17.24", "mass_kg = 17"), source=SOURCE)
    assert cfg.platform.mass_kg == 17.0 and type(cfg.platform.mass_kg) is float
    cfg = load_config_text(edit("size_m = [3.7, 2.4]", "size_m = [4, 3]"), source=SOURCE)
    assert cfg.table.size_m == (4.0, 3.0)
    assert all(type(v) is float for v in cfg.table.size_m)


def test_cfg1_optional_key_has_its_default_and_is_checked():
    assert default_config().guidance.start_phase_deg == 0.0
    text = edit('start = "initial-bearing"', 'start = "fixed"\nstart_phase_deg = 45')
    cfg = load_config_text(text, source=SOURCE)
    assert (cfg.guidance.start, cfg.guidance.start_phase_deg) == ("fixed", 45.0)
    text = edit('start = "initial-bearing"', 'start = "fixed"\nstart_phase_deg = "north"')
    assert message(text) == ("platform.toml: guidance.start_phase_deg: expected a number "
                             "in [-360, 360] (deg, from table +x), got 'north'")


@settings(max_examples=40, deadline=None, database=None)
@given(st.one_of(st.floats(max_value=0.1, exclude_max=True),
                 st.floats(min_value=1000.0, exclude_min=True)))
@example(math.nan)
@example(math.inf)
@example(5e-324)
@example(0.09999999999999999)
@example(1000.0000000000001)
def test_cfg1_any_mass_outside_its_range_is_rejected(mass):
    text = edit("mass_kg = 17.24", f"mass_kg = {_toml_value(mass)}")
    assert errors(text) == [
        f"platform.toml: platform.mass_kg: expected a number in [0.1, 1000] (kg), got {mass!r}"]


@settings(max_examples=40, deadline=None, database=None)
@given(st.floats(min_value=0.1, max_value=1000.0))
@example(0.1)
@example(1000.0)
def test_cfg1_any_mass_in_its_range_is_accepted(mass):
    cfg = load_config_text(edit("mass_kg = 17.24", f"mass_kg = {_toml_value(mass)}"),
                           source=SOURCE)
    assert cfg.platform.mass_kg == mass


@settings(max_examples=40, deadline=None, database=None)
@given(st.one_of(st.floats(max_value=1.0, allow_nan=False),
                 st.floats(min_value=1.0, max_value=100.0),
                 st.floats(min_value=100.0, exclude_min=True)))
@example(100.0)
@example(1.0)
@example(0.9999999999999999)
@example(0.0)
@example(-0.0)
@example(1e-200)
@example(100.00000000000001)
@example(math.inf)
def test_cfg1_duty_max_percent_bounds(duty):
    text = edit("duty_max_percent = 100.0", f"duty_max_percent = {_toml_value(duty)}")
    if 1.0 <= duty <= 100.0:
        cfg = load_config_text(text, source=SOURCE)
        assert cfg.thrusters.duty_max_percent == duty
    else:
        assert message(text) == ("platform.toml: thrusters.duty_max_percent: expected a "
                                 f"number in [1, 100] (%), got {duty!r}")


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
@pytest.mark.parametrize("old, new", [
    ("duty_max_percent = 100.0", "duty_max_percent = 1e-200"),
    ("max_thrust_n = 0.25", "max_thrust_n = 1e-160"),
    ("max_thrust_n = 0.25", "max_thrust_n = 1e160"),
])
def test_cfg1_extreme_thrust_is_handled(old, new):
    text = edit(old, new, count=DEFAULT_TEXT.count(old))
    try:
        cfg = load_config_text(text, source=SOURCE)
    except ConfigError:
        return  # rejecting it is fine
    layout = ThrusterLayout.from_config(cfg.thrusters)
    assert np.isfinite(layout.P).all()
    np.testing.assert_allclose(layout.B @ layout.P, np.eye(3), atol=1e-9)


# ----------------------------------------------------------------------------------
# CFG-2: a layout that cannot push in every direction (force and torque) is rejected.


def test_cfg2_all_nozzles_push_plus_x():
    nozzles = [nozzle("a", (-0.15, 0.075), (1, 0)), nozzle("b", (-0.15, -0.075), (1, 0)),
               nozzle("c", (0.15, 0.075), (1, 0)), nozzle("d", (0.0, 0.0), (1, 0))]
    msg = message(with_nozzles(nozzles))
    # No nozzle pushes along y at all: both +y and -y are blocked (the sign of the
    # reported direction comes from an SVD).
    assert msg in (PREFIX_LAYOUT + "(0, -1, 0)", PREFIX_LAYOUT + "(0, 1, 0)")
    assert_really_blocked(msg, nozzles)


def test_cfg2_default_without_the_minus_y_nozzles():
    nozzles = [n for n in default_data()["thrusters"]["nozzle"] if n["direction"] != [0.0, -1.0]]
    assert len(nozzles) == 6
    msg = message(with_nozzles(nozzles))
    assert msg == PREFIX_LAYOUT + "(0, -1, 0)"
    assert_really_blocked(msg, nozzles)


def test_cfg2_default_without_the_minus_x_nozzles():
    nozzles = [n for n in default_data()["thrusters"]["nozzle"] if n["direction"] != [-1.0, 0.0]]
    msg = message(with_nozzles(nozzles))
    assert msg == PREFIX_LAYOUT + "(-1, 0, 0)"
    assert_really_blocked(msg, nozzles)


@pytest.mark.parametrize("nozzles", [
    pytest.param([nozzle("a", (0.15, 0.0), (-1, 0)), nozzle("b", (-0.15, 0.0), (1, 0)),
                  nozzle("c", (0.0, 0.15), (0, -1)), nozzle("d", (0.0, -0.15), (0, 1))],
                 id="radial-inward-on-axes"),
    pytest.param([nozzle("a", (0.15, 0.0), (1, 0)), nozzle("b", (-0.15, 0.0), (-1, 0)),
                  nozzle("c", (0.0, 0.15), (0, 1)), nozzle("d", (0.0, -0.15), (0, -1))],
                 id="radial-outward-on-axes"),
    pytest.param([nozzle("a", (0.15, 0.15), (-math.sqrt(0.5), -math.sqrt(0.5))),
                  nozzle("b", (-0.15, -0.15), (math.sqrt(0.5), math.sqrt(0.5))),
                  nozzle("c", (0.15, -0.15), (-math.sqrt(0.5), math.sqrt(0.5))),
                  nozzle("d", (-0.15, 0.15), (math.sqrt(0.5), -math.sqrt(0.5)))],
                 id="corners-pushing-through-centre"),
])
def test_cfg2_no_torque_possible(nozzles):
    msg = message(with_nozzles(nozzles))
    assert msg in (PREFIX_LAYOUT + "(0, 0, 1)", PREFIX_LAYOUT + "(0, 0, -1)")
    assert_really_blocked(msg, nozzles)


def test_cfg2_torque_in_one_sense_only():
    # Four nozzles at the corners of a square, all pushing counter-clockwise: they
    # span every force but only positive torque.
    nozzles = []
    for k in range(4):
        a = math.radians(90 * k + 45)
        nozzles.append(nozzle(f"t{k}", (0.1 * math.cos(a), 0.1 * math.sin(a)),
                              (-math.sin(a), math.cos(a))))
    msg = message(with_nozzles(nozzles))
    assert msg.startswith(PREFIX_LAYOUT)
    assert_really_blocked(msg, nozzles)
    # With positive torque from every nozzle, some blocked direction has tau < 0.
    assert blocked_direction(msg)[2] < 0


def test_cfg2_layout_error_from_allocation_directly():
    cfg = default_config()
    bad = dataclasses.replace(cfg.thrusters, nozzle=tuple(
        n for n in cfg.thrusters.nozzle if n.direction != (0.0, -1.0)))
    with pytest.raises(LayoutError) as e:
        ThrusterLayout.from_config(bad)
    assert str(e.value) == ("expected a layout that can push the body in every direction "
                            "(force and torque), got one that cannot push along "
                            "(fx, fy, tau) = (0, -1, 0)")


def _hexagon() -> list[dict]:
    """Six nozzles at the corners of a hexagon pushing tangentially, alternately
    counter-clockwise and clockwise: no two are opposed."""
    out = []
    for k in range(6):
        a = math.radians(60 * k)
        s = 1.0 if k % 2 == 0 else -1.0
        out.append(nozzle(f"h{k}", (0.15 * math.cos(a), 0.15 * math.sin(a)),
                          (-s * math.sin(a), s * math.cos(a))))
    return out


def _diagonal_plus_four() -> list[dict]:
    """Four corner nozzles pushing diagonally through the centre, and four on the
    +-x faces pushing along +-y (these give the torque)."""
    r = math.sqrt(0.5)
    return [nozzle("c1", (0.15, 0.15), (-r, -r)), nozzle("c2", (-0.15, -0.15), (r, r)),
            nozzle("c3", (0.15, -0.15), (-r, r)), nozzle("c4", (-0.15, 0.15), (r, -r)),
            nozzle("f1", (0.15, 0.0), (0, 1)), nozzle("f2", (0.15, 0.0), (0, -1)),
            nozzle("f3", (-0.15, 0.0), (0, 1)), nozzle("f4", (-0.15, 0.0), (0, -1))]


@pytest.mark.parametrize("nozzles", [pytest.param(_hexagon(), id="hexagon-tangential"),
                                     pytest.param(_diagonal_plus_four(), id="diagonal-plus-4")])
def test_cfg2_valid_non_default_layout_is_accepted(nozzles):
    cfg = load_config_text(with_nozzles(nozzles), source=SOURCE)
    assert [n.name for n in cfg.thrusters.nozzle] == [n["name"] for n in nozzles]
    layout = ThrusterLayout.from_config(cfg.thrusters)
    n = len(nozzles)
    assert layout.B.shape == (3, n)
    np.testing.assert_allclose(layout.B, wrenches(nozzles), atol=1e-12)
    np.testing.assert_allclose(layout.B @ layout.P, np.eye(3), atol=1e-12)
    if layout.unpaired:
        assert (layout.null >= 1.0 - 1e-12).all()
        np.testing.assert_allclose(layout.B @ layout.null, 0.0, atol=1e-9)
    # It can actually produce a small wrench in any direction, exactly and with
    # non-negative thrusts.
    achieved, thrust, duty = [0.0] * 7, [0.0] * n, [0.0] * n
    alloc = ThrusterAllocator(layout, [0.0] * 3, achieved, thrust, duty)
    for w in [(0.05, 0.0, 0.0), (-0.05, 0.0, 0.0), (0.0, 0.05, 0.0), (0.0, -0.05, 0.0),
              (0.0, 0.0, 0.005), (0.0, 0.0, -0.005), (-0.03, 0.02, -0.003)]:
        alloc.allocate(*w)
        assert min(thrust) >= 0.0
        assert max(thrust) <= 0.25
        np.testing.assert_allclose(layout.B @ np.array(thrust), w, atol=1e-12)
        assert achieved[3] == 1.0 and achieved[4] == 1.0


def test_cfg2_hexagon_has_no_opposed_pairs():
    layout = ThrusterLayout.from_config(
        load_config_text(with_nozzles(_hexagon()), source=SOURCE).thrusters)
    assert layout.pairs == ()
    assert layout.unpaired == tuple(range(6))


# ----------------------------------------------------------------------------------
# Loading from files.


def test_load_config_from_a_file(tmp_path):
    path = tmp_path / "lab.toml"
    path.write_text(DEFAULT_TEXT, encoding="utf-8")
    assert load_config(path) == default_config()
    assert load_config(str(path)) == default_config()


def test_load_config_names_the_file_in_value_errors(tmp_path):
    path = tmp_path / "lab.toml"
    path.write_text(edit("radius_m = 0.8", "radius_m = -0.8"), encoding="utf-8")
    with pytest.raises(ConfigError) as e:
        load_config(path)
    assert str(e.value) == "lab.toml: guidance.radius_m: expected a number in [0.01, 25] (m), got -0.8"


def test_load_config_missing_file(tmp_path):
    path = tmp_path / "nope.toml"
    with pytest.raises(ConfigError) as e:
        load_config(path)
    assert str(e.value) == f"{path}: expected a readable file, got: No such file or directory"


def test_load_config_unreadable_path(tmp_path):
    with pytest.raises(ConfigError) as e:
        load_config(tmp_path)
    assert str(e.value) == f"{tmp_path}: expected a readable file, got: Is a directory"


def test_config_error_is_a_value_error():
    assert issubclass(ConfigError, ValueError)


@pytest.mark.parametrize("bad", ["schema = = 1", "[platform\nmass_kg = 1", "x = [1, 2"])
def test_invalid_toml(tmp_path, bad):
    with pytest.raises(ConfigError) as e:
        load_config_text(bad, source="bad.toml")
    assert str(e.value).startswith("bad.toml: expected TOML, got a syntax error: ")
    path = tmp_path / "broken.toml"
    path.write_text(bad, encoding="utf-8")
    with pytest.raises(ConfigError) as e:
        load_config(path)
    assert str(e.value).startswith("broken.toml: expected TOML, got a syntax error: ")


# ----------------------------------------------------------------------------------
# with_overrides and frozen dataclasses.


def test_with_overrides_returns_a_changed_copy():
    cfg = default_config()
    new = with_overrides(cfg, **{"control.position": "pd", "run.duration_s": 20.0,
                                 "guidance.center_m": [1.9, 1.1]})
    assert new.control.position == "pd"
    assert new.run.duration_s == 20.0
    assert new.guidance.center_m == (1.9, 1.1)
    assert new != cfg
    # Everything else is unchanged, and the original too.
    assert new.control.sac == cfg.control.sac
    assert new.thrusters == cfg.thrusters
    assert cfg.control.position == "sac"
    assert cfg.run.duration_s == 180.0
    assert cfg.guidance.center_m == (1.752, 1.206)
    assert cfg == load_config_text(DEFAULT_TEXT, source=SOURCE)


def test_with_no_overrides_is_an_equal_copy():
    cfg = default_config()
    assert with_overrides(cfg) == cfg


def test_configuration_is_frozen():
    cfg = default_config()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.control.position = "pd"
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.control = None
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.thrusters.nozzle[0].max_thrust_n = 1.0
    assert isinstance(cfg.thrusters.nozzle, tuple)
    assert cfg.control.position == "sac"


@pytest.mark.parametrize("override, expected", [
    ({"control.position": "lqr"},
     "override: control.position: expected one of 'pd', 'sac', got 'lqr'"),
    ({"control.pd.kpp": 1.0},
     "override: control.pd.kpp: unknown key (expected one of: kp, kd), got 'kpp'"),
    ({"platform.mass_kg": -1.0},
     "override: platform.mass_kg: expected a number in [0.1, 1000] (kg), got -1.0"),
    ({"run.duration_s": True},
     "override: run.duration_s: expected a number in (0, 86400] (s), got True"),
    ({"zzz": 1}, f"override: zzz: unknown key (expected one of: {TOP_KEYS}), got 'zzz'"),
    ({"nope.x": 1}, "override: nope.x: unknown key (expected one of the tables of the top "
                    "level: platform, table, thrusters, loop, estimator, guidance, control, "
                    "run, pose, actuator, telemetry, safety), got 'nope'"),
    ({"control.pd.kp.x": 1},
     "override: control.pd.kp.x: unknown key (expected a table, but control.pd holds "
     "none), got 'kp'"),
    ({"thrusters.nozzle.8.max_thrust_n": 0.3},
     "override: thrusters.nozzle.8.max_thrust_n: unknown key (expected an index 0..7 of "
     "thrusters.nozzle), got '8'"),
    ({"thrusters.nozzle.-1.max_thrust_n": 0.3},
     "override: thrusters.nozzle.-1.max_thrust_n: unknown key (expected an index 0..7 of "
     "thrusters.nozzle), got '-1'"),
    ({"thrusters.nozzle.\u00b2.max_thrust_n": 0.3},
     "override: thrusters.nozzle.\u00b2.max_thrust_n: unknown key (expected an index 0..7 "
     "of thrusters.nozzle), got '\u00b2'"),
    ({"thrusters.nozzle.01.max_thrust_n": 0.3},
     "override: thrusters.nozzle.01.max_thrust_n: unknown key (expected an index 0..7 of "
     "thrusters.nozzle), got '01'"),
    ({"thrusters.nozzle.0": 1},
     "override: thrusters.nozzle.0: unknown key (expected a key of one of the tables of "
     "thrusters.nozzle: thrusters.nozzle.N.KEY), got '0'"),
    ({"thrusters.nozzel.0.max_thrust_n": 0.3},
     "override: thrusters.nozzel.0.max_thrust_n: unknown key (expected one of the tables "
     "of thrusters: nozzle), got 'nozzel'"),
    ({"thrusters.nozzle.0.max_thrust_n": 0.0},
     "override: thrusters.nozzle[0].max_thrust_n: expected a number in [0.001, 100] (N), "
     "got 0.0"),
])
def test_with_overrides_rejects_bad_values(override, expected):
    cfg = default_config()
    with pytest.raises(ConfigError) as e:
        with_overrides(cfg, **override)
    assert str(e.value) == expected
    assert cfg == default_config()


def test_with_overrides_checks_the_layout_too():
    cfg = default_config()
    nozzles = as_dict(cfg)["thrusters"]["nozzle"][:2]
    with pytest.raises(ConfigError) as e:
        with_overrides(cfg, **{"thrusters.nozzle": nozzles})
    assert e.value.errors == [
        "override: thrusters.nozzle: expected at least 4 nozzles (one more than the 3 "
        "degrees of freedom: nozzles only push), got 2",
        "override: actuator.gpio.pins: expected 2 pins (one per nozzle), got 8"]


def test_with_overrides_reaches_a_list_of_tables_by_index():
    cfg = default_config()
    new = with_overrides(cfg, **{"thrusters.nozzle.3.max_thrust_n": 0.3})
    assert [n.max_thrust_n for n in new.thrusters.nozzle] == [0.25] * 3 + [0.3] + [0.25] * 4
    assert cfg == default_config()


def test_with_overrides_accepts_the_configs_own_vector_values():
    cfg = default_config()
    new = with_overrides(cfg, **{"guidance.center_m": cfg.guidance.center_m})
    assert new == cfg
    moved = with_overrides(cfg, **{"guidance.center_m": (1.8, 1.3)})
    assert moved.guidance.center_m == (1.8, 1.3)


# ----------------------------------------------------------------------------------
# The command line.


def test_cli_config_show(capsys):
    assert flightsw_main(["config", "show"]) == 0
    out, err = capsys.readouterr()
    assert err == ""
    assert out == DEFAULT_TEXT
    assert load_config_text(out, source="shown.toml") == default_config()


def test_cli_config_check_default(tmp_path, capsys):
    path = tmp_path / "platform.toml"
    path.write_text(DEFAULT_TEXT, encoding="utf-8")
    assert flightsw_main(["config", "check", str(path)]) == 0
    out, err = capsys.readouterr()
    assert err == ""
    assert out == f"{path}: ok (8 nozzles, 500 Hz, sac position control)\n"


@pytest.mark.parametrize("old, new, expected", [
    ("mass_kg = 17.24", "mass_kg = -17.24",
     "flightsw: bad.toml: platform.mass_kg: expected a number in [0.1, 1000] (kg), got -17.24\n"),
    ("kp = 0.023", "kpp = 0.023",
     "flightsw: bad.toml: control.pd.kpp: unknown key (expected one of: kp, kd), got 'kpp'\n"
     "flightsw: bad.toml: control.pd.kp: expected a number in [0, 1000] (N per gain length "
     "unit), got nothing (the key is missing)\n"),
])
def test_cli_config_check_bad_file(tmp_path, capsys, old, new, expected):
    path = tmp_path / "bad.toml"
    path.write_text(edit(old, new), encoding="utf-8")
    assert flightsw_main(["config", "check", str(path)]) == 2
    out, err = capsys.readouterr()
    assert out == ""
    assert err == expected


def test_cli_config_check_missing_file(tmp_path, capsys):
    path = tmp_path / "missing.toml"
    assert flightsw_main(["config", "check", str(path)]) == 2
    out, err = capsys.readouterr()
    assert out == ""
    assert err == f"flightsw: {path}: expected a readable file, got: No such file or directory\n"


def test_cli_config_check_without_file_is_a_usage_error(capsys):
    assert flightsw_main(["config", "check"]) == 2       # argparse's refusal, returned
    out, err = capsys.readouterr()
    assert out == "" and "file" in err and err.startswith("usage: flightsw config check")


def test_cli_subprocess(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(edit('position = "sac"', 'position = "lqr"'), encoding="utf-8")
    p = subprocess.run([sys.executable, "-m", "flightsw", "config", "check", str(bad)],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2
    assert p.stdout == ""
    assert p.stderr == "flightsw: bad.toml: control.position: expected one of 'pd', 'sac', got 'lqr'\n"

    p = subprocess.run([sys.executable, "-m", "flightsw", "config", "show"],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 0
    assert load_config_text(p.stdout, source="shown.toml") == default_config()


# ----------------------------------------------------------------------------------
# Ranges that make physical sense: the value just outside each bound is refused with
# the exact message, the value just inside is accepted.


def below(x: float) -> float:
    return math.nextafter(x, -math.inf)


def above(x: float) -> float:
    return math.nextafter(x, math.inf)


def set_key(data: dict, key: str, value) -> None:
    """``data`` with ``key`` (``"thrusters.nozzle[3].max_thrust_n"``) set to ``value``."""
    parts = [int(p) if p.isdigit() else p for p in re.findall(r"[^.\[\]]+", key)]
    node = data
    for p in parts[:-1]:
        node = node[p]
    node[parts[-1]] = value


def text_with(**dotted) -> str:
    data = default_data()
    for key, value in dotted.items():
        set_key(data, key, value)
    return toml_dumps(data)


def load_with(**dotted) -> FlightConfig:
    return load_config_text(text_with(**dotted), source=SOURCE)


# The circle on a 0.5 m table; every rate at most 1 Hz; the widest circle.
SMALL_CIRCLE = {"guidance.center_m": [0.25, 0.25], "guidance.radius_m": 0.01}
LOOP_1HZ = {"telemetry.rate_hz": 1.0, "actuator.udp.rate_hz": 1.0,
            "actuator.serial.rate_hz": 1.0, "estimator.velocity_cutoff_hz": 0.5,
            "pose.timeout_s": 1.0}
LOOP_10KHZ = {"loop.rate_hz": 10000.0}
WIDE_CIRCLE = {"table.size_m": [50.0, 50.0], "guidance.center_m": [25.0, 25.0],
               "safety.geofence_margin_m": 0.0}

# key, expected, low, high, low excluded, value as written (a vector: both
# elements, or one), what else must change for the low and the high end to be accepted
BOUNDS = [
    ("platform.mass_kg", "a number in [0.1, 1000] (kg)", 0.1, 1000.0),
    ("platform.inertia_zz_kgm2", "a number in [1e-05, 1000] (kg m^2)", 1e-5, 1000.0),
    ("platform.side_m", "a number in [0.03, 5] (m)", 0.03, 5.0),
    ("table.size_m", "a list of 2 numbers, each in [0.5, 50] (m, extent along table x and y)",
     0.5, 50.0, False, lambda v: [v, v], SMALL_CIRCLE),
    ("table.slope_acceleration_mps2", "a list of 2 numbers, each in [-1, 1] (m/s^2)",
     -1.0, 1.0, False, lambda v: [v, v]),
    ("thrusters.duty_max_percent", "a number in [1, 100] (%)", 1.0, 100.0),
    ("thrusters.nozzle[3].max_thrust_n", "a number in [0.001, 100] (N)", 0.001, 100.0),
    ("thrusters.nozzle[3].position_m", "a list of 2 numbers, each in [-2.5, 2.5] (m)",
     -2.5, 2.5, False, lambda v: [v, -0.075]),
    ("loop.rate_hz", "a number in [1, 10000] (Hz)", 1.0, 10000.0, False, None, LOOP_1HZ),
    ("estimator.velocity_cutoff_hz", "a number in [0.01, 5000] (Hz)", 0.01, 5000.0,
     False, None, {}, LOOP_10KHZ),
    ("estimator.position_noise_m", "a number in [1e-06, 0.1] (m, standard deviation)",
     1e-6, 0.1, False, None, {}, {"estimator.max_position_sd_m": 10.0}),
    ("estimator.attitude_noise_rad", "a number in [1e-06, 0.1] (rad, standard deviation)",
     1e-6, 0.1, False, None, {}, {"estimator.max_attitude_sd_rad": 10.0}),
    ("estimator.position_process_noise", "a number in [1e-12, 100] (m^2/s^3)", 1e-12, 100.0,
     False, None, {}, {"estimator.max_position_sd_m": 1.0}),
    ("estimator.attitude_process_noise", "a number in [1e-12, 100] (rad^2/s^3)", 1e-12, 100.0,
     False, None, {}, {"estimator.max_attitude_sd_rad": 1.0}),
    ("estimator.gate_sigma", "a number in [0, 1000] (standard deviations, 0: no gate)",
     0.0, 1000.0),
    ("estimator.latency_s", "a number in [0, 0.5] (s)", 0.0, 0.5),
    ("estimator.max_position_sd_m", "a number in [0.001, 10] (m)", 0.001, 10.0, False, None,
     {"estimator.position_noise_m": 1e-4}),
    ("estimator.max_attitude_sd_rad", "a number in [0.001, 10] (rad)", 0.001, 10.0, False,
     None, {"estimator.attitude_noise_rad": 1e-4}),
    ("guidance.radius_m", "a number in [0.01, 25] (m)", 0.01, 25.0, False, None, {},
     WIDE_CIRCLE),
    ("guidance.period_s", "a number in [1, 10000000] (s)", 1.0, 1e7),
    ("guidance.start_phase_deg", "a number in [-360, 360] (deg, from table +x)",
     -360.0, 360.0),
    ("control.gain_length_unit_m", "a number in [1e-06, 1] (m)", 1e-6, 1.0),
    ("control.pd.kp", "a number in [0, 1000] (N per gain length unit)", 0.0, 1000.0),
    ("control.pd.kd", "a number in [0, 1000] (N per gain length unit per s)", 0.0, 1000.0),
    ("control.attitude.kp", "a number in [0, 100] (N m/rad)", 0.0, 100.0),
    ("control.attitude.kd", "a number in [0, 100] (N m s/rad)", 0.0, 100.0),
    ("control.sac.settling_time_s", "a number in [1, 3600] (s)", 1.0, 3600.0),
    ("control.sac.damping_ratio", "a number in [0.05, 20]", 0.05, 20.0),
    ("control.sac.alpha_m", "a number in [0.01, 100]", 0.01, 100.0),
    *[(f"control.sac.gamma_{g}", "a number in [0, 1000000]", 0.0, 1e6)
      for g in ("p_e", "p_x", "p_u", "i_e", "i_x", "i_u")],
    *[(f"control.sac.sigma_{g}", "a number in [0, 100] (1/s)", 0.0, 100.0)
      for g in ("e", "x", "u")],
    ("run.duration_s", "a number in (0, 86400] (s)", 0.0, 86400.0, True),
    ("pose.max_age_s", "a number in [0, 3600] (s)", 0.0, 3600.0),
    ("pose.start_timeout_s", "a number in (0, 3600] (s)", 0.0, 3600.0, True),
    ("pose.min_time_step_s", "a number in [1e-06, 0.1] (s)", 1e-6, 0.1),
    ("actuator.pwm_hz", "a number in [0.1, 1000] (Hz)", 0.1, 1000.0, False, None, {},
     {"actuator.min_on_time_s": 0.0}),
    ("actuator.min_on_time_s", "a number in [0, 1] (s)", 0.0, 1.0, False, None, {},
     {"actuator.pwm_hz": 0.5}),
    ("actuator.serial.baud", "an integer in [50, 12000000]", 50, 12_000_000),
    ("actuator.serial.rate_hz", "a number in [1, 10000] (Hz, frames per second)",
     1.0, 10000.0, False, None, {}, LOOP_10KHZ),
    ("actuator.udp.rate_hz", "a number in [1, 10000] (Hz, frames per second)",
     1.0, 10000.0, False, None, {}, LOOP_10KHZ),
    ("telemetry.rate_hz", "a number in [0.1, 10000] (Hz)", 0.1, 10000.0, False, None, {},
     LOOP_10KHZ),
    ("safety.max_consecutive_slips", "an integer in [1, 1000000000]", 1, 10**9),
    ("loop.watchdog_s", "a number in [0.002, 0.1] (s)", 0.002, 0.1),
    ("loop.priority", "an integer in [0, 98]", 0, 98),
]


def _bound_cases():
    for case in BOUNDS:
        key, expected, low, high, *rest = case
        low_open, shape, also_low, also_high = (rest + [False, None, {}, {}][len(rest):])
        shape = shape or (lambda v: v)
        integer = isinstance(low, int)
        out_low = low if low_open else (low - 1 if integer else below(low))
        in_low = above(low) if low_open else low
        out_high = high + 1 if integer else above(high)
        yield key, expected, shape(out_low), shape(in_low), also_low, "low"
        yield key, expected, shape(out_high), shape(high), also_high, "high"


BOUND_CASES = [pytest.param(*c, id=f"{c[0]}-{c[5]}") for c in _bound_cases()]


@pytest.mark.parametrize("key, expected, outside, inside, also, end", BOUND_CASES)
def test_bound_refuses_just_outside(key, expected, outside, inside, also, end):
    assert errors(text_with(**{key: outside})) == [
        f"platform.toml: {key}: expected {expected}, got {outside!r}"]


@pytest.mark.parametrize("key, expected, outside, inside, also, end", BOUND_CASES)
def test_bound_accepts_just_inside(key, expected, outside, inside, also, end):
    cfg = load_with(**also, **{key: inside})
    got = cfg
    for p in re.findall(r"[^.\[\]]+", key):
        got = got[int(p)] if p.isdigit() else getattr(got, p)
    assert got == (tuple(inside) if isinstance(inside, list) else inside)


def test_every_number_of_the_configuration_is_bounded():
    """Every number and integer of the flight configuration has a lower and an upper
    bound (a direction's range is the unit-vector check)."""
    unbounded = []

    def walk(cls, prefix):
        for f in dataclasses.fields(cls):
            m = f.metadata
            key = f"{prefix}{f.name}"
            if m["kind"] in ("table", "tables"):
                hint = typing.get_type_hints(cls)[f.name]
                sub = typing.get_args(hint)[0] if m["kind"] == "tables" else hint
                walk(sub, key + ".")
            elif m["kind"] in ("number", "integer", "vector", "integers") \
                    and key != "thrusters.nozzle.direction":
                if (m["gt"] is None and m["ge"] is None) or (m["lt"] is None and m["le"] is None):
                    unbounded.append(key)

    walk(FlightConfig, "")
    assert unbounded == []


def test_guidance_center_bounds():
    # Inside the bounds the circle check decides (a circle about the corner cannot fit).
    for outside in ([-5e-324, 1.206], [above(50.0), 1.206]):
        assert errors(text_with(**{"guidance.center_m": outside})) == [
            "platform.toml: guidance.center_m: expected a list of 2 numbers, each in "
            f"[0, 50] (m, table frame), got {outside!r}"]
    assert errors(text_with(**{"guidance.center_m": [0.0, 1.206]})) == [
        "platform.toml: guidance.radius_m: expected a circle inside the geofence (table "
        "3.7 x 2.4 m less 0.2 m), got radius 0.8 m about (0, 1.206)"]
    cfg = load_with(**{"table.size_m": [50.0, 2.4], "guidance.center_m": [49.0, 1.206]})
    assert cfg.guidance.center_m == (49.0, 1.206)


def test_pose_timeout_bounds():
    assert errors(text_with(**{"pose.timeout_s": 0.0})) == [
        "platform.toml: pose.timeout_s: expected a number in (0, 10] (s), got 0.0"]
    # Just above 0 the one-tick check refuses it.
    assert errors(text_with(**{"pose.timeout_s": 5e-324})) == [
        "platform.toml: pose.timeout_s: expected at least one tick (0.002 s), got 4.94066e-324"]
    assert load_with(**{"pose.timeout_s": 0.002}).pose.timeout_s == 0.002


def test_geofence_margin_bounds():
    assert errors(text_with(**{"safety.geofence_margin_m": above(25.0)})) == [
        "platform.toml: safety.geofence_margin_m: expected a number in [0, 25] (m), "
        f"got {above(25.0)!r}"]
    # 25 m is within the range; on the largest table it is half of it, refused.
    assert errors(text_with(**{**WIDE_CIRCLE, "safety.geofence_margin_m": 25.0})) == [
        "platform.toml: safety.geofence_margin_m: expected less than half the table "
        "(25 m), got 25"]
    assert load_with(**{"safety.geofence_margin_m": 0.0}).safety.geofence_margin_m == 0.0


@pytest.mark.parametrize("rate, cutoff", [(500.0, 251.0), (500.0, above(250.0)),
                                          (1.0, 0.75), (10000.0, above(5000.0))])
def test_velocity_cutoff_at_most_half_the_loop_rate(rate, cutoff):
    also = LOOP_1HZ if rate == 1.0 else {}
    msgs = errors(text_with(**{**also, "loop.rate_hz": rate,
                               "estimator.velocity_cutoff_hz": cutoff}))
    if cutoff > 5000.0:
        assert msgs == ["platform.toml: estimator.velocity_cutoff_hz: expected a number "
                        f"in [0.01, 5000] (Hz), got {cutoff!r}"]
    else:
        assert msgs == ["platform.toml: estimator.velocity_cutoff_hz: expected at most half "
                        f"the loop rate (loop.rate_hz / 2 = {rate / 2:g} Hz), got {cutoff!r}"]
        cfg = load_with(**{**also, "loop.rate_hz": rate,
                           "estimator.velocity_cutoff_hz": rate / 2})
        assert cfg.estimator.velocity_cutoff_hz == rate / 2


def test_the_estimators_values_that_must_agree():
    assert errors(text_with(**{"estimator.gate_sigma": 1.5})) == [
        "platform.toml: estimator.gate_sigma: expected 0 (no gate) or at least 2 (a narrower "
        "gate refuses good poses), got 1.5"]
    assert load_with(**{"estimator.gate_sigma": 0.0}).estimator.gate_sigma == 0.0
    assert load_with(**{"estimator.gate_sigma": 2.0}).estimator.gate_sigma == 2.0
    # the bound past which the estimate is lost above the mocap's own noise
    assert errors(text_with(**{"estimator.position_noise_m": 0.025})) == [
        "platform.toml: estimator.max_position_sd_m: expected more than twice "
        "estimator.position_noise_m (0.05), got 0.05"]
    assert errors(text_with(**{"estimator.max_attitude_sd_rad": 0.001})) == [
        "platform.toml: estimator.max_attitude_sd_rad: expected more than twice "
        "estimator.attitude_noise_rad (0.001), got 0.001"]
    # the prediction from the first pose over the latency (and 50 ms) inside the bound
    assert errors(text_with(**{"estimator.latency_s": 0.5,
                               "estimator.position_process_noise": 1.0})) == [
        "platform.toml: estimator.max_position_sd_m: expected more than the estimate's "
        "standard deviation 50 ms + estimator.latency_s after the first pose with "
        "estimator.position_process_noise (0.236), got 0.05"]
    assert load_with(**{"estimator.latency_s": 0.5}).estimator.latency_s == 0.5
    assert errors(text_with(**{"estimator.kind": "magic"})) == [
        "platform.toml: estimator.kind: expected one of 'kalman', 'difference', got 'magic'"]


def test_the_estimators_keys_have_defaults():
    """A configuration of the first release ([estimator] with velocity_cutoff_hz alone)
    still loads, and flies the Kalman filter with the documented defaults."""
    from flightsw.config import default_config_text, load_config_text

    text = default_config_text()
    head, rest = text.split("[estimator]\n", 1)
    rest = rest[rest.index("\n[") + 1:]
    cfg = load_config_text(head + "[estimator]\nvelocity_cutoff_hz = 5.0\n\n" + rest)
    e = cfg.estimator
    assert (e.kind, e.position_noise_m, e.attitude_noise_rad, e.position_process_noise,
            e.attitude_process_noise, e.gate_sigma, e.latency_s, e.max_position_sd_m,
            e.max_attitude_sd_rad) == ("kalman", 2e-4, 5e-4, 1.25e-4, 1.25e-4, 6.0, 0.0,
                                       0.05, 0.1)
    assert e == default_config().estimator


def test_min_time_step_at_most_the_max():
    assert errors(text_with(**{"pose.min_time_step_s": 0.1, "pose.max_time_step_s": 0.05})) \
        == ["platform.toml: pose.min_time_step_s: expected at most pose.max_time_step_s "
            "(0.05 s), got 0.1"]
    cfg = load_with(**{"pose.min_time_step_s": 0.05, "pose.max_time_step_s": 0.05})
    assert (cfg.pose.min_time_step_s, cfg.pose.max_time_step_s) == (0.05, 0.05)


def _many_nozzles(count: int) -> list[dict]:
    base = default_data()["thrusters"]["nozzle"]
    return [dict(base[i % 8], name=f"n{i}") for i in range(count)]


def test_at_most_64_nozzles():
    over = {"actuator.kind": "udp"}      # the GPIO has 26 pins
    assert len(load_with(**over, **{"thrusters.nozzle": _many_nozzles(64)})
               .thrusters.nozzle) == 64
    assert errors(text_with(**over, **{"thrusters.nozzle": _many_nozzles(65)})) == [
        "platform.toml: thrusters.nozzle: expected at most 64 nozzles (more than any "
        "platform carries), got 65"]


# ----------------------------------------------------------------------------------
# Every error at once.

FIVE_ERRORS = [
    ("mass_kg = 17.24", "mass_kg = 17.24\ncolour = \"red\"",
     "platform.toml: platform.colour: unknown key (expected one of: mass_kg, "
     "inertia_zz_kgm2, side_m), got 'colour'"),
    ("slope_acceleration_mps2 = [-0.0003, 0.001]", "",
     "platform.toml: table.slope_acceleration_mps2: expected a list of 2 numbers, each in "
     "[-1, 1] (m/s^2), got nothing (the key is missing)"),
    ("max_thrust_n = 0.25\n\n[[thrusters.nozzle]]\nname = \"+y@+x\"",
     "max_thrust_n = 1e308\n\n[[thrusters.nozzle]]\nname = \"+y@+x\"",
     "platform.toml: thrusters.nozzle[3].max_thrust_n: expected a number in [0.001, 100] "
     "(N), got 1e+308"),
    ("priority = 80 ", "priority = \"high\" ",
     "platform.toml: loop.priority: expected an integer in [0, 98], got 'high'"),
    ("velocity_cutoff_hz = 5.0", "velocity_cutoff_hz = 300.0",
     "platform.toml: estimator.velocity_cutoff_hz: expected at most half the loop rate "
     "(loop.rate_hz / 2 = 250 Hz), got 300.0"),
    ("period_s = 180.0", "period_s = 5e-324",
     "platform.toml: guidance.period_s: expected a number in [1, 10000000] (s), got 5e-324"),
    ("duration_s = 180.0", "duration_s = inf",
     "platform.toml: run.duration_s: expected a number in (0, 86400] (s), got inf"),
]


def five_errors_text() -> str:
    text = DEFAULT_TEXT
    # Edited from the last to the first, so that each edit finds its text.
    for old, new, _ in reversed(FIVE_ERRORS):
        text = edit(old, new, text=text)
    return text


def test_every_error_of_a_file_at_once_in_file_order():
    """An unknown key, a missing key, out-of-range values (one in an array of tables),
    a wrong type and a check across values: all of them, in the order of the file."""
    with pytest.raises(ConfigError) as e:
        load_config_text(five_errors_text(), source=SOURCE)
    expected = [m for _, _, m in FIVE_ERRORS]
    assert e.value.errors == expected
    assert str(e.value) == "\n".join(expected)
    assert str(e.value).split("\n")[0] == expected[0]


def test_cli_config_check_prints_every_error(tmp_path, capsys):
    path = tmp_path / "platform.toml"
    path.write_text(five_errors_text(), encoding="utf-8")
    assert flightsw_main(["config", "check", str(path)]) == 2
    out, err = capsys.readouterr()
    assert out == ""
    assert err == "".join(f"flightsw: {m}\n" for _, _, m in FIVE_ERRORS)


def test_errors_in_a_reordered_file_follow_the_file():
    # [run] before [platform], keys of [platform] reversed.
    data = default_data()
    data = {"run": {"duration_s": -1.0},
            **{k: v for k, v in data.items() if k != "run"}}
    data["platform"] = {"side_m": -1.0, "inertia_zz_kgm2": -1.0, "mass_kg": -1.0}
    assert [m.split(":")[1].strip() for m in errors(toml_dumps(data))] == [
        "run.duration_s", "platform.side_m", "platform.inertia_zz_kgm2", "platform.mass_kg"]


def test_checks_across_values_skip_what_was_invalid():
    # The loop rate is what four checks compare with: only its own error.
    assert errors(text_with(**{"loop.rate_hz": "fast"})) == [
        "platform.toml: loop.rate_hz: expected a number in [1, 10000] (Hz), got 'fast'"]
    # A nozzle without a direction: its error, no layout error; the other checks run.
    data = default_data()
    del data["thrusters"]["nozzle"][2]["direction"]
    data["thrusters"]["nozzle"][5]["name"] = "+x@+y"
    data["actuator"]["gpio"]["pins"][1] = 7
    assert errors(toml_dumps(data)) == [
        "platform.toml: thrusters.nozzle[2].direction: expected a list of 2 numbers "
        "(unit vector), got nothing (the key is missing)",
        "platform.toml: thrusters.nozzle[5].name: expected a name not used by another "
        "nozzle, got '+x@+y'",
        "platform.toml: actuator.gpio.pins[1]: expected a pin not used by another valve, "
        "got 7"]


def test_every_nozzle_error_at_once():
    data = default_data()
    data["thrusters"]["nozzle"][1]["max_thrust_n"] = -1.0
    data["thrusters"]["nozzle"][3]["direction"] = [0.6, 0.6]
    data["thrusters"]["nozzle"][6]["colour"] = "red"
    assert errors(toml_dumps(data)) == [
        "platform.toml: thrusters.nozzle[1].max_thrust_n: expected a number in "
        "[0.001, 100] (N), got -1.0",
        "platform.toml: thrusters.nozzle[3].direction: expected a unit vector (length 1 "
        "within 0.001), got [0.6, 0.6] (length 0.8485)",
        "platform.toml: thrusters.nozzle[6].colour: unknown key (expected one of: name, "
        "position_m, direction, max_thrust_n), got 'colour'"]


@dataclasses.dataclass(frozen=True)
class Item:
    name: str = schema.text()
    port: int = schema.integer(ge=1, le=65535)


@dataclasses.dataclass(frozen=True)
class Head:
    root: str = schema.text()


@dataclasses.dataclass(frozen=True)
class File:
    head: Head = schema.section()
    item: tuple[Item, ...] = schema.sections(default=())


def test_build_collects_every_error_for_any_schema():
    """The daemon's, the ground's and the scenarios' loaders use build: the same."""
    build = schema.build
    data = {"head": {"root": 5, "x": 1},
            "item": [{"name": "a", "port": 1}, {"name": 2, "port": 70000}, {"port": 0}]}
    with pytest.raises(ConfigError) as e:
        build(File, data, source="g.toml")
    assert e.value.errors == [
        "g.toml: head.root: expected a string, got 5",
        "g.toml: head.x: unknown key (expected one of: root), got 'x'",
        "g.toml: item[1].name: expected a string, got 2",
        "g.toml: item[1].port: expected an integer in [1, 65535], got 70000",
        "g.toml: item[2].port: expected an integer in [1, 65535], got 0",
        "g.toml: item[2].name: expected a string, got nothing (the key is missing)"]
    assert build(File, {"head": {"root": "/"}}, source="g.toml") == File(Head("/"), ())
    with pytest.raises(ConfigError) as e:
        build(File, [], key="x", source="g.toml")
    assert e.value.errors == ["g.toml: x: expected a table, got []"]


def test_config_error_api():
    one = ConfigError("a.toml: x: expected 1, got 2")
    assert one.errors == ["a.toml: x: expected 1, got 2"]
    assert str(one) == "a.toml: x: expected 1, got 2"
    two = ConfigError("a.toml: x: expected 1, got 2", "a.toml: y: expected 3, got 4")
    assert two.errors == ["a.toml: x: expected 1, got 2", "a.toml: y: expected 3, got 4"]
    assert str(two) == "a.toml: x: expected 1, got 2\na.toml: y: expected 3, got 4"
    assert isinstance(two, ValueError)
    back = pickle.loads(pickle.dumps(two))
    assert type(back) is ConfigError and back.errors == two.errors and str(back) == str(two)


# ----------------------------------------------------------------------------------
# Values Python itself cannot hold.


def test_an_integer_too_long_for_python_in_the_text():
    text = edit("mass_kg = 17.24", "mass_kg = 1" + "0" * 5000)
    msgs = errors(text)
    assert len(msgs) == 1
    assert msgs[0].startswith("platform.toml: expected TOML, got a value Python cannot read: ")


@pytest.mark.parametrize("key", ["platform.mass_kg", "safety.max_consecutive_slips",
                                 "table.size_m"])
def test_an_integer_too_large_for_a_float_in_the_data(key):
    cfg = default_config()
    huge = 10 ** 5000
    value = [huge, 1.0] if key == "table.size_m" else huge
    with pytest.raises(ConfigError) as e:
        with_overrides(cfg, **{key: value})
    assert len(e.value.errors) == 1
    if key == "table.size_m":
        assert e.value.errors[0].startswith("override: table.size_m: expected a list of 2 "
                                            "numbers, each in [0.5, 50]")
        assert e.value.errors[0].endswith("got a list holding an integer too long to print")
    else:
        assert e.value.errors[0].endswith(f"got an integer of {huge.bit_length()} bits")
    with pytest.raises(ConfigError) as e:
        with_overrides(cfg, **{"platform.mass_kg": 10 ** 400})   # too large for a float
    assert e.value.errors == [f"override: platform.mass_kg: expected a number in [0.1, 1000] "
                              f"(kg), got {10 ** 400}"]


def test_a_file_that_is_not_utf8(tmp_path, capsys):
    path = tmp_path / "bad.toml"
    path.write_bytes(b"schema = 1\n\xff\n")
    with pytest.raises(ConfigError) as e:
        load_config(path)
    assert str(e.value) == ("bad.toml: expected UTF-8 text, got: 'utf-8' codec can't decode "
                            "byte 0xff in position 11: invalid start byte")
    assert flightsw_main(["config", "check", str(path)]) == 2
    assert capsys.readouterr().err == f"flightsw: {e.value}\n"


# ----------------------------------------------------------------------------------
# The run length, held to one bound wherever it comes from.


@pytest.mark.parametrize("value", [0, 0.0, -1.0, above(86400.0), math.inf, math.nan, True,
                                   "60", None, [60.0], 10 ** 400])
def test_check_duration_refuses(value):
    with pytest.raises(ConfigError) as e:
        check_duration(value, "run_start: duration")
    assert e.value.errors == [f"run_start: duration: expected a number in (0, 86400] (s), "
                              f"got {value!r}"]


@pytest.mark.parametrize("value", [5e-324, 0.002, 180, 86400, 86400.0])
def test_check_duration_accepts(value):
    got = check_duration(value, "--duration")
    assert got == value and type(got) is float
    assert RUN_DURATION_MAX_S == 86400.0
    assert check_duration(180.0) == 180.0


@pytest.mark.parametrize("arg", ["inf", "nan", "0", "-5", "86400.00000001", "1e308"])
def test_cli_run_duration_is_held_to_the_run_bound(tmp_path, capsys, arg):
    path = tmp_path / "platform.toml"
    path.write_text(DEFAULT_TEXT, encoding="utf-8")
    assert flightsw_main(["run", "--config", str(path), "--duration", arg,
                          "--no-realtime", "--no-log"]) == 2
    out, err = capsys.readouterr()
    assert out == ""
    assert err == (f"flightsw: --duration: expected a number in (0, 86400] (s), "
                   f"got {float(arg)!r}\n")


def test_a_hold_target_outside_the_geofence_is_refused_naming_the_key(cfg):
    from flightsw.config import ConfigError, with_overrides

    with pytest.raises(ConfigError) as e:
        with_overrides(cfg, **{"guidance.kind": "hold"})       # (0, 0): the table's corner
    assert "guidance.hold_position_m: expected a point inside the geofence" in str(e.value)
    assert "got (0, 0)" in str(e.value)
    ok = with_overrides(cfg, **{"guidance.kind": "hold", "guidance.hold_position_m": [1.0, 1.0]})
    assert ok.guidance.hold_position_m == (1.0, 1.0)


def test_a_hold_too_fast_to_stop_inside_the_geofence_margin_is_refused(cfg):
    """Half of two 0.25 N nozzles on 17.24 kg: 0.0145 m/s^2; 0.2 m of margin stops
    0.0762 m/s (v^2 / 2a), so 0.08 m/s is refused, 0.075 m/s is not; with heavier
    nozzles the limit moves with them."""
    from flightsw.config import ConfigError, with_overrides

    hold = {"guidance.kind": "hold", "guidance.hold_position_m": [1.0, 1.0]}
    with pytest.raises(ConfigError) as e:
        with_overrides(cfg, **hold, **{"guidance.hold_speed_mps": 0.08})
    assert str(e.value) == (
        "override: guidance.hold_speed_mps: expected at most 0.0762 m/s (a stop within "
        "safety.geofence_margin_m, 0.2 m, on half the nozzles' force in the weakest "
        "direction, 0.0145 m/s^2), got 0.08")
    assert with_overrides(cfg, **hold, **{"guidance.hold_speed_mps": 0.075})
    strong = {f"thrusters.nozzle.{i}.max_thrust_n": 1.0 for i in range(8)}
    assert with_overrides(cfg, **hold, **strong, **{"guidance.hold_speed_mps": 0.15})
    # the circle's runs do not use the hold's speed: not checked there
    assert with_overrides(cfg, **{"guidance.hold_speed_mps": 1.0})


def test_the_holds_braking_is_the_weakest_direction_and_the_duty_limit(cfg):
    """Half the duty at 50 %: 0.00725 m/s^2, 0.0539 m/s for 0.2 m. The nozzles turned by
    2.5 deg: the weakest direction turns with them, and the figure is the minimum
    over every direction (a search over 0.01 deg steps agrees to 1e-6)."""
    from flightsw.config import ConfigError, _braking_mps2, with_overrides

    hold = {"guidance.kind": "hold", "guidance.hold_position_m": [1.0, 1.0]}
    with pytest.raises(ConfigError, match=r"expected at most 0\.0539 m/s .* 0\.00725 m/s\^2\)"):
        with_overrides(cfg, **hold, **{"thrusters.duty_max_percent": 50.0,
                                       "guidance.hold_speed_mps": 0.06})
    a = math.radians(2.5)
    turned = {}
    for i, n in enumerate(cfg.thrusters.nozzle):
        dx, dy = n.direction
        turned[f"thrusters.nozzle.{i}.direction"] = [dx * math.cos(a) - dy * math.sin(a),
                                                     dx * math.sin(a) + dy * math.cos(a)]
    c = with_overrides(cfg, **turned)
    fine = min(sum(n.max_thrust_n * max(0.0, n.direction[0] * math.cos(u) + n.direction[1]
                                        * math.sin(u)) for n in c.thrusters.nozzle)
               for u in np.linspace(0.0, 2 * math.pi, 36001))
    assert _braking_mps2(c) == pytest.approx(0.5 * fine / c.platform.mass_kg, rel=1e-6)
    assert _braking_mps2(c) == pytest.approx(_braking_mps2(cfg), rel=1e-9)
    # two nozzles fewer on -y: that direction is the weakest now, at half the force
    weak = with_overrides(cfg, **{"thrusters.nozzle.6.max_thrust_n": 0.001,
                                  "thrusters.nozzle.7.max_thrust_n": 0.001})
    assert _braking_mps2(weak) == pytest.approx(0.5 * 0.002 / 17.24, rel=1e-9)


def test_a_hold_target_below_or_above_the_geofence_is_refused(cfg):
    from flightsw.config import ConfigError, with_overrides

    for y in (0.1, cfg.table.size_m[1] - 0.1):
        with pytest.raises(ConfigError, match="guidance.hold_position_m: expected a point "
                                              "inside the geofence"):
            with_overrides(cfg, **{"guidance.kind": "hold",
                                   "guidance.hold_position_m": [1.0, y]})


def test_the_holds_speed_check_hides_nothing_and_adds_nothing(cfg):
    """A bad mass with the hold: the mass's error and the circle's, both (the speed's
    check has its own block); a bad nozzle: its own error only, not a consequence."""
    from flightsw.config import ConfigError, with_overrides

    hold = {"guidance.kind": "hold", "guidance.hold_position_m": [1.0, 1.0]}
    with pytest.raises(ConfigError) as e:
        with_overrides(cfg, **hold, **{"platform.mass_kg": -1.0, "guidance.radius_m": 3.0})
    assert [x.split(":")[1].strip() for x in e.value.errors] == ["platform.mass_kg",
                                                                 "guidance.radius_m"]
    with pytest.raises(ConfigError) as e:
        with_overrides(cfg, **hold, **{"thrusters.nozzle.0.direction": [0.0, 0.0]})
    assert e.value.errors == ["override: thrusters.nozzle[0].direction: expected a unit "
                              "vector (length 1 within 0.001), got [0.0, 0.0] (length 0)"]


def test_a_hold_settle_time_of_zero_is_refused(cfg):
    from flightsw.config import ConfigError, with_overrides

    with pytest.raises(ConfigError) as e:
        with_overrides(cfg, **{"guidance.hold_settle_s": 0.0})
    assert str(e.value) == ("override: guidance.hold_settle_s: expected a number in "
                            "[0.1, 600] (s), got 0.0")
