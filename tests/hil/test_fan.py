"""FAN-1..4: chapter 5's fan (hil.model.fan) in the plant: its direction, schedule,
width factor, gust process, calibration and seeds."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from flightsw.config import default_config
from flightsw.schema import ConfigError
from hil.lockstep.runner import run_scenario
from hil.model.fan import LOW, MEDIUM, OFF, Fan, FanSpec
from hil.model.scenario import builtin_scenarios, load_scenarios

CENTER = (1.752, 1.206)
R = 0.8
START_DEG = -90.0              # the thesis' runs start below the centre (initial bearing)
STILL = dict(gust_sd=0.0, level_sd=0.0, on_sd_s=0.0, bearing_sd_deg=0.0, aim_sd_deg=0.0,
             spinup_s=0.0, spindown_s=0.0)


def _fan(**kw):
    spec = dataclasses.replace(FanSpec(), **{**STILL, **kw})
    return Fan(spec, CENTER, START_DEG)


def _on_circle(bearing_deg):
    b = math.radians(bearing_deg)
    return CENTER[0] + R * math.cos(b), CENTER[1] + R * math.sin(b)


def test_the_force_points_from_the_fan_to_the_chaser():
    """FAN-1: along the whole circle, away from the fan at (5.436, -0.343): negative x,
    positive y; nothing before B."""
    fan = _fan()
    for bearing in range(-90, 270, 5):
        x, y = _on_circle(bearing)
        fx, fy = fan.force(20.0, 0.002, x, y, 0.3)
        assert fx < 0.0 and fy > 0.0, bearing
        ax, ay = x - 5.436, y + 0.343                     # away from the fan
        assert ax * fy - ay * fx == pytest.approx(0.0, abs=1e-12)         # along it
    assert fan.force(14.99, 0.002, *_on_circle(-60), 0.3) == (0.0, 0.0)


def test_the_schedule_is_the_operators():
    """FAN-1: OFF until B (15 s), LOW, MEDIUM from C (90 deg), LOW from D (225 deg),
    counted along the counter-clockwise path from the start."""
    fan = _fan()
    assert fan.setting(10.0, *_on_circle(-80)) == OFF
    got = [fan.setting(20.0, *_on_circle(b)) for b in (-60, 0, 89, 91, 180, 224, 226, 260)]
    assert got == [LOW, LOW, LOW, MEDIUM, MEDIUM, MEDIUM, LOW, LOW]
    # MEDIUM is the arc from C counter-clockwise to D, across the start if it must
    late = _fan(medium_from_deg=200.0, low_from_deg=-80.0)    # 290 and 10 deg travelled
    got = [late.setting(20.0, *_on_circle(b)) for b in (-85, -75, 150, 210, 270)]
    assert got == [MEDIUM, LOW, LOW, MEDIUM, MEDIUM]
    # MEDIUM is twice LOW at the same place and attitude, by the levels
    x, y = _on_circle(100)
    f_med = math.hypot(*fan.force(20.0, 0.002, x, y, 0.0))
    f_low = math.hypot(*_fan(medium_n=FanSpec().low_n).force(20.0, 0.002, x, y, 0.0))
    assert f_med / f_low == pytest.approx(FanSpec().medium_n / FanSpec().low_n, rel=1e-12)


def test_corner_on_is_sqrt_2_of_face_on():
    """FAN-2: the cube's width across the flow: 30 cm face-on, 42 cm corner-on."""
    assert Fan.width(math.pi / 4) / Fan.width(0.0) == pytest.approx(math.sqrt(2), rel=1e-12)
    fan = _fan()
    x, y = _on_circle(0)
    flow = math.atan2(y + 0.343, x - 5.436)          # the flow's direction, table frame
    face = math.hypot(*fan.force(20.0, 0.002, x, y, flow))
    corner = math.hypot(*fan.force(20.0, 0.002, x, y, flow + math.pi / 4))
    assert corner / face == pytest.approx(math.sqrt(2), rel=0.01)
    assert math.hypot(*fan.force(20.0, 0.002, x, y, flow + math.pi / 2)) == pytest.approx(face)


