"""``flightsw install-service`` and ``ground install-service`` (flightsw.service.install,
ground/install.py), on scratch roots: the real useradd/groupadd/usermod with
``--prefix ROOT`` (they need root: those tests skip without it), the real
systemd-analyze where installed, the CLI as a process.

The checked-in systemd/*.service are the templates rendered for /opt/flightsw/venv:
checked here against what ``install-service --dry-run`` prints, and against what it
writes into an image root holding a venv at /opt/flightsw/venv, so they cannot drift."""

from __future__ import annotations

import os
import re
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[3]
ROOT_ONLY = pytest.mark.skipif(os.geteuid() != 0 or shutil.which("useradd") is None,
                               reason="useradd --prefix and chown need root")
ANALYZE = shutil.which("systemd-analyze")


def cli(prog: str, *args: str, check_rc: int | None = 0) -> subprocess.CompletedProcess:
    p = subprocess.run([sys.executable, "-m", prog, "install-service", *args],
                       capture_output=True, text=True, timeout=120)
    if check_rc is not None:
        assert p.returncode == check_rc, (p.stdout, p.stderr)
    return p


def make_root(path: Path) -> Path:
    """A scratch root with the files useradd edits: root, and dialout (gpio missing)."""
    etc = path / "etc"
    etc.mkdir(parents=True)
    (etc / "passwd").write_text("root:x:0:0:root:/root:/bin/sh\n")
    (etc / "group").write_text("root:x:0:\ndialout:x:20:\n")
    (etc / "shadow").write_text("root:*:19000:0:99999:7:::\n")
    (etc / "gshadow").write_text("root:*::\ndialout:*::\n")
    for f in ("shadow", "gshadow"):
        os.chmod(etc / f, 0o600)
    return path


def snapshot(root: Path) -> dict:
    out = {}
    for p in sorted(root.rglob("*")):
        st = p.lstat()
        out[str(p.relative_to(root))] = (stat.filemode(st.st_mode), st.st_uid, st.st_gid,
                                         p.read_bytes() if p.is_file() else None)
    return out


def heredoc(out: str, path: str) -> str:
    """The unit text a --dry-run prints for ``path``."""
    m = re.search(rf"^cat > {re.escape(path)} <<'UNIT'\n(.*?)\nUNIT$", out, re.S | re.M)
    assert m, out
    return m.group(1) + "\n"


def passwd(root: Path) -> dict[str, list[str]]:
    return {r.split(":")[0]: r.split(":") for r in (root / "etc/passwd").read_text().splitlines()}


def group(root: Path) -> dict[str, list[str]]:
    return {r.split(":")[0]: r.split(":") for r in (root / "etc/group").read_text().splitlines()}


@pytest.mark.parametrize("prog, unit", [("flightsw", "flightsw.service"),
                                        ("ground", "ground.service")])
def test_the_checked_in_units_are_what_install_service_renders(prog, unit):
    p = cli(prog, "--dry-run", "--prefix", "/opt/flightsw/venv")
    assert heredoc(p.stdout, f"/etc/systemd/system/{unit}") == \
        (REPO / "systemd" / unit).read_text()
    # and the template is the package's data (in the wheel: tests/test_packaging.py)
    assert "@PREFIX@" in (REPO / "flightsw" / "data" / "systemd" / unit).read_text()


def test_dry_run_prints_every_action_and_changes_nothing(tmp_path):
    root = make_root(tmp_path / "root")
    before = snapshot(root)
    p = cli("flightsw", "--dry-run", "--root", str(root))
    assert snapshot(root) == before
    lines = p.stdout.splitlines()
    assert lines[0].startswith("# flightsw install-service --dry-run: nothing is changed")
    # the group the unit names that the root lacks, the user in both groups, the
    # folders, the unit and its check, each as the command that does it
    assert lines[1:5] == [
        f"groupadd --system --prefix {root} gpio",
        f"useradd --system --user-group --home-dir /var/lib/flightsw --no-create-home "
        f"--shell /usr/sbin/nologin --groups gpio,dialout --prefix {root} flightsw",
        f"install -d -m 0750 -o flightsw -g flightsw {root}/var/lib/flightsw",
        f"install -d -m 0755 {root}/etc/flightsw",
    ]
    unit = f"{root}/etc/systemd/system/flightsw.service"
    text = heredoc(p.stdout, unit)
    assert f"ExecStart={sys.prefix}/bin/flightsw daemon --config /etc/flightsw/daemon.toml\n" \
        in text
    assert f"ExecStopPost={sys.prefix}/bin/flightsw valves-off" in text
    assert f"chmod 0644 {unit}" in lines
    if ANALYZE:
        assert f"{ANALYZE} verify {unit}" in lines
    assert not [ln for ln in lines if ln.startswith("systemctl")]     # not under --root
    assert "systemctl not run" in p.stderr


