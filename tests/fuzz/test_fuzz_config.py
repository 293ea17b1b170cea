"""Fuzz the flight configuration's validation (flightsw.config).

The shipped platform.toml, parsed with tomllib, is mutated ``fuzz_n`` times (the
``--fuzz N`` option of tests/conftest.py: 10,000 by default) with a fixed seed: a
value anywhere (inside [[thrusters.nozzle]] and lists too) replaced by a random value
of a random type (huge, tiny, negative, subnormal, infinite and NaN floats, ints up
to 5000 digits, bools, strings, lists, tables) or by a value at or just past one of
its bounds, a key deleted, an unknown key added; one to four at once. Each variant
is validated through the data path (build and the checks across values, as
``load_config_text`` does after parsing); one in twenty of them (at least 300) is
also written as TOML and read back through ``load_config_text``, which must give
the same verdict and the same messages (or, for an int of 4300 digits and more,
refuse the text itself).

Asserted: only ConfigError is ever raised, each of its messages one line naming
what was expected and what was got; every accepted configuration builds a
``Pipeline`` (with its SafetyMonitor) that runs 50 ticks with poses on the circle
without raising, every duty within [0, 100] %, and its run length in ticks is an
exact integer. Building a Pipeline is the expensive part: it is done for the first
1,500 accepted variants per 10,000 (about all of them; 15,000 at ``--fuzz
100000``), the others are validated only.
"""

from __future__ import annotations

import dataclasses
import json
import math
import random
import re
import sys
import tomllib
import typing

import pytest

from flightsw import config as config_module
from flightsw import schema
from flightsw.config import ConfigError, FlightConfig, default_config_text, load_config_text
from flightsw.tick.pipeline import Pipeline
from flightsw.tick.ports import LockstepPoses
from flightsw.tick.safety import SafetyMonitor

SEED = 20240613
SOURCE = "fuzz"
TICKS = 50
PIPELINES_PER_10K = 1500
BASE = tomllib.loads(default_config_text())
MESSAGE = re.compile(r"fuzz: [^\n]*expected [^\n]*, got [^\n]*")


# ----------------------------------------------------------------------------------
# Random values and mutations.


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def random_float(r: random.Random) -> float:
    pick = r.randrange(8)
    if pick == 0:
        return r.choice([math.inf, -math.inf, math.nan, -0.0, 0.0, 5e-324, -5e-324,
                         2.2250738585072014e-308, 1.7976931348623157e308, -1e308])
    if pick == 1:
        return r.uniform(-1.0, 1.0) * 10.0 ** r.uniform(-323, 308)     # any magnitude
    if pick == 2:
        return math.ldexp(r.random(), -1074 + r.randrange(60))        # subnormal
    return r.uniform(-2.0, 2.0) * 10.0 ** r.randrange(-6, 7)           # plausible-ish


def random_int(r: random.Random) -> int:
    pick = r.randrange(6)
    if pick == 0:
        return r.choice([0, -1, 1, 2**31, 2**63 - 1, -2**63, 2**64, 10**400])
    if pick == 1:
        return 10 ** r.randrange(300, 5000) * r.choice([1, -1])       # past a float, or str()
    return r.randrange(-1000, 100_000)


def random_string(r: random.Random) -> str:
    pick = r.randrange(5)
    if pick == 0:
        return r.choice(["", "gpio", "serial", "udp", "pd", "sac", "ccw", "cw", "circle",
                         "fixed", "initial-bearing", "spot", "checked", "127.0.0.1",
                         "10.0.0.1:25000", "1.2.3.4:0", "256.1.1.1", "nan", "inf", "1e308"])
    alphabet = "abc.:-_ 019\n\t\"\\\x00\x7fé²٣€😀"
    return "".join(r.choice(alphabet) for _ in range(r.randrange(0, 12)))


