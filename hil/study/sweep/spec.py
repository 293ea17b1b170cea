"""A sweep's description (TOML) and its points.

A sweep flies, at every point of a design over some parameters, a campaign of the
chapter-5 kind (:mod:`hil.study.campaign`: N seeded trials per controller). Its file::

    [sweep]
    name = "period-mass"
    scenario = "off-nominal"          # where every point starts from (shipped, or
                                      # a file's: hil sweep --scenarios FILE)
    design = "grid"                   # "grid", "lhs" (Latin hypercube) or "list"
    controllers = ["pd", "sac"]
    trials = 3                        # per point and controller (seeds seed..)
    seed = 0
    duration_s = 180.0                # optional: the scenario's otherwise
    samples = 20                      # "lhs": how many points
    group = 4                         # optional: trials per task (default: a point's)

    [sweep.fixed]                     # optional: values every point shares
    "scenario.perturbation.direction_deg" = 45.0

    [[sweep.parameter]]
    key = "scenario.perturbation.period_s"
    values = [7.0, 10.0, 20.0]        # "grid": the values, or min, max and n

    [[sweep.parameter]]
    key = "config.control.sac.gamma_p"   # a flight-configuration key: config.<dotted>
    min = 0.5
    max = 2.0
    n = 4                             # ("lhs": min and max only)

    [[sweep.point]]                   # "list": the points, each every parameter
    "scenario.perturbation.period_s" = 7.0

A parameter is ``scenario.<key>`` (any scenario key, tables by dots:
``scenario.perturbation.period_s``, ``scenario.fan.level_sd``) or ``config.<key>``
(any flight-configuration key, as ``with_overrides`` takes it). Every point is checked
as a scenario file and a configuration are before anything flies; errors name the key,
the expected and the actual value.

A point's **key** is a hash of everything that decides its trials: the base
scenario's data, the point's values, the campaign spec (duration, noise, scatter),
the flight configuration and the code's version; a trial's key adds the controller
and the seed. A result on record under a key is never flown again (resume).

Requirements (tests/hil/test_sweep.py): SWP-1 a spec's errors name the key, the
expected and the actual value; SWP-2 the grid is the product of the values, the Latin
hypercube has one sample in each of its strata per parameter, the list is its points;
SWP-3 a point's key changes with any of its values, the code's version or the
configuration, and with nothing else.

Requirements (tests/hil/test_sweep_scale.py): SWP-11 a configuration is built and
checked once per distinct set of its overrides (a grid's points share them).
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import flightsw
from flightsw.config import FlightConfig, dumps, with_overrides
from flightsw.schema import ConfigError

from hil.model.metrics import STEADY_START_S as STEADY_FROM_S
from hil.model.scenario import Scenario, derive_scenario, scenario_data
from hil.study.campaign import CampaignSpec

__all__ = ["Parameter", "SweepSpec", "Point", "load_sweep", "parse_sweep", "code_version"]

DESIGNS = ("grid", "lhs", "list")
CONTROLLERS = ("pd", "sac")
# a sweep is thousands to millions of trials; a file asking for more is a typo
MAX_POINTS = 1_000_000
MAX_TRIALS = 10_000


_VERSION: str | None = None


def code_version() -> str:
    """What the results depend on in the code: the package's version (a checkout's
    carries its commit) and a hash of the sources of flightsw, hil and ground as they
    are (an edit not committed changes it; a version string alone would not)."""
    global _VERSION
    if _VERSION is None:
        import ground
        import hil

        h = hashlib.sha256()
        for pkg in (flightsw, hil, ground):
            root = Path(pkg.__file__).parent
            for f in sorted(root.rglob("*.py")):
                h.update(str(f.relative_to(root.parent)).encode())
                h.update(f.read_bytes())
        _VERSION = f"{flightsw.__version__}+src.{h.hexdigest()[:12]}"
    return _VERSION


@dataclass(frozen=True)
class Parameter:
    key: str                         # "scenario.<...>" or "config.<...>"
    values: tuple[float, ...] = ()   # grid
    lo: float | None = None          # lhs (and grid by min/max/n)
    hi: float | None = None


@dataclass(frozen=True)
class Point:
    """One point: its index in the design, its values by parameter key, and its key."""

    index: int
    values: dict
    key: str
    scenario: Scenario = field(repr=False)
    cfg: FlightConfig = field(repr=False)


@dataclass(frozen=True)
class SweepSpec:
    name: str
    scenario: str
    design: str
    controllers: tuple[str, ...]
    trials: int
    seed: int
    parameters: tuple[Parameter, ...]
    duration_s: float | None = None
    samples: int = 0
    group: int = 0
    listed: tuple[dict, ...] = ()
    fixed: tuple[tuple[str, float], ...] = ()

    def campaign_spec(self) -> CampaignSpec:
        return CampaignSpec(duration_s=self.duration_s)

    def designed(self) -> list[dict]:
        """The design's points, each {parameter key: value} (SWP-2)."""
        keys = [p.key for p in self.parameters]
        if self.design == "grid":
            return [dict(zip(keys, combo)) for combo in
                    itertools.product(*(p.values for p in self.parameters))]
        if self.design == "lhs":
            # one sample in each of ``samples`` equal strata per parameter, the strata
            # paired at random (seeded by the sweep's seed)
            rng = np.random.default_rng(np.random.SeedSequence([self.seed, 0x5EED]))
            n = self.samples
            cols = []
            for p in self.parameters:
                u = (rng.permutation(n) + rng.random(n)) / n
                cols.append(p.lo + u * (p.hi - p.lo))
            return [{k: float(cols[j][i]) for j, k in enumerate(keys)} for i in range(n)]
        return [dict(pt) for pt in self.listed]

    def points(self, cfg: FlightConfig, scenarios: dict[str, dict] | None = None,
               version: str | None = None) -> list[Point]:
        """Every point, its scenario and configuration built and checked (ConfigError
        naming the point and the key)."""
        known = scenarios if scenarios is not None else scenario_data()
        if self.scenario not in known:
            raise ConfigError(f"sweep.scenario: expected one of {', '.join(known)}, got "
                              f"{self.scenario!r}")
        version = version or code_version()
        base = json.dumps(known[self.scenario], sort_keys=True, default=str)
        # The configuration in the key is the base one with the point's values (which
        # are in the key): the same thing as the derived one, dumped once instead of
        # per point. A configuration is built (and checked) once per distinct set of
        # its overrides: a grid's points share them.
        cfg_text = dumps(cfg)
        configs: dict[tuple, FlightConfig] = {}
        out = []
        seen: dict[tuple, int] = {}
        for i, swept in enumerate(self.designed()):
            where = f"sweep point {i}"
            swept = {k: v + 0.0 for k, v in swept.items()}       # -0.0 is 0.0
            same = tuple(sorted(swept.items()))
            if same in seen:
                raise ConfigError(f"{where}: expected a point not in the design already, got "
                                  f"the values of point {seen[same]} ({dict(same)})")
            seen[same] = i
            values = {**dict(self.fixed), **swept}
            nested: dict = {}
            dotted: dict = {}
            for k, v in values.items():
                head, _, rest = k.partition(".")
                if head == "scenario":
                    node = nested
                    parts = rest.split(".")
                    for part in parts[:-1]:
                        node = node.setdefault(part, {})
                    node[parts[-1]] = v
                else:
                    dotted[rest] = v
            scen = derive_scenario(self.scenario, nested, name=f"{self.name}-{i}",
                                   source=where, known=known)
            over = tuple(sorted((k, type(v).__name__, v) for k, v in dotted.items()))
            pcfg = configs.get(over)
            if pcfg is None:
                try:
                    pcfg = with_overrides(cfg, **dotted) if dotted else cfg
                except ConfigError as exc:
                    raise ConfigError(f"{where}: {exc}") from None
                configs[over] = pcfg
            key = point_key(base, values, self, cfg_text, version)
            out.append(Point(i, dict(swept), key, scen, pcfg))
        return out


