"""With --json every error of flightsw, hil and ground is one JSON object on stdout
({"ok": false, "error", "code"}) with the exit status it has without --json; without
--json it is prose on stderr and stdout stays empty (flightsw.clitools)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

CASES = [
    # (command line, code, words of the message)
    (["flightsw", "run", "--config", "/nonexistent.toml"], "config", "/nonexistent.toml"),
    (["flightsw", "bench", "--ticks", "5"], "config", "--ticks"),
    (["flightsw", "run", "--bogus", "--config", "x"], "usage", "--bogus"),
    (["hil", "run", "--scenario", "nope", "--controller", "pd"], "config", "'nope'"),
    (["hil", "run", "--scenario", "nominal", "--controller", "xx"], "usage", "'xx'"),
    (["hil", "thesis", "--config", "/nonexistent.toml"], "config", "/nonexistent.toml"),
    (["ground", "--config", "/nonexistent.toml", "runs"], "config", "/nonexistent.toml"),
]


def _run(argv, tmp_path):
    env = dict(os.environ, FLIGHTSW_GROUND_CONFIG=str(tmp_path / "none.toml"))
    return subprocess.run([sys.executable, "-m", argv[0], *argv[1:]], capture_output=True,
                          text=True, timeout=120, cwd=tmp_path, env=env)


@pytest.mark.parametrize("argv,code,words", CASES, ids=[" ".join(c[0][:2]) + f" {c[1]}"
                                                       for c in CASES])
def test_an_error_with_json_is_one_json_object_on_stdout(argv, code, words, tmp_path):
    plain = _run(argv, tmp_path)
    assert plain.returncode == 2
    assert plain.stdout == ""
    assert words in plain.stderr and "Traceback" not in plain.stderr
    as_json = _run([*argv, "--json"], tmp_path)
    assert as_json.returncode == plain.returncode
    assert as_json.stderr == ""                  # nothing said the other way too
    lines = as_json.stdout.splitlines()
    assert len(lines) == 1, as_json.stdout
    answer = json.loads(lines[0])
    assert answer["ok"] is False and answer["code"] == code
    assert words in answer["error"]
    assert answer["error"] in plain.stderr       # the same reason, said the other way
