"""Scenarios: the four of chapter 4, scenario files, eq. (4.3), and the hil CLI.

The thesis numbers are copied here as literals: nothing outside the repository is read.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightsw.config import ConfigError, default_config
from hil.cli import main as hil_main
from hil.model.plant import Perturbation
from hil.lockstep.runner import make_plant
from hil.model.scenario import (SCENARIO_NAMES, PerturbationSpec, PoseNoise, Scenario,
                          builtin_scenarios, get_scenario, load_scenarios)

NAMES = ["nominal", "unknown-mass", "perturbation", "off-nominal", "fan", "fan-unknown-mass"]
SHIPPED = "nominal, unknown-mass, perturbation, off-nominal, fan, fan-unknown-mass"
SCENARIO_KEYS = ("name, description, base, duration_s, mass_kg, inertia_zz_kgm2, "
                 "slope_acceleration_mps2, thrust_scale, initial_position_m, "
                 "initial_attitude_deg, initial_velocity_mps, initial_rate_dps, "
                 "perturbation, fan, pose_noise")


def write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def load_error(tmp_path: Path, name: str, text: str) -> str:
    with pytest.raises(ConfigError) as e:
        load_scenarios(write(tmp_path, name, text))
    return str(e.value)


# ----------------------------------------------------------------------------------
# The four shipped scenarios carry the thesis' numbers.


def test_shipped_scenario_names():
    assert list(builtin_scenarios()) == NAMES
    assert list(SCENARIO_NAMES) == NAMES[:4]          # chapter 4's: hil thesis flies them
    assert all(s.name == n for n, s in builtin_scenarios().items())


@pytest.mark.parametrize("name", NAMES)
def test_shipped_initial_state(name):
    s = builtin_scenarios()[name]
    assert s.initial_position_m == (1.752, 0.756)
    assert s.initial_attitude_deg == 90.0
    assert s.initial_attitude_rad == pytest.approx(math.pi / 2, rel=1e-15)
    assert s.initial_velocity_mps == (0.0, 0.0)
    assert s.initial_rate_dps == 0.0
    assert s.thrust_scale == 1.0
    assert s.pose_noise is None
    assert s.description != ""


@pytest.mark.parametrize("name", ["nominal", "perturbation"])
def test_shipped_nominal_mass(name):
    cfg = default_config()
    s = builtin_scenarios()[name]
    assert s.mass_kg is None and s.inertia_zz_kgm2 is None
    assert s.mass(cfg) == 17.24
    assert s.inertia(cfg) == 0.30


@pytest.mark.parametrize("name", ["unknown-mass", "off-nominal"])
def test_shipped_unknown_mass(name):
    cfg = default_config()
    s = builtin_scenarios()[name]
    assert s.mass_kg == 26.37
    assert s.inertia_zz_kgm2 == 0.36
    assert s.mass(cfg) == 26.37
    assert s.inertia(cfg) == 0.36


@pytest.mark.parametrize("name", ["perturbation", "off-nominal"])
def test_shipped_perturbation_eq_4_3(name):
    p = builtin_scenarios()[name].perturbation
    assert p == PerturbationSpec(amplitude_n=0.125, bias_n=0.125, period_s=10.0,
                                 direction_deg=135.0, phase_deg=0.0, start_s=0.0)


@pytest.mark.parametrize("name", ["nominal", "unknown-mass"])
def test_shipped_without_perturbation(name):
    assert builtin_scenarios()[name].perturbation is None


@pytest.mark.parametrize("name", NAMES)
def test_shipped_values_resolved_from_the_config(name):
    cfg = default_config()
    s = builtin_scenarios()[name]
    assert s.slope_acceleration_mps2 is None
    assert s.slope(cfg) == (-0.0003, 0.001)
    assert s.duration_s is None
    assert s.duration(cfg) == 180.0


def test_scenario_values_win_over_the_config():
    cfg = default_config()
    s = Scenario(name="x", initial_position_m=(1.0, 1.0), initial_attitude_deg=0.0,
                 mass_kg=20.0, inertia_zz_kgm2=0.5, slope_acceleration_mps2=(0.0, 0.0),
                 duration_s=30.0)
    assert (s.mass(cfg), s.inertia(cfg), s.slope(cfg), s.duration(cfg)) == (
        20.0, 0.5, (0.0, 0.0), 30.0)


def test_builtin_scenarios_returns_a_copy():
    b = builtin_scenarios()
    b.pop("nominal")
    assert list(builtin_scenarios()) == NAMES


# ----------------------------------------------------------------------------------
# Eq. (4.3): P(t) = 0.125 sin(2 pi t / 10) + 0.125 N, towards 135 degrees.


def thesis_perturbation() -> Perturbation:
    p = builtin_scenarios()["perturbation"].perturbation
    return Perturbation(p.amplitude_n, p.bias_n, p.period_s, p.direction_deg,
                        p.phase_deg, p.start_s)


@pytest.mark.parametrize("t, expected", [(0.0, 0.125), (2.5, 0.25), (5.0, 0.125),
                                         (7.5, 0.0), (10.0, 0.125), (12.5, 0.25),
                                         (1.0, 0.125 + 0.125 * math.sin(0.2 * math.pi))])
def test_perturbation_values(t, expected):
    assert thesis_perturbation().magnitude(t) == pytest.approx(expected, abs=1e-15)


@settings(max_examples=60, deadline=None, database=None)
@given(st.floats(min_value=0.0, max_value=1000.0))
def test_perturbation_follows_eq_4_3(t):
    p = thesis_perturbation().magnitude(t)
    assert p == pytest.approx(0.125 * math.sin(2 * math.pi * t / 10) + 0.125, abs=1e-12)
    assert -1e-15 <= p <= 0.25 + 1e-15


def test_perturbation_direction_135_deg():
    p = thesis_perturbation()
    assert p.ux == pytest.approx(-0.7071068, abs=1e-7)
    assert p.uy == pytest.approx(0.7071068, abs=1e-7)
    assert math.hypot(p.ux, p.uy) == pytest.approx(1.0, abs=1e-15)


def test_perturbation_start_and_phase():
    p = Perturbation(0.125, 0.125, 10.0, 0.0, phase_deg=90.0, start_s=3.0)
    assert p.magnitude(2.999) == 0.0
    assert p.magnitude(3.0) == pytest.approx(0.25, abs=1e-15)
    assert p.magnitude(8.0) == pytest.approx(0.0, abs=1e-15)
    assert (p.ux, p.uy) == (1.0, 0.0)


class _NoThrust:
    def thrust(self, t, h, out):
        for i in range(len(out)):
            out[i] = 0.0


@pytest.mark.parametrize("name, mass", [("perturbation", 17.24), ("off-nominal", 26.37)])
def test_plant_of_a_scenario_feels_eq_4_3(name, mass):
    cfg = default_config()
    plant = make_plant(cfg, builtin_scenarios()[name], _NoThrust())
    assert plant.mass == mass
    assert tuple(plant.state[:3]) == pytest.approx((1.752, 0.756, math.pi / 2))
    for t in (0.0, 2.5, 7.5, 13.0):
        plant.step(t, 0.002)
        p = 0.125 * math.sin(2 * math.pi * t / 10) + 0.125
        assert plant.force[0] == pytest.approx(-p * math.sqrt(0.5), abs=1e-12)
        assert plant.force[1] == pytest.approx(p * math.sqrt(0.5), abs=1e-12)
        assert plant.force[2] == 0.0


# ----------------------------------------------------------------------------------
# Scenario files.


def test_file_scenario_with_a_shipped_base(tmp_path):
    path = write(tmp_path, "mine.toml", '[[scenario]]\nname = "heavy"\nbase = "off-nominal"\n'
                 'mass_kg = 30.0\n')
    found = load_scenarios(path)
    assert list(found) == ["heavy"]
    s = found["heavy"]
    cfg = default_config()
    assert s.name == "heavy"
    assert s.mass(cfg) == 30.0
    # Inherited from off-nominal (and its own base, perturbation):
    assert s.inertia(cfg) == 0.36
    assert s.perturbation == builtin_scenarios()["off-nominal"].perturbation
    assert s.initial_position_m == (1.752, 0.756)
    assert s.initial_attitude_deg == 90.0
    assert s.slope(cfg) == (-0.0003, 0.001)
    # A description is not inherited.
    assert s.description == ""
    # The shipped scenarios are not changed by it.
    assert builtin_scenarios()["off-nominal"].mass_kg == 26.37


def test_file_scenario_chained_bases_and_full_definition(tmp_path):
    path = write(tmp_path, "mine.toml", """