def point_key(base: str, values: dict, spec: SweepSpec, cfg_text: str, version: str) -> str:
    """The hash of what decides a point's trials (module docstring; SWP-3)."""
    what = {"base": base, "values": sorted(values.items()),
            "campaign": sorted(dataclasses.asdict(spec.campaign_spec()).items()),
            "config": cfg_text, "code": version}
    return hashlib.sha256(json.dumps(what, sort_keys=True, default=str).encode()).hexdigest()[:20]


def trial_key(point: str, controller: str, seed: int) -> str:
    return f"{point}:{controller}:{int(seed)}"


# -- the file -------------------------------------------------------------------------

def load_sweep(path: str | Path) -> SweepSpec:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{path}: expected a readable file, got: {exc.strerror}") from None
    return parse_sweep(text, path.name)


def _got(v) -> str:
    r = repr(v)
    return r if len(r) <= 60 else r[:57] + "..."


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _key_problem(key) -> bool:
    if not isinstance(key, str):
        return True
    head, _, rest = key.partition(".")
    return head not in ("scenario", "config") or not rest or any(not p for p in key.split("."))


# scenario keys a sweep may not set: they are a trial's or the sweep's own, and a value
# given would be keyed and then not flown
_NOT_SWEPT = {
    "scenario.name": "the sweep names each point's scenario",
    "scenario.description": "a text, not a number",
    "scenario.base": "the sweep's scenario is sweep.scenario",
    "scenario.duration_s": "a trial's length is sweep.duration_s",
    "scenario.fan.seed": "each trial draws its own (its seed)",
}


