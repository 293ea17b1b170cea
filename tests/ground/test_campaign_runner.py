"""ground.campaign.runner's sequencing, against a stand-in for the ground daemon's
``call``: the order of trials and returns, the operator's answers, and every way the
campaign stops (a trial's fault, a failed return, a return ended too far). The logs'
poses are stand-ins here (``first_pose``/``final_pose`` replaced); the real logs, the
real daemons and the real flight software fly it in tests/e2e/test_ground_campaign.py.
"""

from __future__ import annotations

import math

import pytest

import ground.campaign.runner as runner
from ground.campaign.runner import (CampaignError, CampaignPlan, fly_campaign,
                                    pose_error, return_overrides)

START = (1.5, 0.3, math.radians(179.0))


class Daemon:
    """Answers ``run`` as the ground daemon does (wait=True): a run name, its state and
    exit; ``exits`` and ``ends`` say how the n-th run and the n-th return end."""

    def __init__(self):
        self.calls = []
        self.aborts = 0
        self.answers = {}          # the n-th run's answer, changed
        self.return_end = (START[0] + 0.004, START[1] - 0.003, math.radians(-179.5))
        self.raise_at = {}         # the n-th run's call raises this
        self.ends = {}

    def __call__(self, op, **kw):
        if op == "abort":
            assert kw == {"platform": "red"}
            self.aborts += 1
            return {"ok": True}
        assert op == "run" and kw.pop("wait") is True and kw.pop("platform") == "red"
        n = len(self.calls)
        name = f"run{n:02d}"
        self.calls.append((name, kw))
        if n in self.raise_at:
            raise self.raise_at[n]
        hold = kw["scenario"] == runner.RETURN_SCENARIO
        if hold:
            self.ends[name] = self.return_end
        r = {"run": name, "state": "collected", "exit": 0, "valves_off": True,
             "summary": {"faults": [], "settled": True if hold else None}}
        r.update(self.answers.get(n, {}))
        return r

    def order(self):
        return [("return" if kw["scenario"] == runner.RETURN_SCENARIO else kw["controller"])
                for _, kw in self.calls]


@pytest.fixture
def daemon(monkeypatch, tmp_path):
    d = Daemon()
    monkeypatch.setattr(runner, "first_pose", lambda folder: START)
    monkeypatch.setattr(runner, "final_pose", lambda folder: d.ends[folder.name])
    return d


def plan(**kw):
    base = dict(platform="red", scenario="fan", controllers=("pd", "sac"), trials=2,
                duration_s=30.0)
    base.update(kw)
    return CampaignPlan(**base)


def test_both_controllers_fly_each_trial_with_a_return_before_every_flight_but_the_first(daemon, tmp_path):
    flown = fly_campaign(plan(), daemon, tmp_path)
    assert daemon.order() == ["pd", "return", "sac", "return", "pd", "return", "sac"]
    assert flown.trials == {"pd": ["run00", "run04"], "sac": ["run02", "run06"]}
    assert flown.start == START and flown.stopped is None
    assert [r["run"] for r in flown.returns] == ["run01", "run03", "run05"]
    # every return is the hold to the start, flown with PD, to the return timeout
    for name, kw in daemon.calls:
        if kw["scenario"] == runner.RETURN_SCENARIO:
            assert kw["controller"] == "pd" and kw["duration"] == 120.0
            assert kw["overrides"] == return_overrides(START, 0.02, 2.0)
            # settled within half the check's tolerances, whatever the platform's own
            assert kw["overrides"]["guidance.hold_tolerance_m"] == 0.01
            assert kw["overrides"]["guidance.hold_tolerance_deg"] == 1.0
        else:
            assert kw["scenario"] == "fan" and kw["duration"] == 30.0 and "overrides" not in kw
    # the end error across the +-180 deg seam: 179 deg against -179.5 deg is 1.5 deg
    assert flown.returns[0]["error_m"] == pytest.approx(0.005, abs=1e-5)
    assert flown.returns[0]["error_deg"] == pytest.approx(1.5, abs=1e-4)


