"""The tick record: every value one tick reads or produces, in one flat float64 buffer.

The record is the pipeline's blackboard. It is made once (an :class:`array.array` of
C doubles); each stage is handed memoryview slices of it at construction, reads its
inputs from them and writes its outputs into them, so a tick moves no objects. The
same bytes, viewed through numpy, are the row that the simulator records and that
telemetry and the onboard log carry.

Fields are SI (m, rad, s, N, N m, %) except where the unit column says otherwise.
Counters are cumulative since the run started and are stored as floats (exact to
2**53) so that incrementing them allocates nothing.

Units: every field's unit is one of :data:`UNITS`, the one table of what each unit
string means (a field whose unit is not in it fails at import). The SAC gains act on
lengths in the gain length unit (``control.gain_length_unit_m``): their unit is
written ``N/unit``, and :func:`si_unit` states it in metres for a given configuration
(``N/(0.001 m)`` for the thesis' millimetres). The onboard log's header and every
export (flightsw.io.logexport) carry these strings.

The layout depends on the number of nozzles: ``thrust_<i>``, ``duty_<i>`` (what
allocation asked for) and ``valve_<i>`` (what the valves were commanded, after the
minimum on-time and the PWM period) come last, one per nozzle, in the order of the
configuration, then ``air_bearing``.
"""

from __future__ import annotations

import array
from dataclasses import dataclass

import numpy as np

__all__ = ["GROUPS", "FIELDS", "UNITS", "RecordLayout", "Field", "offsets", "si_unit"]


@dataclass(frozen=True)
class Field:
    name: str
    unit: str
    doc: str


def _f(name: str, unit: str, doc: str) -> Field:
    return Field(name, unit, doc)


