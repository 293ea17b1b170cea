"""``flightsw install-service`` and ``ground install-service`` (flightsw.service.install,
ground/install.py), on scratch roots: the real useradd/groupadd/usermod with
``--prefix ROOT`` (they need root: those tests skip without it), the real
systemd-analyze where installed, the CLI as a process.

The checked-in systemd/*.service are the templates rendered for /opt/flightsw/venv:
checked here against what ``install-service --dry-run`` prints, and against what it
writes into an image root holding a venv at /opt/flightsw/venv, so they cannot drift.

Under ``--root`` nothing outside the root is written, made or chowned: a symlink on
the way is refused (exit 2) before anything is done, one swapped in while the install
runs stops it (exit 1), and in both cases the folder it points at stays empty; the
unit names the venv as the image sees it (a host venv outside the root is refused
without --prefix); the dry run's steps act on the image (chroot ROOT ...) and come
in the order the install does them (the unit verified before it is written)."""

from __future__ import annotations

import io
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
VENV = "/opt/flightsw/venv"                      # the venv as the image sees it


def cli(prog: str, *args: str, check_rc: int | None = 0) -> subprocess.CompletedProcess:
    p = subprocess.run([sys.executable, "-m", prog, "install-service", *args],
                       capture_output=True, text=True, timeout=120)
    if check_rc is not None:
        assert p.returncode == check_rc, (p.stdout, p.stderr)
    return p


def make_root(path: Path, venv: bool = True) -> Path:
    """A scratch root with the files useradd edits: root, and dialout (gpio missing);
    with ``venv``, a venv at /opt/flightsw/venv whose flightsw and ground exist."""
    etc = path / "etc"
    etc.mkdir(parents=True)
    (etc / "passwd").write_text("root:x:0:0:root:/root:/bin/sh\n")
    (etc / "group").write_text("root:x:0:\ndialout:x:20:\n")
    (etc / "shadow").write_text("root:*:19000:0:99999:7:::\n")
    (etc / "gshadow").write_text("root:*::\ndialout:*::\n")
    for f in ("shadow", "gshadow"):
        os.chmod(etc / f, 0o600)
    if venv:
        bin_ = path / VENV.lstrip("/") / "bin"
        bin_.mkdir(parents=True)
        for tool in ("flightsw", "ground"):
            (bin_ / tool).write_text("#!/bin/sh\nexit 0\n")
            os.chmod(bin_ / tool, 0o755)
    return path


def snapshot(root: Path) -> dict:
    out = {}
    for p in sorted(root.rglob("*")):
        st = p.lstat()
        out[str(p.relative_to(root))] = (stat.filemode(st.st_mode), st.st_uid, st.st_gid,
                                         p.read_bytes() if p.is_file() and not p.is_symlink()
                                         else None)
    return out


def heredoc(out: str, head: str) -> str:
    """The unit text a --dry-run prints after the line ``head <<'UNIT'``."""
    m = re.search(rf"^{re.escape(head)} <<'UNIT'\n(.*?)\nUNIT$", out, re.S | re.M)
    assert m, out
    return m.group(1) + "\n"


def passwd(root: Path) -> dict[str, list[str]]:
    return {r.split(":")[0]: r.split(":") for r in (root / "etc/passwd").read_text().splitlines()}


def group(root: Path) -> dict[str, list[str]]:
    return {r.split(":")[0]: r.split(":") for r in (root / "etc/group").read_text().splitlines()}


def verified_here(root: Path, unit: Path) -> None:
    """systemd-analyze verify of a written unit, its venv named as it is here."""
    if not ANALYZE:
        return
    copy = root.parent / "verify" / unit.name
    copy.parent.mkdir(exist_ok=True)
    copy.write_text(unit.read_text().replace(f"{VENV}/", f"{root}{VENV}/"))
    v = subprocess.run([ANALYZE, "verify", str(copy)], capture_output=True, text=True)
    assert v.returncode == 0 and not v.stderr.strip(), v.stderr


