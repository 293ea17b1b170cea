"""``ground campaign``'s ends through ``main``, against a stand-in for the ground
daemon (``ground.cli.call`` replaced): a first trial that faults is reported as the
stop it is (exit 1, one line naming the run), not as a traceback; Ctrl-C tells the
platform to abort and exits 130. The real daemons fly it in
tests/e2e/test_ground_campaign.py."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

import ground.campaign.fromlogs as fromlogs
import ground.campaign.runner as runner
import ground.cli as cli
from ground.campaign.stats import SERIES, Campaign, ControllerStats, Trial


@pytest.fixture
def ground_cfg(tmp_path):
    cfg = tmp_path / "ground.toml"
    cfg.write_text(f'[ground]\nsocket = "{tmp_path / "none.sock"}"\n'
                   f'runs_dir = "{tmp_path / "runs"}"\n')
    (tmp_path / "runs").mkdir()
    return cfg


def test_a_first_trial_that_faults_is_the_stop_not_a_traceback(ground_cfg, monkeypatch, capsys):
    calls = []

    def call(args, op, **kw):
        calls.append(op)
        return {"run": "red-1-pd", "state": "collected", "exit": 1, "valves_off": True,
                "summary": {"faults": ["geofence"]}}

    monkeypatch.setattr(cli, "call", call)
    code = cli.main(["--config", str(ground_cfg), "--json", "campaign", "red", "--scenario",
                     "fan", "--trials", "3", "--yes"])
    out = json.loads(capsys.readouterr().out)
    assert code == 1 and calls == ["run"]
    assert out["ok"] is False
    assert out["error"] == ("campaign: trial 1/3 (1/6) of fan with PD on red, run red-1-pd: "
                            "exit 1; faults geofence: the campaign stops; no trial to report")


def test_ctrl_c_aborts_the_platform_and_exits_130(ground_cfg, monkeypatch, capsys):
    calls = []

    def call(args, op, **kw):
        calls.append((op, kw.get("platform")))
        if op == "run":
            raise KeyboardInterrupt
        return {"ok": True}

    monkeypatch.setattr(cli, "call", call)
    code = cli.main(["--config", str(ground_cfg), "campaign", "red", "--scenario", "fan",
                     "--yes"])
    err = capsys.readouterr().err
    assert code == 130 and calls == [("run", "red"), ("abort", "red")]
    assert "campaign: interrupted (Ctrl-C, SIGHUP or SIGTERM): red was told to abort its run" in err


def _meta(folder, **kw):
    folder.mkdir(parents=True, exist_ok=True)
    meta = {"run": folder.name, "state": "collected", "exit": 0, "valves_off": True,
            "summary": {"faults": []}}
    meta.update(kw)
    (folder / "run.json").write_text(json.dumps(meta))
    return folder


@pytest.mark.parametrize("kw, ok", [
    ({}, True),
    ({"exit": None}, False),                       # orphaned: no exit record
    ({"exit": 2}, False),
    ({"summary": {"faults": ["watchdog"]}}, False),
    ({"state": "ended"}, False),                   # its log not collected
    ({"summary": None}, True),                     # an older daemon: no summary kept
    ({"valves_off": False}, False),                # the campaign stopped on it
    ({"valves_off": None}, False),
])
def test_a_trial_is_in_the_statistics_only_when_it_ended_clean(tmp_path, kw, ok):
    assert cli._trial_ok(_meta(tmp_path / "r", **kw)) is ok
    assert cli._trial_ok(tmp_path / "missing") is False


class Platform:
    """The daemon's ``run`` answers, in order; a good trial's record on disk; a stand-in
    for the report built from the logs (its trials: one synthetic series each)."""

    def __init__(self, runs_dir, answers):
        self.runs_dir, self.answers, self.calls = runs_dir, list(answers), []

    def __call__(self, args, op, **kw):
        self.calls.append(op)
        if op == "abort":
            return {"ok": True}
        a = self.answers.pop(0)
        if isinstance(a, BaseException):
            raise a
        name = f"run{len(self.calls):02d}"
        _meta(self.runs_dir / name)
        return {"run": name, "state": "collected", "exit": 0, "valves_off": True,
                "summary": {"faults": [], "settled": True}, **a}


@pytest.fixture
def platform(ground_cfg, monkeypatch):
    runs_dir = ground_cfg.parent / "runs"
    t = np.arange(0.0, 40.0, 0.05)

    def report(scenario, folders, spec=None, every_s=0.05):
        stats = {c: ControllerStats.of(c, [Trial(i, c, t, np.full((len(SERIES), t.size), 1.0 + i),
                                                 1.0, 1.0, 1.0, [], 0.0)
                                           for i, _ in enumerate(fs)])
                 for c, fs in folders.items()}
        return Campaign(scenario, 0, {"runs": {c: [f.name for f in fs] for c, fs in
                                               folders.items()}, **(spec or {})},
                        t, stats, 0.0, 1)

    monkeypatch.setattr(fromlogs, "campaign_from_logs", report)
    monkeypatch.setattr(runner, "first_pose", lambda folder: (1.5, 1.0, 0.0))
    monkeypatch.setattr(runner, "final_pose", lambda folder: (1.5, 1.0, 0.0))

    def make(*answers):
        p = Platform(runs_dir, answers)
        monkeypatch.setattr(cli, "call", p)
        return p
    return make


def test_ctrl_c_after_a_good_trial_reports_it_and_exits_130(ground_cfg, platform, capsys, tmp_path):
    p = platform({}, {}, KeyboardInterrupt())      # PD, the return, then Ctrl-C in SAC's
    out_dir = tmp_path / "report"
    code = cli.main(["--config", str(ground_cfg), "campaign", "red", "--scenario", "fan",
                     "--yes", "--no-figures", "--out", str(out_dir)])
    out, err = capsys.readouterr()
    assert code == 130 and p.calls == ["run", "run", "run", "abort"]
    assert "campaign: interrupted (Ctrl-C, SIGHUP or SIGTERM): red was told to abort its run" in err
    summary = json.loads((out_dir / "summary.json").read_text())
    assert summary["spec"]["stopped"] == "interrupted (Ctrl-C, SIGHUP or SIGTERM): red was told to abort its run"
    assert list(summary["controllers"]) == ["pd"]
    assert "stopped early: interrupted" in out


def test_a_bad_return_after_a_good_trial_reports_it_and_exits_1(ground_cfg, platform, capsys, tmp_path):
    p = platform({}, {"summary": {"faults": [], "settled": False}})
    out_dir = tmp_path / "report"
    code = cli.main(["--config", str(ground_cfg), "campaign", "red", "--scenario", "fan",
                     "--yes", "--no-figures", "--out", str(out_dir)])
    out, err = capsys.readouterr()
    assert code == 1 and p.calls == ["run", "run"]
    assert "stopped early: the return to the start, run run02: not settled" in out
    assert "ground: campaign: the return to the start, run run02: not settled" in err
    summary = json.loads((out_dir / "summary.json").read_text(),
                         parse_constant=lambda c: pytest.fail(f"{c} in summary.json"))
    # one trial: no spread (null, not NaN, which is not JSON)
    assert summary["controllers"]["pd"]["steady_max_3sd_mm"] is None
    assert math.isclose(summary["controllers"]["pd"]["steady_max_of_mean_mm"], 1.0)


def test_with_json_a_stopped_campaign_is_one_document(ground_cfg, platform, capsys, tmp_path):
    platform({}, {"exit": 3})
    code = cli.main(["--config", str(ground_cfg), "--json", "campaign", "red", "--scenario",
                     "fan", "--yes", "--no-figures", "--out", str(tmp_path / "r")])
    out, err = capsys.readouterr()
    doc = json.loads(out)                          # one JSON document, nothing after it
    assert code == 1 and err == ""
    assert doc["ok"] is False and doc["code"] == "stopped"
    assert doc["error"] == ("campaign: the return to the start, run run02: exit 3: the "
                            "campaign stops")
    assert list(doc["controllers"]) == ["pd"]


def test_with_json_an_interrupted_campaign_with_nothing_to_report_says_so(ground_cfg, platform,
                                                                          capsys):
    platform(KeyboardInterrupt())
    code = cli.main(["--config", str(ground_cfg), "--json", "campaign", "red", "--scenario",
                     "fan", "--yes"])
    out, err = capsys.readouterr()
    assert code == 130
    assert json.loads(out) == {"ok": False, "code": "interrupted",
                               "error": "campaign: interrupted (Ctrl-C, SIGHUP or SIGTERM): red was told to "
                                        "abort its run; no trial to report"}


def test_a_hangup_stops_the_campaign_as_ctrl_c_does(ground_cfg, platform, capsys):
    """SIGHUP (the ssh session gone) during a run: the platform told to abort, 130."""
    import os
    import signal

    p = platform()

    def hung_up(args, op, **kw):
        p.calls.append(op)
        if op == "run":
            os.kill(os.getpid(), signal.SIGHUP)
            return {"never": "reached"}
        return {"ok": True}

    cli.call = hung_up                             # (the fixture's monkeypatch restores it)
    before = signal.getsignal(signal.SIGHUP)
    code = cli.main(["--config", str(ground_cfg), "campaign", "red", "--scenario", "fan",
                     "--yes"])
    assert code == 130 and p.calls == ["run", "abort"]
    assert "interrupted (Ctrl-C, SIGHUP or SIGTERM): red was told to abort its run" in capsys.readouterr().err
    assert signal.getsignal(signal.SIGHUP) is before          # put back