def random_value(r: random.Random, depth: int = 0):
    kind = r.randrange(9 if depth < 2 else 5)
    if kind in (0, 1):
        return random_float(r)
    if kind == 2:
        return random_int(r)
    if kind == 3:
        return r.random() < 0.5
    if kind == 4:
        return random_string(r)
    if kind in (5, 6):
        n = r.choice([0, 1, 2, 2, 2, 3, 8, 9])
        if r.random() < 0.5:                                          # a vector-like list
            return [random_float(r) if r.random() < 0.8 else random_value(r, depth + 1)
                    for _ in range(n)]
        return [random_value(r, depth + 1) for _ in range(n)]
    if kind == 7:
        return {random_key(r): random_value(r, depth + 1) for _ in range(r.randrange(0, 4))}
    # an array of tables (for a nozzle list, or anywhere)
    return [{random_key(r): random_value(r, depth + 1) for _ in range(r.randrange(0, 4))}
            for _ in range(r.randrange(1, 4))]


def random_key(r: random.Random) -> str:
    return r.choice(["x", "colour", "mass", "rate_hz ", "kp2", "", "a.b", "é", "nozzle",
                     "line\nbreak", random_string(r)])


def _meta(path: list):
    """The field metadata of the value at ``path`` (keys and list indices), or None."""
    cls = FlightConfig
    meta = None
    for p in path:
        if isinstance(p, int):
            if meta is None or meta["kind"] not in ("tables", "vector", "integers"):
                return None
            if meta["kind"] != "tables":
                return meta                 # an element of a vector: its bounds
            continue
        if cls is None or not dataclasses.is_dataclass(cls):
            return None
        fields = {f.name: f for f in dataclasses.fields(cls)}
        if p not in fields:
            return None
        meta = fields[p].metadata
        hint = schema._resolve_hints(cls)[p]
        cls = typing.get_args(hint)[0] if meta["kind"] == "tables" else hint
    return meta


def edge_value(r: random.Random, meta: dict):
    """A value at one of the field's bounds: mostly the last one accepted (the bound,
    or the float next to an excluded one: 5e-324 for "> 0"), else the first refused,
    or the bound times 0.5 to 2."""
    bounds = [(b, name) for name in ("gt", "ge", "lt", "le")
              if (b := meta[name]) is not None]
    if not bounds:
        return None
    b, name = r.choice(bounds)
    inward = math.inf if name in ("gt", "ge") else -math.inf
    if meta["kind"] in ("integer", "integers"):
        step = 1 if inward > 0 else -1
        inside = int(b) + (step if name in ("gt", "lt") else 0)
        return r.choice([inside, inside, inside, inside - step])
    inside = math.nextafter(b, inward) if name in ("gt", "lt") else b
    outside = b if name in ("gt", "lt") else math.nextafter(b, -inward)
    return r.choice([inside, inside, inside, outside, b * r.uniform(0.5, 2.0)])


def _leaves(node, path=()):
    """The path of every number (and list of numbers) of the data."""
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _leaves(v, path + (k,))
    elif isinstance(node, list) and node and all(isinstance(v, dict) for v in node):
        for i, v in enumerate(node):
            yield from _leaves(v, path + (i,))
    elif _is_number(node) or isinstance(node, list):
        yield path


# Every number of the shipped file, and the optional ones it leaves out: each is as
# likely to be taken to an edge of its range.
EDGE_PATHS = list(_leaves(BASE)) + [("loop", "watchdog_s"), ("guidance", "start_phase_deg"),
                                    ("pose", "table_margin_m"), ("pose", "max_abs_theta_rad"),
                                    ("pose", "min_time_step_s"), ("pose", "max_time_step_s"),
                                    ("pose", "max_sequence_gap")]


def at_edge(r: random.Random, data: dict):
    """One number of the data (by EDGE_PATHS) taken to an edge of its range; what was
    done, or None if that number is gone."""
    path = r.choice(EDGE_PATHS)
    node = data
    for p in path[:-1]:
        if not (isinstance(node, dict) and p in node or isinstance(node, list)
                and isinstance(p, int) and p < len(node)):
            return None
        node = node[p]
    if not isinstance(node, dict):
        return None
    meta = _meta(list(path))
    edge = edge_value(r, meta) if meta is not None else None
    if edge is None:
        return None
    old = node.get(path[-1])
    if meta["kind"] in ("vector", "integers"):
        edge = list(old) if isinstance(old, list) and old else [edge] * (meta["length"] or 1)
        edge[r.randrange(len(edge))] = edge_value(r, meta)
    node[path[-1]] = edge
    return f"edge {path} = {show(edge)}"