# The fixed part of the record, in groups. A group is contiguous, and each stage is
# handed the slices of the groups it reads and writes; the offsets its code uses are
# the positions within these tuples.
GROUPS: dict[str, tuple[Field, ...]] = {
    "time": (
        _f("t", "s", "tick time since the run started"),
    ),
    "pose": (  # pose input, as the pose source delivered it this tick
        _f("pose_fresh", "1", "1 if a new pose arrived this tick, else 0"),
        _f("pose_seq", "1", "sequence number of the newest pose"),
        _f("pose_time", "s", "capture time of the newest pose (sender's clock)"),
        _f("pose_x", "m", "measured position, table frame"),
        _f("pose_y", "m", "measured position, table frame"),
        _f("pose_theta", "rad", "measured attitude, as sent"),
        _f("pose_quality", "1", "quality reported by the motion capture"),
    ),
    "est": (  # estimator
        _f("est_valid", "1", "1 once a valid pose has been accepted this run"),
        _f("est_x", "m", "estimated position, table frame"),
        _f("est_y", "m", "estimated position, table frame"),
        _f("est_theta", "rad", "estimated attitude, unwrapped (continuous)"),
        _f("est_vx", "m/s", "estimated velocity, table frame"),
        _f("est_vy", "m/s", "estimated velocity, table frame"),
        _f("est_omega", "rad/s", "estimated angular rate"),
        _f("pose_accepted", "count", "poses accepted"),
        _f("pose_repeated", "count", "poses rejected: sequence not newer than the last"),
        _f("pose_missing", "count", "ticks without a new pose (estimate extrapolated)"),
        _f("pose_invalid", "count",
           "poses rejected: non-finite or implausible value, or capture time not "
           "increasing"),
        # the Kalman filter's (estimator.kind = "kalman"; 0.0 with the difference)
        _f("pose_gated", "count",
           "poses refused by the innovation gate: an outlier or a glitch"),
        _f("est_var_x", "m^2", "variance of est_x, predicted to the tick"),
        _f("est_var_y", "m^2", "variance of est_y, predicted to the tick"),
        _f("est_var_theta", "rad^2", "variance of est_theta, predicted to the tick"),
        _f("est_var_vx", "m^2/s^2", "variance of est_vx"),
        _f("est_var_vy", "m^2/s^2", "variance of est_vy"),
        _f("est_var_omega", "rad^2/s^2", "variance of est_omega"),
        _f("est_nu_x", "m", "innovation of the last pose judged (taken or refused)"),
        _f("est_nu_y", "m", "innovation of the last pose judged"),
        _f("est_nu_theta", "rad", "innovation of the last pose judged, in [-pi, pi]"),
        _f("est_lost", "1",
           "1 once a standard deviation passed estimator.max_*_sd (SAFE: estimator)"),
    ),
    "des": (  # guidance
        _f("des_x", "m", "desired position, table frame"),
        _f("des_y", "m", "desired position, table frame"),
        _f("des_theta", "rad", "desired attitude (camera on the target), unwrapped"),
        _f("des_vx", "m/s", "desired velocity"),
        _f("des_vy", "m/s", "desired velocity"),
        _f("des_omega", "rad/s", "desired angular rate"),
        _f("track_err", "m", "distance of the estimate from the circle, eq. (4.4)"),
    ),
    "cmd": (  # controller outputs
        _f("cmd_fx", "N", "commanded force, table frame"),
        _f("cmd_fy", "N", "commanded force, table frame"),
        _f("cmd_tau", "N m", "commanded torque"),
    ),
    "sac": (  # SAC internals (zero while the PD flies); K = [K_e K_x K_u], row-major
        _f("sac_xm_x", "m", "ideal-model position"),
        _f("sac_xm_y", "m", "ideal-model position"),
        _f("sac_xm_vx", "m/s", "ideal-model velocity"),
        _f("sac_xm_vy", "m/s", "ideal-model velocity"),
        _f("sac_ym_x", "m", "ideal-model output alpha_m x_m + dx_m/dt (eq. 3.1; m and m/s summed)"),
        _f("sac_ym_y", "m", "ideal-model output"),
        _f("sac_ey_x", "m", "output error y_m - y (eq. 3.6)"),
        _f("sac_ey_y", "m", "output error y_m - y"),
        _f("sac_ke_xx", "N/unit", "K_e(t) row x, column e_x; unit = gain length unit"),
        _f("sac_ke_xy", "N/unit", "K_e(t) row x, column e_y"),
        _f("sac_kx_x_x", "N/unit", "K_x(t) row x, column x_m"),
        _f("sac_kx_x_y", "N/unit", "K_x(t) row x, column y_m"),
        _f("sac_kx_x_vx", "N s/unit", "K_x(t) row x, column dx_m/dt"),
        _f("sac_kx_x_vy", "N s/unit", "K_x(t) row x, column dy_m/dt"),
        _f("sac_ku_xx", "N/unit", "K_u(t) row x, column u_x"),
        _f("sac_ku_xy", "N/unit", "K_u(t) row x, column u_y"),
        _f("sac_ke_yx", "N/unit", "K_e(t) row y, column e_x"),
        _f("sac_ke_yy", "N/unit", "K_e(t) row y, column e_y"),
        _f("sac_kx_y_x", "N/unit", "K_x(t) row y, column x_m"),
        _f("sac_kx_y_y", "N/unit", "K_x(t) row y, column y_m"),
        _f("sac_kx_y_vx", "N s/unit", "K_x(t) row y, column dx_m/dt"),
        _f("sac_kx_y_vy", "N s/unit", "K_x(t) row y, column dy_m/dt"),
        _f("sac_ku_yx", "N/unit", "K_u(t) row y, column u_x"),
        _f("sac_ku_yy", "N/unit", "K_u(t) row y, column u_y"),
        _f("sac_kie_trace", "N/unit", "trace of the integral part K_Ie(t) (sigma-modification)"),
    ),
    "body": (  # the command in the body frame, as allocation receives it
        _f("body_fx", "N", "commanded force, body frame"),
        _f("body_fy", "N", "commanded force, body frame"),
        _f("body_tau", "N m", "commanded torque"),
    ),
    "alloc": (  # what allocation made of it
        _f("ach_fx", "N", "force the nozzles produce, body frame, after saturation"),
        _f("ach_fy", "N", "force the nozzles produce, body frame, after saturation"),
        _f("ach_tau", "N m", "torque the nozzles produce, after saturation"),
        _f("alloc_force_scale", "1", "factor the force was scaled by to fit the nozzles (1: none)"),
        _f("alloc_torque_scale", "1", "factor the torque was scaled by (1: none)"),
        _f("sat_force", "count", "ticks whose force was scaled down"),
        _f("sat_torque", "count", "ticks whose torque was scaled down"),
    ),
    "rx": (  # the pose source's datagram counts (zero when poses arrive in-process)
        _f("rx_datagrams", "count", "datagrams read from the pose socket"),
        _f("rx_accepted", "count", "pose packets passed on to the estimator"),
        _f("rx_superseded", "count", "valid packets replaced by a newer one in the same tick"),
        _f("rx_bad_size", "count", "rejected: not the pose packet's size"),
        _f("rx_bad_magic", "count", "rejected: wrong magic"),
        _f("rx_bad_version", "count", "rejected: unknown version"),
        _f("rx_other_body", "count", "rejected: another body id"),
        _f("rx_untracked", "count", "rejected: the motion capture lost the body"),
        _f("rx_non_finite", "count", "rejected: NaN or infinite value"),
        _f("rx_old_sequence", "count", "rejected: duplicate or out-of-order sequence"),
        _f("rx_stale", "count", "rejected: capture time older (or newer) than pose.max_age_s"),
        _f("rx_low_quality", "count", "rejected: quality below pose.min_quality"),
        _f("rx_not_allowed", "count", "rejected: sender not in pose.allow"),
        _f("rx_off_table", "count",
           "rejected: position further than pose.table_margin_m outside the table"),
        _f("rx_theta_range", "count", "rejected: theta beyond +-pose.max_abs_theta_rad"),
        _f("rx_time_step", "count", "rejected: capture time less than pose.min_time_step_s "
           "or more than pose.max_time_step_s after the last accepted, or outside "
           "[0, 1e10] s"),
        _f("rx_sequence_jump", "count",
           "rejected: sequence more than pose.max_sequence_gap past the last accepted"),
        _f("rx_resynced", "count", "times a new stream (sender restarted, clock stepped) "
           "was followed after consistent packets"),
        _f("rx_jump", "count", "rejected: further from the last accepted than "
           "pose.max_speed_mps and pose.max_rate_radps allow over the time step"),
        # (appended: a log names its fields in its header, older logs read as before)
        _f("rx_unsigned", "count", "rejected: unsigned, and pose.require_signed"),
        _f("rx_bad_tag", "count", "rejected: signed, and its tag is not the pose key's"),
        _f("rx_replayed", "count", "rejected: signed, its counter not above the last "
           "verified packet's"),
    ),
    "loop": (  # the real-time loop and the safety monitor
        _f("state", "1", "0 idle, 1 armed, 2 running, 3 safe"),
        _f("faults", "1", "fault bits (flightsw.tick.safety.Fault), latched for the run"),
        _f("slips", "count", "deadlines missed (ticks skipped)"),
        _f("late", "s", "wake-up lateness of this tick"),
        _f("compute_prev", "s", "compute time of the previous tick"),
        _f("compute_max", "s", "longest tick so far"),
    ),
}