[[scenario]]
name = "fast"
description = "a short noisy run"
initial_position_m = [1.0, 1.2]
initial_attitude_deg = 0.0
duration_s = 20.0
slope_acceleration_mps2 = [0.0, 0.0]
pose_noise = { position_m = [0.001, 0.002], attitude_rad = 0.003 }

[[scenario]]
name = "fast-heavy"
base = "fast"
mass_kg = 25.0
thrust_scale = 0.9
""")
    found = load_scenarios(path)
    assert list(found) == ["fast", "fast-heavy"]
    cfg = default_config()
    fast, heavy = found["fast"], found["fast-heavy"]
    assert fast.description == "a short noisy run"
    assert fast.duration(cfg) == 20.0
    assert fast.slope(cfg) == (0.0, 0.0)
    assert fast.mass(cfg) == 17.24
    assert fast.pose_noise == PoseNoise(position_m=(0.001, 0.002), attitude_rad=0.003, seed=0)
    assert heavy.initial_position_m == (1.0, 1.2)
    assert heavy.duration(cfg) == 20.0
    assert heavy.mass(cfg) == 25.0
    assert heavy.thrust_scale == 0.9
    assert heavy.pose_noise == fast.pose_noise
    assert heavy.description == ""


def test_get_scenario(tmp_path):
    path = write(tmp_path, "two.toml", '[[scenario]]\nname = "a"\nbase = "nominal"\n'
                 'mass_kg = 20.0\n\n[[scenario]]\nname = "b"\nbase = "unknown-mass"\n'
                 'duration_s = 10.0\n')
    assert get_scenario("nominal") == builtin_scenarios()["nominal"]
    assert get_scenario("off-nominal") == builtin_scenarios()["off-nominal"]
    assert get_scenario(f"{path}:b").name == "b"
    assert get_scenario(f"{path}:b").duration_s == 10.0
    assert get_scenario(f"{path}:b").mass_kg == 26.37
    assert get_scenario(f"{path}:a").mass_kg == 20.0
    # FILE alone: its first scenario.
    assert get_scenario(str(path)).name == "a"


def test_get_scenario_unknown_name():
    with pytest.raises(ConfigError) as e:
        get_scenario("nope")
    assert str(e.value) == (f"scenario: expected one of {SHIPPED} or a scenario file, "
                            "got 'nope'")


def test_get_scenario_missing_file(tmp_path):
    spec = f"{tmp_path / 'missing.toml'}:heavy"
    with pytest.raises(ConfigError) as e:
        get_scenario(spec)
    assert str(e.value) == (f"scenario: expected one of {SHIPPED} or a scenario file, "
                            f"got {spec!r}")


def test_get_scenario_unknown_name_in_file(tmp_path):
    path = write(tmp_path, "two.toml", '[[scenario]]\nname = "a"\nbase = "nominal"\n\n'
                 '[[scenario]]\nname = "b"\nbase = "nominal"\n')
    with pytest.raises(ConfigError) as e:
        get_scenario(f"{path}:c")
    assert str(e.value) == "two.toml: scenario: expected one of a, b, got 'c'"


def test_load_scenarios_missing_file(tmp_path):
    path = tmp_path / "missing.toml"
    with pytest.raises(ConfigError) as e:
        load_scenarios(path)
    assert str(e.value) == f"{path}: expected a readable file, got: No such file or directory"


@pytest.mark.parametrize("text, expected", [
    pytest.param(
        '[[scenario]]\nname = "x"\nbase = "nominal"\n[scenario.perturbation]\n'
        'amplitude_n = 0.1\nbias_n = 0.0\nperiod_s = 5.0\ndirection_deg = 0.0\nfoo = 1\n',
        "bad.toml: scenario[0].perturbation.foo: unknown key (expected one of: amplitude_n, "
        "bias_n, period_s, direction_deg, phase_deg, start_s), got 'foo'",
        id="unknown-key-in-perturbation"),
    pytest.param(
        '[[scenario]]\nname = "x"\nbase = "nominall"\n',
        f"bad.toml: scenario[0].base: expected the name of a scenario defined before it "
        f"({SHIPPED}), got 'nominall'",
        id="unknown-base"),
    pytest.param(
        '[[scenario]]\nname = "x"\nbase = "y"\n\n[[scenario]]\nname = "y"\nbase = "nominal"\n',
        f"bad.toml: scenario[0].base: expected the name of a scenario defined before it "
        f"({SHIPPED}), got 'y'",
        id="base-defined-later"),
    pytest.param(
        '[[scenario]]\nname = "y"\nbase = "nominal"\n\n[[scenario]]\nname = "x"\nbase = "z"\n',
        f"bad.toml: scenario[1].base: expected the name of a scenario defined before it "
        f"({SHIPPED}, y), got 'z'",
        id="unknown-base-second"),
    pytest.param(
        '[[scenario]]\nname = "x"\ninitial_attitude_deg = 0.0\n',
        "bad.toml: scenario[0].initial_position_m: expected a list of 2 numbers "
        "(m, table frame), got nothing (the key is missing)",
        id="missing-initial-position"),
    pytest.param(
        '[[scenario]]\nname = "x"\nbase = "nominal"\nmass_kg = -1.0\n',
        "bad.toml: scenario[0].mass_kg: expected a number > 0 (kg), got -1.0",
        id="negative-mass"),
    pytest.param(
        '[[scenario]]\nname = "x"\nbase = "nominal"\nmass_kg = inf\n',
        "bad.toml: scenario[0].mass_kg: expected a number > 0 (kg), got inf",
        id="infinite-mass"),
    pytest.param(
        '[[scenario]]\nname = "x"\nbase = "nominal"\nduration_s = 0\n',
        "bad.toml: scenario[0].duration_s: expected a number > 0 (s), got 0",
        id="zero-duration"),
    pytest.param(
        '[[scenario]]\nname = "x"\nbase = "nominal"\ninitial_position_m = [1.0]\n',
        "bad.toml: scenario[0].initial_position_m: expected a list of 2 numbers "
        "(m, table frame), got [1.0]",
        id="short-vector"),
    pytest.param(
        '[[scenario]]\nname = "x"\nbase = "nominal"\n'
        'pose_noise = { position_m = [-0.001, 0.001], attitude_rad = 0.0 }\n',
        "bad.toml: scenario[0].pose_noise.position_m: expected a list of 2 numbers, "
        "each >= 0 (m, standard deviation along x and y), got [-0.001, 0.001]",
        id="negative-noise"),
    pytest.param(
        '[[scenario]]\nname = "x"\nbase = "nominal"\nperturbation = { period_s = 5.0 }\n',
        # every missing key at once, one line each (flightsw.schema reports all)
        "bad.toml: scenario[0].perturbation.amplitude_n: expected a number >= 0 (N), "
        "got nothing (the key is missing)\n"
        "bad.toml: scenario[0].perturbation.bias_n: expected a number (N), got nothing "
        "(the key is missing)\n"
        "bad.toml: scenario[0].perturbation.direction_deg: expected a number (deg, "
        "counter-clockwise from table +x), got nothing (the key is missing)",
        id="incomplete-perturbation"),
    pytest.param(
        '[[scenario]]\nbase = "nominal"\n',
        "bad.toml: scenario[0].name: expected a non-empty string, got nothing "
        "(the key is missing)",
        id="missing-name"),
    pytest.param(
        '[[scenario]]\nname = 5\nbase = "nominal"\n',
        "bad.toml: scenario[0].name: expected a non-empty string, got 5",
        id="name-not-string"),
    pytest.param(
        'name = "x"\n',
        "bad.toml: name: unknown key (expected one of: scenario), got 'name'",
        id="no-scenario-array-but-other-key"),
    pytest.param(
        '',
        "bad.toml: scenario: expected an array of tables ([[scenario]]), got nothing "
        "(no [[scenario]] table)",
        id="empty-file"),
    pytest.param(
        '[scenario]\nname = "x"\n',
        "bad.toml: scenario: expected an array of tables ([[scenario]]), got {'name': 'x'}",
        id="scenario-table-not-array"),
])
def test_scenario_file_errors(tmp_path, text, expected):
    assert load_error(tmp_path, "bad.toml", text) == expected


def test_scenario_file_unknown_key(tmp_path):
    msg = load_error(tmp_path, "bad.toml",
                     '[[scenario]]\nname = "x"\nbase = "nominal"\nmass_kgg = 30.0\n')
    assert msg == (f"bad.toml: scenario[0].mass_kgg: unknown key (expected one of: "
                   f"{SCENARIO_KEYS}), got 'mass_kgg'")


def test_scenario_file_unknown_key_lists_base(tmp_path):
    msg = load_error(tmp_path, "bad.toml",
                     '[[scenario]]\nname = "x"\nbase = "nominal"\nmass_kgg = 30.0\n')
    listed = msg.split("(expected one of: ")[1].split("), got")[0].split(", ")
    assert "base" in listed


def test_scenario_file_invalid_toml(tmp_path):
    msg = load_error(tmp_path, "bad.toml", '[[scenario]\nname = "x"\n')
    assert msg.startswith("bad.toml: expected TOML, got a syntax error: ")


# ----------------------------------------------------------------------------------
# The hil command line.


def test_hil_scenarios_lists_them_all(capsys):
    assert hil_main(["scenarios"]) == 0
    out, err = capsys.readouterr()
    assert err == ""
    lines = out.splitlines()
    assert [line.split()[0] for line in lines] == NAMES
    for line, (name, s) in zip(lines, builtin_scenarios().items()):
        assert line.startswith(name)
        assert line.endswith(s.description)


def test_hil_run_unknown_scenario(capsys):
    assert hil_main(["run", "--scenario", "nope", "--controller", "pd"]) == 2
    out, err = capsys.readouterr()
    assert out == ""
    assert err == (f"hil: scenario: expected one of {SHIPPED} or a scenario file, "
                   "got 'nope'\n")
    assert err.count("\n") == 1


def test_hil_run_bad_scenario_file(tmp_path, capsys):
    path = write(tmp_path, "bad.toml", '[[scenario]]\nname = "x"\nbase = "nominal"\n'
                 'mass_kg = -1.0\n')
    assert hil_main(["run", "--scenario", str(path), "--controller", "pd"]) == 2
    out, err = capsys.readouterr()
    assert out == ""
    assert err == "hil: bad.toml: scenario[0].mass_kg: expected a number > 0 (kg), got -1.0\n"


def test_base_tables_merge_key_by_key(tmp_path):
    """A scenario that changes one perturbation value keeps the base's others."""
    path = tmp_path / "s.toml"
    path.write_text('[[scenario]]\nname = "fast"\nbase = "perturbation"\n'
                    'perturbation = { period_s = 5.0 }\n')
    p = load_scenarios(path)["fast"].perturbation
    assert (p.amplitude_n, p.bias_n, p.period_s, p.direction_deg) == (0.125, 0.125, 5.0, 135.0)
    assert load_scenarios(path)["fast"].base == "perturbation"


def test_duplicate_scenario_names_are_rejected(tmp_path):
    msg = load_error(tmp_path, "bad.toml", '[[scenario]]\nname = "x"\nbase = "nominal"\n\n'
                     '[[scenario]]\nname = "x"\nbase = "nominal"\n')
    assert msg == ("bad.toml: scenario[1].name: expected a name not used by an earlier "
                   "scenario of the file, got 'x'")
