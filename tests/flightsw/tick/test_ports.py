"""PORT-1..4 (flightsw.tick.ports): the ports as contracts.

PORT-1 every port class of flightsw and hil has every member of its Protocol (checked
against the Protocol's own member list, as typing computes it) and subclasses the
port's base; PORT-2 the bases' defaults do what they say, and allocate nothing;
PORT-3 the pipeline refuses a port without a member at construction (a TypeError
naming it), and calls ``attach`` and ``reset`` on the pose source itself (no probe);
PORT-4 the per-tick methods of the no-op ports allocate nothing.
"""

from __future__ import annotations

import array
import importlib
import inspect
import pkgutil
import typing

import pytest

import flightsw
import hil
from flightsw.host.allocprobe import AllocProbe
from flightsw.host.rt import gc_paused
from flightsw.tick import ports
from flightsw.tick.pipeline import Pipeline
from flightsw.tick.ports import (Actuator, ActuatorBase, Clock, ClockBase, LockstepPoses,
                                 NullActuator, NullTelemetry, PoseSource, PoseSourceBase,
                                 TelemetrySink, TelemetrySinkBase, members, missing, require)

BASES = {PoseSource: PoseSourceBase, Actuator: ActuatorBase, TelemetrySink: TelemetrySinkBase,
         Clock: ClockBase}

# Every port the code has, by where it is defined (a new one is found by PORT-1's
# search below and must be added here).
KNOWN = {
    PoseSource: {"flightsw.io.posein.UdpPoseSource", "flightsw.tick.ports.LockstepPoses",
                 "flightsw.host.bench._StuckPoses", "hil.model.compiled.CompiledPoses"},
    Actuator: {"flightsw.io.actuators.framed.FramedValves",
               "flightsw.io.actuators.serial_board.SerialValves",
               "flightsw.io.actuators.udp.UdpValves", "flightsw.io.actuators.gpio.GpioValves",
               "flightsw.tick.ports.NullActuator", "flightsw.host.bench._TimedValves",
               "hil.lockstep.runner.PlantValves", "hil.model.compiled.CompiledValves"},
    TelemetrySink: {"flightsw.io.telemetry.Telemetry", "flightsw.io.telemetry.LiveStream",
                    "flightsw.tick.ports.NullTelemetry"},
    Clock: {"flightsw.io.clock.MonotonicClock", "flightsw.io.clock.VirtualClock",
            "flightsw.io.clock.LockstepClock"},
}


def _protocol_attrs(protocol) -> set[str]:
    """The members typing itself counts for ``protocol`` (3.12+: an attribute)."""
    attrs = getattr(protocol, "__protocol_attrs__", None)
    if attrs is None:
        attrs = typing._get_protocol_attrs(protocol)      # 3.11
    return set(attrs)


def _modules():
    for pkg in (flightsw, hil):
        yield pkg
        for info in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + "."):
            if info.name.endswith("__main__"):
                continue                 # runs the command line when imported
            yield importlib.import_module(info.name)


def _classes():
    seen = {}
    for mod in _modules():
        for _, cls in inspect.getmembers(mod, inspect.isclass):
            if cls.__module__ == mod.__name__:
                seen[f"{cls.__module__}.{cls.__qualname__}"] = cls
    return seen


def _params(cls, name):
    fn = getattr(cls, name, None)
    if not callable(fn):
        return None
    try:
        return tuple(inspect.signature(fn).parameters)
    except (TypeError, ValueError):
        return None


def _looks_like(cls, protocol) -> bool:
    """A class that has the per-tick method of ``protocol`` (by name and argument), or
    subclasses its base: a port of it, whatever it says (not the Protocol itself)."""
    if getattr(cls, "_is_protocol", False):
        return False
    if issubclass(cls, BASES[protocol]) and cls is not BASES[protocol]:
        return True
    if protocol is PoseSource:
        return _params(cls, "poll") == ("self", "out")
    if protocol is Actuator:
        return _params(cls, "write") == ("self", "command")
    if protocol is TelemetrySink:
        return _params(cls, "write") == ("self", "record")
    return _params(cls, "sleep_until") == ("self", "deadline")


@pytest.fixture(scope="module")
def classes():
    return _classes()


@pytest.mark.parametrize("protocol", list(BASES), ids=lambda p: p.__name__)
def test_members_are_the_protocols_own(protocol):
    """PORT-1: the contract is what typing says the Protocol is."""
    assert set(members(protocol)) == _protocol_attrs(protocol)


def test_the_members():
    assert members(PoseSource) == ("attach", "close", "filtering", "kernel_drops", "poll",
                                   "reset")
    assert members(Actuator) == ("close", "counters", "write")
    assert members(TelemetrySink) == ("close", "errors", "write")
    assert members(Clock) == ("capture_time", "close", "now", "sleep_until")


@pytest.mark.parametrize("protocol", list(BASES), ids=lambda p: p.__name__)
def test_every_port_class_has_every_member(protocol, classes):
    """PORT-1: each port class found in flightsw and hil, and each known one."""
    found = {name for name, cls in classes.items() if _looks_like(cls, protocol)}
    assert found == KNOWN[protocol]
    for name in sorted(found):
        cls = classes[name]
        assert missing(cls, protocol) == (), name
        assert issubclass(cls, BASES[protocol]), name
        # the per-tick and required methods are the port's own, not a Protocol stub
        for m in members(protocol):
            assert getattr(cls, m) is not getattr(protocol, m, object()), (name, m)