@pytest.mark.parametrize("prog, unit", [("flightsw", "flightsw.service"),
                                        ("ground", "ground.service")])
def test_the_checked_in_units_are_what_install_service_renders(prog, unit):
    p = cli(prog, "--dry-run", "--prefix", VENV)
    assert heredoc(p.stdout, f"cat > /etc/systemd/system/{unit}") == \
        (REPO / "systemd" / unit).read_text()
    # and the template is the package's data (in the wheel: tests/test_packaging.py)
    assert "@PREFIX@" in (REPO / "flightsw" / "data" / "systemd" / unit).read_text()


def test_dry_run_prints_every_action_on_the_image_and_changes_nothing(tmp_path):
    root = make_root(tmp_path / "root")
    before = snapshot(root)
    p = cli("flightsw", "--dry-run", "--root", str(root), "--prefix", VENV)
    assert snapshot(root) == before
    lines = p.stdout.splitlines()
    assert lines[0].startswith("# flightsw install-service --dry-run: nothing is changed")
    # the group the unit names that the root lacks, the user in both groups, the
    # folders (owned by the image's user: chroot, not this machine's users), the
    # unit's check, then the unit, each as the command that does it
    unit = "/etc/systemd/system/flightsw.service"
    want = [
        f"groupadd --system --prefix {root} gpio",
        f"useradd --system --user-group --home-dir /var/lib/flightsw --no-create-home "
        f"--shell /usr/sbin/nologin --groups gpio,dialout --prefix {root} flightsw",
        f"chroot {root} install -d -m 0750 -o flightsw -g flightsw /var/lib/flightsw",
        f"chroot {root} install -d -m 0755 /etc/flightsw",
        *([f"# {ANALYZE} verify: the unit, before it is written (a copy in a temporary "
           f"folder, naming the venv {root}{VENV})"] if ANALYZE else []),
        f"chroot {root} sh -c 'cat > {unit}' <<'UNIT'",
    ]
    assert lines[1:1 + len(want)] == want
    text = heredoc(p.stdout, f"chroot {root} sh -c 'cat > {unit}'")
    assert text == (REPO / "systemd/flightsw.service").read_text()
    assert lines[-1] == f"chroot {root} chmod 0644 {unit}"
    # no step names this machine's users or writes a path of the root from here
    assert not [ln for ln in lines if re.match(r"(install|cat|chmod|chown) ", ln)]
    assert not [ln for ln in lines if ln.startswith("systemctl")]     # not under --root
    assert "systemctl not run" in p.stderr


@ROOT_ONLY
def test_the_dry_run_says_the_steps_in_the_order_the_install_does_them(tmp_path):
    """The same root, a dry run then the install: the same steps in the same order
    (the unit verified before it is written), the dry run's heredoc and chmod where
    the install says it wrote the unit."""
    root = make_root(tmp_path / "root")
    unit = "/etc/systemd/system/flightsw.service"

    def steps(out: str) -> list[str]:
        out = re.sub(rf"^chroot {re.escape(str(root))} sh -c 'cat > {unit}' <<'UNIT'\n.*?"
                     rf"\nUNIT\nchroot {re.escape(str(root))} chmod 0644 {unit}$",
                     "WRITE", out, flags=re.S | re.M)
        out = re.sub(rf"^# wrote {re.escape(str(root))}{unit} \(\d+ bytes\)$", "WRITE", out,
                     flags=re.M)
        return [ln for ln in out.splitlines() if not ln.startswith("# flightsw install-s")]

    dry = steps(cli("flightsw", "--dry-run", "--root", str(root), "--prefix", VENV).stdout)
    real = steps(cli("flightsw", "--root", str(root), "--prefix", VENV).stdout)
    assert dry == real and len(real) == 5 + bool(ANALYZE), (dry, real)
    assert real[-1] == "WRITE"
    if ANALYZE:
        assert real[-2].startswith(f"# {ANALYZE} verify: the unit, before it is written")


