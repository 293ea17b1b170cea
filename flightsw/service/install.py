"""``flightsw install-service`` (and ``ground install-service``, ground/install.py): a
service's systemd unit written for the venv it runs from, with its system user,
groups and folders.

The unit templates are package data (flightsw/data/systemd/*.service), so that a venv
installed from the wheel carries them; ``@PREFIX@`` (the venv), ``@USER@`` and
``@CONFIG@`` are all that differs between installations. The top-level systemd/
folder of the source holds the same units rendered for the default layout
(/opt/flightsw/venv), checked equal to this module's rendering by
tests/flightsw/service/test_install_service.py.

What an install does, in order (each action printed as the shell line that does the
same; with ``dry_run`` the printout is all that happens):

1. refusals first, before anything is changed (:class:`InstallError`, one line, exit
   status 2): not root; a bad ``--user``, ``--config`` or ``--prefix``; a unit already
   there that differs from the one for this venv (without ``force``);
2. the supplementary groups the unit names (``SupplementaryGroups=``) made if missing
   (systemd refuses to start a unit that names a group that does not exist);
3. the system user (``useradd --system``, its own group, home = the state folder, in
   those groups), or, if it exists, added to the groups it is missing;
4. the state folder (``StateDirectory=``, owned by the user, 0750) and the
   configuration folder (``ConfigurationDirectory=``, root's, 0755) made if missing;
5. the unit checked by ``systemd-analyze verify`` where that is installed (before it
   is written: a unit that fails is never installed), then written (0644, by rename);
6. ``systemctl daemon-reload`` where systemd runs, ``systemctl enable --now`` only
   with ``enable``; otherwise the command is printed.

With ``root`` every path is under that folder, the user tools get ``--prefix ROOT``
(they edit ROOT/etc/passwd and ROOT/etc/group without chrooting) and systemctl is not
run. A venv under ``root`` is named in the unit as seen from inside it.

A failing step (a tool exits non-zero) is :class:`InstallFailed`: one line, exit
status 1, the steps before it done.
"""

from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Callable

from flightsw.schema import ConfigError

__all__ = ["Service", "FLIGHTSW_SERVICE", "InstallError", "InstallFailed", "render_unit",
           "install_service", "add_install_arguments", "install_command"]

# what may stand where: a systemd unit splits ExecStart= on white space and expands
# "%" and "$"; a user name as useradd takes it
_PATH = re.compile(r"/[A-Za-z0-9_./+-]*")
_USER = re.compile(r"[a-z_][a-z0-9_-]{0,31}")
_TOKEN = re.compile(r"@[A-Z]+@")
_NOLOGIN = "/usr/sbin/nologin"


class InstallError(ConfigError):
    """The install was refused before anything was changed (exit status 2)."""


class InstallFailed(Exception):
    """A step of the install failed (exit status 1); the steps before it were done."""


@dataclass(frozen=True)
class Service:
    """One service: its unit (the template's and the installed file's name), the
    command it runs (``PREFIX/bin/COMMAND``), its default user and configuration
    file. The groups and folders are read from the unit itself."""

    unit: str
    command: str
    user: str
    config: str


FLIGHTSW_SERVICE = Service("flightsw.service", "flightsw", "flightsw",
                           "/etc/flightsw/daemon.toml")


def template(unit: str) -> str:
    """The unit template shipped in the package (flightsw/data/systemd/UNIT)."""
    return (resources.files("flightsw") / "data" / "systemd" / unit).read_text(
        encoding="utf-8")


def render_unit(service: Service, *, prefix: str, user: str | None = None,
                config: str | None = None) -> str:
    """The unit text for the venv at ``prefix`` (an absolute path)."""
    text = template(service.unit)
    for token, value in (("@PREFIX@", prefix), ("@USER@", user or service.user),
                         ("@CONFIG@", config or service.config)):
        text = text.replace(token, value)
    left = _TOKEN.findall(text)
    assert not left, f"{service.unit}: tokens left unrendered: {left}"
    return text