def clone(v):
    """A deep copy of TOML data (dicts, lists, scalars), faster than copy.deepcopy."""
    if isinstance(v, dict):
        return {k: clone(x) for k, x in v.items()}
    if isinstance(v, list):
        return [clone(x) for x in v]
    return v


def random_place(r: random.Random, data: dict, tables_only: bool = False):
    """A random (container, key or index, path) at any depth: a walk from the top
    that goes one level further down three times in four. With ``tables_only``,
    (table, None, path) of a table to add a key to."""
    node, path = data, ()
    while True:
        keys = list(node) if isinstance(node, dict) else list(range(len(node)))
        inner = [k for k in keys if isinstance(node[k], (dict, list)) and node[k]]
        if tables_only:
            inner = [k for k in inner if isinstance(node[k], dict) or any(
                isinstance(x, (dict, list)) for x in node[k])]
            if isinstance(node, dict) and (not inner or r.random() < 0.25):
                return node, None, path
            if not inner:
                return data, None, ()
            k = r.choice(inner)
        else:
            if not keys:
                return None
            k = r.choice(keys)
            if k not in inner or r.random() < 0.25:
                return node, k, path + (k,)
        node, path = node[k], path + (k,)


def nudge(r: random.Random, old, meta: dict | None):
    """A value near ``old`` of its own kind (often still valid): a number times 0.5 to
    2, an integer +-2, another of the choices, the other boolean; None if none."""
    if isinstance(old, bool):
        return not old
    if isinstance(old, int):
        return old + r.randrange(-2, 3)
    if isinstance(old, float):
        return old * r.uniform(0.5, 2.0)
    if isinstance(old, str) and meta is not None and meta["kind"] == "choice":
        return r.choice(meta["choices"])
    if isinstance(old, list) and old and all(_is_number(x) for x in old):
        return [x if r.random() < 0.5 else
                x * r.uniform(0.5, 2.0) if isinstance(x, float) else x + r.randrange(-2, 3)
                for x in old]
    return None


def mutate(r: random.Random, data: dict) -> list[str]:
    """Apply one to four random mutations to ``data`` in place; what was done:
    three in ten a random value of a random type, two an edge of the field's range,
    one a number scaled by a power of ten, two a value nudged, one a key deleted, one
    an unknown key added."""
    done = []
    for _ in range(r.choice([1, 1, 1, 2, 2, 3, 4])):
        how = r.randrange(10)
        if how in (3, 4):
            what = at_edge(r, data)
            if what is not None:
                done.append(what)
                continue
        place = random_place(r, data)
        if how == 9 or place is None:
            table, _, path = random_place(r, data, tables_only=True)
            key = random_key(r)
            table[key] = random_value(r)
            done.append(f"add {path + (key,)} = {show(table[key])}")
            continue
        node, k, path = place
        old = node[k]
        if how == 8:
            del node[k]
            done.append(f"delete {path}")
            continue
        meta = _meta(list(path))
        if how in (6, 7):
            near = nudge(r, old, meta)
            if near is not None:
                node[k] = near
                done.append(f"nudge {path} = {show(near)}")
                continue
        if how in (3, 4) and meta is not None:
            edge = edge_value(r, meta)
            if edge is not None:
                node[k] = [edge, *old[1:]] if isinstance(old, list) and old and \
                    meta["kind"] in ("vector", "integers") else edge
                done.append(f"edge {path} = {show(node[k])}")
                continue
        if how == 5 and _is_number(old):
            try:                      # scaled (to inf or a subnormal, at times)
                node[k] = (old * 10.0 ** r.randrange(-300, 300)) * 10.0 ** r.randrange(-30, 30)
            except OverflowError:     # a huge int
                node[k] = -old
        else:
            node[k] = random_value(r)
        done.append(f"set {path} = {show(node[k])}")
    return done


def _unlimited_str(fn, v) -> str:
    """``fn(v)`` for a value that may hold an int of more than 4300 digits."""
    limit = sys.get_int_max_str_digits()
    sys.set_int_max_str_digits(0)
    try:
        return fn(v)
    finally:
        sys.set_int_max_str_digits(limit)


def show(v) -> str:
    return _unlimited_str(repr, v)[:80]


# ----------------------------------------------------------------------------------
# A small TOML writer for arbitrary data: everything inline, every key quoted.


def _toml_str(s: str) -> str:
    return json.dumps(s, ensure_ascii=False).replace("\x7f", "\\u007f")