@ROOT_ONLY
def test_install_on_a_scratch_root(tmp_path):
    root = make_root(tmp_path / "root")
    p = cli("flightsw", "--root", str(root))
    unit = root / "etc/systemd/system/flightsw.service"
    text = unit.read_text()
    assert stat.S_IMODE(unit.stat().st_mode) == 0o644
    assert f"ExecStart={sys.prefix}/bin/flightsw daemon --config /etc/flightsw/daemon.toml\n" \
        in text
    assert "User=flightsw\nGroup=flightsw\nSupplementaryGroups=gpio dialout\n" in text
    # the user: a system user with its own group, home the state folder, no login, in
    # the unit's groups (gpio made, dialout there already)
    u = passwd(root)["flightsw"]
    uid, gid = int(u[2]), int(u[3])
    assert uid < 1000 and u[5:] == ["/var/lib/flightsw", "/usr/sbin/nologin"]
    g = group(root)
    assert int(g["flightsw"][2]) == gid
    assert "flightsw" in g["gpio"][3].split(",") and "flightsw" in g["dialout"][3].split(",")
    state = root / "var/lib/flightsw"
    assert stat.S_IMODE(state.stat().st_mode) == 0o750
    assert (state.stat().st_uid, state.stat().st_gid) == (uid, gid)
    conf = root / "etc/flightsw"
    assert stat.S_IMODE(conf.stat().st_mode) == 0o755 and conf.stat().st_uid == 0
    assert f"# wrote {unit} ({len(text.encode())} bytes)" in p.stdout.splitlines()
    if ANALYZE:                                     # what was written is a valid unit
        v = subprocess.run([ANALYZE, "verify", str(unit)], capture_output=True, text=True)
        assert v.returncode == 0 and not v.stderr.strip(), v.stderr

    # again: nothing to do, nothing changed
    before = snapshot(root)
    again = cli("flightsw", "--root", str(root))
    assert snapshot(root) == before
    assert f"# {unit}: already this unit, left as it is" in again.stdout
    assert not [ln for ln in again.stdout.splitlines()
                if ln.startswith(("useradd", "groupadd", "usermod", "install"))]

    # the ground's on the same root: its own user, no supplementary groups
    cli("ground", "--root", str(root), "--config", "/etc/flightsw/station.toml")
    gtext = (root / "etc/systemd/system/ground.service").read_text()
    assert f"ExecStart={sys.prefix}/bin/ground --config /etc/flightsw/station.toml daemon\n" \
        in gtext
    assert passwd(root)["flightsw-ground"][5] == "/var/lib/flightsw-ground"
    assert (root / "var/lib/flightsw-ground").stat().st_uid == \
        int(passwd(root)["flightsw-ground"][2])


@ROOT_ONLY
def test_an_existing_user_gets_the_groups_it_lacks(tmp_path):
    root = make_root(tmp_path / "root")
    with open(root / "etc/passwd", "a") as f:
        f.write("pilot:x:990:990::/home/pilot:/bin/sh\n")
    with open(root / "etc/group", "a") as f:
        f.write("pilot:x:990:\ngpio:x:997:\n")
    p = cli("flightsw", "--root", str(root), "--user", "pilot")
    assert f"usermod --append --groups gpio,dialout --prefix {root} pilot" in p.stdout
    assert not [ln for ln in p.stdout.splitlines() if ln.startswith(("useradd", "groupadd"))]
    g = group(root)
    assert g["gpio"][3] == "pilot" and g["dialout"][3] == "pilot"
    assert "User=pilot\nGroup=pilot\n" in (root / "etc/systemd/system/flightsw.service").read_text()


@ROOT_ONLY
def test_an_image_root_with_the_default_venv_gets_the_checked_in_unit(tmp_path):
    """A venv inside the root is named as seen from inside it; the unit is verified
    naming it as it is here, where its commands exist."""
    root = make_root(tmp_path / "root")
    venv = root / "opt/flightsw/venv"
    (venv / "bin").mkdir(parents=True)
    for tool in ("flightsw", "ground"):
        (venv / "bin" / tool).write_text("#!/bin/sh\nexit 0\n")
        os.chmod(venv / "bin" / tool, 0o755)
    for prog, unit in (("flightsw", "flightsw.service"), ("ground", "ground.service")):
        cli(prog, "--root", str(root), "--prefix", str(venv))
        assert (root / "etc/systemd/system" / unit).read_text() == \
            (REPO / "systemd" / unit).read_text()


