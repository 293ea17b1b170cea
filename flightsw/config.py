"""Platform configuration: TOML in, frozen dataclasses out, validated once at start-up.

Every value is in SI units, except the position-controller gains, which act on
lengths in the unit named by ``control.gain_length_unit_m`` (the thesis' gains act on
millimetres: ``gain_length_unit_m = 0.001``).

A configuration file is complete: every key without a documented default must be
present. ``flightsw config show`` prints the shipped defaults (Table 4.1 of the
thesis) as a starting point.

The dataclasses below are written in the configuration language of
:mod:`flightsw.schema` (the field kinds, the messages, every error at once); this
module is the flight's schema, its checks across values and its loaders.

Errors are :class:`ConfigError` (a :class:`ValueError`, defined in
:mod:`flightsw.schema`), and every message names the key, what was expected and what
was found::

    platform.toml: platform.mass_kg: expected a number in [0.1, 1000] (kg), got -17.24

Validation reports every problem it finds in one pass: unknown, missing, mistyped and
out-of-range values, and the checks across values whose inputs are themselves valid.
``ConfigError.errors`` lists the messages in file order (a missing key after the keys
present in its table); ``str()`` is them joined by newlines, the first one first.

Every number has a range that makes physical sense for this platform (17 kg on a
3.7 x 2.4 m table, a 500 Hz loop, runs of minutes), wide enough for any sane tuning
and narrow enough that no accepted value can overflow, divide by a subnormal or make
a stage of the tick raise; each bound is justified next to its field.

Requirements (checked in tests/flightsw/test_config.py):
- CFG-1 unknown keys, wrong types, missing values and non-physical values are
  rejected with the key, the expected and the actual value;
- CFG-2 a thruster layout that cannot push the body in every direction (force and
  torque) is rejected;
- CFG-3 the shipped defaults equal Table 4.1 of the thesis.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.resources
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

# The language's helpers for a loader that builds and checks across values in one pass
# (flightsw.schema's docstring): shared with it, not its public face.
from flightsw.schema import (_INVALID, ConfigError, _build, _Errors, _expected, _got,
                             _in_bounds, _is_finite_number, _parse_toml, _read_text,
                             _reporter, _skip, _Unavailable, choice, flag, integer, integers,
                             number, section, sections, text, texts, vector)

__all__ = [
    "ConfigError",
    "FlightConfig",
    "PlatformConfig",
    "TableConfig",
    "NozzleConfig",
    "ThrustersConfig",
    "LoopConfig",
    "EstimatorConfig",
    "GuidanceConfig",
    "PDConfig",
    "AttitudePDConfig",
    "SACConfig",
    "ControlConfig",
    "RunConfig",
    "PoseConfig",
    "PoseLimits",
    "CAPTURE_TIME_MAX_S",
    "JUMP_SLACK_M",
    "JUMP_SLACK_RAD",
    "RUN_DURATION_MAX_S",
    "check_duration",
    "GpioConfig",
    "SerialConfig",
    "UdpActuatorConfig",
    "ActuatorConfig",
    "TelemetryConfig",
    "SafetyConfig",
    "load_config",
    "load_config_text",
    "default_config",
    "default_config_text",
    "with_overrides",
    "dumps",
]


# ----------------------------------------------------------------------------------
# The configuration itself. Field order is the order of the shipped file.


@dataclass(frozen=True)
class PlatformConfig:
    """Physical properties of the platform. The controllers never read these: they
    document the platform and give the simulator its nominal plant."""

    # 17.24 kg here: nothing under 100 g carries a computer and a gas tank, and no
    # platform floating on a granite table weighs a tonne. The simulator divides by it.
    mass_kg: float = number("kg", ge=0.1, le=1000)
    # 0.30 here (m s^2 / 6 for a cube): the lightest, smallest platform below (0.1 kg,
    # 3 cm) has 1.5e-5, a tonne 2.4 m across about 1000. The simulator divides by it.
    inertia_zz_kgm2: float = number("kg m^2", ge=1e-5, le=1000)
    # 0.30 here: from 3 cm (room for a nozzle) to 5 m (a tenth of the largest table).
    side_m: float = number("m", ge=0.03, le=5)


@dataclass(frozen=True)
class TableConfig:
    """The granite table, in the table frame (origin top-left corner, x down, y right)."""

    # 3.7 x 2.4 m here: a platform needs half a metre to move at all, and the largest
    # air-bearing floors are some 20 m across; 50 m is generous.
    size_m: tuple[float, float] = vector(2, "m, extent along table x and y", ge=0.5, le=50)
    # A levelled granite table gives 1e-3 m/s^2; 1 m/s^2 is a 6 degree tilt, where
    # nothing floats.
    slope_acceleration_mps2: tuple[float, float] = vector(2, "m/s^2", ge=-1, le=1)


@dataclass(frozen=True)
class NozzleConfig:
    """One air nozzle, in the body frame (origin at the centre of mass, x = camera)."""

    name: str = text()
    # On the platform: within half the largest side (platform.side_m) of the centre.
    position_m: tuple[float, float] = vector(2, "m", ge=-2.5, le=2.5)
    # The direction the nozzle pushes the body: opposite to its exhaust. Its range is
    # the unit-vector check across values (_check).
    direction: tuple[float, float] = vector(2, "unit vector")
    # 0.25 N here: cold-gas nozzles on air-bearing platforms give 10 mN to 10 N; 1 mN
    # to 100 N (6 m/s^2 on this platform) is generous, and keeps the ratio of two
    # nozzles' capacities (at most 1e5) well conditioned for the allocation.
    max_thrust_n: float = number("N", ge=0.001, le=100)


@dataclass(frozen=True)
class ThrustersConfig:
    # Duty cycles are clamped to [0, duty_max_percent]; the allocation plans with
    # max_thrust_n * duty_max_percent / 100 per nozzle so that a scaled-down command
    # keeps its direction.
    # At least 1 %: below that the nozzles give next to nothing (2.5 mN here), and
    # the allocation divides by the capacities.
    duty_max_percent: float = number("%", ge=1, le=100)
    nozzle: tuple[NozzleConfig, ...] = sections()


@dataclass(frozen=True)
class LoopConfig:
    # 500 Hz here: under 1 Hz nothing is controlled; over 10 kHz no Pi keeps up.
    rate_hz: float = number("Hz", ge=1, le=10000)
    # Spin for the last part of each wait instead of sleeping (0: never; a Pi has few
    # cores, so spinning is off by default).
    busy_wait_us: float = number("us", ge=0, le=1000)
    # Real-time set-up, each step skipped with a warning where not permitted:
    # (at most 98: the tick watchdog's thread runs one above the loop, to preempt it)
    priority: int = integer(ge=0, le=98, doc="SCHED_FIFO priority, 0: do not ask")
    cpu: int = integer(ge=-1, le=1023, doc="CPU to pin the loop to, -1: any")
    lock_memory: bool = flag()
    # A tick still running after this long is stuck: a watchdog thread closes every
    # valve and the run ends in SAFE with the "watchdog" fault (flightsw.host.watchdog).
    # (at most 0.1 s: a watchdog that lets a stuck tick hold the valves for seconds
    # guards nothing)
    watchdog_s: float = number("s", ge=0.002, le=0.1, default=0.02)


@dataclass(frozen=True)
class EstimatorConfig:
    """How poses become the state estimate (flightsw.tick.estimator, .kalman; README,
    "Estimator", for how to choose the values)."""

    # "kalman": a constant-velocity Kalman filter per axis (flightsw.tick.kalman), the
    # shipped default: it tracks best under mocap noise (README, "Estimator"). The
    # "difference" of successive poses through a low-pass is the first wave's, kept
    # to compare the thesis' deterministic figures with both.
    kind: str = choice("kalman", "difference", default="kalman")
    # kind = "difference": first-order low-pass on the finite-difference velocity and
    # angular rate. 5 Hz here: under 0.01 Hz the estimate lags by 16 s (a run is
    # minutes); at most half the loop rate (checked across values: above Nyquist it
    # filters nothing), and 5000 Hz is half the fastest loop.
    velocity_cutoff_hz: float = number("Hz", ge=0.01, le=5000, default=5.0)
    # kind = "kalman": the motion capture's noise, one standard deviation (its
    # datasheet's, or a recorded static pose's). From 1 um / 1 urad (no system is
    # better; the innovation variance never approaches a subnormal) to 10 cm / 0.1 rad
    # (nothing worse tracks anything).
    position_noise_m: float = number("m, standard deviation", ge=1e-6, le=0.1,
                                     default=2e-4)
    attitude_noise_rad: float = number("rad, standard deviation", ge=1e-6, le=0.1,
                                       default=5e-4)
    # ... the platform's unmodelled acceleration, as a white-noise spectral density
    # (m^2/s^3 = (m/s^2)^2/Hz; rad^2/s^3): larger follows faster, smaller smooths more.
    # From 1e-12 (a model trusted to 1 um/s^2) to 100 (10 m/s^2 in a second: nothing
    # floating on this table).
    position_process_noise: float = number("m^2/s^3", ge=1e-12, le=100, default=1.25e-4)
    attitude_process_noise: float = number("rad^2/s^3", ge=1e-12, le=100, default=1.25e-4)
    # A pose whose innovation is beyond this many standard deviations is refused and
    # counted (pose_gated): an outlier or a glitch. 0: no gate; otherwise at least 2
    # (a 2-sigma gate refuses 5 % of good poses), at most 1000.
    gate_sigma: float = number("standard deviations, 0: no gate", ge=0, le=1000,
                               default=6.0)
    # kind = "kalman" (the difference ignores it): how long before its stamp a pose
    # was captured: the mocap's latency when the relay stamps on arrival (applied
    # then, the state predicted to the tick). 0 when the stamp is the capture time.
    # At most half a second: no mocap is slower.
    latency_s: float = number("s", ge=0, le=0.5, default=0.0)
    # The estimate's standard deviation past which it is no longer known: SAFE (fault
    # "estimator"), as after a pose timeout. It grows in a dropout and with every
    # refused pose (by 2 in variance: a real step of the platform is followed after a
    # few). From 1 mm / 1 mrad to 10 m / 10 rad.
    max_position_sd_m: float = number("m", ge=0.001, le=10, default=0.05)
    max_attitude_sd_rad: float = number("rad", ge=0.001, le=10, default=0.1)


@dataclass(frozen=True)
class GuidanceConfig:
    # "circle": the thesis' inspection circle; "hold": a smooth straight move to the
    # hold_* pose and station-keeping there (a campaign's return to the start).
    kind: str = choice("circle", "hold")
    # On the table (origin at its corner, at most 50 m); the circle inside the
    # geofence is checked across values.
    center_m: tuple[float, float] = vector(2, "m, table frame", ge=0, le=50)
    # 0.8 m here: 1 cm is a point, 25 m half the largest table.
    radius_m: float = number("m", ge=0.01, le=25)
    # 180 s here: one turn a second is 5 m/s on this circle, more than 0.25 N can ever
    # give 17 kg; 1e7 s (four months, 1e6 s is a tested near-standstill) keeps
    # 2 pi / period far from subnormal.
    period_s: float = number("s", ge=1, le=1e7)
    direction: str = choice("ccw", "cw")
    # "initial-bearing": start on the circle at the bearing of the first pose from
    # the centre (the thesis' runs); "fixed": start at start_phase_deg.
    start: str = choice("initial-bearing", "fixed")
    # One turn either way is every phase.
    start_phase_deg: float = number("deg, from table +x", ge=-360, le=360, default=0.0)
    # The hold (kind = "hold"): the target (inside the geofence, checked across values),
    # the move's largest speed and rate (a gentle move: 5 cm/s, 5 deg/s; the speed is
    # checked across values to stop within the geofence margin on half the nozzles'
    # force), and when it has arrived: within both tolerances for hold_settle_s on end
    # (the run then ends normally; at least 0.1 s, 50 ticks: not a pass through).
    hold_position_m: tuple[float, float] = vector(2, "m, table frame", ge=0, le=50,
                                                  default=(0.0, 0.0))
    hold_attitude_deg: float = number("deg, from table +x", ge=-360, le=360, default=0.0)
    hold_speed_mps: float = number("m/s", ge=0.001, le=1, default=0.05)
    hold_rate_degps: float = number("deg/s", ge=0.1, le=90, default=5.0)
    hold_tolerance_m: float = number("m", ge=0.001, le=1, default=0.01)
    hold_tolerance_deg: float = number("deg", ge=0.01, le=90, default=1.0)
    hold_settle_s: float = number("s", ge=0.1, le=600, default=2.0)


@dataclass(frozen=True)
class PDConfig:
    """Eq. (4.1): f = kp (r_des - r) + kd (v_des - v), lengths in gain_length_unit_m."""

    # Thesis: 0.023 N/mm, 0.065 N/(mm/s). The gains scale as 1 / gain_length_unit_m;
    # 1000 in metres would saturate 0.5 N at 0.5 mm of error (no sane tuning), and is
    # more generous still in any smaller unit.
    kp: float = number("N per gain length unit", ge=0, le=1000)
    kd: float = number("N per gain length unit per s", ge=0, le=1000)


@dataclass(frozen=True)
class AttitudePDConfig:
    """Eq. (4.2): tau = kp (theta_des - theta) + kd (omega_des - omega), radians."""

    # Thesis: 0.33 and 0.56. The nozzles give about 0.15 N m: 100 saturates at
    # 1.5 mrad (or mrad/s) of error, past any tuning.
    kp: float = number("N m/rad", ge=0, le=100)
    kd: float = number("N m s/rad", ge=0, le=100)


@dataclass(frozen=True)
class SACConfig:
    """Simple Adaptive Control, eqs. (3.4)-(3.32), with sigma-modification."""

    # Thesis: 12 s, 0.9, 1. With the damping ratio below, omega_n = 4 / (ts zeta)
    # stays finite and at most 80 rad/s; a model settling in an hour follows nothing
    # in a run of minutes.
    settling_time_s: float = number("s", ge=1, le=3600)
    # From a model ringing for ten cycles (0.05) to one twenty times overdamped.
    damping_ratio: float = number("", ge=0.05, le=20)
    # y = alpha_m r + v (1/s, positive: C B positive): from position weighed a
    # hundredth of velocity to a hundred times, past any design either way.
    alpha_m: float = number("", ge=0.01, le=100)
    # Thesis: 1e-5, 8e-9, 8e-9, 1e-5, 1e-11, 1e-11 (millimetres). Gamma scales as
    # gain_length_unit_m^-3: the largest is 1e4 in metres; 1e6 is 100 times that.
    gamma_p_e: float = number("", ge=0, le=1e6)
    gamma_p_x: float = number("", ge=0, le=1e6)
    gamma_p_u: float = number("", ge=0, le=1e6)
    gamma_i_e: float = number("", ge=0, le=1e6)
    gamma_i_x: float = number("", ge=0, le=1e6)
    gamma_i_u: float = number("", ge=0, le=1e6)
    # Thesis: 0.4 1/s. Forgetting K_I within 10 ms (100 1/s) is no adaptation.
    sigma_e: float = number("1/s", ge=0, le=100)
    sigma_x: float = number("1/s", ge=0, le=100)
    sigma_u: float = number("1/s", ge=0, le=100)


@dataclass(frozen=True)
class ControlConfig:
    position: str = choice("pd", "sac")
    # The position gains act on lengths in this unit (thesis: millimetres); from a
    # micrometre to a metre (1 / unit is a gain factor: never a subnormal's inverse).
    gain_length_unit_m: float = number("m", ge=1e-6, le=1)
    pd: PDConfig = section()
    sac: SACConfig = section()
    attitude: AttitudePDConfig = section()


# Runs are minutes (the thesis': 180 s); a day is past any, and keeps the loop's
# buffers (duration x rate) and every count of ticks small and exact.
RUN_DURATION_MAX_S = 86400.0


@dataclass(frozen=True)
class RunConfig:
    duration_s: float = number("s", gt=0, le=RUN_DURATION_MAX_S)


@dataclass(frozen=True)
class PoseConfig:
    """Pose input over UDP (the ground relay's pose packets, flightsw.wire)."""

    bind: str = text()
    port: int = integer(ge=1, le=65535)
    body_id: int = integer(ge=0, le=65535)
    # Senders allowed to send poses: "a.b.c.d" or "a.b.c.d:port"; empty: anyone.
    allow: tuple[str, ...] = texts()
    # A pose captured longer ago than this (capture time against this host's clock in
    # the same time base) is stale and rejected; 0: no age check (clocks not synced).
    # An hour: a clock further off than that is not synced at all.
    max_age_s: float = number("s", ge=0, le=3600)
    min_quality: float = number("", ge=0, le=1)
    # No accepted pose for this long while running: SAFE. At least one tick (checked
    # across values); at most 10 s: in 10 s blind, 0.25 N drives 17 kg 0.7 m.
    timeout_s: float = number("s", gt=0, le=10)
    # No accepted pose for this long after arming: SAFE. An hour to start the motion
    # capture; the valves stay closed meanwhile.
    start_timeout_s: float = number("s", gt=0, le=3600)
    # Plausibility, checked on every packet before it is used (flightsw.io.posein): a
    # position further than this outside the table's extent is rejected ...
    table_margin_m: float = number("m", ge=0, le=100, default=0.5)
    # ... so is an attitude beyond +-this (relays send (-pi, pi]; unwrapped ones
    # count turns) ...
    max_abs_theta_rad: float = number("rad", gt=0, le=1e4, default=100.0)
    # ... a capture time less than min_time_step_s after the last accepted one (a
    # rate no motion capture has; a step of 1e-300 s would make any rate "infinite")
    # or more than max_time_step_s after it ...
    # (At least 1 us: no motion capture runs at 1 MHz, and 1 / step stays finite; at
    # most max_time_step_s, checked across values.)
    min_time_step_s: float = number("s", ge=1e-6, le=0.1, default=1e-4)
    max_time_step_s: float = number("s", gt=0, le=3600, default=1.0)
    # ... and a sequence number this far past the last accepted one. A sender that
    # restarts (or a clock that steps) is followed again after a few consistent
    # packets, so one implausible packet never locks the real sender out.
    max_sequence_gap: int = integer(ge=1, le=1 << 31, default=1000)
    # ... and a pose further from the last accepted one than this speed and this rate
    # allow over their capture-time step (plus 5 cm and 0.1 rad for noise): a glitch
    # (a marker swapped, a body briefly mistaken for another) is not the platform
    # moving. A jump that stays is followed like a new stream. The platform moves at
    # a few cm/s and turns at a few deg/s; it cannot reach these.
    max_speed_mps: float = number("m/s", gt=0, le=100, default=2.0)
    max_rate_radps: float = number("rad/s", gt=0, le=1000, default=10.0)
    # Signed pose packets (flightsw.wire, 72 bytes: a counter and a truncated
    # HMAC-SHA256 tag; docs/interfaces.md). The platform's key file (64 hex digits,
    # mode 0600: the command link's, whose pose key is derived from it), read when a
    # run starts; "": no key, and a signed packet is taken on its pose alone (its tag
    # not checked). With a key, a signed packet with a wrong tag or a counter not above
    # the last verified one is rejected (rx_bad_tag, rx_replayed).
    key_file: str = text(default="")
    # Unsigned packets rejected (rx_unsigned); needs key_file.
    require_signed: bool = flag(default=False)
    # An empty allow-list is then a configuration error (a platform that must never
    # take poses from any host).
    require_allow: bool = flag(default=False)


@dataclass(frozen=True)
class GpioConfig:
    """rpi-lgpio (the RPi.GPIO API): one output per valve, board pin numbers."""

    pins: tuple[int, ...] = integers(ge=1, le=40)
    air_bearing_pin: int = integer(ge=0, le=40, doc="0: no air-bearing valve on the GPIO")


@dataclass(frozen=True)
class SerialConfig:
    """A PWM board on a serial port (pyserial)."""

    device: str = text()
    # The slowest standard rate to the fastest USB-serial bridges (12 Mbaud).
    baud: int = integer(ge=50, le=12_000_000)
    framing: str = choice("spot", "checked")
    # At least 1 frame a second (the board's own watchdog closes the valves after 2 s
    # without one); at most the loop rate and what the baud carries (checked across
    # values); 10 kHz is the fastest loop.
    rate_hz: float = number("Hz, frames per second", ge=1, le=10000)


@dataclass(frozen=True)
class UdpActuatorConfig:
    """Checked valve frames over UDP (the HIL shim)."""

    host: str = text()
    port: int = integer(ge=1, le=65535)
    # As for the serial board: 1 Hz to the loop rate.
    rate_hz: float = number("Hz, frames per second", ge=1, le=10000)


@dataclass(frozen=True)
class ActuatorConfig:
    kind: str = choice("gpio", "serial", "udp")
    # Valve PWM period (GPIO PWM frequency; the board's period for serial and UDP):
    # duties are held for a period, and an on-time shorter than min_on_time_s is not
    # fired but carried into the next period.
    # 5 Hz here: down to 0.1 Hz (a duty held for 10 s; slower is no control), up to
    # 1 kHz (solenoid valves switch no faster).
    pwm_hz: float = number("Hz", ge=0.1, le=1000)
    # Solenoid valves open in milliseconds: a second is no valve. Less than the PWM
    # period (checked across values).
    min_on_time_s: float = number("s", ge=0, le=1)
    gpio: GpioConfig = section()
    serial: SerialConfig = section()
    udp: UdpActuatorConfig = section()


@dataclass(frozen=True)
class TelemetryConfig:
    host: str = text(doc="the ground station")
    port: int = integer(ge=1, le=65535)
    # 50 Hz here: a frame every 10 s is still a live view; at most the loop rate
    # (checked across values).
    rate_hz: float = number("Hz", ge=0.1, le=10000)
    log_dir: str = text()
    # Records per log block; at most 256, so that the loop's bookkeeping of a block
    # stays within CPython's cached small integers (no allocation per tick).
    block_records: int = integer(ge=1, le=256)


@dataclass(frozen=True)
class SafetyConfig:
    # The estimated position must stay this far inside the table edges.
    # Less than half the table (checked across values); 25 m is half the largest.
    geofence_margin_m: float = number("m", ge=0, le=25)
    # 5 here; the test benches use 1e6 (loaded machines without real time); 1e9
    # (more than a day at 10 kHz) is "never", and stays an exact float.
    max_consecutive_slips: int = integer(ge=1, le=10**9)
    air_bearing_in_safe: bool = flag()


@dataclass(frozen=True)
class FlightConfig:
    schema: int = integer(ge=1, le=1)
    platform: PlatformConfig = section()
    table: TableConfig = section()
    thrusters: ThrustersConfig = section()
    loop: LoopConfig = section()
    estimator: EstimatorConfig = section()
    guidance: GuidanceConfig = section()
    control: ControlConfig = section()
    run: RunConfig = section()
    pose: PoseConfig = section()
    actuator: ActuatorConfig = section()
    telemetry: TelemetryConfig = section()
    safety: SafetyConfig = section()

    @property
    def period_s(self) -> float:
        return 1.0 / self.loop.rate_hz

    @property
    def pose_limits(self) -> "PoseLimits":
        return PoseLimits.of(self.pose, self.table.size_m)


# Capture times are seconds on the relay's clock (CLOCK_REALTIME: about 1.8e9 today)
# or the simulator's (from 0): anything outside [0, 1e10] s (year 2286) is no clock.
CAPTURE_TIME_MAX_S = 1e10
# What noise may add to a step between two poses, beyond the speed and rate limits.
JUMP_SLACK_M = 0.05
JUMP_SLACK_RAD = 0.1


@dataclass(frozen=True)
class PoseLimits:
    """What a plausible pose is: position (m, table frame) within the table's extent
    and ``pose.table_margin_m``, ``|theta| <= theta_max`` (rad), a capture time (s) in
    ``[0, time_max]`` and from ``time_step_min`` to ``time_step_max`` after the last
    accepted one, a sequence number at most ``sequence_gap_max`` past it, a position
    and an attitude within ``speed_max`` (m/s) and ``rate_max`` (rad/s) of the last
    accepted over the time step, plus ``JUMP_SLACK_M`` and ``JUMP_SLACK_RAD``. Without
    a table size the position is not bounded (a pose source tested on its own)."""

    x_min: float
    x_max: float
    y_min: float
    y_max: float
    theta_max: float
    time_max: float
    time_step_min: float
    time_step_max: float
    sequence_gap_max: float
    speed_max: float = float("inf")
    rate_max: float = float("inf")

    @classmethod
    def of(cls, pose: PoseConfig, table_size_m=None) -> "PoseLimits":
        if table_size_m is None:
            inf = float("inf")
            x0, x1, y0, y1 = -inf, inf, -inf, inf
        else:
            m = pose.table_margin_m
            x0, x1, y0, y1 = -m, table_size_m[0] + m, -m, table_size_m[1] + m
        return cls(x0, x1, y0, y1, pose.max_abs_theta_rad, CAPTURE_TIME_MAX_S,
                   pose.min_time_step_s, pose.max_time_step_s, float(pose.max_sequence_gap),
                   pose.max_speed_mps, pose.max_rate_radps)


# ----------------------------------------------------------------------------------
# Checks across values.
#
# Each check reads the values it needs from the configuration built so far; if one of
# them was invalid (a _Partial raises _Unavailable for it, its own error already
# reported), the check is skipped: every error reported is a real one, and none is a
# consequence of another.

# At least n + 1 = 4 (pushing, never pulling, in every direction of (fx, fy, tau));
# at most 64: more than any air-bearing platform carries (SPOT: 8), and the tick's
# allocation is O(n) at the loop rate on a Pi (the frames would carry 255).
NOZZLES_MAX = 64


@functools.lru_cache(maxsize=64)
def _layout_problem(thrusters: "ThrustersConfig") -> str | None:
    """Why the nozzles cannot push the body in every direction, or None (cached: the
    same layout is checked again on every load and override)."""
    from flightsw.tick.allocation import LayoutError, ThrusterLayout  # geometry lives with allocation

    try:
        ThrusterLayout.from_config(thrusters)
    except LayoutError as exc:
        return str(exc)
    return None


def _check(cfg: FlightConfig, source: str, errs: _Errors | None = None,
           data: Any = None) -> None:
    """The checks across values. Without ``errs``: raise :class:`ConfigError` with
    every problem; with it, report to it (ordered by where the keys are in ``data``)."""
    own = errs is None
    if own:
        errs = _Errors(source)
    bad = _reporter(errs, data)
    with _skip():
        nozzles = cfg.thrusters.nozzle
        layout = True       # worth checking: every nozzle counted, unit directions
        if len(nozzles) < 4:
            layout = False
            bad("thrusters.nozzle",
                f"expected at least 4 nozzles (one more than the 3 degrees of freedom: "
                f"nozzles only push), got {len(nozzles)}")
        if len(nozzles) > NOZZLES_MAX:
            layout = False
            bad("thrusters.nozzle", f"expected at most {NOZZLES_MAX} nozzles (more than "
                f"any platform carries), got {len(nozzles)}")
        names = set()
        for i, n in enumerate(nozzles):
            with _skip():
                if n.name in names:
                    bad(f"thrusters.nozzle[{i}].name",
                        f"expected a name not used by another nozzle, got {n.name!r}")
                names.add(n.name)
            with _skip():
                norm = math.hypot(*n.direction)
                if abs(norm - 1.0) > 1e-3:
                    layout = False
                    bad(f"thrusters.nozzle[{i}].direction",
                        f"expected a unit vector (length 1 within 0.001), got "
                        f"{list(n.direction)} (length {norm:.4g})")
        if layout:
            problem = _layout_problem(cfg.thrusters)
            if problem is not None:
                bad("thrusters.nozzle", problem)
    _check_io(cfg, source, errs, data)
    if own:
        errs.raise_if_any()


# Raspberry Pi header pins that are GPIOs (board numbering, 40-pin header).
GPIO_BOARD_PINS = (3, 5, 7, 8, 10, 11, 12, 13, 15, 16, 18, 19, 21, 22, 23, 24, 26, 29, 31,
                   32, 33, 35, 36, 37, 38, 40)


def parse_allow(entry: str) -> tuple[bytes, int | None]:
    """``"a.b.c.d"`` or ``"a.b.c.d:port"`` -> (4 address bytes, port or None).
    Raises ValueError."""
    host, _, port = entry.partition(":")
    parts = host.split(".")
    if len(parts) != 4 or not all(p.isdigit() and int(p) <= 255 for p in parts):
        raise ValueError(entry)
    if port and not (port.isdigit() and 1 <= int(port) <= 65535):
        raise ValueError(entry)
    return bytes(int(p) for p in parts), (int(port) if port else None)


def _check_gpio(g, n: int | None, bad) -> None:
    """``n``: the number of nozzles, None if unknown (their table was invalid)."""
    pins = g.pins
    if n is not None and len(pins) != n:
        bad("actuator.gpio.pins", f"expected {n} pins (one per nozzle), got {len(pins)}")
    for i, pin in enumerate(pins):
        if pin not in GPIO_BOARD_PINS:
            bad(f"actuator.gpio.pins[{i}]", f"expected a GPIO pin of the 40-pin header "
                f"(board numbering), got {pin}")
        elif pin in pins[:i]:
            bad(f"actuator.gpio.pins[{i}]", f"expected a pin not used by another valve, "
                f"got {pin}")
    with _skip():
        ab = g.air_bearing_pin
        if ab and (ab not in GPIO_BOARD_PINS or ab in pins):
            bad("actuator.gpio.air_bearing_pin", f"expected 0 or a GPIO pin not used by a "
                f"valve, got {ab}")


def _check_io(cfg: FlightConfig, source: str, errs: _Errors | None = None,
              data: Any = None) -> None:
    """The checks across values of the loop, the ports, the pose input, the guidance
    and the geofence (see :func:`_check` for ``errs`` and ``data``)."""
    own = errs is None
    if own:
        errs = _Errors(source)
    bad = _reporter(errs, data)
    n = rate = None
    with _skip():
        n = len(cfg.thrusters.nozzle)
    with _skip():
        rate = cfg.loop.rate_hz
    with _skip():
        period = 1.0 / cfg.actuator.pwm_hz
        if cfg.actuator.min_on_time_s >= period:
            bad("actuator.min_on_time_s", f"expected less than the PWM period "
                f"({period:g} s), got {cfg.actuator.min_on_time_s:g}")
    with _skip():
        if cfg.actuator.kind == "gpio":   # only the back-end in use is held to its hardware
            _check_gpio(cfg.actuator.gpio, n, bad)
    with _skip():
        if cfg.actuator.kind == "serial":
            ser = cfg.actuator.serial
            with _skip():
                if ser.framing == "spot" and n is not None and n != 8:
                    bad("actuator.serial.framing", f"expected 'checked' for {n} nozzles "
                        f"(the spot framing carries 8), got 'spot'")
            with _skip():
                from flightsw.wire import SPOT_FRAME_SIZE, checked_frame_size

                if ser.framing == "spot":
                    size = SPOT_FRAME_SIZE
                elif n is not None and 1 <= n <= 255:
                    size = checked_frame_size(n)
                else:
                    raise _Unavailable("thrusters.nozzle")
                line_max = ser.baud / (10.0 * size)      # 8N1: 10 bits per byte
                if ser.rate_hz > line_max:
                    bad("actuator.serial.rate_hz", f"expected at most {line_max:.0f} (what "
                        f"{ser.baud} baud carries in {size}-byte frames), got {ser.rate_hz:g}")
    if rate is not None:
        for key, path in (("actuator.serial.rate_hz", ("actuator", "serial", "rate_hz")),
                          ("actuator.udp.rate_hz", ("actuator", "udp", "rate_hz")),
                          ("telemetry.rate_hz", ("telemetry", "rate_hz"))):
            with _skip():
                value = cfg
                for p in path:
                    value = getattr(value, p)
                if value > rate:
                    bad(key, f"expected at most the loop rate ({rate:g} Hz), got {value:g}")
        with _skip():
            fc = cfg.estimator.velocity_cutoff_hz
            if fc > rate / 2:
                bad("estimator.velocity_cutoff_hz", f"expected at most half the loop rate "
                    f"(loop.rate_hz / 2 = {rate / 2:g} Hz), got {fc!r}")
        with _skip():
            if cfg.pose.timeout_s < 1.0 / rate:
                bad("pose.timeout_s", f"expected at least one tick ({1.0 / rate:g} s), "
                    f"got {cfg.pose.timeout_s:g}")
    # The bound past which the estimate is lost must exceed the mocap's own noise:
    # the filter's variance right after a pose is below r, and at the bound every run
    # would end in SAFE at its first pose.
    for bound, noise in (("max_position_sd_m", "position_noise_m"),
                         ("max_attitude_sd_rad", "attitude_noise_rad")):
        with _skip():
            b_, n_ = getattr(cfg.estimator, bound), getattr(cfg.estimator, noise)
            if not b_ > 2.0 * n_:
                bad(f"estimator.{bound}", f"expected more than twice estimator.{noise} "
                    f"({2.0 * n_!r}), got {b_!r}")
    # ... and the filter's prediction from the first pose (velocity variance P0_VEL)
    # over the latency and a slow mocap's step (50 ms) must stay inside it, or every
    # run would end in SAFE at its first tick (a large latency or process noise).
    for bound, noise, q in (("max_position_sd_m", "position_noise_m", "position_process_noise"),
                            ("max_attitude_sd_rad", "attitude_noise_rad",
                             "attitude_process_noise")):
        with _skip():
            from flightsw.tick.kalman import P0_VEL

            e = cfg.estimator
            b_, r_, q_ = getattr(e, bound), getattr(e, noise) ** 2, getattr(e, q)
            h = e.latency_s + 0.05
            sd = math.sqrt(r_ + P0_VEL * h * h + q_ * h ** 3 / 3.0)
            if b_ > 2.0 * math.sqrt(r_) and not b_ > sd:
                bad(f"estimator.{bound}", f"expected more than the estimate's standard "
                    f"deviation 50 ms + estimator.latency_s after the first pose with "
                    f"estimator.{q} ({sd:.3g}), got {b_!r}")
    with _skip():
        g = cfg.estimator.gate_sigma
        if 0 < g < 2:
            bad("estimator.gate_sigma", f"expected 0 (no gate) or at least 2 (a "
                f"narrower gate refuses good poses), got {g!r}")
    with _skip():
        for i, entry in enumerate(cfg.pose.allow):
            try:
                parse_allow(entry)
            except ValueError:
                bad(f"pose.allow[{i}]", f"expected an IPv4 address, optionally with :port, "
                    f"got {entry!r}")
    with _skip():
        if cfg.pose.require_signed and not cfg.pose.key_file:
            bad("pose.require_signed", "expected false without pose.key_file (no key to "
                "check a tag with), got true")
    with _skip():
        if cfg.pose.require_allow and not cfg.pose.allow:
            bad("pose.allow", "expected at least one sender (pose.require_allow is true), "
                "got []")
    with _skip():
        lo, hi = cfg.pose.min_time_step_s, cfg.pose.max_time_step_s
        if lo > hi:
            bad("pose.min_time_step_s", f"expected at most pose.max_time_step_s "
                f"({hi!r} s), got {lo!r}")
    # The circle must fit inside the geofence, or every run would end in SAFE.
    with _skip():
        m = cfg.safety.geofence_margin_m
        sx, sy = cfg.table.size_m
        if 2 * m >= min(sx, sy):
            bad("safety.geofence_margin_m", f"expected less than half the table "
                f"({min(sx, sy) / 2:g} m), got {m:g}")
        else:
            hx, hy = cfg.guidance.hold_position_m
            if cfg.guidance.kind == "hold" and not (m <= hx <= sx - m and m <= hy <= sy - m):
                bad("guidance.hold_position_m", f"expected a point inside the geofence "
                    f"(table {sx:g} x {sy:g} m less {m:g} m), got ({hx:g}, {hy:g})")
            (cx, cy), r = cfg.guidance.center_m, cfg.guidance.radius_m
            if cx - r < m or cy - r < m or cx + r > sx - m or cy + r > sy - m:
                bad("guidance.radius_m", f"expected a circle inside the geofence (table "
                    f"{sx:g} x {sy:g} m less {m:g} m), got radius {r:g} m about "
                    f"({cx:g}, {cy:g})")
    # The hold's speed stops within the margin (its own check: a bad mass or nozzle is
    # reported where it is, and hides nothing here; a bad layout is not checked again)
    with _skip():
        if cfg.guidance.kind == "hold" and _layout_sound(cfg.thrusters):
            m = cfg.safety.geofence_margin_m
            v, a = cfg.guidance.hold_speed_mps, _braking_mps2(cfg)
            if a <= 0 or v * v / (2.0 * a) > m:
                vmax = math.sqrt(2.0 * a * m) if a > 0 else 0.0
                bad("guidance.hold_speed_mps", f"expected at most {vmax:.3g} m/s (a "
                    f"stop within safety.geofence_margin_m, {m:g} m, on half the "
                    f"nozzles' force in the weakest direction, {a:.3g} m/s^2), got {v:g}")
    if own:
        errs.raise_if_any()


def _layout_sound(thrusters) -> bool:
    """4 to NOZZLES_MAX nozzles of unit directions that push every way (what _check
    reports otherwise)."""
    nozzles = thrusters.nozzle
    return (4 <= len(nozzles) <= NOZZLES_MAX
            and all(abs(math.hypot(*n.direction) - 1.0) <= 1e-3 for n in nozzles)
            and _layout_problem(thrusters) is None)


def _braking_mps2(cfg) -> float:
    """The deceleration (m/s^2) the hold's speed is checked against: half the nozzles'
    force (duty-limited) in the weakest direction, over the mass. Half: the nozzles
    also hold the attitude, and the controller does not brake flat out.

    The force along u, sum c_i max(0, d_i . u), is between the directions square to a
    nozzle a single sinusoid A . u, positive, so concave: its minimum is at one of
    those directions, and trying them all is exact."""
    duty = cfg.thrusters.duty_max_percent / 100.0
    worst = math.inf
    for m in cfg.thrusters.nozzle:
        for ux, uy in ((-m.direction[1], m.direction[0]), (m.direction[1], -m.direction[0])):
            f = sum(n.max_thrust_n * duty * max(0.0, n.direction[0] * ux + n.direction[1] * uy)
                    for n in cfg.thrusters.nozzle)
            worst = min(worst, f)
    return 0.5 * worst / cfg.platform.mass_kg


def _from_data(data: dict, source: str) -> FlightConfig:
    """Build and check a configuration; ConfigError with every problem."""
    errs = _Errors(source)
    cfg = _build(FlightConfig, data, "", errs, ())
    if cfg is not _INVALID:
        _check(cfg, source, errs, data)
    errs.raise_if_any()
    return cfg


def check_duration(value: Any, key: str = "run.duration_s") -> float:
    """``value`` as a run length in seconds, held to the bound of ``run.duration_s``
    (``(0, RUN_DURATION_MAX_S]``): for ``flightsw run --duration`` and the daemon's
    ``run_start`` ``duration``. ``key`` names the value in the message
    (``"--duration: expected a number in (0, 86400] (s), got inf"``). Raises
    :class:`ConfigError`."""
    meta = {f.name: f for f in dataclasses.fields(RunConfig)}["duration_s"].metadata
    if not (_is_finite_number(value) and _in_bounds(value, meta)):
        raise ConfigError(f"{key}: expected {_expected(meta)}, got {_got(value)}")
    return float(value)


def load_config_text(text_: str, source: str = "config") -> FlightConfig:
    """Parse and validate a configuration given as TOML text."""
    return _from_data(_parse_toml(text_, source), source)


def load_config(path: str | Path | None = None) -> FlightConfig:
    """Load a configuration file, or the shipped defaults when ``path`` is None."""
    if path is None:
        return default_config()
    path = Path(path)
    return load_config_text(_read_text(path), source=path.name)


def default_config_text() -> str:
    """The shipped configuration file (Table 4.1 of the thesis), as text."""
    return importlib.resources.files("flightsw").joinpath("data/platform.toml").read_text(
        encoding="utf-8")


_DEFAULT: FlightConfig | None = None


def default_config() -> FlightConfig:
    global _DEFAULT
    if _DEFAULT is None:
        _DEFAULT = load_config_text(default_config_text(), source="platform.toml")
    return _DEFAULT


def with_overrides(cfg: FlightConfig, **dotted: Any) -> FlightConfig:
    """A copy of ``cfg`` with values replaced by dotted key, checked like the file.

    ``with_overrides(cfg, **{"control.position": "pd", "run.duration_s": 20.0})``;
    a list of tables by index: ``thrusters.nozzle.0.max_thrust_n``.
    """
    data = as_dict(cfg)
    for key, value in dotted.items():
        node = data
        parts = key.split(".")
        for depth, p in enumerate(parts[:-1]):
            if isinstance(node, list):     # a list of tables (thrusters.nozzle.3.x)
                where = ".".join(parts[:depth])
                if not (p.isascii() and p.isdigit() and int(p) < len(node)
                        and (p == "0" or not p.startswith("0"))):
                    raise ConfigError(f"override: {key}: unknown key (expected an index "
                                      f"0..{len(node) - 1} of {where}), got {p!r}")
                node = node[int(p)]
                continue
            sub = node.get(p)
            if not (isinstance(sub, dict) or (isinstance(sub, list) and sub
                                              and isinstance(sub[0], dict))):
                where = ".".join(parts[:depth]) or "the top level"
                tables = [k for k, v in node.items() if isinstance(v, dict)
                          or (isinstance(v, list) and v and isinstance(v[0], dict))]
                expected = (f"one of the tables of {where}: {', '.join(tables)}" if tables
                            else f"a table, but {where} holds none")
                raise ConfigError(f"override: {key}: unknown key (expected {expected}), "
                                  f"got {p!r}")
            node = sub
        if isinstance(node, list):         # thrusters.nozzle.0 = ...: a table, whole
            where = ".".join(parts[:-1])
            raise ConfigError(f"override: {key}: unknown key (expected a key of one of "
                              f"the tables of {where}: {where}.N.KEY), got {parts[-1]!r}")
        node[parts[-1]] = as_dict(value)   # tuples, as the config holds them, become lists
    return _from_data(data, "override")


def dumps(cfg: FlightConfig) -> str:
    """A configuration as TOML text that :func:`load_config_text` reads back equal
    (for generated configurations: the HIL bench, tests). Comments are not kept."""
    lines: list[str] = []

    def scalar(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, float)):
            return repr(v)
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, list):
            return "[" + ", ".join(scalar(x) for x in v) + "]"
        raise TypeError(type(v))

    def table(path: str, d: dict) -> None:
        plain = {k: v for k, v in d.items() if not isinstance(v, dict)
                 and not (isinstance(v, list) and v and isinstance(v[0], dict))}
        if path:
            lines.append(f"\n[{path}]")
        for k, v in plain.items():
            lines.append(f"{k} = {scalar(v)}")
        for k, v in d.items():
            sub = f"{path}.{k}" if path else k
            if isinstance(v, dict):
                table(sub, v)
            elif isinstance(v, list) and v and isinstance(v[0], dict):
                for item in v:
                    lines.append(f"\n[[{sub}]]")
                    for ik, iv in item.items():
                        lines.append(f"{ik} = {scalar(iv)}")

    table("", as_dict(cfg))
    return "\n".join(lines) + "\n"


def as_dict(obj: Any) -> Any:
    """The TOML-shaped data of a configuration (tuples become lists)."""
    if dataclasses.is_dataclass(obj):
        return {f.name: as_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple):
        return [as_dict(v) for v in obj]
    return obj

