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
   a dry run prints these in that order too;
6. ``systemctl daemon-reload`` where systemd runs, ``systemctl enable --now`` only
   with ``enable``; otherwise the command is printed.

With ``root`` (an image, or a scratch root) nothing is written, made or chowned
outside it: every path is under that folder, reached without following a symlink
(one on the way is refused up front, exit status 2; one swapped in while the install
runs stops it, exit status 1: :class:`_Tree`); the user tools get ``--prefix ROOT``
(they edit ROOT/etc/passwd and ROOT/etc/group without chrooting); the owners are the
image's users (ids read from ROOT/etc/passwd), and the steps on files are printed as
``chroot ROOT ...`` lines, which act on the image as they say; systemctl is not run.
The unit names the venv as seen inside the image: ``--prefix`` is that path (or the
venv's path here under ROOT), and without ``--prefix`` the running venv must be
inside the root (a host venv, which the image does not have, is refused).

A failing step (a tool exits non-zero) is :class:`InstallFailed`: one line, exit
status 1, the steps before it done.
"""

from __future__ import annotations

import errno
import os
import re
import shlex
import shutil
import stat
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


def _rows(data: bytes | None) -> list[list[str]]:
    """The rows of /etc/passwd or /etc/group (colon-separated fields)."""
    if data is None:
        return []
    return [line.split(":") for line in data.decode("utf-8", "replace").splitlines()
            if line and not line.startswith("#")]


def _ids(tree: _Tree, user: str) -> tuple[int, int] | None:
    """(uid, gid) of ``user`` in the tree's /etc/passwd (the image's, under --root)."""
    for row in _rows(tree.read_bytes("/etc/passwd")):
        if len(row) >= 4 and row[0] == user and row[2].isdigit() and row[3].isdigit():
            return int(row[2]), int(row[3])
    return None


def _groups(tree: _Tree) -> dict[str, tuple[int, set[str]]]:
    """group name -> (gid, member names), from the tree's /etc/group."""
    out = {}
    for row in _rows(tree.read_bytes("/etc/group")):
        if len(row) >= 3:
            out[row[0]] = (int(row[2]) if row[2].isdigit() else -1,
                           set(filter(None, row[3].split(","))) if len(row) > 3 else set())
    return out


# the files the user tools edit under the root (useradd/groupadd/usermod --prefix)
_USER_DB = ("/etc/passwd", "/etc/group", "/etc/shadow", "/etc/gshadow")
_DIR = os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC


class _Tree:
    """The folder an install writes in (``/``, or the ``--root`` image), its paths
    given as the image sees them (``/etc/...``) and reached one component at a time
    from a descriptor of the folder above, never by a path string.

    Under ``--root`` (``confined``) every step is O_NOFOLLOW: a symlink on the way,
    there before the install (refused up front: :func:`_symlink_on_the_way`) or
    swapped in while it runs, is refused (:class:`InstallFailed`), not followed, so
    that nothing outside the root is written, made or chowned (a symlink in an image
    names a path of the image, which the host would resolve against its own /). The
    folder made is reached by the descriptor it was made through, chmod and chown
    by that descriptor (fchmod, fchown); a file is written under a temporary name
    made O_EXCL | O_NOFOLLOW and renamed over the target (a rename replaces a
    symlink there, it does not follow it). Outside a root, the host's own symlinks
    are followed as any tool would."""

    def __init__(self, top: Path, confined: bool):
        self.top = top
        self.confined = confined
        self._nofollow = os.O_NOFOLLOW if confined else 0

    def host(self, path: str) -> Path:
        """``path`` (the image's) as this machine names it."""
        return self.top / path.lstrip("/")

    def _open(self, fd: int, name: str, flags: int, path: str) -> int:
        try:
            return os.open(name, flags | self._nofollow, 0o600, dir_fd=fd)
        except OSError as exc:
            if self.confined and exc.errno in (errno.ELOOP, errno.ENOTDIR, errno.EMLINK):
                try:
                    link = stat.S_ISLNK(os.stat(name, dir_fd=fd, follow_symlinks=False).st_mode)
                except OSError:
                    link = False
                if link:
                    raise InstallFailed(f"{self.host(path)}: a symlink (put there while the "
                                        f"install ran): not followed under --root, nothing "
                                        f"written through it") from None
            raise

    def open_dir(self, path: str, make: bool = False) -> int | None:
        """A descriptor of the folder ``path``, or None if one on the way is missing;
        with ``make``, the missing ones made (0755, owned by whoever runs this, as
        ``install -d`` makes the parents)."""
        fd = os.open(self.top, _DIR)
        walked = ""
        try:
            for name in Path(path).parts[1:]:
                walked += "/" + name
                try:
                    nfd = self._open(fd, name, _DIR, walked)
                except FileNotFoundError:
                    if not make:
                        os.close(fd)
                        return None
                    os.mkdir(name, 0o700, dir_fd=fd)     # mkdir never follows a link
                    nfd = self._open(fd, name, _DIR, walked)
                    os.fchmod(nfd, 0o755)                # whatever the umask is
                os.close(fd)
                fd = nfd
            return fd
        except BaseException:
            os.close(fd)
            raise

    def is_dir(self, path: str) -> bool:
        try:
            fd = self.open_dir(path)
        except NotADirectoryError:
            return False
        if fd is None:
            return False
        os.close(fd)
        return True

    def read_bytes(self, path: str) -> bytes | None:
        """The file's bytes, or None if it (or a folder on the way) is missing."""
        parent, name = os.path.split(path)
        dfd = self.open_dir(parent)
        if dfd is None:
            return None
        try:
            fd = self._open(dfd, name, os.O_RDONLY | os.O_CLOEXEC, path)
        except FileNotFoundError:
            return None
        finally:
            os.close(dfd)
        with os.fdopen(fd, "rb") as f:
            return f.read()

    def make_dir(self, path: str, mode: int, ids: tuple[int, int] | None) -> None:
        """Make the folder ``path`` (its parents too), ``mode`` and owner ``ids`` set
        through its descriptor."""
        parent, name = os.path.split(path)
        dfd = self.open_dir(parent, make=True)
        try:
            os.mkdir(name, 0o700, dir_fd=dfd)
            fd = self._open(dfd, name, _DIR, path)
            try:
                os.fchmod(fd, mode)
                if ids is not None:
                    os.fchown(fd, *ids)
            finally:
                os.close(fd)
        finally:
            os.close(dfd)

    def write(self, path: str, data: bytes, mode: int) -> None:
        """Write ``path`` whole (a temporary file beside it, renamed over it)."""
        parent, name = os.path.split(path)
        tmp = f".{name}.new"
        dfd = self.open_dir(parent, make=True)
        try:
            try:
                os.unlink(tmp, dir_fd=dfd)              # a leftover (or a link): not followed
            except FileNotFoundError:
                pass
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW
                         | os.O_CLOEXEC, 0o600, dir_fd=dfd)
            try:
                view = memoryview(data)
                while view:
                    view = view[os.write(fd, view):]
                os.fchmod(fd, mode)
                os.fsync(fd)
            finally:
                os.close(fd)
            os.rename(tmp, name, src_dir_fd=dfd, dst_dir_fd=dfd)
        finally:
            os.close(dfd)


