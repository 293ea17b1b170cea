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
import re
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from flightsw.allocation import LayoutError, ThrusterAllocator, ThrusterLayout
from flightsw.cli import main as flightsw_main
from flightsw.config import (ConfigError, FlightConfig, as_dict, default_config,
                             default_config_text, load_config, load_config_text,
                             with_overrides)
from flightsw.control.sac import SAC
from flightsw.record import GROUPS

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
        f"platform.toml: platformx: unknown key (expected one of: {TOP_KEYS}), got 'platformx'",
        id="unknown-section"),
    pytest.param(
        "kp = 0.023", "kpp = 0.023",
        "platform.toml: control.pd.kpp: unknown key (expected one of: kp, kd), got 'kpp'",
        id="unknown-nested"),
    pytest.param(
        "[control.pd]", "[control.pdd]",
        "platform.toml: control.pdd: unknown key (expected one of: position, "
        "gain_length_unit_m, pd, sac, attitude), got 'pdd'",
        id="unknown-nested-section"),
    pytest.param(
        "mass_kg = 17.24", 'mass_kg = "17.24"',
        "platform.toml: platform.mass_kg: expected a number > 0 (kg), got '17.24'",
        id="string-for-number"),
    pytest.param(
        "mass_kg = 17.24", "mass_kg = true",
        "platform.toml: platform.mass_kg: expected a number > 0 (kg), got True",
        id="bool-for-number"),
    pytest.param(
        "size_m = [3.7, 2.4]", "size_m = [3.7, 2.4, 1.0]",
        "platform.toml: table.size_m: expected a list of 2 numbers, each > 0 "
        "(m, extent along table x and y), got [3.7, 2.4, 1.0]",
        id="vector-too-long"),
    pytest.param(
        "slope_acceleration_mps2 = [-0.0003, 0.001]", "slope_acceleration_mps2 = [-0.0003]",
        "platform.toml: table.slope_acceleration_mps2: expected a list of 2 numbers "
        "(m/s^2), got [-0.0003]",
        id="vector-too-short"),
    pytest.param(
        "size_m = [3.7, 2.4]", "size_m = 3.7",
        "platform.toml: table.size_m: expected a list of 2 numbers, each > 0 "
        "(m, extent along table x and y), got 3.7",
        id="scalar-for-vector"),
    pytest.param(
        "size_m = [3.7, 2.4]", 'size_m = [3.7, "a"]',
        "platform.toml: table.size_m: expected a list of 2 numbers, each > 0 "
        "(m, extent along table x and y), got [3.7, 'a']",
        id="string-in-vector"),
    pytest.param(
        "size_m = [3.7, 2.4]", "size_m = [3.7, -2.4]",
        "platform.toml: table.size_m: expected a list of 2 numbers, each > 0 "
        "(m, extent along table x and y), got [3.7, -2.4]",
        id="negative-in-vector"),
    pytest.param(
        "kp = 0.023", "# kp removed",
        "platform.toml: control.pd.kp: expected a number >= 0 "
        "(N per gain length unit), got nothing (the key is missing)",
        id="missing-pd-kp"),
    pytest.param(
        "schema = 1", "",
        "platform.toml: schema: expected an integer in [1, 1], got nothing (the key is missing)",
        id="missing-schema"),
    pytest.param(
        "mass_kg = 17.24", "mass_kg = -17.24",
        "platform.toml: platform.mass_kg: expected a number > 0 (kg), got -17.24",
        id="negative-mass"),
    pytest.param(
        "mass_kg = 17.24", "mass_kg = inf",
        "platform.toml: platform.mass_kg: expected a number > 0 (kg), got inf",
        id="infinite-mass"),
    pytest.param(
        "mass_kg = 17.24", "mass_kg = nan",
        "platform.toml: platform.mass_kg: expected a number > 0 (kg), got nan",
        id="nan-mass"),
    pytest.param(
        "radius_m = 0.8", "radius_m = 0",
        "platform.toml: guidance.radius_m: expected a number > 0 (m), got 0",
        id="zero-radius"),
    pytest.param(
        "duty_max_percent = 100.0", "duty_max_percent = 120",
        "platform.toml: thrusters.duty_max_percent: expected a number in (0, 100] (%), got 120",
        id="duty-120"),
    pytest.param(
        "duty_max_percent = 100.0", "duty_max_percent = 0",
        "platform.toml: thrusters.duty_max_percent: expected a number in (0, 100] (%), got 0",
        id="duty-0"),
    pytest.param(
        "kd = 0.065", "kd = -0.065",
        "platform.toml: control.pd.kd: expected a number >= 0 "
        "(N per gain length unit per s), got -0.065",
        id="negative-pd-gain"),
    pytest.param(
        "kp = 0.33", "kp = -0.33",
        "platform.toml: control.attitude.kp: expected a number >= 0 (N m/rad), got -0.33",
        id="negative-attitude-gain"),
    pytest.param(
        "gamma_p_e = 1.0e-5", "gamma_p_e = -1.0e-5",
        "platform.toml: control.sac.gamma_p_e: expected a number >= 0, got -1e-05",
        id="negative-sac-gain"),
    pytest.param(
        "rate_hz = 500.0              # timestep", "rate_hz = 20000.0 # timestep",
        "platform.toml: loop.rate_hz: expected a number in (0, 10000] (Hz), got 20000.0",
        id="rate-too-high"),
    pytest.param(
        'position = "sac"', 'position = "lqr"',
        "platform.toml: control.position: expected one of 'pd', 'sac', got 'lqr'",
        id="choice-lqr"),
    pytest.param(
        'kind = "circle"', 'kind = "square"',
        "platform.toml: guidance.kind: expected one of 'circle', got 'square'",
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
    assert message(edit(old, new)) == expected


def test_cfg1_source_name_is_used():
    assert message(edit("mass_kg = 17.24", "mass_kg = -1"), source="lab.toml") == (
        "lab.toml: platform.mass_kg: expected a number > 0 (kg), got -1")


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
                             "(deg, from table +x), got 'north'")