def test_a_given_start_is_returned_to_before_the_first_trial(daemon, tmp_path):
    fly_campaign(plan(controllers=("sac",), trials=1, start=START), daemon, tmp_path)
    assert daemon.order() == ["return", "sac"]


def test_return_overrides_are_the_hold_at_the_start_with_the_attitude_wrapped():
    o = return_overrides((1.0, -2.0, math.radians(370.0)), 0.03, 4.0)
    assert o == {"guidance.kind": "hold", "guidance.hold_position_m": [1.0, -2.0],
                 "guidance.hold_attitude_deg": pytest.approx(10.0, abs=1e-9),
                 "guidance.hold_tolerance_m": 0.015, "guidance.hold_tolerance_deg": 2.0}
    assert pose_error((0.0, 0.0, math.radians(-179.0)), (0.03, 0.04, math.radians(179.0))) \
        == pytest.approx((0.05, 2.0), abs=1e-9)


def test_the_operator_answering_no_stops_before_the_flight_and_keeps_what_flew(daemon, tmp_path):
    answers = iter([True, True, False])
    questions = []

    def confirm(q):
        questions.append(q)
        return next(answers)

    with pytest.raises(CampaignError) as exc:
        fly_campaign(plan(), daemon, tmp_path, confirm=confirm)
    # the third flight (trial 2's PD) is asked before its return: neither flies
    assert daemon.order() == ["pd", "return", "sac"]
    assert questions[0] == "trial 1/2 (1/4) of fan with PD on red: fly the trial?"
    assert questions[2] == ("trial 2/2 (3/4) of fan with PD on red: fly the return to "
                            "the start, then the trial?")
    assert exc.value.flown.trials == {"pd": ["run00"], "sac": ["run02"]}
    assert "operator stopped before trial 2/2" in str(exc.value)


@pytest.mark.parametrize("answer, says", [
    ({"exit": 3, "summary": {"faults": ["geofence"]}}, "exit 3; faults geofence"),
    ({"exit": None}, "exit None"),                 # orphaned: no exit record
    ({"state": "failed"}, "ended failed (log not collected)"),
    ({"valves_off": False}, "valves NOT CONFIRMED CLOSED"),
    ({"valves_off": None}, "valves NOT CONFIRMED CLOSED"),
    ({"summary": {"faults": ["stale_pose"]}}, "faults stale_pose"),
])
def test_a_trial_not_ended_clean_stops_the_campaign_and_is_kept_on_record(daemon, tmp_path,
                                                                          answer, says):
    daemon.answers = {2: answer}                   # SAC's first trial
    with pytest.raises(CampaignError) as exc:
        fly_campaign(plan(), daemon, tmp_path)
    assert daemon.order() == ["pd", "return", "sac"]
    assert exc.value.flown.trials["sac"] == ["run02"]
    assert f"trial 1/2 (2/4) of fan with SAC on red, run run02: {says}" in str(exc.value)
    assert str(exc.value).endswith("the campaign stops") and not exc.value.interrupted


@pytest.mark.parametrize("answer, says", [
    ({"exit": 4}, "exit 4"),
    ({"summary": {"faults": [], "settled": False}}, "not settled at the start"),
    ({"summary": {"faults": []}}, "not settled at the start"),      # no word on it
    ({"summary": None}, "not settled at the start"),
    ({"valves_off": False}, "valves NOT CONFIRMED CLOSED"),
])
def test_a_return_not_ended_clean_stops_before_the_next_trial(daemon, tmp_path, answer, says):
    daemon.answers = {1: answer}
    with pytest.raises(CampaignError) as exc:
        fly_campaign(plan(), daemon, tmp_path)
    assert daemon.order() == ["pd", "return"]
    assert f"the return to the start, run run01: {says}" in str(exc.value)


