"""ArduCopter SITL as a child process: start a fresh instance, know its MAVLink URL, stop it.

The one SITL launcher of the project: ``lorna-geo montecarlo --autopilot ardupilot-sitl``,
``tools/ardupilot_sitl.py start`` (a supervised instance stopped by PID), the SITL tools and
the tests all start SITL through :class:`ArduCopterSitl`.

Every start is a fresh autopilot, as ArduPilot's own autotest does it: a new, empty working
directory (so a new ``eeprom.bin``: the parameter defaults and nothing a previous flight
set), the given defaults file(s), and ``-I N`` for instance N, whose MAVLink TCP port is
5760 + 10·N. The binary is one built by ``tools/ardupilot_sitl.py build`` (patched to bind
127.0.0.1 only; an unpatched 4.7 binds every interface, which :meth:`ArduCopterSitl.start`
warns about).

Facts of ArduCopter SITL this module relies on (ArduPilot 4.7.0-dev):

- it listens on its TCP port and waits for the first client before it boots, so the EKF's
  ~41 s (speed-up 1) to use GPS only starts when the flight connects; whether it listens is
  therefore read from /proc/net/tcp, never by connecting;
- it exits when its parent process goes away (it polls ``kill(parent_pid, 0)``), so the
  process that starts it must live for the flight (a Monte Carlo worker, the tool's
  supervisor);
- ``--speedup N`` runs its clock N times faster than the wall clock.

Only the standard library is used here: this runs on a Dask worker, in tests and in tools.
"""

from __future__ import annotations

import contextlib
import fcntl
import ipaddress
import logging
import os
import shutil
import signal
import socket
import subprocess
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO

from lorna_geo.core.errors import LornaError

log = logging.getLogger(__name__)

ENV_BINARY = "LORNA_ARDUPILOT_SITL"
# ArduPilot's SITL default home (Canberra model flying club), lat, lon, alt AMSL, heading
DEFAULT_HOME = (-35.363261, 149.165230, 584.0, 353.0)
BASE_PORT = 5760  # SERIAL0 (MAVLink) of instance 0; SERIAL1/2 are +2/+3
PORT_STRIDE = 10  # every port of instance N is offset by 10·N
LOG_NAME = "arducopter.log"
_TCP_LISTEN = "0A"  # the state column of /proc/net/tcp for a listening socket


class SitlError(LornaError):
    """SITL cannot be found, started or reached; the message says what is wrong."""


def mavlink_port(instance: int) -> int:
    return BASE_PORT + PORT_STRIDE * instance


def mavlink_url(instance: int) -> str:
    return f"tcp:127.0.0.1:{mavlink_port(instance)}"


def parse_home(text: str) -> tuple[float, float, float, float]:
    """``LAT,LON,ALT,HDG`` (deg, deg, m AMSL, deg) as SITL's ``--home`` takes it."""
    try:
        lat, lon, alt, hdg = (float(p) for p in text.split(","))
    except ValueError as e:
        raise SitlError(f"home {text!r}: expected LAT,LON,ALT,HDG (four numbers)") from e
    home = (lat, lon, alt, hdg)
    _check_home(home)
    return home


def _check_home(home: tuple[float, float, float, float]) -> None:
    lat, lon, alt, hdg = home
    # NaN fails every comparison, so it lands here too
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0 and -1000.0 <= alt <= 1e5
            and 0.0 <= hdg <= 360.0):
        raise SitlError(f"home {home}: latitude in [-90, 90], longitude in [-180, 180], altitude "
                        "in [-1000, 100000] m and heading in [0, 360] expected")


def find_binary(binary: str | os.PathLike[str] | None = None) -> Path:
    """The SITL binary: ``binary``, else the ``LORNA_ARDUPILOT_SITL`` environment variable."""
    name = binary if binary is not None else os.environ.get(ENV_BINARY)
    if not name:
        raise SitlError(f"no ArduCopter SITL binary: pass one or set {ENV_BINARY} "
                        "(build it with tools/ardupilot_sitl.py build --src ARDUPILOT_CHECKOUT)")
    p = Path(name).expanduser()
    _check_binary(p)
    return p