FIELDS: tuple[Field, ...] = tuple(f for group in GROUPS.values() for f in group)

# The units table: every unit string a field of the record (or a series exported with
# it: hil's true state and forces) carries, and what it means. One place: the log
# header, docs/interfaces.md and the exports (.csv units row, .mat units struct, .npz
# and Parquet metadata) all use these strings.
UNITS: dict[str, str] = {
    "s": "second",
    "m": "metre",
    "m/s": "metre per second",
    "rad": "radian",
    "rad/s": "radian per second",
    "m^2": "square metre: a variance of a position",
    "m^2/s^2": "square metre per square second: a variance of a velocity",
    "rad^2": "square radian: a variance of an attitude",
    "rad^2/s^2": "square radian per square second: a variance of a rate",
    "N": "newton",
    "N m": "newton metre",
    "%": "percent of the valve's PWM period (0 to 100): a duty cycle",
    "1": "dimensionless: a flag (0 or 1), a state, fault bits, a ratio or a sequence number",
    "count": "dimensionless: events counted since the run started",
    "N/unit": "newton per gain length unit (control.gain_length_unit_m metres; the "
              "thesis: 1 mm)",
    "N s/unit": "newton second per gain length unit (control.gain_length_unit_m metres)",
}

_NO_UNIT = [f.name for f in FIELDS if f.unit not in UNITS]
if _NO_UNIT:      # a new field must say its unit in the table
    raise AssertionError(f"record fields without a unit in UNITS: {', '.join(_NO_UNIT)}")