def unit_settings(text: str) -> dict[str, list[str]]:
    """``{"Section.Key": [values]}`` of a unit's text, in file order."""
    out: dict[str, list[str]] = {}
    section = ""
    for line in text.splitlines():
        line = line.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            section = line.strip("[]")
            continue
        key, _, value = line.partition("=")
        out.setdefault(f"{section}.{key.strip()}", []).append(value.strip())
    return out


def _last(settings: dict, key: str) -> str | None:
    v = settings.get(key)
    return v[-1] if v else None


def _read_db(path: Path) -> list[list[str]]:
    """The rows of /etc/passwd or /etc/group (colon-separated fields)."""
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except FileNotFoundError:
        return []
    return [line.split(":") for line in text.splitlines() if line and not line.startswith("#")]


def _ids(root: Path, user: str) -> tuple[int, int] | None:
    for row in _read_db(root / "etc" / "passwd"):
        if len(row) >= 4 and row[0] == user:
            return int(row[2]), int(row[3])
    return None


def _groups(root: Path) -> dict[str, tuple[int, set[str]]]:
    """group name -> (gid, member names)."""
    out = {}
    for row in _read_db(root / "etc" / "group"):
        if len(row) >= 3:
            out[row[0]] = (int(row[2]) if row[2].isdigit() else -1,
                           set(filter(None, row[3].split(","))) if len(row) > 3 else set())
    return out


def _under(root: Path, path: str) -> Path:
    return root / path.lstrip("/")


def _inside(root: Path, prefix: Path) -> str:
    """``prefix`` as seen from inside ``root`` (unchanged if it is not under it)."""
    if root != Path("/"):
        try:
            return "/" + str(prefix.relative_to(root))
        except ValueError:
            pass
    return str(prefix)


def _run(argv: list[str]) -> subprocess.CompletedProcess:
    return subprocess.run(argv, capture_output=True, text=True, timeout=120)


