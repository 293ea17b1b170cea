"""COMP-1..5: the compiled world (hil.model.compiled) against the Python models it
stands in for, to the bit. Every comparison is of whole runs of the real flight tick,
so a compiled world that drifted by one rounding anywhere (a contracted multiply-add,
a libm call numba replaced, a gust drawn out of turn) fails here."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest

from flightsw.config import with_overrides
from hil.lockstep.runner import run_scenario
from hil.model import compiled
from hil.model.scenario import PoseNoise, Scenario, builtin_scenarios

pytestmark = pytest.mark.skipif(not compiled.AVAILABLE, reason="numba (the sim extra)")


def _bits(x: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(x).view(np.uint64)


def _same(a, b) -> None:
    """Identical runs, bit for bit (NaN where NaN, the sign of every zero)."""
    for name in ("record", "true", "force"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.shape == y.shape, name
        assert np.array_equal(_bits(x), _bits(y)), \
            f"{name} differs first at {np.argwhere(_bits(x) != _bits(y))[:1]}"
    assert (a.info["engine"], b.info["engine"]) == ("python", "compiled")
    assert {k: v for k, v in a.info.items() if k != "engine"} == \
        {k: v for k, v in b.info.items() if k != "engine"} and a.names == b.names
    assert repr(a.metrics) == repr(b.metrics)          # (NaN windows of a short run)


def _both(cfg, scenario, controller, **kw):
    py = run_scenario(cfg, scenario, controller, engine="python", **kw)
    co = run_scenario(cfg, scenario, controller, engine="compiled", **kw)
    return py, co


@pytest.mark.parametrize("controller", ["pd", "sac"])
@pytest.mark.parametrize("name", ["nominal", "unknown-mass", "perturbation", "off-nominal",
                                  "fan-unknown-mass"])
def test_every_scenario_to_the_bit(cfg, name, controller):
    """COMP-1 (20 s: the perturbation's swings, the fan switched on at B)."""
    py, co = _both(cfg, builtin_scenarios()[name], controller, duration_s=20.0)
    _same(py, co)
    assert np.abs(py.force).max() > 0.0


def test_the_fans_whole_schedule_to_the_bit(cfg):
    """COMP-1: the fan scenario's 180 s, off, LOW, MEDIUM from C, LOW from D, the
    motor's spin-up and spin-down and every gust, with a trial's operator draws."""
    from hil.study.campaign import CampaignSpec, trial_draws

    from hil.model.fan import LOW, MEDIUM, OFF, Fan

    d = trial_draws(builtin_scenarios()["fan"], 7, CampaignSpec())
    py, co = _both(cfg, d.scenario, "sac", pose_noise=d.pose_noise)
    _same(py, co)
    # the whole schedule was flown: the trial's own fan, along the true path
    (cx, cy), (x0, y0) = cfg.guidance.center_m, d.scenario.initial_position_m
    fan = Fan(d.scenario.fan, cfg.guidance.center_m, math.degrees(math.atan2(y0 - cy, x0 - cx)))
    s = [fan.setting(t, x, y) for t, x, y in zip(py.t[::50], py.true[::50, 0], py.true[::50, 1])]
    medium = s.index(MEDIUM)
    assert s[0] == OFF and LOW in s[:medium]           # off until B, then LOW until C
    assert OFF not in s[medium:] and s[-1] == LOW      # MEDIUM from C, LOW again from D


def test_substeps_noise_latency_offsets_and_kicks_to_the_bit(cfg):
    """COMP-2."""
    py, co = _both(cfg, builtin_scenarios()["fan"], "pd", duration_s=18.0, substeps=3,
                   pose_noise=PoseNoise(position_m=(2e-4, 1e-4), attitude_rad=2e-3, seed=5),
                   latency_s=0.01, pose_offsets=((0.5, 0.01, -0.02, 0.03), (9.0, 0, 0, 7.0)),
                   impulses=((-1.0, 5.0, 5.0, 5.0), (0.7, 0.1, 0.0, 0.0), (0.7, 0.0, -0.05, 0.2),
                             (16.0, 0, 0, 1.0), (99.0, 1.0, 1.0, 1.0)))
    _same(py, co)
    k = int(round(16.0 / py.dt))
    assert py.true[k + 1, 5] - py.true[k, 5] == pytest.approx(1.0, abs=0.01)
    j = int(round(0.7 / py.dt))                    # (the kick before the run: none)
    assert co.true[j + 1, 4] - co.true[j, 4] == pytest.approx(-0.05, abs=2e-3)


def _fly_to_the_edge(cfg, engine, **over):
    edge = Scenario(name="edge", initial_position_m=(0.35, 1.206), initial_attitude_deg=90.0,
                    initial_velocity_mps=(-0.3, 0.0), fan=builtin_scenarios()["fan"].fan)
    return run_scenario(with_overrides(cfg, **over), edge, "pd", duration_s=3.0,
                        engine=engine)


@pytest.mark.parametrize("in_safe", [False, True])
def test_a_fault_to_the_bit(cfg, in_safe):
    """COMP-3: a geofence breach; with the air bearing kept on in SAFE the platform
    floats on with its valves shut (the fan's on_s moved into the run so its gusts are
    drawn before and after)."""
    import dataclasses

    fan = dataclasses.replace(builtin_scenarios()["fan"].fan, on_s=0.0, on_sd_s=0.0)
    edge = Scenario(name="edge", initial_position_m=(0.35, 1.206), initial_attitude_deg=90.0,
                    initial_velocity_mps=(-0.3, 0.0), fan=fan)
    c = with_overrides(cfg, **{"safety.air_bearing_in_safe": in_safe})
    py, co = _both(c, edge, "pd", duration_s=3.0)
    _same(py, co)
    assert py.info["faults"] == ["geofence"]
    k = int(round(py.info["t_safe"] / py.dt))
    first = py.names.index("valve_0")
    assert np.all(co.record[k:, first:first + 8] == 0.0)
    moving = np.abs(co.true[k + 2:, 3:]).max()
    assert (moving > 0.0) if in_safe else (moving == 0.0)


def test_a_nan_pose_storm_to_the_bit(cfg, monkeypatch):
    """COMP-3: from 2 s every pose is NaN (the attitude wrap of a NaN is NaN, as
    math.remainder's); SAFE on pose_timeout, the same run."""
    import hil.lockstep.runner as runner

    real = runner._noise

    def storm(noise, n):
        nx, ny, nth = real(noise, n)
        nx, nth = list(nx), list(nth)
        nx[1000:] = [math.nan] * (n - 1000)
        nth[1500:] = [math.nan, -math.nan] * ((n - 1500) // 2)   # both signs of NaN
        return nx, ny, nth

    monkeypatch.setattr(runner, "_noise", storm)
    py, co = _both(cfg, builtin_scenarios()["nominal"], "pd", duration_s=4.0)
    _same(py, co)
    assert py.info["faults"] == ["pose_timeout"]
    assert np.isnan(co.column("pose_theta")[1500:]).all()


def test_the_wrap_is_cpythons_remainder():
    """COMP-4: ties (odd multiples of pi land on +pi or -pi as IEEE says), signed
    zeros, tiny and large values, random ones."""
    compiled.kernel()
    rem = compiled._remainder
    two_pi = 2.0 * math.pi
    xs = [0.0, -0.0, math.pi, -math.pi, 3 * math.pi, -3 * math.pi, two_pi, -two_pi,
          5e-324, -5e-324, 1e300, -1e300, 7.0, -7.0, math.nextafter(math.pi, 4.0),
          math.nextafter(-math.pi, -4.0)]
    rng = random.Random(11)
    xs += [rng.uniform(-50.0, 50.0) for _ in range(20000)]
    for x in xs:
        want = math.remainder(x, two_pi)
        got = rem(x, two_pi)
        assert got == want and math.copysign(1.0, got) == math.copysign(1.0, want), x
    for nan in (math.nan, -math.nan):              # returned as it is, sign bit too
        got = rem(nan, two_pi)
        assert np.float64(got).view(np.uint64) == np.float64(nan).view(np.uint64) \
            == np.float64(math.remainder(nan, two_pi)).view(np.uint64)
    for inf in (math.inf, -math.inf):              # Python's error, not a number
        with pytest.raises(ValueError, match="math domain error"):
            math.remainder(inf, two_pi)
        with pytest.raises(ValueError, match="math domain error"):
            rem(inf, two_pi)


def test_refusals(cfg, monkeypatch):
    """COMP-5."""
    with pytest.raises(ValueError, match=r"^run_scenario: engine: expected 'auto', "
                                         r"'python' or 'compiled', got 'fast'$"):
        run_scenario(cfg, builtin_scenarios()["nominal"], "pd", duration_s=0.1, engine="fast")
    from flightsw.tick import RecordLayout
    from hil.lockstep.runner import make_plant
    from hil.model.valves import IdealValves

    model = IdealValves([1.0] * 8)
    plant = make_plant(cfg, builtin_scenarios()["nominal"], model)
    layout = RecordLayout(8)
    world = compiled.CompiledWorld(plant, model._fmax, 10, ([0.0] * 10,) * 3, 0, {},
                                   layout.size, 0.002)
    values = layout.as_numpy(buf := layout.new_buffer())
    v0 = layout.index["valve_0"]
    mv = memoryview(buf)
    with pytest.raises(ValueError, match=r"^CompiledWorld.bind: expected the record's valve "
                                         r"group \(n \+ 1 = 9 values at valve_0 = "):
        world.bind(values, v0, mv[v0 - 1:v0 + 8])          # one early
    with pytest.raises(ValueError, match="CompiledWorld.bind"):
        world.bind(values, v0, mv[v0:v0 + 8])              # without the air bearing
    world.bind(values, v0, mv[v0:v0 + 9])
    monkeypatch.setattr(compiled, "AVAILABLE", False)
    with pytest.raises(ValueError, match=r"^run_scenario: engine: 'compiled' needs numba "
                                         r"\(pip install 'flightsw\[sim\]'\)"):
        run_scenario(cfg, builtin_scenarios()["nominal"], "pd", duration_s=0.1,
                     engine="compiled")
    r = run_scenario(cfg, builtin_scenarios()["nominal"], "pd", duration_s=0.1)
    assert len(r.t) == 50                              # auto: the Python models


def test_a_command_after_close_flies_as_with_the_python_ports(cfg):
    """COMP-3: close() (valves shut, landed) then a command: both ports fly it again."""
    from flightsw.tick import RecordLayout
    from hil.lockstep.runner import PlantValves, make_plant
    from hil.model.valves import IdealValves

    sc = builtin_scenarios()["nominal"]
    fmax = [nz.max_thrust_n for nz in cfg.thrusters.nozzle]
    n, N, dt = len(fmax), 40, 0.002
    layout = RecordLayout(n)
    v0 = layout.index["valve_0"]
    m = IdealValves(fmax)
    plant = make_plant(cfg, sc, m)
    port = PlantValves(m, plant, n)
    m2 = IdealValves(fmax)
    world = compiled.CompiledWorld(make_plant(cfg, sc, m2), m2._fmax, N, ([0.0] * N,) * 3, 0,
                                   {}, layout.size, dt)
    cport = compiled.CompiledValves(world)
    values = np.zeros(layout.size)
    world.bind(values, v0, memoryview(values)[v0:v0 + n + 1])
    cmd = memoryview(values)[v0:v0 + n + 1]
    for k in range(N):
        values[v0:v0 + n] = 60.0
        values[v0 + n] = 1.0
        port.t = k * dt
        port.write(cmd)
        cport.write(cmd)
        if k in (20, 30):
            port.close()
            cport.close()
        plant.step(k * dt, dt)
        world.after_tick(k, k * dt)
        assert np.array_equal(world.work[:6], plant.state_np), k
    assert plant.state_np[3] != 0.0                 # flying again after the closes


def test_auto_flies_the_python_models_when_numba_does_not_import(cfg, monkeypatch):
    """COMP-5: numba installed but failing to import: one warning, the Python models."""
    import builtins

    real_import = builtins.__import__

    def no_numba(name, *a, **kw):
        if name == "numba" or name.startswith("numba."):
            raise ImportError("numba built for another NumPy")
        return real_import(name, *a, **kw)

    monkeypatch.setattr(compiled, "_KERNEL", None)
    monkeypatch.setattr(compiled, "_UNUSABLE", None)
    monkeypatch.setattr(builtins, "__import__", no_numba)
    with pytest.warns(RuntimeWarning, match="numba is installed but cannot be used "
                                            r"\(ImportError: numba built for another NumPy\)"):
        r = run_scenario(cfg, builtin_scenarios()["nominal"], "pd", duration_s=0.1)
    assert len(r.t) == 50 and not compiled.usable()
    monkeypatch.setattr(builtins, "__import__", real_import)
    monkeypatch.setattr(compiled, "_UNUSABLE", None)
    assert compiled.usable()                        # (numba back: compiled again)


@pytest.mark.parametrize("change", [
    {"medium_from_deg": 150.0, "low_from_deg": 150.0, "bearing_sd_deg": 0.0},  # C = D
    {"medium_from_deg": 250.0, "low_from_deg": 100.0},                        # C > D
    {"spinup_s": 0.0, "spindown_s": 0.0},                                     # no motor
    {"gust_sd": 2.0, "gust_tau_s": 0.05},                                     # the floor
    {"falloff": 0.0, "low_n": 0.0},
], ids=["c-equals-d", "c-after-d", "no-motor", "gust-floor", "no-falloff-no-low"])
def test_the_fans_corners_to_the_bit(cfg, change):
    """COMP-1: the fan's corners (on from the start, 60 s: LOW, MEDIUM and LOW again)."""
    import dataclasses

    fan = dataclasses.replace(builtin_scenarios()["fan"].fan, on_s=0.0, on_sd_s=0.0,
                              seed=3, **change)
    scen = dataclasses.replace(builtin_scenarios()["fan"], fan=fan)
    py, co = _both(cfg, scen, "pd", duration_s=60.0)
    _same(py, co)


def test_auto_is_the_compiled_world_and_time_ticks_splits_the_loop(cfg):
    """COMP-5: with numba "auto" flies the compiled world; ``time_ticks`` puts the
    seconds inside the flight's ticks in info (a part of the loop's, never more)."""
    r = run_scenario(cfg, builtin_scenarios()["nominal"], "pd", duration_s=1.0,
                     time_ticks=True)
    assert r.info["engine"] == "compiled"
    assert 0.0 < r.info["tick_s"] < r.wall_s
    p = run_scenario(cfg, builtin_scenarios()["nominal"], "pd", duration_s=1.0,
                     engine="python", time_ticks=True)
    assert p.info["engine"] == "python" and 0.0 < p.info["tick_s"] < p.wall_s
    assert "tick_s" not in run_scenario(cfg, builtin_scenarios()["nominal"], "pd",
                                        duration_s=0.1).info