def si_unit(unit: str, gain_length_unit_m: float | None) -> str:
    """``unit`` in SI terms: the gain length unit written in metres (``N/unit`` with
    ``gain_length_unit_m = 0.001``: ``N/(0.001 m)``); any other unit as it is, and
    ``unit`` as it is when ``gain_length_unit_m`` is None (not known)."""
    if gain_length_unit_m is None or not unit.endswith("/unit"):
        return unit
    return f"{unit[:-len('unit')]}({gain_length_unit_m:g} m)"


def offsets(group: str, *names: str, start: str | None = None) -> tuple[int, ...]:
    """The offsets of ``names`` within group ``group``: a stage binds them at import
    (``EST_X, EST_Y = offsets("est", "est_x", "est_y")``), so that its code reads
    ``o[EST_X]``, not ``o[1]``, and a layout change that drops a field it uses fails at
    import, not in flight.

    With ``start``, the offsets are within a slice of the group that begins at field
    ``start`` (the pipeline hands the controllers ``est`` from est_x on:
    ``offsets("est", "est_theta", start="est_x")`` is (2,)); a name before ``start``
    is refused too.

    Names follow the group: ``<GROUP>_<FIELD>`` for an offset in the whole group (the
    field's own group prefix dropped: ``EST_X``, ``EST_POSE_INVALID``),
    ``<GROUP>_<SLICE>_<FIELD>`` for one in a slice that starts inside it
    (``EST_STATE_THETA``)."""
    fields = [f.name for f in GROUPS[group]]
    missing = [n for n in names if n not in fields]
    if start is not None and start not in fields:
        missing.append(start)
    if missing:
        raise KeyError(f"offsets: {', '.join(missing)}: not in the record's {group!r} group "
                       f"({', '.join(fields)})")
    first = 0 if start is None else fields.index(start)
    before = [n for n in names if fields.index(n) < first]
    if before:
        raise KeyError(f"offsets: {', '.join(before)}: before {start!r} in the record's "
                       f"{group!r} group ({', '.join(fields)})")
    return tuple(fields.index(n) - first for n in names)


class RecordLayout:
    """Names, units and offsets of a tick record for ``n_nozzles`` nozzles.

    ``layout.index["est_x"]`` is the offset of a field; ``layout.slice(mv, "est_x", 6)``
    the memoryview of six consecutive fields.
    """

    def __init__(self, n_nozzles: int):
        fields = list(FIELDS)
        fields += [_f(f"thrust_{i}", "N", f"thrust of nozzle {i}") for i in range(n_nozzles)]
        fields += [_f(f"duty_{i}", "%", f"duty cycle allocation asked of nozzle {i}")
                   for i in range(n_nozzles)]
        fields += [_f(f"valve_{i}", "%", f"duty cycle commanded to valve {i}")
                   for i in range(n_nozzles)]
        fields.append(_f("air_bearing", "1", "1 when the air bearing is commanded on"))
        self.fields: tuple[Field, ...] = tuple(fields)
        self.names: tuple[str, ...] = tuple(f.name for f in fields)
        self.index: dict[str, int] = {n: i for i, n in enumerate(self.names)}
        self.n_nozzles = n_nozzles
        self.size = len(fields)

    def new_buffer(self) -> array.array:
        """A zeroed record: ``array('d')`` of :attr:`size` doubles."""
        return array.array("d", bytes(8 * self.size))

    def group(self, mv: memoryview, name: str) -> memoryview:
        """The memoryview of group ``name`` (see :data:`GROUPS`; also "thrust", "duty",
        "valve")."""
        if name in ("thrust", "duty", "valve"):
            return self.slice(mv, f"{name}_0", self.n_nozzles)
        fields = GROUPS[name]
        return self.slice(mv, fields[0].name, len(fields))

    def slice(self, mv: memoryview, first: str, count: int = 1) -> memoryview:
        """The memoryview of ``count`` fields starting at ``first``."""
        i = self.index[first]
        if i + count > self.size:
            raise ValueError(f"slice: {first!r} + {count} fields runs past the record "
                             f"({self.size} fields)")
        return mv[i:i + count]

    def as_numpy(self, buf: array.array) -> np.ndarray:
        """A float64 view of the record (shares memory, shape (size,))."""
        return np.frombuffer(buf, dtype=np.float64)

    def dtype(self) -> np.dtype:
        """A structured dtype with one float64 per field, for reading logs."""
        return np.dtype([(n, "<f8") for n in self.names])
