"""``ground campaign``: a scenario's trials flown back to back on one platform.

For every trial, for every controller asked (PD then SAC, so the two fly the same
conditions as nearly as a lab can):

1. **the operator's confirmation** (``confirm``; none with ``--yes``), before anything
   moves: the fan set, the mass on, people clear;
2. **the return to the start** (all but the very first flight, and that one too when
   the start pose is given): a run of the hold guidance (flightsw.tick.guidance:
   a smooth straight move at 5 cm/s and 5 deg/s, station-keeping, the run ending once
   within 1 cm and 1 deg for 2 s) flown by the flight software with the PD; its log
   collected, and its last estimated pose checked within ``tolerance_m`` (2 cm) and
   ``tolerance_deg`` (2 deg) of the start: if not, the campaign stops there;
3. **the trial**: a run of the scenario, waited for and its log collected. A flight
   that does not end clean (collected, exit 0, no fault, the valves confirmed closed;
   a return also settled) stops the campaign, and so do a failed call to the daemon
   and Ctrl-C, both after telling the platform to abort; what was collected is
   reported.

The start pose is given (``start``), or else the pose the first trial started from
(its first RUNNING estimate). At the end, the report of :mod:`ground.campaign.fromlogs`
from every trial's log, with the statistics, files and figures of ``hil campaign``.

Every call to the ground daemon goes through ``call(op, **params)`` (the CLI's).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from ground.campaign.fromlogs import final_pose, first_pose

__all__ = ["CampaignPlan", "CampaignError", "fly_campaign", "return_overrides",
           "pose_error"]

RETURN_SCENARIO = "return-to-start"


class CampaignError(RuntimeError):
    """The campaign stopped: a return, a trial or the operator said so; ``flown``: what
    it flew until then (its trials are reported); ``interrupted``: by Ctrl-C."""

    def __init__(self, message: str, flown=None):
        super().__init__(message)
        self.flown = flown
        self.interrupted = False


@dataclass
class CampaignPlan:
    platform: str
    scenario: str
    controllers: tuple[str, ...]
    trials: int
    duration_s: float | None = None
    start: tuple[float, float, float] | None = None      # m, m, rad
    tolerance_m: float = 0.02
    tolerance_deg: float = 2.0
    return_timeout_s: float = 120.0
    flight_config: str | None = None


@dataclass
class Flown:
    """What a campaign flew: trial runs per controller, the returns with their end
    errors, and why it stopped early (None: it did not)."""

    start: tuple[float, float, float] | None = None
    trials: dict = field(default_factory=dict)     # controller -> [run name]
    returns: list = field(default_factory=list)    # {run, error_m, error_deg}
    stopped: str | None = None
    calling: bool = False                          # a run asked for, not yet answered


def return_overrides(start, tolerance_m: float = 0.02, tolerance_deg: float = 2.0) -> dict:
    """The return's configuration: the hold at ``start`` (x m, y m, theta rad), settled
    within half the campaign's tolerances, so that a settled return always passes its
    check whatever the platform's own hold tolerances are."""
    x, y, th = start
    return {"guidance.kind": "hold", "guidance.hold_position_m": [float(x), float(y)],
            "guidance.hold_attitude_deg": math.degrees(math.remainder(th, 2 * math.pi)),
            "guidance.hold_tolerance_m": tolerance_m / 2.0,
            "guidance.hold_tolerance_deg": tolerance_deg / 2.0}


def pose_error(pose, start) -> tuple[float, float]:
    """(m, deg): the distance between two (x, y, theta) poses, and their attitude
    difference wrapped to [-180, 180]."""
    d = math.hypot(pose[0] - start[0], pose[1] - start[1])
    a = math.degrees(math.remainder(pose[2] - start[2], 2 * math.pi))
    return d, abs(a)


def fly_campaign(plan: CampaignPlan, call: Callable[..., dict], runs_dir: Path,
                 confirm: Callable[[str], bool] | None = None,
                 say: Callable[[str], None] = lambda line: None) -> Flown:
    """Fly ``plan`` (module docstring); ``confirm(question)`` None: no questions.

    Every stop is a :class:`CampaignError` carrying what flew: an operator's no, a
    flight not ended clean (:func:`_accept`), a call to the daemon that failed (the
    platform is then told to abort, as far as it can be reached), and Ctrl-C
    (KeyboardInterrupt: the platform is told to abort, ``interrupted`` set)."""
    runs_dir = Path(runs_dir)
    flown = Flown(start=plan.start, trials={c: [] for c in plan.controllers})
    try:
        _fly(plan, call, runs_dir, confirm, say, flown)
    except KeyboardInterrupt:
        # at the prompt nothing flies; during a call a run may be flying, or about to
        # start (the ground daemon goes on with run_start after the client has gone)
        told = (_abort(plan, call, linger_s=ABORT_LINGER_S) if flown.calling
                else "nothing was flying")
        flown.stopped = f"interrupted (Ctrl-C, SIGHUP or SIGTERM): {told}"
        exc = CampaignError(flown.stopped, flown)
        exc.interrupted = True
        raise exc from None
    return flown


# how long an abort keeps being sent while the platform says no run is in progress:
# longer than the ground daemon takes to start one (a 5 s wait for the link, the clock)
ABORT_LINGER_S = 10.0