def _toml(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return _unlimited_str(str, v)     # tomllib refuses 4300+ digits: tested too
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) \
            else repr(v)
    if isinstance(v, str):
        return _toml_str(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_str(k)} = {_toml(x)}" for k, x in v.items()) + "}"
    raise TypeError(type(v))


def dump(data: dict) -> str:
    return "".join(f"{_toml_str(k)} = {_toml(v)}\n" for k, v in data.items())


def test_the_writer_round_trips_the_shipped_file():
    assert tomllib.loads(dump(BASE)) == BASE
    assert load_config_text(dump(BASE), source=SOURCE) == config_module.default_config()


# ----------------------------------------------------------------------------------
# What an accepted configuration must do.


def fly(cfg: FlightConfig, controller: str) -> None:
    """A Pipeline and its SafetyMonitor, 50 ticks with poses on the circle; and the
    run's length in ticks (what the flight sizes its buffers by) an exact integer."""
    rate = cfg.loop.rate_hz
    ticks = cfg.run.duration_s * rate + cfg.pose.start_timeout_s * rate
    assert math.isfinite(ticks) and ticks < 2.0 ** 53, ticks
    poses = LockstepPoses()
    pipe = Pipeline(cfg, poses, controller=controller)
    pipe.set_monitor(SafetyMonitor(cfg, pipe, cfg.run.duration_s))
    g = cfg.guidance
    (cx, cy), radius, w = g.center_m, g.radius_m, 2.0 * math.pi / g.period_s
    dt = cfg.period_s
    for k in range(TICKS):
        t = k * dt
        phi = (w * t) % (2.0 * math.pi)     # (never raises: inf % x is nan)
        if not math.isfinite(phi):          # no circle to follow: hold the start
            phi = 0.0
        poses.put(k + 1, t, cx + radius * math.cos(phi), cy + radius * math.sin(phi),
                  phi - math.pi)
        pipe.tick(t)
        for d in pipe.duties:
            assert 0.0 <= d <= 100.0, (k, list(pipe.duties))


def _verdict(fn):
    """(config or None, messages)."""
    try:
        return fn(), []
    except ConfigError as exc:
        return None, exc.errors


def test_fuzz_config(fuzz_n):
    r = random.Random(SEED)
    n_text = min(fuzz_n, max(300, fuzz_n // 20))
    text_every = max(1, fuzz_n // n_text)
    cap = PIPELINES_PER_10K * max(1, fuzz_n // 10_000)
    accepted = flown = via_text = 0
    for i in range(fuzz_n):
        data = clone(BASE)
        done = mutate(r, data)
        where = f"variant {i} (seed {SEED}): {done}"
        try:
            cfg, msgs = _verdict(lambda: config_module._from_data(data, SOURCE))
        except Exception as exc:        # anything but ConfigError is a bug
            pytest.fail(f"{where}: {type(exc).__name__}: {exc}")
        if cfg is None:
            assert msgs, where
            for m in msgs:
                assert MESSAGE.fullmatch(m), (where, m)
        if i % text_every == 0:
            via_text += 1
            try:
                text = dump(data)
                cfg2, msgs2 = _verdict(lambda: load_config_text(text, source=SOURCE))
            except Exception as exc:
                pytest.fail(f"{where}, as TOML: {type(exc).__name__}: {exc}")
            if not (msgs2 and "expected TOML" in msgs2[0]):   # 4300+ digit ints
                assert (cfg2, msgs2) == (cfg, msgs), where
        if cfg is None:
            continue
        accepted += 1
        if flown < cap:
            flown += 1
            controller = cfg.control.position if flown % 2 else \
                ("pd" if cfg.control.position == "sac" else "sac")
            try:
                fly(cfg, controller)
            except Exception as exc:
                pytest.fail(f"{where}, accepted, {controller}: {type(exc).__name__}: {exc}")
    # The fuzz reached both sides: plenty refused, and enough accepted to fly.
    print(f"fuzz_config: {fuzz_n} variants, {accepted} accepted, {flown} flown, "
          f"{via_text} also through TOML text")
    assert via_text >= min(fuzz_n, 300)
    assert accepted >= fuzz_n // 20 and fuzz_n - accepted >= fuzz_n // 2
    assert flown == min(accepted, cap)
