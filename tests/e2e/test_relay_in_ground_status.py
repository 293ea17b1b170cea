"""The relay's per-platform counters in ``ground platforms`` and ``ground status``
(text and --json), read by the ground daemon from the relay's status file: a real
platform daemon and a real ground daemon on loopback, the status file written by the
relay's own writer (ground.relay.status.write_status) from a Relay's status."""

from __future__ import annotations

import json
import socket
import time

from hil.bench.station import Station

from ground.config import load_ground_config
from ground.relay import Body, Frame
from ground.relay.relay import Relay
from ground.relay.status import write_status


def test_ground_platforms_and_status_show_the_relay(tmp_path):
    st = Station(tmp_path, clock="monotonic", overrides={"pose.start_timeout_s": 0.5})
    status_file = tmp_path / "relay.json"
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    text = st.config.read_text().replace(
        'config = ', f'pose_port = {sink.getsockname()[1]}\nconfig = ', 1)
    st.config.write_text(text + f'\n[relay]\nstatus_file = "{status_file}"\n'
                         f'time = "source"\n')
    out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    relay = Relay(load_ground_config(st.config), {"red": None}, out)
    for k in range(7):                    # 5 poses, 1 lost, 1 untracked
        bodies = [] if k == 3 else [Body("red", k != 5, None, None, (0.1, 0.2, 0.3))]
        relay.handle(Frame(time.time(), time.perf_counter_ns(), float(k), k, bodies, None))
    write_status(status_file, relay.status("running", None, "natnet"))
    try:
        st.start()
        # no status file (no relay ever ran): no relay entry, no relay line
        status_file.rename(tmp_path / "relay.saved")
        _, o, _ = st.ground("--json", "platforms")
        assert json.loads(o)[0]["relay"] is None
        _, o, _ = st.ground("platforms")
        assert "relay" not in o
        (tmp_path / "relay.saved").rename(status_file)
        _, o, _ = st.ground("--json", "platforms")
        r = json.loads(o)[0]["relay"]
        assert (r["poses_out"], r["untracked_out"], r["lost"], r["send_errors"]) == (5, 2, 1, 0)
        assert r["state"] == "running" and r["latency_us"]["n"] == 7
        _, o, _ = st.ground("platforms")
        assert "relay running: 5 poses, 2 untracked (1 lost), 0 send errors" in o, o
        _, o, _ = st.ground("--json", "status", "red")
        assert json.loads(o)["relay"]["poses_out"] == 5
        _, o, _ = st.ground("status", "red")
        assert "\n  relay running: 5 poses, 2 untracked (1 lost)" in o, o
    finally:
        st.stop()
        sink.close()
        out.close()