def test_a_failed_call_stops_the_campaign_and_tells_the_platform_to_abort(daemon, tmp_path):
    daemon.raise_at = {2: ConnectionResetError("the ground daemon went away")}
    with pytest.raises(CampaignError) as exc:
        fly_campaign(plan(), daemon, tmp_path)
    assert daemon.aborts == 1
    assert exc.value.flown.trials == {"pd": ["run00"], "sac": []}
    assert ("trial 1/2 (2/4) of fan with SAC on red: the ground daemon went away; red was "
            "told to abort its run") == str(exc.value)


def test_ctrl_c_tells_the_platform_to_abort_and_keeps_what_flew(daemon, tmp_path):
    daemon.raise_at = {1: KeyboardInterrupt()}     # during the return
    with pytest.raises(CampaignError) as exc:
        fly_campaign(plan(), daemon, tmp_path)
    assert exc.value.interrupted and daemon.aborts == 1
    assert exc.value.flown.trials == {"pd": ["run00"], "sac": []}
    assert str(exc.value) == "interrupted (Ctrl-C, SIGHUP or SIGTERM): red was told to abort its run"


def test_an_abort_that_cannot_be_sent_says_so(daemon, tmp_path):
    def gone(op, **kw):
        if op == "abort":
            raise ConnectionRefusedError("connection refused")
        return daemon(op, **kw)

    daemon.raise_at = {0: KeyboardInterrupt()}
    with pytest.raises(CampaignError) as exc:
        fly_campaign(plan(), gone, tmp_path)
    assert "red could NOT be told to abort (ConnectionRefusedError: connection refused)" \
        in str(exc.value)


def test_a_return_whose_last_pose_is_not_a_number_does_not_pass(daemon, tmp_path):
    daemon.return_end = (START[0], START[1], math.nan)
    with pytest.raises(CampaignError) as exc:
        fly_campaign(plan(), daemon, tmp_path)
    assert daemon.order() == ["pd", "return"]
    assert "nan deg from it" in str(exc.value)


@pytest.mark.parametrize("end, what", [
    ((START[0] + 0.021, START[1], START[2]), "2.1 cm and 0.0 deg"),
    ((START[0], START[1], START[2] + math.radians(2.1)), "0.0 cm and 2.1 deg"),
    ((START[0], START[1], START[2] - math.radians(2.1)), "0.0 cm and 2.1 deg"),
    ((START[0], START[1], START[2] - math.radians(10.0)), "0.0 cm and 10.0 deg"),
])
def test_a_return_ended_beyond_2_cm_or_2_deg_stops_the_campaign(daemon, tmp_path, end, what):
    daemon.return_end = end
    with pytest.raises(CampaignError) as exc:
        fly_campaign(plan(), daemon, tmp_path)
    assert daemon.order() == ["pd", "return"]
    assert f"ended {what} from it: expected within 2 cm and 2 deg" in str(exc.value)
    assert exc.value.flown.returns[0]["run"] == "run01"


def test_a_return_just_inside_the_tolerances_goes_on(daemon, tmp_path):
    daemon.return_end = (START[0] + 0.0199, START[1], START[2] - math.radians(1.99))
    flown = fly_campaign(plan(trials=1), daemon, tmp_path)
    assert daemon.order() == ["pd", "return", "sac"]
    assert flown.stopped is None


def test_a_return_exactly_on_the_tolerances_goes_on(monkeypatch, tmp_path):
    """Within means at most: binary-exact numbers, so that the check's <= is what is
    tested (1/64 m and 1/2 deg from the start)."""
    d = Daemon()
    start = (1.0, 1.0, 0.0)
    d.return_end = (1.0 + 0.015625, 1.0, math.radians(0.5))
    monkeypatch.setattr(runner, "first_pose", lambda folder: start)
    monkeypatch.setattr(runner, "final_pose", lambda folder: d.ends[folder.name])
    p = plan(trials=1, tolerance_m=0.015625, tolerance_deg=0.5)
    flown = fly_campaign(p, d, tmp_path)
    assert d.order() == ["pd", "return", "sac"] and flown.stopped is None
    assert pose_error((0.0, 0.0, -0.25), (0.0, 0.0, 0.25))[1] > 0


