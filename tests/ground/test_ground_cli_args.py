"""``--json`` is taken before the command and after it alike (``ground runs --json``
was refused: only ``ground --json runs`` worked)."""

from __future__ import annotations

import json

import pytest

from ground.cli import _parser

COMMANDS = [["daemon"], ["keygen"], ["platforms"], ["runs"], ["status", "red"],
            ["releases", "red"], ["rollback", "red"], ["abort", "red"], ["deploy", "red"],
            ["run", "red", "--controller", "sac"], ["watch", "red"], ["logs", "list", "red"],
            ["logs", "fetch", "r1"], ["report", "r1"]]


@pytest.mark.parametrize("argv", COMMANDS, ids=lambda a: " ".join(a))
def test_json_before_or_after_the_command(argv):
    p = _parser()
    assert p.parse_args(argv).json is False
    assert p.parse_args(["--json", *argv]).json is True
    assert p.parse_args([*argv, "--json"]).json is True
    # given before the command, not undone by the command's own (absent) flag
    assert p.parse_args(["--json", *argv]).command == argv[0]


def test_after_the_command_the_answer_is_the_same(tmp_path, capsys):
    """The same call both ways, through main, against no daemon: the same answer."""
    from ground.cli import main

    cfg = tmp_path / "ground.toml"
    cfg.write_text(f'[ground]\nsocket = "{tmp_path / "none.sock"}"\n')
    a = main(["--config", str(cfg), "--json", "runs"])
    first = capsys.readouterr()
    b = main(["--config", str(cfg), "runs", "--json"])
    second = capsys.readouterr()
    assert a == b and a != 0
    # the refusal itself is JSON, on stdout (test_ground_json.py has the rest)
    assert first == second and json.loads(first.out)["code"] == "no_daemon"
