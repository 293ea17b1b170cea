"""``hil serve --flights N`` refuses a flight configuration that keeps the air bearing
on in SAFE: a flight's end is its frame with the air bearing off, so with it on one
would end only on the answer time-out, and the next flight's frames could be taken as
the last one's answers (and the last one's poses reach the next). Refused before
anything is bound, naming the option, the expected and the actual value; the shim
itself refuses it too."""

from __future__ import annotations

import pytest

from flightsw.config import default_config, dumps, with_overrides
from hil.cli import main
from hil.model.scenario import builtin_scenarios
from hil.wire.serve import Shim


def test_the_command_refuses_it_with_one_line(tmp_path, capsys):
    cfg = tmp_path / "flight.toml"
    cfg.write_text(dumps(with_overrides(default_config(), **{"safety.air_bearing_in_safe": True})))
    code = main(["serve", "--config", str(cfg), "--platform", "127.0.0.1:9", "--transport",
                 "udp", "--udp-port", "0", "--timing", "lockstep", "--flights", "2"])
    out, err = capsys.readouterr()
    assert code == 2 and out == ""
    assert err == ("hil: --flights: expected 1 with safety.air_bearing_in_safe true in the "
                   "flight configuration (a flight's end is its frame with the air bearing "
                   "off), got 2\n")


def test_the_shim_refuses_it_too():
    cfg = with_overrides(default_config(), **{"safety.air_bearing_in_safe": True})
    with pytest.raises(ValueError, match="flights: expected 1 with safety.air_bearing_in_safe"):
        Shim(cfg, builtin_scenarios()["nominal"], board=None, platform=("127.0.0.1", 9),
             timing="lockstep", flights=2)


def test_busy_poll_is_for_lockstep_over_udp_only(capsys):
    from flightsw.cli import main as flightsw_main

    code = main(["serve", "--platform", "127.0.0.1:9", "--timing", "realtime", "--busy-poll"])
    assert code == 2
    assert capsys.readouterr().err == ("hil: --busy-poll: expected with --timing lockstep and "
                                       "--transport udp, got --timing realtime --transport udp\n")
    assert flightsw_main(["run", "--config", "x.toml", "--busy-poll"]) == 2
    assert capsys.readouterr().err == ("flightsw: --busy-poll: expected with --clock lockstep "
                                       "(a simulator's bench), got --clock monotonic\n")
