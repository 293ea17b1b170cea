"""The configuration language (flightsw.schema) on a small schema of its own: what each
field kind accepts and stores, its refusal message word for word, missing and unknown
keys, every error at once in file order, and reading TOML files.

The flight configuration's own messages are pinned in tests/flightsw/test_config.py;
here nothing depends on the platform's dataclasses.
"""

from __future__ import annotations

import ast
import dataclasses
import pickle
import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path

import pytest

import flightsw.config
from flightsw import schema
from flightsw.schema import (ConfigError, build, choice, flag, integer, integers, number,
                             read_toml, section, sections, text, texts, vector)

SOURCE = "rig.toml"


@dataclass(frozen=True)
class Limits:
    speed_mps: float = number("m/s", gt=0, le=10)
    margin_m: float = number("m", ge=0, lt=1, default=0.25)


@dataclass(frozen=True)
class Valve:
    name: str = text()
    pin: int = integer(ge=1, le=40)


@dataclass(frozen=True)
class Rig:
    mass_kg: float = number("kg", ge=0.1, le=1000)
    count: int = integer(ge=1, le=8)
    offset_m: tuple[float, float] = vector(2, "m", ge=-1, le=1)
    mode: str = choice("pd", "sac")
    label: str = text()
    hosts: tuple[str, ...] = texts()
    pins: tuple[int, ...] = integers(ge=1, le=40)
    armed: bool = flag()
    limits: Limits = section()
    valve: tuple[Valve, ...] = sections()
    rate_hz: float = number("Hz", gt=0, le=1000, default=50.0)


FIELDS = ("mass_kg, count, offset_m, mode, label, hosts, pins, armed, limits, valve, "
          "rate_hz")


def good() -> dict:
    """A complete, valid file's data, keys in field order (a fresh copy each time)."""
    return {"mass_kg": 17, "count": 8, "offset_m": [0, -0.5], "mode": "sac",
            "label": "bench", "hosts": ["10.0.0.1"], "pins": [3, 5], "armed": False,
            "limits": {"speed_mps": 2}, "valve": [{"name": "a", "pin": 7}]}


def errors(data, **kw) -> list[str]:
    with pytest.raises(ConfigError) as e:
        build(Rig, data, source=SOURCE, **kw)
    assert str(e.value) == "\n".join(e.value.errors)
    return e.value.errors


def test_a_valid_file_is_built_converted_with_its_defaults():
    rig = build(Rig, good(), source=SOURCE)
    assert rig == Rig(mass_kg=17.0, count=8, offset_m=(0.0, -0.5), mode="sac",
                      label="bench", hosts=("10.0.0.1",), pins=(3, 5), armed=False,
                      limits=Limits(speed_mps=2.0, margin_m=0.25),
                      valve=(Valve("a", 7),), rate_hz=50.0)
    # numbers are floats even when TOML wrote integers; lists are tuples
    assert type(rig.mass_kg) is float and type(rig.limits.speed_mps) is float
    assert [type(v) for v in rig.offset_m] == [float, float]
    assert type(rig.hosts) is tuple and type(rig.pins) is tuple and type(rig.valve) is tuple
    assert type(rig.count) is int


def test_a_default_is_overridden_and_the_bounds_are_inclusive_where_they_say_so():
    data = good()
    data.update(mass_kg=0.1, count=1, offset_m=[-1, 1.0], hosts=[], pins=[1, 40],
                rate_hz=1000, valve=[])
    data["limits"] = {"speed_mps": 10, "margin_m": 0}
    rig = build(Rig, data, source=SOURCE)
    assert (rig.mass_kg, rig.count, rig.offset_m, rig.rate_hz) == (0.1, 1, (-1.0, 1.0), 1000.0)
    assert rig.hosts == () and rig.pins == (1, 40) and rig.valve == ()
    assert rig.limits == Limits(10.0, 0.0)