def test_the_bases_are_not_ports_by_themselves():
    """A base gives the optional members only: a subclass that forgets its per-tick
    method is no port (the contract check catches it)."""
    assert missing(PoseSourceBase, PoseSource) == ("poll",)
    assert missing(ActuatorBase, Actuator) == ("write",)
    assert missing(TelemetrySinkBase, TelemetrySink) == ("write",)
    assert missing(ClockBase, Clock) == ("capture_time", "now", "sleep_until")
    for base in BASES.values():
        assert typing.Protocol not in base.__mro__        # (no Protocol stub inherited)


def test_pose_source_base_defaults():
    """PORT-2: counts nothing, forgets nothing, holds nothing, no kernel, no filter."""
    src = PoseSourceBase()
    counters = array.array("d", [1.0, 2.0, 3.0])
    assert src.attach(counters) is None and list(counters) == [1.0, 2.0, 3.0]
    assert src.reset() is None
    assert src.close() is None and src.close() is None          # idempotent
    assert src.kernel_drops() is None
    assert src.filtering is None


def test_actuator_base_defaults():
    """PORT-2: nothing to close; counters 0 sent, 0 dropped, 0 errors, read-only (one
    array shared by every port that does not count: nobody may write it)."""
    a, b = NullActuator(), ActuatorBase()
    assert a.close() is None and a.close() is None
    assert list(a.counters) == [0.0, 0.0, 0.0] and a.counters is b.counters
    with pytest.raises(TypeError):
        a.counters[0] = 1.0
    assert a.write([50.0] * 8 + [1.0]) is None
    assert [int(v) for v in a.counters] == [0, 0, 0]


def test_telemetry_sink_and_clock_base_defaults():
    """PORT-2: nothing to close, no errors."""
    t = NullTelemetry()
    assert t.write(array.array("d", bytes(80))) is None
    assert t.close() is None and tuple(t.errors) == ()
    assert ClockBase().close() is None


def test_a_counting_port_keeps_its_own_counters():
    """A port that counts sets its own array: the shared zeros stay zero."""
    from flightsw.host.bench import _TimedValves

    v = _TimedValves()
    v.counters[0] = 5.0
    assert list(ActuatorBase.counters) == [0.0, 0.0, 0.0]


def test_require_names_what_is_missing():
    """PORT-3."""
    class Half:
        def poll(self, out):
            out[0] = 0.0

    with pytest.raises(TypeError, match=r"^poses: expected a PoseSource \(attach, close, "
                       r"filtering, kernel_drops, poll, reset\), got a Half without attach, "
                       r"close, filtering, kernel_drops, reset$"):
        require(Half(), PoseSource, "poses")
    src = LockstepPoses()
    assert require(src, PoseSource, "poses") is src


@pytest.mark.parametrize("which", ["poses", "actuator", "telemetry"])
def test_the_pipeline_refuses_an_incomplete_port(cfg, which):
    """PORT-3: at construction, before any tick."""
    class WriteOnly:
        def write(self, x):
            pass

    class PollOnly:
        def poll(self, out):
            out[0] = 0.0

    args = {"poses": LockstepPoses(), "actuator": None, "telemetry": None}
    args[which] = PollOnly() if which == "poses" else WriteOnly()
    want = {"poses": "PoseSource", "actuator": "Actuator", "telemetry": "TelemetrySink"}[which]
    with pytest.raises(TypeError, match=rf"^Pipeline: {which}: expected a {want} "):
        Pipeline(cfg, args["poses"], args["actuator"], args["telemetry"])


def test_the_pipeline_attaches_and_resets_the_source(cfg):
    """PORT-3: attach once with the record's "rx" group, reset on every reset."""
    calls = []

    class Source(LockstepPoses):
        def attach(self, counters):
            calls.append(("attach", len(counters)))

        def reset(self):
            calls.append(("reset",))

    p = Pipeline(cfg, Source())
    rx = p.layout.group(p._mv, "rx")
    assert calls == [("attach", len(rx)), ("reset",)]
    p.reset()
    assert calls[-1] == ("reset",) and len(calls) == 3


def test_per_tick_methods_of_the_no_op_ports_allocate_nothing(cfg):
    """PORT-4: poll, write and the bases' defaults, under the allocation probe."""
    p = Pipeline(cfg, LockstepPoses())
    pose, record, valves = p._pose, p.record, p.valves
    src, act, tel = LockstepPoses(), NullActuator(), NullTelemetry()
    base = PoseSourceBase()
    rx = p.layout.group(p._mv, "rx")

    def one(k):
        if k & 1:
            src.put(1.0, 0.002, 1.0, 1.0, 0.5)
        src.poll(pose)
        act.write(valves)
        tel.write(record)
        base.attach(rx)
        base.reset()
        base.kernel_drops()
        act.close()
        tel.close()

    args = list(range(2000))
    probe = AllocProbe()
    with gc_paused():
        seen = probe.run(one, args)
        floor = probe.baseline(args)
    assert AllocProbe.within(seen, floor), (sorted(seen)[-3:], sorted(floor))


def test_ports_module_exports():
    for name in ("PoseSourceBase", "ActuatorBase", "TelemetrySinkBase", "ClockBase",
                 "require", "members", "missing"):
        assert name in ports.__all__
    import flightsw.tick as tick

    for name in ("PoseSourceBase", "ActuatorBase", "TelemetrySinkBase", "ClockBase"):
        assert getattr(tick, name) is getattr(ports, name)