def test_the_gust_process_has_its_variance_and_correlation_time():
    """FAN-3: 2,000,000 steps of 2 ms (4000 s, 4000 correlation times)."""
    spec = dataclasses.replace(FanSpec(), gust_sd=0.3, gust_tau_s=0.5, seed=5)
    fan = Fan(spec, CENTER, START_DEG)
    h, n = 0.002, 2_000_000
    g = np.fromiter((fan.step_gust(h) for _ in range(n)), float, n)
    assert g.std() == pytest.approx(0.3, rel=0.10)
    assert abs(g.mean()) < 0.03
    # the autocorrelation at lag tau is 1/e; the lag-1 coefficient is exp(-h/tau)
    lag = int(round(0.5 / h))
    c = np.corrcoef(g[:-lag], g[lag:])[0, 1]
    assert c == pytest.approx(math.exp(-1.0), rel=0.10)
    a = np.corrcoef(g[:-1], g[1:])[0, 1]
    assert -h / math.log(a) == pytest.approx(0.5, rel=0.10)
    # the factor never returns to zero while on
    fan2 = Fan(dataclasses.replace(spec, gust_sd=2.0, gust_floor=0.2), CENTER, START_DEG)
    x, y = _on_circle(0)
    mags = [math.hypot(*fan2.force(20.0, h, x, y, 0.0)) for _ in range(20000)]
    assert min(mags) > 0.0


def test_a_trial_is_its_seed():
    """FAN-4: the same seed, the same operator and gusts; another seed, another."""
    spec = FanSpec()
    path = [(15.0 + 0.002 * k, *_on_circle(-60 + 0.004 * k), 0.1) for k in range(20000)]

    def forces(seed):
        fan = Fan(spec, CENTER, START_DEG, seed=seed)
        return [fan.force(t, 0.002, x, y, th) for t, x, y, th in path], fan

    a, fa = forces(7)
    b, fb = forces(7)
    c, fc = forces(8)
    assert a == b and (fa.level_scale, fa.on_s, fa.aim_rad) == (fb.level_scale, fb.on_s,
                                                                  fb.aim_rad)
    assert a != c and fa.level_scale != fc.level_scale
    # the spreads are the spec's (over many trials)
    trials = [Fan(spec, CENTER, START_DEG, seed=s) for s in range(2000)]
    assert np.std([f.level_scale for f in trials]) == pytest.approx(spec.level_sd, rel=0.1)
    assert np.std([f.on_s for f in trials]) == pytest.approx(spec.on_sd_s, rel=0.1)
    assert np.degrees(np.std([f.aim_rad for f in trials])) == pytest.approx(spec.aim_sd_deg,
                                                                           rel=0.1)


def test_the_calibration_is_chapter_4s_magnitude():
    """Along a SAC run of the fan scenario, the fan without its randomness: mean force
    from B on 0.125 N (eq. 4.3's mean, its bias), largest under 0.25 N (eq. 4.3's);
    the flow comes from the fan's side in every tick."""
    cfg = default_config()
    scen = builtin_scenarios()["fan"]
    r = run_scenario(cfg, scen, "sac")
    fan = Fan(dataclasses.replace(scen.fan, **STILL), cfg.guidance.center_m, START_DEG)
    f = np.array([fan.force(t, r.dt, *r.true[k, :3]) for k, t in enumerate(r.t)])
    mag = np.hypot(f[:, 0], f[:, 1])
    on = r.t >= 15.0
    assert mag[on].mean() == pytest.approx(0.125, rel=0.05)
    assert 0.15 < mag.max() < 0.25 and np.all(mag[~on] == 0.0)
    assert np.all(f[on, 0] < 0.0) and np.all(f[on, 1] > 0.0)
    assert r.info["faults"] == []