# Each kind's refusal: the key, the value, the exact message (after "rig.toml: ").
REFUSED = [
    # number: finite, not a boolean, within the bounds
    ("mass_kg", -1, "mass_kg: expected a number in [0.1, 1000] (kg), got -1"),
    ("mass_kg", 0.09999, "mass_kg: expected a number in [0.1, 1000] (kg), got 0.09999"),
    ("mass_kg", 1000.5, "mass_kg: expected a number in [0.1, 1000] (kg), got 1000.5"),
    ("mass_kg", True, "mass_kg: expected a number in [0.1, 1000] (kg), got True"),
    ("mass_kg", "17", "mass_kg: expected a number in [0.1, 1000] (kg), got '17'"),
    ("mass_kg", float("nan"), "mass_kg: expected a number in [0.1, 1000] (kg), got nan"),
    ("mass_kg", float("inf"), "mass_kg: expected a number in [0.1, 1000] (kg), got inf"),
    ("mass_kg", 10**400, f"mass_kg: expected a number in [0.1, 1000] (kg), got {10**400}"),
    ("rate_hz", 0, "rate_hz: expected a number in (0, 1000] (Hz), got 0"),
    # integer: an integer, never a float or a boolean
    ("count", 3.0, "count: expected an integer in [1, 8], got 3.0"),
    ("count", True, "count: expected an integer in [1, 8], got True"),
    ("count", 9, "count: expected an integer in [1, 8], got 9"),
    ("count", 0, "count: expected an integer in [1, 8], got 0"),
    # vector: exactly its length of finite numbers, each within the bounds
    ("offset_m", [1], "offset_m: expected a list of 2 numbers, each in [-1, 1] (m), got [1]"),
    ("offset_m", [0, 0, 0],
     "offset_m: expected a list of 2 numbers, each in [-1, 1] (m), got [0, 0, 0]"),
    ("offset_m", [0, 1.5],
     "offset_m: expected a list of 2 numbers, each in [-1, 1] (m), got [0, 1.5]"),
    ("offset_m", [0, "a"],
     "offset_m: expected a list of 2 numbers, each in [-1, 1] (m), got [0, 'a']"),
    ("offset_m", [0, False],
     "offset_m: expected a list of 2 numbers, each in [-1, 1] (m), got [0, False]"),
    ("offset_m", 0.5, "offset_m: expected a list of 2 numbers, each in [-1, 1] (m), got 0.5"),
    # choice: one of its strings, exactly
    ("mode", "PD", "mode: expected one of 'pd', 'sac', got 'PD'"),
    ("mode", 1, "mode: expected one of 'pd', 'sac', got 1"),
    # text: a string
    ("label", 5, "label: expected a string, got 5"),
    ("label", ["a"], "label: expected a string, got ['a']"),
    # texts: a list of strings
    ("hosts", "10.0.0.1", "hosts: expected a list of strings, got '10.0.0.1'"),
    ("hosts", ["a", 1], "hosts: expected a list of strings, got ['a', 1]"),
    # integers: a list of integers, each within the bounds
    ("pins", [1, 41], "pins: expected a list of integers, each in [1, 40], got [1, 41]"),
    ("pins", [1, True], "pins: expected a list of integers, each in [1, 40], got [1, True]"),
    ("pins", [1, 2.0], "pins: expected a list of integers, each in [1, 40], got [1, 2.0]"),
    ("pins", 3, "pins: expected a list of integers, each in [1, 40], got 3"),
    # flag: true or false
    ("armed", 1, "armed: expected true or false, got 1"),
    ("armed", "true", "armed: expected true or false, got 'true'"),
    # section: a table
    ("limits", 5, "limits: expected a table, got 5"),
    ("limits", [], "limits: expected a table, got []"),
    ("limits", [{"speed_mps": 1}], "limits: expected a table, got an array of tables"),
    # sections: an array of tables
    ("valve", {"name": "a", "pin": 1}, "valve: expected an array of tables, got a table"),
    ("valve", [1], "valve: expected an array of tables, got [1]"),
    ("valve", [{"name": "a", "pin": 1}, 2],
     "valve: expected an array of tables, got [{'name': 'a', 'pin': 1}, 2]"),
]


@pytest.mark.parametrize("key, value, message", REFUSED)
def test_each_kind_refuses_naming_the_key_what_it_expected_and_what_it_got(key, value,
                                                                          message):
    data = good()
    data[key] = value
    assert errors(data) == [f"{SOURCE}: {message}"]


def test_values_inside_tables_are_named_by_their_dotted_key_and_index():
    data = good()
    data["limits"] = {"speed_mps": 0}
    data["valve"] = [{"name": "a", "pin": 7}, {"name": "b", "pin": 41}]
    assert errors(data) == [
        "rig.toml: limits.speed_mps: expected a number in (0, 10] (m/s), got 0",
        "rig.toml: valve[1].pin: expected an integer in [1, 40], got 41"]
    data = good()
    data["limits"] = {"speed_mps": 1, "margin_m": 1}
    assert errors(data) == [
        "rig.toml: limits.margin_m: expected a number in [0, 1) (m), got 1"]