def _check_binary(p: Path) -> None:
    if not p.is_file() or not os.access(p, os.X_OK):
        raise SitlError(f"ArduCopter SITL binary {p} is not an executable file "
                        "(build it with tools/ardupilot_sitl.py build)")


def copter_defaults(src: str | os.PathLike[str]) -> Path:
    """The parameter defaults ArduPilot's own autotest flies SITL copters with."""
    p = Path(src) / "Tools/autotest/default_params/copter.parm"
    if not p.is_file():
        raise SitlError(f"{p}: no copter defaults; expected an ArduPilot source tree at {src}")
    return p


def defaults_beside(binary: str | os.PathLike[str]) -> Path | None:
    """copter.parm of the source tree a ``<src>/build/sitl/bin/arducopter`` was built in."""
    parents = Path(binary).resolve().parents
    if len(parents) < 4:
        return None
    p = parents[3] / "Tools/autotest/default_params/copter.parm"
    return p if p.is_file() else None


def default_params(binary: Path) -> Path:
    """Like :func:`defaults_beside`, but an error when there is none."""
    found = defaults_beside(binary)
    if found is None:
        raise SitlError(f"no Tools/autotest/default_params/copter.parm in the ArduPilot tree of "
                        f"{binary} (expected <src>/build/sitl/bin/arducopter); pass the defaults "
                        "file explicitly")
    return found


# ---------------------------------------------------------------- sockets

def _proc_address(hex_addr: str) -> str:
    """An address column of /proc/net/tcp{,6}: 32-bit words in host (little-endian) order."""
    raw = bytes.fromhex(hex_addr)
    words = b"".join(raw[i:i + 4][::-1] for i in range(0, len(raw), 4))
    return str(ipaddress.ip_address(words))


def listening_addresses(port: int, tables: tuple[str, ...] = ("/proc/net/tcp", "/proc/net/tcp6"),
                        ) -> set[str]:
    """Addresses with a TCP socket listening on ``port`` on this machine ("0.0.0.0", "::" for
    every interface). Read from /proc, without connecting: SITL takes its first client as
    the one to boot for."""
    found: set[str] = set()
    for table in tables:
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            cols = line.split()
            if len(cols) < 4 or cols[3] != _TCP_LISTEN:
                continue
            addr_hex, _, port_hex = cols[1].rpartition(":")
            if int(port_hex, 16) == port:
                found.add(_proc_address(addr_hex))
    return found


def port_listening(port: int) -> bool:
    """Whether something listens on TCP ``port`` of this machine."""
    return bool(listening_addresses(port))


def loopback_only(addresses: set[str]) -> bool:
    return bool(addresses) and all(ipaddress.ip_address(a).is_loopback for a in addresses)


