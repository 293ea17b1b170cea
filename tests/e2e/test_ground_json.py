"""``ground --json``: every error of every command is one JSON object on stdout,
``{"ok": false, "error": ..., "code": ...}``, with the exit status the same command
has without --json, and the same reason (it was plain text on stderr: ``ground --json
abort`` with nothing running). Through real processes: the ``ground`` CLI, a ground
daemon and a platform daemon on loopback (hil.bench.station).

And ``ground --json releases`` gives each release's selftest report as an object (it
was the report's text, a JSON string inside the JSON)."""

from __future__ import annotations

import hashlib
import io
import json
import subprocess
import sys
import zipfile

import pytest

from hil.bench.station import Station

pytestmark = pytest.mark.slow


def ground(config, *args):
    p = subprocess.run([sys.executable, "-m", "ground", "--config", str(config), *args],
                       capture_output=True, text=True, timeout=120)
    return p.returncode, p.stdout, p.stderr


def both_ways(config, *args, after=False) -> tuple[int, dict, str]:
    """The command without --json, and with it (before the command, or ``after`` it):
    the same exit status, the JSON error one object on stdout and nothing on stderr.
    Returns (exit status, the JSON error, the plain stderr)."""
    code, out, err = ground(config, *args)
    jargs = [*args, "--json"] if after else ["--json", *args]
    jcode, jout, jerr = ground(config, *jargs)
    assert jcode == code != 0, (code, jcode, err, jout, jerr)
    assert jerr == "", jerr
    assert out == "", out
    assert jout.endswith("\n") and jout.count("\n") == 1, jout     # one object, one line
    obj = json.loads(jout)
    assert set(obj) == {"ok", "error", "code"} and obj["ok"] is False, obj
    assert isinstance(obj["code"], str) and obj["code"], obj
    return jcode, obj, err


def same_reason(obj: dict, err: str) -> None:
    assert err == f"ground: {obj['error']}\n", (obj, err)


# -- without a ground daemon ------------------------------------------------------------

def test_no_daemon_bad_configuration_and_files(tmp_path):
    cfg = tmp_path / "ground.toml"
    cfg.write_text(f'[ground]\nsocket = "{tmp_path}/absent.sock"\nruns_dir = "{tmp_path}"\n')
    for args in (["platforms"], ["abort", "red"], ["runs"], ["logs", "fetch", "r1"]):
        code, obj, err = both_ways(cfg, *args)
        assert code == 1 and obj["code"] == "no_daemon", obj
        assert obj["error"].startswith("the ground daemon is not running (")
        same_reason(obj, err)
    code, obj, err = both_ways(cfg, "runs", after=True)
    assert code == 1 and obj["code"] == "no_daemon"

    bad = tmp_path / "bad.toml"
    bad.write_text('[ground]\nsocket = "/tmp/x.sock"\ncolour = "red"\n')
    code, obj, err = both_ways(bad, "platforms")
    assert code == 2 and obj["code"] == "config" and "colour" in obj["error"]
    same_reason(obj, err)
    code, obj, err = both_ways(tmp_path / "missing.toml", "abort", "red")
    assert code == 2 and obj["code"] == "config" and "missing.toml" in obj["error"]

    key = tmp_path / "k.key"
    assert ground(cfg, "keygen", "--out", str(key))[0] == 0
    code, obj, err = both_ways(cfg, "keygen", "--out", str(key))
    assert code == 1 and obj == {"ok": False, "error": f"{key}: exists already",
                                 "code": "exists"}
    code, obj, err = both_ways(cfg, "keygen", "--out", str(tmp_path / "no" / "k.key"))
    assert code == 1 and obj["code"] == "os_error"
    assert obj["error"] == f"{tmp_path / 'no' / 'k.key'}: No such file or directory"
    same_reason(obj, err)