@ROOT_ONLY
def test_install_on_a_scratch_root(tmp_path):
    root = make_root(tmp_path / "root")
    p = cli("flightsw", "--root", str(root), "--prefix", VENV)
    unit = root / "etc/systemd/system/flightsw.service"
    text = unit.read_text()
    assert stat.S_IMODE(unit.stat().st_mode) == 0o644
    assert f"ExecStart={VENV}/bin/flightsw daemon --config /etc/flightsw/daemon.toml\n" in text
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
    for parent in ("var", "var/lib", "etc/systemd", "etc/systemd/system"):
        st = (root / parent).stat()
        assert (stat.S_IMODE(st.st_mode), st.st_uid) == (0o755, 0), parent
    conf = root / "etc/flightsw"
    assert stat.S_IMODE(conf.stat().st_mode) == 0o755 and conf.stat().st_uid == 0
    assert f"# wrote {unit} ({len(text.encode())} bytes)" in p.stdout.splitlines()
    verified_here(root, unit)                       # what was written is a valid unit

    # again: nothing to do, nothing changed
    before = snapshot(root)
    again = cli("flightsw", "--root", str(root), "--prefix", VENV)
    assert snapshot(root) == before
    assert f"# {unit}: already this unit, left as it is" in again.stdout
    assert not [ln for ln in again.stdout.splitlines()
                if ln.startswith(("useradd", "groupadd", "usermod", "chroot"))]

    # the ground's on the same root: its own user, no supplementary groups
    cli("ground", "--root", str(root), "--prefix", VENV, "--config",
        "/etc/flightsw/station.toml")
    gtext = (root / "etc/systemd/system/ground.service").read_text()
    assert f"ExecStart={VENV}/bin/ground --config /etc/flightsw/station.toml daemon\n" in gtext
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
    p = cli("flightsw", "--root", str(root), "--user", "pilot", "--prefix", VENV)
    assert f"usermod --append --groups gpio,dialout --prefix {root} pilot" in p.stdout
    assert not [ln for ln in p.stdout.splitlines() if ln.startswith(("useradd", "groupadd"))]
    g = group(root)
    assert g["gpio"][3] == "pilot" and g["dialout"][3] == "pilot"
    assert "User=pilot\nGroup=pilot\n" in (root / "etc/systemd/system/flightsw.service").read_text()
    # the state folder owned by the image's pilot (990), whoever 990 is here
    st = (root / "var/lib/flightsw").stat()
    assert (st.st_uid, st.st_gid) == (990, 990)


@ROOT_ONLY
def test_an_image_root_with_the_default_venv_gets_the_checked_in_unit(tmp_path):
    """A venv inside the root is named as seen from inside it, whether --prefix gives
    its path here or the image's; the unit is verified naming it as it is here,
    where its commands exist."""
    root = make_root(tmp_path / "root")
    for prog, unit, prefix in (("flightsw", "flightsw.service", f"{root}{VENV}"),
                               ("ground", "ground.service", VENV)):
        cli(prog, "--root", str(root), "--prefix", prefix)
        assert (root / "etc/systemd/system" / unit).read_text() == \
            (REPO / "systemd" / unit).read_text()


def test_without_prefix_the_running_venv_must_be_inside_the_root(tmp_path, monkeypatch):
    """This venv is not in the image: refused (the unit would name a path the image
    does not have); a venv inside the root is named as the image sees it."""
    root = make_root(tmp_path / "root")
    before = snapshot(root)
    for prog in ("flightsw", "ground"):
        for dry in ((), ("--dry-run",)):
            p = cli(prog, "--root", str(root), *dry, check_rc=2)
            assert p.stdout == "" and p.stderr == (
                f"{prog}: --root: this venv ({sys.prefix}) is not inside {root}, and the "
                f"image's unit cannot run it; --prefix VENV: the venv as seen inside the "
                f"image (e.g. /opt/flightsw/venv)\n")
    assert snapshot(root) == before

    from flightsw.service import FLIGHTSW_SERVICE, install_service

    monkeypatch.setattr(sys, "prefix", f"{root}{VENV}")    # run from the image's venv
    out = io.StringIO()
    install_service(FLIGHTSW_SERVICE, root=root, dry_run=True, out=out, err=io.StringIO())
    assert f"ExecStart={VENV}/bin/flightsw daemon " in out.getvalue()
    assert snapshot(root) == before


