"""The `ground` CLI as a user meets it: exit codes, one-line reasons, --json, watch,
keygen, and what it says when the daemon or a platform is not there."""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys

import pytest

from hil.bench.station import Station, wait_for

pytestmark = pytest.mark.slow


def ground(config, *args):
    p = subprocess.run([sys.executable, "-m", "ground", "--config", str(config), *args],
                       capture_output=True, text=True, timeout=120)
    return p.returncode, p.stdout, p.stderr


@pytest.fixture(scope="module")
def station(tmp_path_factory):
    s = Station(tmp_path_factory.mktemp("cli")).start()
    yield s
    s.stop()


def one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("ground: ")
    return lines[0]


def test_keygen(tmp_path):
    code, out, err = ground(tmp_path / "none.toml", "keygen")
    assert code == 0 and len(out.strip()) == 64 and bytes.fromhex(out.strip())
    assert ground(tmp_path / "none.toml", "keygen")[1] != out
    k = tmp_path / "red.key"
    code, out, err = ground(tmp_path / "none.toml", "keygen", "--out", str(k))
    assert code == 0 and out == "" and stat.S_IMODE(os.stat(k).st_mode) == 0o600
    assert len(bytes.fromhex(k.read_text().strip())) == 32
    first = k.read_text()
    code, out, err = ground(tmp_path / "none.toml", "keygen", "--out", str(k))
    assert code == 1 and "exists already" in one_line(err) and k.read_text() == first


def test_no_daemon(tmp_path):
    cfg = tmp_path / "ground.toml"
    cfg.write_text(f'[ground]\nsocket = "{tmp_path}/absent.sock"\nruns_dir = "{tmp_path}"\n')
    code, out, err = ground(cfg, "platforms")
    assert code == 1 and "the ground daemon is not running" in one_line(err)


def test_configuration_errors_name_the_key(tmp_path):
    cfg = tmp_path / "ground.toml"
    cfg.write_text('[ground]\nsocket = "/tmp/x.sock"\nruns_dir = "/tmp"\ncolour = "red"\n')
    code, _, err = ground(cfg, "platforms")
    assert code == 2 and "colour" in one_line(err)
    cfg.write_text('[ground]\nsocket = "/tmp/x.sock"\nruns_dir = "/tmp"\n'
                   'telemetry_port = 70000\n')
    code, _, err = ground(cfg, "platforms")
    assert code == 2 and "telemetry_port" in one_line(err) and "70000" in err
    cfg.write_text(f'[ground]\nsocket = "/tmp/{"s" * 120}.sock"\n')
    code, _, err = ground(cfg, "platforms")
    assert code == 2 and "ground.socket: expected a path of at most 107 bytes" in one_line(err)
    code, _, err = ground(tmp_path / "missing.toml", "platforms")
    assert code == 2 and "missing.toml" in one_line(err)


def test_usage_and_refusals(station):
    c = station.config
    code, out, _ = ground(c, "platforms")
    assert code == 0 and out.split()[:3] == ["red", "127.0.0.1:%d" % station.platforms["red"].port,
                                              "connected"]
    code, out, _ = ground(c, "--json", "platforms")
    assert json.loads(out)[0]["connected"] is True
    # GROUND-4: datagrams on the telemetry port that are not live frames, or of no run:
    # counted (and, with a run in progress, never routed to it: the test after the next)
    import socket

    from flightsw.wire import LiveFrame

    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    before = station.call("platforms")["telemetry"]
    for junk in (b"", b"\x85garbage", bytes(149)):
        tx.sendto(junk, ("127.0.0.1", station.telemetry_port))
    stray = LiveFrame(8, token=12345)             # a valid frame of a run we never started
    stray.stamp()
    tx.sendto(bytes(stray.buffer), ("127.0.0.1", station.telemetry_port))
    after = wait_for(lambda: (t := station.call("platforms")["telemetry"])["malformed"]
                     == before["malformed"] + 3 and t["unknown_run"] == before["unknown_run"] + 1
                     and t, timeout=10, what="the datagrams counted")
    assert after["port"] == station.telemetry_port
    tx.close()
    out = ground(c, "platforms")[1]
    assert f"{after['malformed']} malformed datagrams" in out
    code, _, err = ground(c, "status", "blue")
    assert code == 1 and "platform: expected one of red, got 'blue'" in one_line(err)
    code, _, err = ground(c, "abort", "red")
    assert code == 1 and "no run in progress" in one_line(err)
    code, _, err = ground(c, "rollback", "red")
    assert code == 1 and one_line(err)
    code, _, err = ground(c, "logs", "fetch", "no-such-run")
    assert code == 1 and "no-such-run" in one_line(err)
    code, _, err = ground(c, "run", "red", "--controller", "pd", "--duration", "-1")
    assert code == 2 and "--duration" in one_line(err)
    code, _, err = ground(c, "deploy", "red", str(station.dir / "nothing.whl"))
    assert code == 2 and "nothing.whl" in one_line(err)
    bad = station.dir / "bad-flight.toml"
    bad.write_text(station.platforms["red"].flight_cfg.read_text()
                   .replace("mass_kg = 17.24", "mass_kg = -1.0", 1))
    code, _, err = ground(c, "run", "red", "--controller", "pd", "--flight-config", str(bad))
    assert code == 1 and "mass_kg" in one_line(err)
    code, _, err = ground(c, "report", "no-such-run")
    assert code in (1, 2) and "no-such-run" in one_line(err)
    code, out, _ = ground(c, "watch", "red", "--once")
    assert code == 0 and out.strip() == "no live telemetry yet"
    # nothing of that reached the platform's state
    s = json.loads(ground(c, "--json", "status", "red")[1])
    assert s["state"] == "idle" and s["run"] is None
    assert json.loads(ground(c, "--json", "runs")[1]) == []   # refused before it was one