def test_usage_errors_with_json_are_json(tmp_path):
    cfg = tmp_path / "ground.toml"
    cfg.write_text(f'[ground]\nsocket = "{tmp_path}/absent.sock"\n')
    code, obj, err = both_ways(cfg, "run", "red")              # no --controller
    assert code == 2 and obj["code"] == "usage"
    assert obj["error"] == "the following arguments are required: --controller"
    assert err.startswith("usage: ground run ") and err.endswith(     # argparse's words
        f"\nground run: error: {obj['error']}\n")
    code, obj, err = both_ways(cfg, "run", "red", "--controller", "lqr", after=True)
    assert code == 2 and obj["code"] == "usage" and "'lqr'" in obj["error"]
    code, obj, err = both_ways(cfg, "frobnicate")
    assert code == 2 and obj["code"] == "usage" and "'frobnicate'" in obj["error"]
    code, obj, err = both_ways(cfg, "watch", "red", "--interval", "often", after=True)
    assert code == 2 and obj["code"] == "usage" and "'often'" in obj["error"]
    # a "--json" after "--" is an argument, not the flag: plain usage error
    p = subprocess.run([sys.executable, "-m", "ground", "--config", str(cfg), "status",
                        "--", "--json", "x"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and p.stdout == "" and "unrecognized arguments" in p.stderr


# -- against a ground daemon and a platform daemon --------------------------------------

@pytest.fixture(scope="module")
def station(tmp_path_factory):
    s = Station(tmp_path_factory.mktemp("json"))
    for p in s.platforms.values():     # a stand-in release, judged by its selftest alone
        p.daemon_cfg.write_text(p.daemon_cfg.read_text() + "qualify = false\n")
    try:
        s.start()                   # (a start that fails half-way stops what it started)
        yield s
    finally:
        s.stop()


REPORT = {"ok": True, "checks": {"imports": {"ok": True, "detail": "14 modules"},
                                 "flight": {"ok": True, "detail": "closes in"}},
          "wall_s": 0.01}


def stub_wheel(tmp_path):
    """A stand-in release whose selftest prints a report as flightsw selftest does
    (indented JSON) and passes."""
    name = "flightsw-9.7-py3-none-any.whl"
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("flightsw/__init__.py", "__version__ = '9.7'\n")
        z.writestr("flightsw/__main__.py",
                   f"import json\nprint(json.dumps({REPORT!r}, indent=2))\n")
        z.writestr("flightsw-9.7.dist-info/WHEEL",
                   "Wheel-Version: 1.0\nRoot-Is-Purelib: true\n")
    path = tmp_path / name
    path.write_bytes(buf.getvalue())
    return path


def test_refusals_of_the_daemon_and_the_platform(station):
    c = station.config
    code, obj, err = both_ways(c, "abort", "red")
    assert code == 1 and obj == {"ok": False, "error": "no run in progress", "code": "no_run"}
    same_reason(obj, err)
    code, obj, err = both_ways(c, "abort", "red", after=True)
    assert obj["code"] == "no_run"
    code, obj, err = both_ways(c, "status", "blue")
    assert code == 1 and obj["code"] == "unknown_platform"
    assert obj["error"] == "platform: expected one of red, got 'blue'"
    same_reason(obj, err)
    code, obj, err = both_ways(c, "logs", "fetch", "no-such-run")
    assert code == 1 and obj["code"] == "unknown_run" and "'no-such-run'" in obj["error"]
    code, obj, err = both_ways(c, "rollback", "red")
    assert code == 1 and obj["code"] and obj["error"]
    same_reason(obj, err)
    code, obj, err = both_ways(c, "run", "red", "--controller", "pd", "--duration", "-1")
    assert code == 2 and obj["code"] == "config" and "--duration" in obj["error"]
    code, obj, err = both_ways(c, "deploy", "red", str(station.dir / "nothing.whl"))
    assert code == 2 and obj["code"] == "config" and "nothing.whl" in obj["error"]
    bad = station.dir / "bad-flight.toml"
    bad.write_text(station.platforms["red"].flight_cfg.read_text()
                   .replace("mass_kg = 17.24", "mass_kg = -1.0", 1))
    code, obj, err = both_ways(c, "run", "red", "--controller", "pd", "--flight-config",
                               str(bad))
    assert code == 1 and obj["code"] == "config" and "mass_kg" in obj["error"]
    same_reason(obj, err)
    code, obj, err = both_ways(c, "report", "no-such-run")
    assert "no-such-run" in obj["error"]
    # nothing of that reached the platform
    s = json.loads(ground(c, "--json", "status", "red")[1])
    assert s["state"] == "idle" and s["run"] is None


def test_releases_give_the_selftest_report_as_an_object(station, tmp_path):
    wheel = stub_wheel(tmp_path)
    code, out, err = ground(station.config, "--json", "deploy", "red", str(wheel))
    assert code == 0, err
    d = json.loads(out)
    sha = hashlib.sha256(wheel.read_bytes()).hexdigest()
    assert d["release"] == f"9.7-{sha[:12]}" and d["selftest"]["report"] == REPORT
    code, out, err = ground(station.config, "releases", "red", "--json")
    assert code == 0, err
    rel = json.loads(out)["releases"]
    assert [r["id"] for r in rel] == [d["release"]]
    t = rel[0]["selftest"]
    assert t["ok"] is True and t["report"] == REPORT          # an object, not its text
    assert t["detail"] == "passed: imports, flight"
    code, out, _ = ground(station.config, "releases", "red")
    assert code == 0 and f"* {d['release']}" in out and "selftest passed" in out


def test_a_platform_that_is_down_is_json_too(station):
    """Last: it stops the platform daemon."""
    p = station.platforms["red"]
    p.proc.terminate()
    p.proc.wait(10)
    code, obj, err = both_ways(station.config, "status", "red")
    assert code == 1 and obj["code"] == "unreachable"
    # (the reason in the parentheses may differ between the two calls: the link's
    # end, then the refused reconnections)
    assert obj["error"].startswith("red is not reachable (")
    assert err.startswith("ground: red is not reachable (") and err.count("\n") == 1