def test_a_second_ctrl_c_while_aborting_is_still_the_campaigns_stop(daemon, tmp_path):
    def impatient(op, **kw):
        if op == "abort":
            raise KeyboardInterrupt
        return daemon(op, **kw)

    daemon.raise_at = {2: KeyboardInterrupt()}
    with pytest.raises(CampaignError) as exc:
        fly_campaign(plan(), impatient, tmp_path)
    assert exc.value.interrupted
    assert "red could NOT be told to abort (KeyboardInterrupt" in str(exc.value)
    assert exc.value.flown.trials == {"pd": ["run00"], "sac": []}


class NoRun(Exception):
    """The platform's answer to abort with nothing in progress, as call raises it."""
    code = "no_run"


def test_ctrl_c_at_the_prompt_sends_no_abort(daemon, tmp_path):
    def confirm(q):
        raise KeyboardInterrupt

    with pytest.raises(CampaignError) as exc:
        fly_campaign(plan(), daemon, tmp_path, confirm=confirm)
    assert exc.value.interrupted and daemon.aborts == 0 and daemon.calls == []
    assert str(exc.value) == "interrupted (Ctrl-C, SIGHUP or SIGTERM): nothing was flying"


def test_an_abort_keeps_being_sent_while_a_run_may_still_be_starting():
    """The daemon may send run_start after the CLI has gone: no_run is asked again
    every second for the linger, and a run that starts meanwhile is aborted."""
    answers = [NoRun("no run in progress"), NoRun("no run in progress"), {"ok": True}]
    slept = []

    def call(op, **kw):
        a = answers.pop(0)
        if isinstance(a, Exception):
            raise a
        return a

    p = plan()
    assert runner._abort(p, call, linger_s=10.0, sleep=slept.append) == \
        "red was told to abort its run"
    assert slept == [1.0, 1.0] and answers == []

    def never(op, **kw):
        raise NoRun("no run in progress")

    assert runner._abort(p, never, linger_s=0.0, sleep=slept.append) == "nothing was flying on red"


def test_ctrl_c_during_a_run_lingers_on_no_run(daemon, tmp_path, monkeypatch):
    monkeypatch.setattr(runner, "ABORT_LINGER_S", 0.0)

    def starting(op, **kw):
        if op == "abort":
            raise NoRun("no run in progress")
        raise KeyboardInterrupt                    # before run_start reached it

    with pytest.raises(CampaignError) as exc:
        fly_campaign(plan(), starting, tmp_path)
    assert str(exc.value) == "interrupted (Ctrl-C, SIGHUP or SIGTERM): nothing was flying on red"


def test_a_log_that_cannot_be_read_stops_the_campaign_with_what_flew(daemon, tmp_path, monkeypatch):
    from flightsw.config import ConfigError

    def broken(folder):
        raise ConfigError("run run01: expected a log with RUNNING ticks, got none (it never flew)")

    monkeypatch.setattr(runner, "final_pose", broken)
    with pytest.raises(CampaignError) as exc:
        fly_campaign(plan(), daemon, tmp_path)
    assert str(exc.value) == ("the return to the start, run run01: its log cannot be read: run "
                              "run01: expected a log with RUNNING ticks, got none (it never flew)")
    assert exc.value.flown.trials["pd"] == ["run00"]


def test_an_answer_without_valves_off_names_an_older_daemon(daemon, tmp_path):
    daemon.answers = {0: {"valves_off": ...}}
    r = dict(run="run00", state="collected", exit=0, summary={"faults": []})
    with pytest.raises(CampaignError) as exc:
        runner._accept(r, "trial 1", runner.Flown())
    assert "the ground daemon did not say whether the valves closed (an older one: " \
           "restart it)" in str(exc.value)