def install_service(service: Service, *, prefix: str | Path | None = None,
                    root: str | Path | None = None, user: str | None = None,
                    config: str | None = None, dry_run: bool = False, force: bool = False,
                    enable: bool = False, out=None, err=None,
                    run: Callable[[list[str]], subprocess.CompletedProcess] = _run,
                    euid: int | None = None, which: Callable[[str], str | None] = shutil.which,
                    systemd_running: bool | None = None) -> list[str]:
    """Install ``service`` (see the module docstring). Returns the actions, as the
    shell lines printed on ``out`` (default stdout); notes go to ``err`` (stderr).

    ``prefix``: the venv whose ``bin/COMMAND`` the unit runs (default: this
    interpreter's, ``sys.prefix``). ``run``, ``euid``, ``which`` and
    ``systemd_running``: the machine, for tests.
    """
    out = out or sys.stdout
    err = err or sys.stderr
    euid = os.geteuid() if euid is None else euid
    tool = service.command
    prefix = Path(prefix if prefix is not None else sys.prefix)
    root_p = Path(root) if root is not None else Path("/")
    user = user if user is not None else service.user
    config = config if config is not None else service.config

    # 1. refusals, before anything is done
    if not dry_run and euid != 0:
        raise InstallError(f"install-service: expected to run as root (it adds a system user "
                           f"and writes {_under(root_p, '/etc/systemd/system')}), got uid "
                           f"{euid}; --dry-run shows what it would do")
    if not _USER.fullmatch(user):
        raise InstallError(f"--user: expected a user name ([a-z_][a-z0-9_-]*, at most 32 "
                           f"characters), got {user!r}")
    if not _PATH.fullmatch(config):
        raise InstallError(f"--config: expected an absolute path of letters, digits and "
                           f"_./+-, got {config!r}")
    if not prefix.is_absolute() or not _PATH.fullmatch(str(prefix)):
        raise InstallError(f"--prefix: expected the absolute path of a venv, of letters, "
                           f"digits and _./+-, got {str(prefix)!r}")
    exe = prefix / "bin" / tool
    if not dry_run and not os.access(exe, os.X_OK):
        raise InstallError(f"--prefix: expected a venv with {tool} installed, got no "
                           f"executable {exe}")
    if root is not None:
        if not root_p.is_absolute() or not root_p.is_dir():
            raise InstallError(f"--root: expected an existing folder (absolute path), got "
                               f"{str(root)!r}")
        if not (root_p / "etc" / "passwd").is_file():
            raise InstallError(f"--root: expected {root_p / 'etc' / 'passwd'} (the user is "
                               f"added there), got no such file")
    inside = _inside(root_p, prefix)
    text = render_unit(service, prefix=inside, user=user, config=config)
    unit_path = _under(root_p, f"/etc/systemd/system/{service.unit}")
    unchanged = False
    if unit_path.exists():
        try:
            unchanged = unit_path.read_text(encoding="utf-8") == text
        except (OSError, UnicodeDecodeError):
            unchanged = False
        if not unchanged and not force:
            raise InstallError(f"{unit_path}: exists and differs from the unit for {inside}; "
                               f"--force replaces it")

    settings = unit_settings(text)
    groups = (_last(settings, "Service.SupplementaryGroups") or "").split()
    state = _last(settings, "Service.StateDirectory")
    confdir = _last(settings, "Service.ConfigurationDirectory")
    home = f"/var/lib/{state}" if state else "/nonexistent"
    tools = ["--prefix", str(root_p)] if root is not None else []
    actions: list[str] = []

    def say(line: str) -> None:
        actions.append(line)
        print(line, file=out, flush=True)

    def note(line: str) -> None:
        print(f"{tool} install-service: {line}", file=err, flush=True)

    def do(argv: list[str]) -> None:
        say(shlex.join(argv))
        if dry_run:
            return
        try:
            p = run(argv)
        except OSError as exc:
            raise InstallFailed(f"{argv[0]}: cannot run it: {exc.strerror or exc}") from None
        if p.returncode != 0:
            why = ((p.stderr or "") + (p.stdout or "")).strip().splitlines()
            raise InstallFailed(f"{shlex.join(argv)}: exit status {p.returncode}"
                                + (f": {why[-1]}" if why else ""))

    if dry_run:
        say(f"# {tool} install-service --dry-run: nothing is changed; it would do this:")

    # 2. groups, 3. the user
    known = _groups(root_p)
    for g in groups:
        if g not in known:
            do(["groupadd", "--system", *tools, g])
    ids = _ids(root_p, user)
    if ids is None:
        do(["useradd", "--system", "--user-group", "--home-dir", home, "--no-create-home",
            "--shell", _NOLOGIN, *(["--groups", ",".join(groups)] if groups else []),
            *tools, user])
    else:
        missing = [g for g in groups if g in known and user not in known[g][1]
                   and known[g][0] != ids[1]]
        if missing:
            do(["usermod", "--append", "--groups", ",".join(missing), *tools, user])

    # 4. folders
    def folder(path: str, mode: int, owner: str | None) -> None:
        where = _under(root_p, path)
        if where.is_dir():
            return
        own = ["-o", owner, "-g", owner] if owner else []
        say(shlex.join(["install", "-d", "-m", f"{mode:04o}", *own, str(where)]))
        if dry_run:
            return
        try:
            where.mkdir(parents=True, mode=mode)
            os.chmod(where, mode)           # whatever the umask took away
            if owner:
                uid_gid = _ids(root_p, owner)
                if uid_gid is None:
                    raise InstallFailed(f"{where}: user {owner} not found in "
                                        f"{root_p / 'etc' / 'passwd'} after adding it")
                os.chown(where, *uid_gid)
        except OSError as exc:
            raise InstallFailed(f"{where}: cannot make it: {exc.strerror or exc}") from None

    if state:
        folder(home, 0o750, user)
    if confdir:
        folder(f"/etc/{confdir}", 0o755, None)

    # 5. verified, then written
    analyze = which("systemd-analyze")
    if unchanged:
        say(f"# {unit_path}: already this unit, left as it is")
    else:
        if dry_run:
            say(f"cat > {shlex.quote(str(unit_path))} <<'UNIT'\n{text.rstrip()}\nUNIT")
            say(shlex.join(["chmod", "0644", str(unit_path)]))
        if analyze is None:
            note("systemd-analyze is not installed: the unit is not verified")
        else:
            say(shlex.join([analyze, "verify", str(unit_path)]))
            if not dry_run:
                _verify(analyze, service, text if inside == str(prefix) else
                        render_unit(service, prefix=str(prefix), user=user, config=config),
                        run)
        if not dry_run:
            _write(unit_path, text)
            say(f"# wrote {unit_path} ({len(text.encode())} bytes)")

    # 6. systemd told
    if root is not None:
        note(f"installed under {root_p}: systemctl not run")
        return actions
    running = (Path("/run/systemd/system").is_dir() if systemd_running is None
               else systemd_running)
    if which("systemctl") is None or not running:
        note("systemd is not running here: systemctl daemon-reload not run")
        if not dry_run:
            print(f"then, where systemd runs: systemctl daemon-reload && systemctl enable "
                  f"--now {service.unit}", file=out)
        return actions
    do(["systemctl", "daemon-reload"])
    if enable:
        do(["systemctl", "enable", "--now", service.unit])
    else:
        print(f"{'# ' if dry_run else ''}then: systemctl enable --now {service.unit}",
              file=out)
    return actions