def _not_swept(key: str) -> str | None:
    if key in _NOT_SWEPT:
        return _NOT_SWEPT[key]
    if key == "scenario.pose_noise" or key.startswith("scenario.pose_noise."):
        return "each trial draws its pose noise (hil.study.campaign's spec)"
    return None


def parse_sweep(text: str, source: str = "sweep.toml") -> SweepSpec:
    """A sweep from its TOML text (module docstring); ConfigError naming the key, the
    expected and the actual value (SWP-1)."""
    def bad(key, expected, got):
        raise ConfigError(f"{source}: {key}: expected {expected}, got {got}")

    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: expected TOML, got a syntax error: {exc}") from None
    if set(data) != {"sweep"} or not isinstance(data.get("sweep"), dict):
        extra = sorted(set(data) - {"sweep"})
        bad(extra[0] if extra else "sweep", "one [sweep] table",
            repr(extra[0]) if extra else "nothing")
    d = dict(data["sweep"])
    known = {"name", "scenario", "design", "controllers", "trials", "seed", "duration_s",
             "samples", "group", "parameter", "point", "fixed"}
    for k in d:
        if k not in known:
            bad(f"sweep.{k}", f"one of: {', '.join(sorted(known))}", repr(k))
    name = d.get("name", "sweep")
    if not isinstance(name, str) or not name or not all(c.isalnum() or c in "-_." for c in name):
        bad("sweep.name", "a name of letters, digits, '-', '_' and '.'", _got(name))
    scenario = d.get("scenario", "off-nominal")
    if not isinstance(scenario, str) or not scenario:
        bad("sweep.scenario", "a scenario's name", _got(scenario))
    design = d.get("design", "grid")
    if design not in DESIGNS:
        bad("sweep.design", f"one of {', '.join(map(repr, DESIGNS))}", _got(design))
    ctl = d.get("controllers", list(CONTROLLERS))
    if (not isinstance(ctl, list) or not ctl or len(set(ctl)) != len(ctl)
            or not all(c in CONTROLLERS for c in ctl)):
        bad("sweep.controllers", "a list of 'pd' and/or 'sac', each once", _got(ctl))
    ints = {}
    for k, lo, hi, default in (("trials", 1, MAX_TRIALS, 1), ("seed", 0, 2 ** 32 - 1, 0),
                               ("samples", 1, MAX_POINTS, None), ("group", 1, MAX_TRIALS, None)):
        v = d.get(k, default)
        if v is None:
            ints[k] = 0
            continue
        if not isinstance(v, int) or isinstance(v, bool) or not lo <= v <= hi:
            bad(f"sweep.{k}", f"an integer in [{lo}, {hi}]", _got(v))
        ints[k] = v
    dur = d.get("duration_s")
    if dur is not None and not (_number(dur) and 0 < dur <= 86400):
        bad("sweep.duration_s", "a number in (0, 86400] (s)", _got(dur))
    if dur is not None and dur <= STEADY_FROM_S:
        bad("sweep.duration_s", f"more than {STEADY_FROM_S:g} s (a trial's figures are its "
            f"steady state's, from {STEADY_FROM_S:g} s)", _got(dur))
    plist = d.get("parameter", [])
    if not isinstance(plist, list) or not plist or not all(isinstance(p, dict) for p in plist):
        bad("sweep.parameter", "an array of tables ([[sweep.parameter]]), at least one",
            _got(plist))
    params = []
    seen = set()
    for i, p in enumerate(plist):
        at = f"sweep.parameter[{i}]"
        for k in p:
            if k not in ("key", "values", "min", "max", "n"):
                bad(f"{at}.{k}", "one of: key, values, min, max, n", repr(k))
        key = p.get("key")
        if _key_problem(key):
            bad(f"{at}.key", "'scenario.<key>' or 'config.<section>.<key>'", _got(key))
        if _not_swept(key):
            bad(f"{at}.key", f"a key a sweep may set ({_not_swept(key)})", _got(key))
        if key in seen:
            bad(f"{at}.key", "a key not swept by an earlier parameter", _got(key))
        seen.add(key)
        values = ()
        lo = hi = None
        extra = ({"values", "min", "max", "n"} & set(p)) - (
            {"values"} if "values" in p and design == "grid" else {"min", "max", "n"}
            if design == "grid" else {"min", "max"} if design == "lhs" else set())
        if extra:
            k = sorted(extra)[0]
            bad(f"{at}.{k}", "values, or min, max and n (grid); min and max (lhs); none "
                f"(list: the points give them)", f"{k} with the design {design!r}")
        if design == "grid":
            if "values" in p:
                v = p["values"]
                if not isinstance(v, list) or not v or not all(_number(x) for x in v):
                    bad(f"{at}.values", "a non-empty list of finite numbers", _got(v))
                values = tuple(float(x) for x in v)
            else:
                lo, hi, n = p.get("min"), p.get("max"), p.get("n")
                if not (_number(lo) and _number(hi) and lo <= hi):
                    bad(f"{at}.min", "min and max, finite numbers, min <= max",
                        f"{_got(lo)} and {_got(hi)}")
                if not isinstance(n, int) or isinstance(n, bool) or not 1 <= n <= MAX_POINTS:
                    bad(f"{at}.n", f"an integer in [1, {MAX_POINTS}]", _got(n))
                values = tuple(float(x) for x in np.linspace(lo, hi, n))
        elif design == "lhs":
            lo, hi = p.get("min"), p.get("max")
            if not (_number(lo) and _number(hi) and lo <= hi):
                bad(f"{at}.min", "min and max, finite numbers, min <= max",
                    f"{_got(lo)} and {_got(hi)}")
            lo, hi = float(lo), float(hi)
        params.append(Parameter(key, values, lo, hi))
    listed = ()
    if design == "list":
        pts = d.get("point")
        if not isinstance(pts, list) or not pts or not all(isinstance(x, dict) for x in pts):
            bad("sweep.point", "an array of tables ([[sweep.point]]) with the design "
                "'list'", _got(pts))
        for i, pt in enumerate(pts):
            if set(pt) != seen:
                missing = sorted(seen - set(pt)) or sorted(set(pt) - seen)
                bad(f"sweep.point[{i}]", f"a value for each parameter ({', '.join(sorted(seen))})",
                    f"{'no' if seen - set(pt) else 'an unknown'} {missing[0]!r}")
            for k, v in pt.items():
                if not _number(v):
                    bad(f"sweep.point[{i}].{json.dumps(k)}", "a finite number", _got(v))
        listed = tuple({k: float(v) for k, v in pt.items()} for pt in pts)
    elif "point" in d:
        bad("sweep.point", "no points unless design = 'list'", f"{len(d['point'])} points")
    fixed = d.get("fixed", {})
    if not isinstance(fixed, dict):
        bad("sweep.fixed", "a table of parameter keys and values", _got(fixed))
    for k, v in fixed.items():
        if _key_problem(k):
            bad(f"sweep.fixed.{json.dumps(k)}", "'scenario.<key>' or 'config.<section>.<key>'",
                repr(k))
        if _not_swept(k):
            bad(f"sweep.fixed.{json.dumps(k)}", f"a key a sweep may set ({_not_swept(k)})",
                repr(k))
        if k in seen:
            bad(f"sweep.fixed.{json.dumps(k)}", "a key not also swept", repr(k))
        if not _number(v):
            bad(f"sweep.fixed.{json.dumps(k)}", "a finite number", _got(v))
    every = sorted(seen | set(fixed))
    for a in every:
        for b in every:
            if b.startswith(a + "."):
                bad(f"sweep.parameter", f"keys none of which holds another", f"{a!r} and {b!r}")
    if ints["samples"] and design != "lhs":
        bad("sweep.samples", "none unless design = 'lhs'", str(ints["samples"]))
    if design == "lhs" and not ints["samples"]:
        bad("sweep.samples", "the number of points, with the design 'lhs'", "nothing")
    spec = SweepSpec(name, scenario, design, tuple(ctl), ints["trials"], ints["seed"],
                     tuple(params), duration_s=float(dur) if dur is not None else None,
                     samples=ints["samples"], group=ints["group"], listed=listed,
                     fixed=tuple((k, float(v)) for k, v in sorted(fixed.items())))
    n = (math.prod(len(p.values) for p in params) if design == "grid"
         else ints["samples"] if design == "lhs" else len(listed))
    if n > MAX_POINTS:
        bad("sweep.parameter", f"a design of at most {MAX_POINTS} points", f"{n}")
    return spec