def _refused(capsys, monkeypatch, *args, euid=0, prog="flightsw") -> str:
    if prog == "flightsw":
        from flightsw.cli import main
    else:
        from ground.cli import main
    monkeypatch.setattr(os, "geteuid", lambda: euid)
    assert main(["install-service", *args]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    return err


def test_refusals_are_one_line_exit_2_and_change_nothing(tmp_path, capsys, monkeypatch):
    root = make_root(tmp_path / "root")
    unit = root / "etc/systemd/system/flightsw.service"
    unit.parent.mkdir(parents=True)
    unit.write_text("[Service]\nExecStart=/bin/true\n")
    before = snapshot(root)
    # not root (whatever else is wrong: that first)
    err = _refused(capsys, monkeypatch, "--root", str(root), euid=1000)
    assert err == (f"flightsw: install-service: expected to run as root (it adds a system "
                   f"user and writes {root}/etc/systemd/system), got uid 1000; --dry-run "
                   f"shows what it would do\n")
    # a unit there that is not this one: kept, and nothing else done first
    err = _refused(capsys, monkeypatch, "--root", str(root))
    assert err == (f"flightsw: {unit}: exists and differs from the unit for {sys.prefix}; "
                   f"--force replaces it\n")
    assert snapshot(root) == before
    # bad options
    assert "--user: expected a user name" in _refused(capsys, monkeypatch, "--root", str(root),
                                                      "--user", "Bad User", "--dry-run")
    assert _refused(capsys, monkeypatch, "--config", "etc/daemon.toml", "--dry-run") == (
        "flightsw: --config: expected an absolute path of letters, digits and _./+-, got "
        "'etc/daemon.toml'\n")
    err = _refused(capsys, monkeypatch, "--root", str(root), "--prefix", str(tmp_path / "novenv"))
    assert err == (f"flightsw: --prefix: expected a venv with flightsw installed, got no "
                   f"executable {tmp_path / 'novenv'}/bin/flightsw\n")
    err = _refused(capsys, monkeypatch, "--root", str(tmp_path), prog="ground")
    assert err == (f"ground: --root: expected {tmp_path}/etc/passwd (the user is added there), "
                   f"got no such file\n")
    assert snapshot(root) == before


@ROOT_ONLY
def test_force_replaces_a_unit_that_differs(tmp_path):
    root = make_root(tmp_path / "root")
    unit = root / "etc/systemd/system/flightsw.service"
    unit.parent.mkdir(parents=True)
    unit.write_text("[Service]\nExecStart=/bin/true\n")
    cli("flightsw", "--root", str(root), check_rc=2)
    cli("flightsw", "--root", str(root), "--force")
    assert f"ExecStart={sys.prefix}/bin/flightsw daemon" in unit.read_text()


@ROOT_ONLY
def test_a_unit_that_fails_verification_is_not_written(tmp_path, capsys):
    """systemd-analyze says no (here: told to by the machine passed in): exit 1, one
    line with its reason, the unit not written (the user and folders made before it
    stay: they are what any unit of this service needs)."""
    from flightsw.service import FLIGHTSW_SERVICE, InstallFailed, install_service

    root = make_root(tmp_path / "root")

    def run(argv):
        if argv[1:2] == ["verify"]:
            return subprocess.CompletedProcess(argv, 1, "", "flightsw.service: Unknown key\n")
        return subprocess.run(argv, capture_output=True, text=True)

    with pytest.raises(InstallFailed) as e:
        install_service(FLIGHTSW_SERVICE, root=root, run=run, which=lambda t: f"/usr/bin/{t}")
    assert str(e.value) == ("systemd-analyze verify flightsw.service: exit status 1: "
                            "flightsw.service: Unknown key (nothing written)")
    assert not (root / "etc/systemd/system/flightsw.service").exists()
    assert "flightsw" in passwd(root)


def test_outside_a_root_systemd_is_told_where_it_runs(tmp_path):
    """Without --root: the unit into /etc/systemd/system, then daemon-reload; enable
    only when asked. (A dry run: this machine's own /etc is not touched.)"""
    from flightsw.service import FLIGHTSW_SERVICE, install_service
    import io

    out = io.StringIO()
    acts = install_service(FLIGHTSW_SERVICE, dry_run=True, out=out, err=io.StringIO(),
                           systemd_running=True, which=lambda t: f"/usr/bin/{t}")
    assert acts[-1] == "systemctl daemon-reload"
    assert out.getvalue().endswith("# then: systemctl enable --now flightsw.service\n")
    acts = install_service(FLIGHTSW_SERVICE, dry_run=True, enable=True, out=io.StringIO(),
                           err=io.StringIO(), systemd_running=True,
                           which=lambda t: f"/usr/bin/{t}")
    assert acts[-2:] == ["systemctl daemon-reload", "systemctl enable --now flightsw.service"]
    assert "cat > /etc/systemd/system/flightsw.service <<'UNIT'" in acts[-5]