def _symlink_on_the_way(top: Path, paths) -> tuple[Path, str] | None:
    """The first symlink among the components that exist of ``paths`` (the image's)
    under ``top``, and where it points; None if there is none."""
    for path in paths:
        here = top
        for name in Path(path).parts[1:]:
            here = here / name
            try:
                mode = os.lstat(here).st_mode
            except (FileNotFoundError, NotADirectoryError):
                break
            if stat.S_ISLNK(mode):
                return here, os.readlink(here)
            if not stat.S_ISDIR(mode):
                break
    return None


def _relative(path: str, *tops: Path) -> str | None:
    """``path`` as seen inside the first of ``tops`` it lies under, or None."""
    p = Path(os.path.normpath(path))
    for top in tops:
        try:
            rel = str(p.relative_to(top))
        except ValueError:
            continue
        return "/" if rel == "." else "/" + rel
    return None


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
    interpreter's, ``sys.prefix``); under ``root``, the venv as seen inside the image
    (``/opt/flightsw/venv``) or its path on this machine under the root. ``run``,
    ``euid``, ``which`` and ``systemd_running``: the machine, for tests.
    """
    out = out or sys.stdout
    err = err or sys.stderr
    euid = os.geteuid() if euid is None else euid
    tool = service.command
    confined = root is not None
    root_p = Path(root) if confined else Path("/")
    user = user if user is not None else service.user
    config = config if config is not None else service.config

    # 1. refusals, before anything is done (a dry run refuses the same)
    if not dry_run and euid != 0:
        raise InstallError(f"install-service: expected to run as root (it adds a system user "
                           f"and writes {root_p / 'etc/systemd/system'}), got uid "
                           f"{euid}; --dry-run shows what it would do")
    if not _USER.fullmatch(user):
        raise InstallError(f"--user: expected a user name ([a-z_][a-z0-9_-]*, at most 32 "
                           f"characters), got {user!r}")
    if not _PATH.fullmatch(config):
        raise InstallError(f"--config: expected an absolute path of letters, digits and "
                           f"_./+-, got {config!r}")
    if confined:
        if not root_p.is_absolute() or not root_p.is_dir():
            raise InstallError(f"--root: expected an existing folder (absolute path), got "
                               f"{str(root)!r}")
        if not (root_p / "etc" / "passwd").is_file():
            raise InstallError(f"--root: expected {root_p / 'etc' / 'passwd'} (the user is "
                               f"added there), got no such file")
        top = Path(os.path.realpath(root_p))     # the root itself may be a link: chosen
    else:
        top = Path("/")
    given = str(prefix if prefix is not None else sys.prefix)
    if not Path(given).is_absolute():
        raise InstallError(f"--prefix: expected the absolute path of a venv, of letters, "
                           f"digits and _./+-, got {given!r}")
    if confined:
        # the unit runs inside the image: it names the venv as the image sees it
        inside = _relative(given, root_p, top)
        if inside is None and prefix is None:
            raise InstallError(f"--root: this venv ({given}) is not inside {root_p}, and "
                               f"the image's unit cannot run it; --prefix VENV: the venv as "
                               f"seen inside the image (e.g. /opt/flightsw/venv)")
        inside = inside or os.path.normpath(given)
    else:
        inside = given
    if not _PATH.fullmatch(inside):
        raise InstallError(f"--prefix: expected the absolute path of a venv, of letters, "
                           f"digits and _./+-, got {inside!r}")
    tree = _Tree(top, confined)
    host_prefix = tree.host(inside) if confined else Path(inside)
    exe = host_prefix / "bin" / tool
    if not dry_run and not os.access(exe, os.X_OK):
        raise InstallError(f"--prefix: expected a venv with {tool} installed, got no "
                           f"executable {exe}"
                           + (" (under --root: the venv as seen inside the image)"
                              if confined else ""))
    text = render_unit(service, prefix=inside, user=user, config=config)
    settings = unit_settings(text)
    groups = (_last(settings, "Service.SupplementaryGroups") or "").split()
    state = _last(settings, "Service.StateDirectory")
    confdir = _last(settings, "Service.ConfigurationDirectory")
    home = f"/var/lib/{state}" if state else "/nonexistent"
    unit = f"/etc/systemd/system/{service.unit}"
    unit_path = tree.host(unit)
    if confined:
        # everything written, made, chowned or read here, and the files the user
        # tools edit: through no symlink (it would lead where the host says)
        link = _symlink_on_the_way(top, [*_USER_DB, unit, *([home] if state else []),
                                         *([f"/etc/{confdir}"] if confdir else [])])
        if link is not None:
            raise InstallError(f"--root: expected no symlink on the way to what it writes, "
                               f"got {link[0]} -> {link[1]} (followed from here it could "
                               f"lead outside {top})")
    try:
        there = tree.read_bytes(unit)
    except (OSError, InstallFailed):
        there = b"\0"                   # unreadable: not this unit
    unchanged = there is not None and there == text.encode()
    if there is not None and not unchanged and not force:
        raise InstallError(f"{unit_path}: exists and differs from the unit for {inside}; "
                           f"--force replaces it")

    tools = ["--prefix", str(top)] if confined else []
    # under --root a file-system step is said as the command that does it in the
    # image (chroot: names and paths the image's), not on this machine
    in_image = ["chroot", str(top)] if confined else []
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
    known = _groups(tree)
    for g in groups:
        if g not in known:
            do(["groupadd", "--system", *tools, g])
    ids = _ids(tree, user)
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
        if tree.is_dir(path):
            return
        own = ["-o", owner, "-g", owner] if owner else []
        say(shlex.join([*in_image, "install", "-d", "-m", f"{mode:04o}", *own,
                        path if confined else str(tree.host(path))]))
        if dry_run:
            return
        uid_gid = None
        if owner:
            uid_gid = _ids(tree, owner)
            if uid_gid is None:
                raise InstallFailed(f"{tree.host(path)}: user {owner} not found in "
                                    f"{tree.host('/etc/passwd')} after adding it")
        try:
            tree.make_dir(path, mode, uid_gid)
        except OSError as exc:
            raise InstallFailed(f"{tree.host(path)}: cannot make it: "
                                f"{exc.strerror or exc}") from None

    if state:
        folder(home, 0o750, user)
    if confdir:
        folder(f"/etc/{confdir}", 0o755, None)

    # 5. verified, then written: the same order with and without --dry-run
    analyze = which("systemd-analyze")
    if unchanged:
        say(f"# {unit_path}: already this unit, left as it is")
    else:
        if analyze is None:
            note("systemd-analyze is not installed: the unit is not verified")
        else:
            say(f"# {analyze} verify: the unit, before it is written (a copy in a "
                f"temporary folder{f', naming the venv {host_prefix}' if confined else ''})")
            if not dry_run:
                _verify(analyze, service, text if not confined else
                        render_unit(service, prefix=str(host_prefix), user=user,
                                    config=config), run)
        if dry_run:
            cat = f"cat > {shlex.quote(unit)}"
            say(f"{shlex.join([*in_image, 'sh', '-c', cat]) if confined else cat} "
                f"<<'UNIT'\n{text.rstrip()}\nUNIT")
            say(shlex.join([*in_image, "chmod", "0644", unit]))
        else:
            try:
                tree.write(unit, text.encode(), 0o644)
            except OSError as exc:
                raise InstallFailed(f"{unit_path}: cannot write it: "
                                    f"{exc.strerror or exc}") from None
            say(f"# wrote {unit_path} ({len(text.encode())} bytes)")

    # 6. systemd told
    if confined:
        note(f"installed under {top}: systemctl not run")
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