def test_an_integer_too_long_to_print_is_named_by_its_size():
    data = good()
    data["count"] = 10**5000
    assert errors(data) == [f"rig.toml: count: expected an integer in [1, 8], got an "
                            f"integer of {(10**5000).bit_length()} bits"]


def test_a_missing_key_is_refused_unless_it_has_a_default():
    data = good()
    del data["label"]
    assert errors(data) == [
        "rig.toml: label: expected a string, got nothing (the key is missing)"]
    data = good()
    del data["limits"]["speed_mps"]
    assert errors(data) == ["rig.toml: limits.speed_mps: expected a number in (0, 10] "
                            "(m/s), got nothing (the key is missing)"]
    data = good()
    del data["valve"]
    assert errors(data) == [
        "rig.toml: valve: expected an array of tables, got nothing (the key is missing)"]


def test_an_unknown_key_is_refused_listing_the_keys_of_its_table():
    data = good()
    data["colour"] = "red"
    assert errors(data) == [f"rig.toml: colour: unknown key (expected one of: {FIELDS}), "
                            "got 'colour'"]
    data = good()
    data["valve"][0]["Pin"] = 7
    assert errors(data) == ["rig.toml: valve[0].Pin: unknown key (expected one of: name, "
                            "pin), got 'Pin'"]


@pytest.mark.parametrize("key, shown", [
    ("rate-hz_2", "rate-hz_2"),            # bare in TOML: as it is
    ("a.b", '"a.b"'),                      # anything else quoted as TOML quotes it
    ("", '""'),
    ("é", '"\\u00e9"'),
    ("line\nbreak", '"line\\nbreak"'),     # one line, whatever the key holds
])
def test_an_unknown_key_is_shown_as_toml_would_write_it(key, shown):
    data = good()
    data["limits"][key] = 1
    assert errors(data) == [f"rig.toml: limits.{shown}: unknown key (expected one of: "
                            f"speed_mps, margin_m), got {key!r}"]


def test_every_error_at_once_in_file_order():
    # Keys in the file's order, not the fields': an error's place is where its key is;
    # a missing key comes after the keys present in its table, in field order.
    data = {"valve": [{"pin": 0, "x": 1}, {"name": "b", "pin": 2}],
            "mode": "lqr",
            "limits": {"margin_m": -1, "speed_mps": 1},
            "colour": "red",
            "mass_kg": 0,
            "count": 2, "offset_m": [0, 0], "hosts": [], "pins": [3], "armed": True}
    assert errors(data) == [
        "rig.toml: valve[0].pin: expected an integer in [1, 40], got 0",
        "rig.toml: valve[0].x: unknown key (expected one of: name, pin), got 'x'",
        "rig.toml: valve[0].name: expected a string, got nothing (the key is missing)",
        "rig.toml: mode: expected one of 'pd', 'sac', got 'lqr'",
        "rig.toml: limits.margin_m: expected a number in [0, 1) (m), got -1",
        f"rig.toml: colour: unknown key (expected one of: {FIELDS}), got 'colour'",
        "rig.toml: mass_kg: expected a number in [0.1, 1000] (kg), got 0",
        "rig.toml: label: expected a string, got nothing (the key is missing)"]


def test_a_table_that_is_not_one_is_one_error_and_nothing_inside_is_looked_at():
    assert errors([]) == ["rig.toml: expected a table, got []"]
    assert errors("x", key="rig") == ["rig.toml: rig: expected a table, got 'x'"]
    data = good()
    data["valve"] = [{"pin": 99}, "b"]
    assert errors(data) == ["rig.toml: valve: expected an array of tables, got "
                            "[{'pin': 99}, 'b']"]


def test_the_key_argument_prefixes_every_key():
    data = good()
    data["count"] = 0
    data["limits"]["speed_mps"] = -1
    assert errors(data, key="rig") == [
        "rig.toml: rig.count: expected an integer in [1, 8], got 0",
        "rig.toml: rig.limits.speed_mps: expected a number in (0, 10] (m/s), got -1"]