# the symlinks an image may hold that lead out of it, each on the way to something
# install-service writes, makes, chowns or has useradd edit
LINKS = ["etc/systemd/system", "etc/systemd", "var", "var/lib", "var/lib/flightsw",
         "etc/flightsw", "etc/shadow", "etc/systemd/system/flightsw.service"]


@pytest.mark.parametrize("link", LINKS)
def test_a_symlink_in_the_root_is_refused_and_nothing_is_written_outside(tmp_path, link):
    root = make_root(tmp_path / "root")
    victim = tmp_path / "victim"
    victim.mkdir()
    where = root / link
    where.parent.mkdir(parents=True, exist_ok=True)
    if link == "etc/shadow":
        where.unlink()
    where.symlink_to(victim)
    before = snapshot(root)
    for args in ((), ("--dry-run",)):            # the venv's path here: as before
        p = cli("flightsw", "--root", str(root), "--prefix", f"{root}{VENV}", *args,
                check_rc=None)
        assert list(victim.iterdir()) == []
        assert p.returncode == 2 and p.stdout == "" and p.stderr == (
            f"flightsw: --root: expected no symlink on the way to what it writes, got "
            f"{where} -> {victim} (followed from here it could lead outside {root})\n")
    assert list(victim.iterdir()) == []
    assert snapshot(root) == before


@ROOT_ONLY
@pytest.mark.parametrize("prog", ["flightsw", "ground"])
def test_the_review_repro_writes_nothing_outside(tmp_path, prog):
    """The review's case: R/etc/systemd/system and R/var both lead to a victim
    folder: refused, as root, and the victim stays empty."""
    root = make_root(tmp_path / "R")
    victim = tmp_path / "victim"
    victim.mkdir()
    (root / "etc/systemd").mkdir()
    (root / "etc/systemd/system").symlink_to(victim)
    (root / "var").symlink_to(victim)
    p = cli(prog, "--root", str(root), "--prefix", f"{root}{VENV}", check_rc=None)
    assert list(victim.iterdir()) == []
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "symlink" in p.stderr, p.stderr


@pytest.mark.parametrize("swap, step", [("var", "state folder"),
                                        ("etc/systemd", "unit")])
