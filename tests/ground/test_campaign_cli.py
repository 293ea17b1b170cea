"""``ground campaign``'s ends through ``main``, against a stand-in for the ground
daemon (``ground.cli.call`` replaced): a first trial that faults is reported as the
stop it is (exit 1, one line naming the run), not as a traceback; Ctrl-C tells the
platform to abort and exits 130. The real daemons fly it in
tests/e2e/test_ground_campaign.py."""

from __future__ import annotations

import json

import pytest

import ground.cli as cli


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
    assert "campaign: interrupted (Ctrl-C): red was told to abort its run" in err