def test_watch_during_a_run(station):
    c = station.config
    # 30 s: the lockstep run takes about 5 s of wall time, well past the CLI calls
    # below, one of which must find it still in progress (8 s took 1.3 s, a race lost)
    serve = station.platforms["red"].serve("nominal", 30.0)
    code, out, _ = ground(c, "--json", "run", "red", "--controller", "sac", "--duration", "30")
    assert code == 0
    run = json.loads(out)["run"]

    def running():
        code, out, _ = ground(c, "watch", "red", "--once")
        return out if code == 0 and " running " in out else None
    line = wait_for(running, timeout=60, what="a live frame of the running run")
    assert line.startswith(run) and " err " in line and "valves [" in line
    r = json.loads(ground(c, "--json", "watch", "red", "--once")[1])
    assert r["run"] == run and len(r["frame"]["valves"]) == 8
    assert r["frame"]["state"] in (2, 3)
    code, _, err = ground(c, "run", "red", "--controller", "pd")
    assert code == 1 and "in progress" in one_line(err)
    refused = [m for m in json.loads(ground(c, "--json", "runs")[1]) if m["run"] != run]
    assert [m["state"] for m in refused] == ["refused"] and "in progress" in refused[0]["error"]
    meta = wait_for(lambda: (m := json.loads((station.runs / run / "run.json").read_text()))
                    ["state"] == "collected" and m, timeout=120, what="collection")
    assert meta["exit"] == 0
    serve.communicate(timeout=30)
    code, out, _ = ground(c, "report", run)
    assert code == 0 and "first 15 s: max" in out
    code, out, _ = ground(c, "logs", "list", "red")
    assert code == 0 and run in out


def test_stray_and_malformed_datagrams_during_a_run_are_counted_never_routed(station):
    """GROUND-4 with a run in progress, its frames arriving: three datagrams that are
    not live frames and a valid frame of another token are counted, each once and
    apart, and the run's live.bin holds its own frames only, as many as it counted."""
    import socket

    from flightsw.wire import LiveFrame, decode_live

    c = station.config
    serve = station.platforms["red"].serve("nominal", 8.0)
    code, out, _ = ground(c, "--json", "run", "red", "--controller", "pd", "--duration", "8")
    assert code == 0
    run = json.loads(out)["run"]
    folder = station.runs / run
    wait_for(lambda: (folder / "live.bin").exists(), timeout=60,
             what="the run's first live frame routed")
    token = json.loads((folder / "run.json").read_text())["token"]
    before = station.call("platforms")["telemetry"]
    stray = LiveFrame(8, token=(token + 1) % 2 ** 32)
    stray.stamp()
    sent = [b"", b"\x85garbage", bytes(149), bytes(stray.buffer)]
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for d in sent:
        tx.sendto(d, ("127.0.0.1", station.telemetry_port))
    tx.close()
    wait_for(lambda: (t := station.call("platforms")["telemetry"])["malformed"]
             == before["malformed"] + 3 and t["unknown_run"] == before["unknown_run"] + 1,
             timeout=10, what="the datagrams counted")
    meta = wait_for(lambda: (m := json.loads((folder / "run.json").read_text()))
                    ["state"] == "collected" and m, timeout=120, what="collection")
    assert meta["exit"] == 0 and meta["token"] == token
    serve.communicate(timeout=30)
    live = (folder / "live.bin").read_bytes()
    frames, off = [], 0
    while off < len(live):
        n = int.from_bytes(live[off:off + 2], "big")
        frames.append(live[off + 2:off + 2 + n])
        off += 2 + n
    assert off == len(live) and len(frames) == meta["live"]["frames"] > 100
    assert not set(sent) & set(frames)
    assert {decode_live(f)["r"] for f in frames} == {token}
    after = station.call("platforms")["telemetry"]
    assert after["malformed"] == before["malformed"] + 3


def test_a_platform_that_is_down(station):
    p = station.platforms["red"]
    p.proc.terminate()
    p.proc.wait(10)
    try:
        code, _, err = ground(station.config, "status", "red")
        assert code == 1 and one_line(err).startswith("ground: red is not reachable (")
        code, out, _ = ground(station.config, "platforms")
        assert code == 0 and "disconnected since " in out
    finally:
        p.start()
        wait_for(lambda: json.loads(ground(station.config, "--json", "platforms")[1])[0]
                 ["connected"], timeout=30, what="the link back")


def test_the_ground_daemon_notifies_systemd(tmp_path):
    """Type=notify: READY once serving, WATCHDOG from its event loop, STOPPING at SIGTERM."""
    import signal
    import socket

    from hil.bench.station import free_port

    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(tmp_path / "notify"))
    sock.settimeout(10)
    cfg = tmp_path / "ground.toml"
    cfg.write_text(f'[ground]\nsocket = "{tmp_path}/g.sock"\nruns_dir = "{tmp_path}/runs"\n'
                   f"telemetry_port = {free_port()}\n")
    env = dict(os.environ, NOTIFY_SOCKET=str(tmp_path / "notify"), WATCHDOG_USEC="200000")
    p = subprocess.Popen([sys.executable, "-m", "ground", "--config", str(cfg), "daemon"],
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    try:
        got = [sock.recv(4096).decode()]
        assert got[0] == "READY=1" and (tmp_path / "g.sock").is_socket()
        while got.count("WATCHDOG=1") < 3:
            got.append(sock.recv(4096).decode())
        p.send_signal(signal.SIGTERM)
        while "STOPPING=1" not in got:
            got.append(sock.recv(4096).decode())
        assert p.wait(10) == 0
    finally:
        if p.poll() is None:
            p.kill()
        sock.close()