@settings(max_examples=40, deadline=None, database=None)
@given(st.floats(max_value=0.0, allow_nan=False))
def test_cfg1_any_non_positive_mass_is_rejected(mass):
    text = edit("mass_kg = 17.24", f"mass_kg = {_toml_value(mass)}")
    assert message(text) == (
        f"platform.toml: platform.mass_kg: expected a number > 0 (kg), got {mass!r}")


@settings(max_examples=40, deadline=None, database=None)
@given(st.floats(min_value=0.0, max_value=1e6, exclude_min=True))
def test_cfg1_any_positive_finite_mass_is_accepted(mass):
    cfg = load_config_text(edit("mass_kg = 17.24", f"mass_kg = {_toml_value(mass)}"),
                           source=SOURCE)
    assert cfg.platform.mass_kg == mass


@settings(max_examples=40, deadline=None, database=None)
@given(st.one_of(st.floats(max_value=0.0, allow_nan=False),
                 st.floats(min_value=1e-6, max_value=100.0),
                 st.floats(min_value=100.0, exclude_min=True)))
@example(100.0)
@example(0.0)
@example(-0.0)
@example(100.00000000000001)
@example(math.inf)
def test_cfg1_duty_max_percent_bounds(duty):
    # Tiny positive duties are left to test_cfg1_extreme_thrust_is_handled.
    text = edit("duty_max_percent = 100.0", f"duty_max_percent = {_toml_value(duty)}")
    if 0.0 < duty <= 100.0:
        cfg = load_config_text(text, source=SOURCE)
        assert cfg.thrusters.duty_max_percent == duty
    else:
        assert message(text) == ("platform.toml: thrusters.duty_max_percent: expected a "
                                 f"number in (0, 100] (%), got {duty!r}")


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
    assert str(e.value) == "lab.toml: guidance.radius_m: expected a number > 0 (m), got -0.8"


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
     "override: platform.mass_kg: expected a number > 0 (kg), got -1.0"),
    ({"run.duration_s": True},
     "override: run.duration_s: expected a number > 0 (s), got True"),
    ({"zzz": 1}, f"override: zzz: unknown key (expected one of: {TOP_KEYS}), got 'zzz'"),
    ({"nope.x": 1}, "override: nope.x: unknown key (expected one of the tables of the top "
                    "level: platform, table, thrusters, loop, estimator, guidance, control, "
                    "run, pose, actuator, telemetry, safety), got 'nope'"),
    ({"control.pd.kp.x": 1},
     "override: control.pd.kp.x: unknown key (expected a table, but control.pd holds "
     "none), got 'kp'"),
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
    assert str(e.value) == ("override: thrusters.nozzle: expected at least 4 nozzles "
                            "(one more than the 3 degrees of freedom: nozzles only push), "
                            "got 2")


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
     "flightsw: bad.toml: platform.mass_kg: expected a number > 0 (kg), got -17.24\n"),
    ("kp = 0.023", "kpp = 0.023",
     "flightsw: bad.toml: control.pd.kpp: unknown key (expected one of: kp, kd), got 'kpp'\n"),
])
def test_cli_config_check_bad_file(tmp_path, capsys, old, new, expected):
    path = tmp_path / "bad.toml"
    path.write_text(edit(old, new), encoding="utf-8")
    assert flightsw_main(["config", "check", str(path)]) == 2
    out, err = capsys.readouterr()
    assert out == ""
    assert err == expected
    assert err.count("\n") == 1


def test_cli_config_check_missing_file(tmp_path, capsys):
    path = tmp_path / "missing.toml"
    assert flightsw_main(["config", "check", str(path)]) == 2
    out, err = capsys.readouterr()
    assert out == ""
    assert err == f"flightsw: {path}: expected a readable file, got: No such file or directory\n"


def test_cli_config_check_without_file_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as e:
        flightsw_main(["config", "check"])
    assert e.value.code == 2
    assert "file" in capsys.readouterr().err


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