def port_free(port: int) -> bool:
    """Whether SITL could bind TCP ``port`` on 127.0.0.1. With SO_REUSEADDR, as SITL binds:
    the TIME_WAIT remnants of a previous instance's connections do not count, a listener or
    a bound socket does."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


# ---------------------------------------------------------------- one SITL process

@dataclass(frozen=True)
class SitlConfig:
    """One ArduCopter SITL instance.

    binary: the ``arducopter`` executable (``build/sitl/bin/arducopter`` of a checkout).
    defaults: parameter files passed with ``--defaults`` (empty: the checkout's
        ``Tools/autotest/default_params/copter.parm``, found from the binary's path).
    instance: ``-I N``; MAVLink on TCP 5760 + 10·N.
    speedup: SITL's clock runs this many times the wall clock.
    model: SITL's ``--model`` (frame).
    home: lat (deg), lon (deg), altitude AMSL (m), heading (deg).
    start_timeout_s: wall seconds to wait for the TCP port to listen.
    extra_args: more arguments for the binary, appended as given.
    """

    binary: Path
    defaults: tuple[Path, ...] = ()
    instance: int = 0
    speedup: float = 1.0
    model: str = "+"
    home: tuple[float, float, float, float] = DEFAULT_HOME
    start_timeout_s: float = 30.0
    extra_args: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        # accept str paths (a JSON options dict, a CLI argument) but store Paths
        object.__setattr__(self, "binary", Path(self.binary))
        object.__setattr__(self, "defaults", tuple(Path(d) for d in self.defaults))
        object.__setattr__(self, "home", tuple(float(v) for v in self.home))
        if not 0 <= self.instance <= 99:
            raise SitlError(f"SITL instance must be in 0..99, got {self.instance}")
        if not 0 < self.speedup <= 100:
            raise SitlError(f"SITL speedup must be in (0, 100], got {self.speedup}")
        if not self.start_timeout_s > 0:
            raise SitlError(f"SITL start timeout must be > 0 s, got {self.start_timeout_s}")
        if len(self.home) != 4:
            raise SitlError(f"SITL home must be (lat, lon, alt, heading), got {self.home}")
        _check_home(self.home)

    @property
    def port(self) -> int:
        return mavlink_port(self.instance)

    @property
    def url(self) -> str:
        return mavlink_url(self.instance)


class ArduCopterSitl:
    """A fresh ArduCopter SITL process, a child of the calling process; a context manager
    that stops it on exit.

    ``workdir`` must be new or empty (an old ``eeprom.bin`` would carry parameters over);
    without one a temporary directory is made and removed again by :meth:`stop`. The
    process runs in a session of its own, so :meth:`stop` ends exactly its process group.
    """

    def __init__(self, cfg: SitlConfig, workdir: str | os.PathLike[str] | None = None) -> None:
        self.cfg = cfg
        self._workdir_arg = Path(workdir) if workdir is not None else None
        self.workdir: Path | None = None
        self._own_workdir = False
        self.proc: subprocess.Popen[bytes] | None = None
        self._log: IO[bytes] | None = None

    @property
    def binary(self) -> Path:
        return self.cfg.binary

    @property
    def instance(self) -> int:
        return self.cfg.instance

    @property
    def port(self) -> int:
        return self.cfg.port

    @property
    def url(self) -> str:
        return self.cfg.url

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc is not None else None

    @property
    def log_path(self) -> Path | None:
        """SITL's stdout and stderr (in the working directory, once started)."""
        return self.workdir / LOG_NAME if self.workdir is not None else None

    def command(self) -> list[str]:
        c = self.cfg
        defaults = c.defaults or (default_params(c.binary),)
        lat, lon, alt, hdg = c.home
        return [str(c.binary.resolve()), "--model", c.model, "--speedup", f"{c.speedup:g}",
                "-I", str(c.instance), "--home", f"{lat:.7f},{lon:.7f},{alt:.2f},{hdg:.1f}",
                "--defaults", ",".join(str(d.resolve()) for d in defaults), *c.extra_args]

    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def log_tail(self, n: int = 15) -> str:
        p = self.log_path
        if p is None or not p.is_file():
            return ""
        return "\n".join(p.read_text(errors="replace").splitlines()[-n:])

    def start(self) -> str:
        """Start SITL and wait until its MAVLink port listens; returns the URL."""
        c = self.cfg
        if self.proc is not None:
            raise SitlError(f"SITL instance {c.instance} is already started (pid {self.proc.pid})")
        _check_binary(c.binary)
        for d in c.defaults:
            if not d.is_file():
                raise SitlError(f"SITL defaults {d}: no such parameter file")
        cmd = self.command()  # before anything is made: it may find no copter.parm
        if port_listening(c.port) or not port_free(c.port):
            raise SitlError(f"TCP port {c.port} (SITL instance {c.instance}) is already in use: "
                            "another SITL or program holds it; pick another instance")
        self._make_workdir()
        assert self.workdir is not None and self.log_path is not None
        self._log = open(self.log_path, "wb")  # noqa: SIM115 - lives with the process
        log.info("starting SITL %d: %s (in %s)", c.instance, " ".join(cmd), self.workdir)
        # its own session: stop() signals exactly this group; stdin closed so SITL cannot
        # wait on a terminal; output to a file (a pipe nobody reads would block it)
        self.proc = subprocess.Popen(cmd, cwd=self.workdir, stdin=subprocess.DEVNULL,
                                     stdout=self._log, stderr=subprocess.STDOUT,
                                     start_new_session=True)
        try:
            self._wait_listening()
        except BaseException:
            self.stop()  # the error holds the log's tail
            raise
        return self.url

    def _make_workdir(self) -> None:
        if self._workdir_arg is None:
            self.workdir = Path(tempfile.mkdtemp(prefix=f"lorna-sitl-{self.cfg.instance}-"))
            self._own_workdir = True
            return
        d = self._workdir_arg
        if d.exists() and (not d.is_dir() or any(d.iterdir())):
            raise SitlError(f"SITL workdir {d}: not an empty directory; every SITL needs a fresh "
                            "one (an old eeprom.bin would carry parameters over)")
        d.mkdir(parents=True, exist_ok=True)
        self.workdir = d

    def _wait_listening(self) -> None:
        assert self.proc is not None
        c = self.cfg
        end = time.monotonic() + c.start_timeout_s
        while True:
            addrs = listening_addresses(c.port)
            if addrs:
                if not loopback_only(addrs):
                    log.warning("SITL instance %d listens on %s, not on loopback only: a binary "
                                "built without tools/ardupilot_sitl_loopback.patch?", c.instance,
                                sorted(addrs))
                return
            if self.proc.poll() is not None:
                raise SitlError(f"SITL exited with code {self.proc.returncode} before listening on "
                                f"TCP {c.port}; the end of {self.log_path}:\n{self.log_tail()}")
            if time.monotonic() > end:
                raise SitlError(f"SITL did not listen on TCP {c.port} within "
                                f"{c.start_timeout_s:g} s; the end of {self.log_path}:\n"
                                f"{self.log_tail()}")
            time.sleep(0.05)

    def stop(self, timeout_s: float = 10.0) -> int | None:
        """SIGTERM the SITL process group, SIGKILL it after ``timeout_s``; its exit code (None
        if never started). Safe to call twice. A temporary working directory is removed; a
        given one is kept, with the log."""
        code = None
        p = self.proc
        if p is not None:
            if p.poll() is None:
                signal_group(p.pid, signal.SIGTERM)
                try:
                    p.wait(timeout=timeout_s)
                except subprocess.TimeoutExpired:
                    signal_group(p.pid, signal.SIGKILL)
                    p.wait(timeout=timeout_s)
                # anything it left in its group: Linux keeps a pid from reuse while it names
                # a live group, so right after the reap this reaches only what SITL started
                signal_group(p.pid, signal.SIGKILL)
            code = p.returncode
        if self._log is not None:
            self._log.close()
            self._log = None
        if self._own_workdir and self.workdir is not None:
            shutil.rmtree(self.workdir, ignore_errors=True)
            self._own_workdir = False
        return code

    def __enter__(self) -> ArduCopterSitl:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def signal_group(pid: int, sig: int) -> None:
    """Signal the process group SITL leads (it runs in a session of its own: pgid == pid)."""
    with contextlib.suppress(ProcessLookupError):
        os.killpg(pid, sig)


@contextlib.contextmanager
def claim_instance(first: int = 0, count: int = 20) -> Iterator[int]:
    """A SITL instance number no other process of this machine holds (a lock file per
    number in the temp directory, released on exit) and whose port is free: parallel Monte
    Carlo workers each get their own instance and port."""
    if not (first >= 0 and count >= 1 and first + count <= 100):
        raise SitlError(f"SITL instances {first}..{first + count - 1}: expected a range in 0..99")
    lock_dir = Path(tempfile.gettempdir())
    for n in range(first, first + count):
        f = open(lock_dir / f"lorna-sitl-instance-{n}.lock", "a+")  # noqa: SIM115
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            f.close()
            continue
        if port_listening(mavlink_port(n)) or not port_free(mavlink_port(n)):
            fcntl.flock(f, fcntl.LOCK_UN)
            f.close()
            continue
        try:
            yield n
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)
            f.close()
        return
    raise SitlError(f"no free SITL instance among {first}..{first + count - 1}")