def test_a_symlink_swapped_in_during_the_install_is_not_followed(tmp_path, swap, step):
    """Past the checks, while the user is being added, a folder on the way is
    replaced by a symlink to a victim folder: the install stops there (InstallFailed,
    exit status 1), nothing is made, chowned or written in the victim. (useradd is
    played by the test, adding a user of this process's own ids, so that chown works
    without root.)"""
    from flightsw.service import FLIGHTSW_SERVICE, InstallFailed, install_service

    root = make_root(tmp_path / "root")
    victim = tmp_path / "victim"
    victim.mkdir()
    (root / swap).mkdir(parents=True)             # a real folder when it is checked

    def run(argv):
        if argv[0] == "groupadd":
            with open(root / "etc/group", "a") as f:
                f.write(f"{argv[-1]}:x:997:\n")
        elif argv[0] == "useradd":
            with open(root / "etc/passwd", "a") as f:
                f.write(f"{argv[-1]}:x:{os.getuid()}:{os.getgid()}::/var/lib/flightsw:"
                        f"/usr/sbin/nologin\n")
            (root / swap).rename(root / f"{swap}.was")
            (root / swap).symlink_to(victim)
        return subprocess.CompletedProcess(argv, 0, "", "")

    out = io.StringIO()
    try:
        install_service(FLIGHTSW_SERVICE, root=root, prefix=f"{root}{VENV}", run=run,
                        euid=0, which=lambda t: None, out=out, err=io.StringIO())
        failed = None
    except InstallFailed as exc:
        failed = str(exc)
    assert sorted(str(p.relative_to(victim)) for p in victim.rglob("*")) == []
    assert failed == (f"{root / swap}: a symlink (put there while the install ran): "
                      f"not followed under --root, nothing written through it")
    assert not (root / "etc/systemd/system/flightsw.service").exists()
    if step == "unit":                              # the folders before it were made
        assert (root / "var/lib/flightsw").is_dir()
        assert "# wrote" not in out.getvalue()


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
    err = _refused(capsys, monkeypatch, "--root", str(root), "--prefix", VENV)
    assert err == (f"flightsw: {unit}: exists and differs from the unit for {VENV}; "
                   f"--force replaces it\n")
    assert snapshot(root) == before
    # bad options
    assert "--user: expected a user name" in _refused(capsys, monkeypatch, "--root", str(root),
                                                      "--user", "Bad User", "--dry-run")
    assert _refused(capsys, monkeypatch, "--config", "etc/daemon.toml", "--dry-run") == (
        "flightsw: --config: expected an absolute path of letters, digits and _./+-, got "
        "'etc/daemon.toml'\n")
    # under --root, a --prefix outside it is the image's path: looked for in the image
    err = _refused(capsys, monkeypatch, "--root", str(root), "--prefix", str(tmp_path / "novenv"))
    assert err == (f"flightsw: --prefix: expected a venv with flightsw installed, got no "
                   f"executable {root}{tmp_path}/novenv/bin/flightsw (under --root: the venv "
                   f"as seen inside the image)\n")
    err = _refused(capsys, monkeypatch, "--prefix", str(tmp_path / "novenv"))
    assert err == (f"flightsw: --prefix: expected a venv with flightsw installed, got no "
                   f"executable {tmp_path}/novenv/bin/flightsw\n")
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
    cli("flightsw", "--root", str(root), "--prefix", VENV, check_rc=2)
    cli("flightsw", "--root", str(root), "--prefix", VENV, "--force")
    assert f"ExecStart={VENV}/bin/flightsw daemon" in unit.read_text()
    assert stat.S_IMODE(unit.stat().st_mode) == 0o644
    assert sorted(p.name for p in unit.parent.iterdir()) == ["flightsw.service"]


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
        install_service(FLIGHTSW_SERVICE, root=root, prefix=VENV, run=run,
                        which=lambda t: f"/usr/bin/{t}")
    assert str(e.value) == ("systemd-analyze verify flightsw.service: exit status 1: "
                            "flightsw.service: Unknown key (nothing written)")
    assert not (root / "etc/systemd/system/flightsw.service").exists()
    assert "flightsw" in passwd(root)


def test_outside_a_root_systemd_is_told_where_it_runs(tmp_path):
    """Without --root: the unit into /etc/systemd/system (verified first), then
    daemon-reload; enable only when asked. (A dry run: this machine's own /etc is not
    touched.)"""
    from flightsw.service import FLIGHTSW_SERVICE, install_service

    out = io.StringIO()
    acts = install_service(FLIGHTSW_SERVICE, dry_run=True, out=out, err=io.StringIO(),
                           systemd_running=True, which=lambda t: f"/usr/bin/{t}")
    assert acts[-1] == "systemctl daemon-reload"
    assert out.getvalue().endswith("# then: systemctl enable --now flightsw.service\n")
    acts = install_service(FLIGHTSW_SERVICE, dry_run=True, enable=True, out=io.StringIO(),
                           err=io.StringIO(), systemd_running=True,
                           which=lambda t: f"/usr/bin/{t}")
    assert acts[-2:] == ["systemctl daemon-reload", "systemctl enable --now flightsw.service"]
    assert acts[-5] == ("# /usr/bin/systemd-analyze verify: the unit, before it is written "
                        "(a copy in a temporary folder)")
    assert acts[-4].startswith("cat > /etc/systemd/system/flightsw.service <<'UNIT'\n")
    assert acts[-3] == "chmod 0644 /etc/systemd/system/flightsw.service"