def _abort(plan, call, linger_s: float = 0.0, sleep=None) -> str:
    """Tell the platform to abort whatever it flies, and say what came of it (best
    effort). While it answers that no run is in progress, ask again every second for
    ``linger_s``: a run asked for may still be on its way."""
    deadline = time.monotonic() + linger_s
    while True:
        try:
            call("abort", platform=plan.platform)
            return f"{plan.platform} was told to abort its run"
        except BaseException as exc:  # noqa: BLE001 - a second Ctrl-C, the daemon gone
            if getattr(exc, "code", None) != "no_run":
                return (f"{plan.platform} could NOT be told to abort ({type(exc).__name__}: "
                        f"{exc}): check it with `ground status {plan.platform}`")
        if time.monotonic() >= deadline:
            return f"nothing was flying on {plan.platform}"
        try:
            (sleep or time.sleep)(1.0)
        except KeyboardInterrupt:
            return (f"{plan.platform} had no run in progress when last asked; check it "
                    f"with `ground status {plan.platform}`")


def _run(plan, call, what, flown, **kw) -> dict:
    """One flight through the daemon; a failed call stops the campaign, the platform
    told to abort (a run may have started before the call failed)."""
    flown.calling = True          # (left set by a Ctrl-C: fly_campaign aborts then)
    try:
        r = call("run", platform=plan.platform, wait=True, **kw)
    except Exception as exc:  # noqa: BLE001 - the daemon's refusal, a lost connection
        flown.calling = False
        # a lost connection may leave a run on its way to the platform; a refusal not
        linger = ABORT_LINGER_S if isinstance(exc, OSError) else 0.0
        flown.stopped = f"{what}: {exc}; {_abort(plan, call, linger_s=linger)}"
        raise CampaignError(flown.stopped, flown) from exc
    flown.calling = False
    return r


def _pose(read, folder: Path, what: str, flown):
    """A pose from a collected log (first_pose/final_pose); a log that cannot be read
    stops the campaign with what flew until then (nothing is flying: it was collected)."""
    try:
        return read(folder)
    except (ValueError, OSError) as exc:         # ConfigError and LogFormatError too
        flown.stopped = f"{what}, run {folder.name}: its log cannot be read: {exc}"
        raise CampaignError(flown.stopped, flown) from exc


def _accept(r: dict, what: str, flown, *, hold: bool = False) -> None:
    """A flight counts only when it ended clean: collected, exit 0 (None is no exit
    record: orphaned by a daemon restart), valves confirmed closed, no fault, and a
    return settled at its target (not ended by its time-out)."""
    summary = r.get("summary") or {}
    faults = summary.get("faults") or []
    problems = []
    if r.get("state") != "collected":
        problems.append(f"ended {r.get('state')} (log not collected)")
    if r.get("exit") != 0:
        problems.append(f"exit {r.get('exit')}")
    if faults:
        problems.append(f"faults {', '.join(map(str, faults))}")
    if hold and summary.get("settled") is not True:
        problems.append("not settled at the start within its time-out")
    if "valves_off" not in r:
        problems.append("the ground daemon did not say whether the valves closed (an "
                        "older one: restart it); check the platform now")
    elif r.get("valves_off") is not True:
        problems.append("valves NOT CONFIRMED CLOSED: check the platform now")
    if problems:
        flown.stopped = f"{what}, run {r.get('run')}: {'; '.join(problems)}: the campaign stops"
        raise CampaignError(flown.stopped, flown)


def _fly(plan, call, runs_dir, confirm, say, flown) -> None:
    total = plan.trials * len(plan.controllers)
    n = 0
    for i in range(plan.trials):
        for c in plan.controllers:
            n += 1
            what = (f"trial {i + 1}/{plan.trials} ({n}/{total}) of {plan.scenario} with "
                    f"{c.upper()} on {plan.platform}")
            # asked before anything moves: the return is a flight too
            back = "the return to the start, then " if flown.start is not None else ""
            if confirm is not None and not confirm(f"{what}: fly {back}the trial?"):
                flown.stopped = f"the operator stopped before {what}"
                raise CampaignError(flown.stopped, flown)
            if flown.start is not None:
                _return(plan, call, runs_dir, flown, say)
            say(f"{what}: flying")
            r = _run(plan, call, what, flown, controller=c, scenario=plan.scenario,
                     duration=plan.duration_s, config_text=plan.flight_config)
            run = r["run"]
            flown.trials[c].append(run)
            _accept(r, what, flown)
            if flown.start is None:
                flown.start = _pose(first_pose, runs_dir / run, what, flown)
                say(f"start pose (trial 1's): x {flown.start[0]:.4f} m, y "
                    f"{flown.start[1]:.4f} m, theta {math.degrees(flown.start[2]):.2f} deg")
            say(f"{what}: done, run {run}")


def _return(plan, call, runs_dir, flown, say) -> None:
    say(f"return to the start (x {flown.start[0]:.3f} m, y {flown.start[1]:.3f} m, "
        f"theta {math.degrees(flown.start[2]):.1f} deg)")
    what = "the return to the start"
    r = _run(plan, call, what, flown, controller="pd", scenario=RETURN_SCENARIO,
             duration=plan.return_timeout_s, config_text=plan.flight_config,
             overrides=return_overrides(flown.start, plan.tolerance_m, plan.tolerance_deg))
    run = r["run"]
    _accept(r, what, flown, hold=True)
    d, a = pose_error(_pose(final_pose, runs_dir / run, what, flown), flown.start)
    flown.returns.append({"run": run, "error_m": round(d, 5), "error_deg": round(a, 4)})
    # "not within" rather than "beyond": a NaN pose is not within anything
    if not (d <= plan.tolerance_m and a <= plan.tolerance_deg):
        flown.stopped = (f"the return to the start, run {run}, ended {d * 100:.1f} cm and "
                         f"{a:.1f} deg from it: expected within {plan.tolerance_m * 100:g} cm "
                         f"and {plan.tolerance_deg:g} deg; the campaign stops")
        raise CampaignError(flown.stopped, flown)
    say(f"back at the start: {d * 1000:.1f} mm, {a:.2f} deg off (run {run})")