@pytest.mark.parametrize("spec, expected", [
    (number("u", gt=0, lt=10), "a number in (0, 10) (u)"),
    (number("u", ge=0, le=10), "a number in [0, 10] (u)"),
    (number("u", gt=0, le=10), "a number in (0, 10] (u)"),
    (number("u", ge=0, lt=10), "a number in [0, 10) (u)"),
    (number("u", gt=0), "a number > 0 (u)"),
    (number("u", ge=0), "a number >= 0 (u)"),
    (number("u", lt=10), "a number < 10 (u)"),
    (number("u", le=10), "a number <= 10 (u)"),
    (number("u"), "a number (u)"),
    (number(ge=0.5, le=1.0), "a number in [0.5, 1]"),     # a whole float as an integer
    (number(ge=1e-6, le=1e16), "a number in [1e-06, 1e+16]"),
    (integer("Hz", ge=1), "an integer >= 1 (Hz)"),
    (integer(), "an integer"),
    (vector(3), "a list of 3 numbers"),
    (integers(2, "pins"), "a list of 2 integers (pins)"),
    (integers(), "a list of integers"),
    (choice("a"), "one of 'a'"),
])
def test_what_is_expected_reads_the_bounds_and_the_unit(spec, expected):
    one = dataclasses.make_dataclass("One", [("v", object, spec)], frozen=True)
    with pytest.raises(ConfigError) as e:
        build(one, {"v": "x"}, source="one.toml")
    assert e.value.errors == [f"one.toml: v: expected {expected}, got 'x'"]


def test_a_list_of_integers_of_a_given_length_holds_to_it():
    pair = dataclasses.make_dataclass("Pair", [("v", tuple, integers(2, ge=0))], frozen=True)
    assert build(pair, {"v": [0, 7]}) == pair((0, 7))
    for value in ([1], [1, 2, 3], [1, -2]):
        with pytest.raises(ConfigError) as e:
            build(pair, {"v": value}, source="pair.toml")
        assert e.value.errors == [f"pair.toml: v: expected a list of 2 integers, each >= 0, "
                                  f"got {value}"]


def test_config_error_is_one_class_pickled_with_its_messages():
    assert flightsw.config.ConfigError is ConfigError       # the flight's re-export
    e = ConfigError("a.toml: x: expected 1, got 2", "a.toml: y: expected 3, got 4")
    assert isinstance(e, ValueError)
    assert str(e) == "a.toml: x: expected 1, got 2\na.toml: y: expected 3, got 4"
    back = pickle.loads(pickle.dumps(e))
    assert type(back) is ConfigError and back.errors == e.errors


# ----------------------------------------------------------------------------------
# Reading TOML files.


def test_read_toml_reads_a_file(tmp_path):
    path = tmp_path / "rig.toml"
    path.write_text('mode = "pd"\n[limits]\nspeed_mps = 2\n', encoding="utf-8")
    assert read_toml(path) == {"mode": "pd", "limits": {"speed_mps": 2}}
    assert read_toml(str(path)) == {"mode": "pd", "limits": {"speed_mps": 2}}


def refusal(path) -> str:
    with pytest.raises(ConfigError) as e:
        read_toml(path)
    assert len(e.value.errors) == 1
    return e.value.errors[0]


def test_read_toml_refuses_naming_the_file(tmp_path):
    missing = tmp_path / "none.toml"
    assert refusal(missing) == (f"{missing}: expected a readable file, got: No such file "
                                f"or directory")
    assert refusal(tmp_path) == f"{tmp_path}: expected a readable file, got: Is a directory"

    latin = tmp_path / "latin.toml"
    latin.write_bytes(b'label = "caf\xe9"\n')
    try:
        latin.read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:
        why = str(exc)
    assert refusal(latin) == f"latin.toml: expected UTF-8 text, got: {why}"

    bad = tmp_path / "bad.toml"
    bad.write_text("mode pd\n", encoding="utf-8")
    try:
        tomllib.loads("mode pd\n")
    except tomllib.TOMLDecodeError as exc:
        why = str(exc)
    assert refusal(bad) == f"bad.toml: expected TOML, got a syntax error: {why}"

    long = tmp_path / "long.toml"
    long.write_text("count = 1" + "0" * 5000 + "\n", encoding="utf-8")
    try:
        int("1" + "0" * 5000)
    except ValueError as exc:
        why = str(exc)
    assert refusal(long) == f"long.toml: expected TOML, got a value Python cannot read: {why}"

    deep = tmp_path / "deep.toml"
    deep.write_text("a = " + "[" * 3000 + "]" * 3000 + "\n", encoding="utf-8")
    assert refusal(deep) == "deep.toml: expected TOML, got values nested too deep to read"


def test_the_language_imports_nothing_but_the_standard_library():
    # Any layer, hil and ground use it: it must not bring a layer (or numpy) along.
    tree = ast.parse(Path(schema.__file__).read_text(encoding="utf-8"))
    imported = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            imported |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            assert node.level == 0, "a relative import"
            imported.add(node.module.split(".")[0])
    assert imported - {"__future__"} <= set(sys.stdlib_module_names), imported