def test_a_fan_run_is_reproducible_and_its_seed_matters():
    cfg = default_config()
    scen = builtin_scenarios()["fan"]
    a = run_scenario(cfg, scen, "pd", duration_s=40.0)
    b = run_scenario(cfg, scen, "pd", duration_s=40.0)
    assert np.array_equal(a.true, b.true)
    other = dataclasses.replace(scen, fan=dataclasses.replace(scen.fan, seed=1))
    c = run_scenario(cfg, other, "pd", duration_s=40.0)
    assert not np.array_equal(a.true, c.true)
    # before B the fan is off: the same as the nominal scenario to the bit
    nominal = run_scenario(cfg, builtin_scenarios()["nominal"], "pd", duration_s=40.0)
    before = a.t < min(Fan(scen.fan, cfg.guidance.center_m, START_DEG).on_s, 13.0)
    assert np.array_equal(a.true[before], nominal.true[before])


def test_a_scenario_file_sets_the_fans_keys_and_names_a_bad_one(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text('[[scenario]]\nname = "windy"\nbase = "fan"\n'
                    'fan = { medium_n = 0.3, gust_sd = 0.5 }\n')
    s = load_scenarios(path)["windy"]
    assert s.fan.medium_n == 0.3 and s.fan.gust_sd == 0.5 and s.fan.low_n == FanSpec().low_n
    path.write_text('[[scenario]]\nname = "windy"\nbase = "fan"\nfan = { gust_sd = -1 }\n')
    with pytest.raises(ConfigError, match=r"fan.gust_sd: expected a number in \[0, 2\], "
                                          r"got -1"):
        load_scenarios(path)



def test_the_motor_reaches_a_new_setting_with_its_time_constant():
    """spinup_s: the level follows the setting as a first-order lag, exactly per step:
    63 % of a step after one time constant."""
    fan = _fan(spinup_s=2.0)
    x, y = _on_circle(0)
    h = 0.002
    for k in range(int(round(2.0 / h))):             # 2 s after B (LOW)
        fan.force(15.0 + k * h, h, x, y, 0.0)
    assert fan.level == pytest.approx(FanSpec().low_n * (1 - math.exp(-1.0)), rel=1e-9)
    for k in range(int(round(20.0 / h))):
        fan.force(17.0 + k * h, h, x, y, 0.0)
    assert fan.level == pytest.approx(FanSpec().low_n, rel=1e-4)


def test_the_blades_slow_down_with_their_own_time_constant():
    """spindown_s: from MEDIUM down to LOW (past D) the level falls as a first-order lag
    of its own, 63 % of the step after one time constant; going up it is spinup_s."""
    spec = FanSpec()
    fan = _fan(spinup_s=0.5, spindown_s=4.0)
    h = 0.002
    medium, low = _on_circle(150.0), _on_circle(300.0)   # inside C..D, and past D
    for k in range(int(round(10.0 / h))):                # MEDIUM, reached
        fan.force(20.0 + k * h, h, *medium, 0.0)
    assert fan.level == pytest.approx(spec.medium_n, rel=1e-6)
    for k in range(int(round(4.0 / h))):                 # 4 s in LOW
        fan.force(30.0 + k * h, h, *low, 0.0)
    want = spec.low_n + (spec.medium_n - spec.low_n) * math.exp(-1.0)
    assert fan.level == pytest.approx(want, rel=1e-6)
    for k in range(int(round(0.5 / h))):                 # and up again: 0.5 s
        fan.force(34.0 + k * h, h, *medium, 0.0)
    up = spec.medium_n - (spec.medium_n - want) * math.exp(-1.0)
    assert fan.level == pytest.approx(up, rel=1e-6)


def test_a_gust_never_stops_the_fan():
    """The gust's factor is max(gust_floor, 1 + g): with g at -1.5 the force is the
    floor's share of the still force, never zero or reversed."""
    x, y = _on_circle(0)
    still = _fan()
    gusty = _fan(gust_sd=2.0)
    gusty.step_gust = lambda h: -1.5                 # a deep lull, held
    f0 = still.force(20.0, 0.002, x, y, 0.0)
    f1 = gusty.force(20.0, 0.002, x, y, 0.0)
    floor = FanSpec().gust_floor
    assert f1[0] == pytest.approx(floor * f0[0], rel=1e-12)
    assert f1[1] == pytest.approx(floor * f0[1], rel=1e-12)
    assert f1[0] < 0.0 < f1[1]