def _verify(analyze: str, service: Service, text: str, run) -> None:
    """``systemd-analyze verify`` of ``text`` as a file of the unit's name. A unit
    installed under a scratch root names its venv as seen from inside it; it is
    verified naming the venv as it is here, where its commands exist."""
    with tempfile.TemporaryDirectory(prefix="flightsw-unit-") as tmp:
        path = Path(tmp) / service.unit
        path.write_text(text, encoding="utf-8")
        try:
            p = run([analyze, "verify", str(path)])
        except OSError as exc:
            raise InstallFailed(f"{analyze}: cannot run it: {exc.strerror or exc}") from None
    lines = [ln for ln in ((p.stderr or "") + (p.stdout or "")).splitlines() if ln.strip()]
    if p.returncode != 0:
        raise InstallFailed(f"systemd-analyze verify {service.unit}: exit status "
                            f"{p.returncode}: {lines[0] if lines else 'no reason given'} "
                            f"(nothing written)")


def _write(path: Path, text: str) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.new")
        tmp.write_text(text, encoding="utf-8")
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except OSError as exc:
        raise InstallFailed(f"{path}: cannot write it: {exc.strerror or exc}") from None


def add_install_arguments(parser, service: Service) -> None:
    """The ``install-service`` options, the same for every command that has one."""
    parser.add_argument("--prefix", metavar="VENV",
                        help=f"the venv whose bin/{service.command} the unit runs "
                             f"(default: this one, {sys.prefix})")
    parser.add_argument("--root", metavar="DIR",
                        help="install under DIR (an image or a scratch root): every path "
                             "there, the user added to DIR/etc/passwd, no systemctl")
    parser.add_argument("--dry-run", action="store_true",
                        help="print every action (the unit's text too) and do nothing")
    parser.add_argument("--user", metavar="NAME",
                        help=f"the service's system user (default {service.user})")
    # dest service_config: ``ground --config`` (before the command) is the CLI's own
    parser.add_argument("--config", metavar="FILE", dest="service_config",
                        help=f"the configuration the service reads (default {service.config})")
    parser.add_argument("--force", action="store_true",
                        help="replace a unit that is there and differs")
    parser.add_argument("--enable", action="store_true",
                        help="also systemctl enable --now the service")


def install_command(service: Service, args) -> int:
    """``COMMAND install-service``: exit status 0, 1 (a step failed) or 2 (refused);
    the reason in one line on stderr."""
    try:
        install_service(service, prefix=args.prefix, root=args.root, user=args.user,
                        config=args.service_config, dry_run=args.dry_run, force=args.force,
                        enable=args.enable)
    except InstallError as exc:
        print(f"{service.command}: {exc}", file=sys.stderr)
        return 2
    except InstallFailed as exc:
        print(f"{service.command}: {exc}", file=sys.stderr)
        return 1
    except BrokenPipeError:
        # the reader went away (``--dry-run | head``): no traceback
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
    return 0
