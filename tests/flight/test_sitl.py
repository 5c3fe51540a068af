"""lorna_geo.flight.sitl, the one ArduCopter SITL launcher, on a stand-in binary that
listens like the loopback-patched SITL does (the real SITL: tests/flight/test_ardupilot_sitl.py).

Every test that starts something takes its instance from ``claim_instance`` in 40..59, so
it runs beside interactive SITLs (0..9) and other test sessions.
"""

from __future__ import annotations

import logging
import os
import socket
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from lorna_geo.core.errors import LornaError
from lorna_geo.flight import sitl as sitlmod
from lorna_geo.flight.sitl import ArduCopterSitl, SitlConfig, SitlError

STAND_IN = """\
#!{python}
# Stand-in for arducopter: listens on 127.0.0.1:5760+10*I like the patched SITL, then waits.
import os, signal, socket, subprocess, sys, time
args = sys.argv[1:]
inst = int(args[args.index("-I") + 1])
{extra}
s = socket.socket()
s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
s.bind(("127.0.0.1", 5760 + 10 * inst))
s.listen(1)
print("bind port", 5760 + 10 * inst, "args", args, flush=True)
while True:
    time.sleep(0.1)
"""


def stand_in(root: Path, extra: str = "", parm: bool = True) -> Path:
    """``root/build/sitl/bin/arducopter`` in a fake ArduPilot tree, with the tree's
    copter.parm unless ``parm`` is false."""
    p = root / "build/sitl/bin/arducopter"  # `stop` of the tool recognises SITL by this name
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(STAND_IN.format(python=sys.executable, extra=extra))
    p.chmod(0o755)
    if parm:
        d = root / "Tools/autotest/default_params"
        d.mkdir(parents=True, exist_ok=True)
        (d / "copter.parm").write_text("FRAME_CLASS 1\n")
    return p


@pytest.fixture()
def instance() -> Iterator[int]:
    with sitlmod.claim_instance(first=40, count=20) as n:
        yield n


def _gone(pid: int) -> bool:
    try:
        return "zombie" in Path(f"/proc/{pid}/status").read_text().lower()
    except OSError:
        return True


# ---------------------------------------------------------------- configuration

def test_ports_urls_and_home() -> None:
    assert sitlmod.mavlink_port(0) == 5760 and sitlmod.mavlink_port(3) == 5790
    assert sitlmod.mavlink_url(5) == "tcp:127.0.0.1:5810"
    assert sitlmod.parse_home("-35.36,149.16,584,353") == (-35.36, 149.16, 584.0, 353.0)
    for bad in ("1,2,3", "a,b,c,d", "95,0,0,0", "0,200,0,0", "0,0,0,400", "nan,0,0,0", "0,0,inf,0"):
        with pytest.raises(SitlError, match="home"):
            sitlmod.parse_home(bad)
    cfg = SitlConfig("/x/arducopter", instance=7, defaults=("/a.parm",))  # type: ignore[arg-type]
    assert cfg.binary == Path("/x/arducopter") and cfg.defaults == (Path("/a.parm"),)
    assert cfg.port == 5830 and cfg.url == "tcp:127.0.0.1:5830"


@pytest.mark.parametrize("kw, what", [
    ({"instance": -1}, "instance"), ({"instance": 100}, "instance"),
    ({"speedup": 0.0}, "speedup"), ({"speedup": float("nan")}, "speedup"),
    ({"speedup": 101.0}, "speedup"), ({"start_timeout_s": 0.0}, "timeout"),
    ({"home": (0.0, 0.0, 0.0)}, "home"), ({"home": (91.0, 0.0, 0.0, 0.0)}, "home"),
])
def test_bad_config_is_refused(kw: dict, what: str) -> None:
    with pytest.raises(SitlError, match=what) as e:
        SitlConfig(Path("arducopter"), **kw)
    assert isinstance(e.value, LornaError)  # the CLI's exit 2


def test_find_binary(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(sitlmod.ENV_BINARY, raising=False)
    with pytest.raises(SitlError, match=sitlmod.ENV_BINARY):
        sitlmod.find_binary()
    b = stand_in(tmp_path)
    monkeypatch.setenv(sitlmod.ENV_BINARY, str(b))
    assert sitlmod.find_binary() == b
    assert sitlmod.find_binary(b) == b
    plain = tmp_path / "plain"
    plain.write_text("")
    for bad in (tmp_path / "nope", plain, tmp_path):
        with pytest.raises(SitlError, match="not an executable"):
            sitlmod.find_binary(bad)


def test_defaults_found_beside_the_binary(tmp_path: Path) -> None:
    binary = stand_in(tmp_path, parm=False)
    assert sitlmod.defaults_beside(binary) is None
    with pytest.raises(SitlError, match="copter.parm"):
        sitlmod.default_params(binary)
    with pytest.raises(SitlError, match="copter defaults"):
        sitlmod.copter_defaults(tmp_path)
    parm = stand_in(tmp_path).parents[3] / "Tools/autotest/default_params/copter.parm"
    assert sitlmod.defaults_beside(binary) == parm.resolve() == sitlmod.default_params(binary)
    assert sitlmod.copter_defaults(tmp_path) == parm
    assert sitlmod.defaults_beside("arducopter") is None  # too short a path to be in a tree


# ---------------------------------------------------------------- sockets

def test_listening_addresses_parse_proc_tables(tmp_path: Path) -> None:
    tcp, tcp6 = tmp_path / "tcp", tmp_path / "tcp6"
    head = "  sl  local_address rem_address   st tx_queue rx_queue tr tm->when retrnsmt   uid\n"
    # 127.0.0.1:5790 listening, 0.0.0.0:5790 established (not a listener), 10.1.2.3:5800
    tcp.write_text(head + "   0: 0100007F:169E 00000000:0000 0A 00000000:00000000 00:00000000 0\n"
                   "   1: 00000000:169E 0100007F:D431 01 00000000:00000000 00:00000000 0\n"
                   "   2: 0302010A:16A8 00000000:0000 0A 00000000:00000000 00:00000000 0\n")
    # [::1]:5790 and [::]:5800 listening
    tcp6.write_text(head + "   0: 00000000000000000000000001000000:169E "
                    "00000000000000000000000000000000:0000 0A 0\n"
                    "   1: 00000000000000000000000000000000:16A8 "
                    "00000000000000000000000000000000:0000 0A 0\n")
    tables = (str(tcp), str(tcp6), str(tmp_path / "missing"))
    assert sitlmod.listening_addresses(5790, tables) == {"127.0.0.1", "::1"}
    assert sitlmod.listening_addresses(5800, tables) == {"10.1.2.3", "::"}
    assert sitlmod.listening_addresses(5810, tables) == set()
    assert sitlmod.loopback_only({"127.0.0.1", "::1"})
    assert not sitlmod.loopback_only({"127.0.0.1", "::"}) and not sitlmod.loopback_only({"0.0.0.0"})
    assert not sitlmod.loopback_only(set())


def test_listening_addresses_of_a_real_socket() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        assert sitlmod.listening_addresses(port) == set() and sitlmod.port_free(port) is False
        s.listen(1)
        assert sitlmod.listening_addresses(port) == {"127.0.0.1"} and sitlmod.port_listening(port)
    assert not sitlmod.port_listening(port) and sitlmod.port_free(port)


# ---------------------------------------------------------------- the process

def test_start_stop_on_a_stand_in(tmp_path: Path, instance: int) -> None:
    binary = stand_in(tmp_path / "src")
    sitl = ArduCopterSitl(SitlConfig(binary, instance=instance, speedup=5,
                                     home=(1.0, 2.0, 3.0, 4.0)))
    assert sitl.stop() is None and sitl.pid is None and sitl.log_tail() == ""  # not started
    with sitl:
        assert sitl.running() and sitl.url == f"tcp:127.0.0.1:{5760 + 10 * instance}"
        assert sitlmod.listening_addresses(sitl.port) == {"127.0.0.1"}
        cmd = sitl.command()
        assert cmd[0] == str(binary.resolve())
        assert cmd[cmd.index("--speedup") + 1] == "5" and cmd[cmd.index("-I") + 1] == str(instance)
        assert cmd[cmd.index("--home") + 1] == "1.0000000,2.0000000,3.00,4.0"
        parm = tmp_path / "src/Tools/autotest/default_params/copter.parm"
        assert cmd[cmd.index("--defaults") + 1] == str(parm.resolve())
        assert sitl.pid is not None and os.getpgid(sitl.pid) == sitl.pid  # own group
        with pytest.raises(SitlError, match="already started"):
            sitl.start()
        with pytest.raises(SitlError, match="in use"):
            ArduCopterSitl(SitlConfig(binary, instance=instance)).start()
        workdir = sitl.workdir
        assert workdir is not None and sitl.log_path == workdir / sitlmod.LOG_NAME
        _wait_for(lambda: "bind port" in sitl.log_tail())
    assert not sitl.running() and not workdir.exists()  # its own temporary dir: removed
    assert not sitlmod.port_listening(sitl.port) and sitlmod.port_free(sitl.port)
    assert sitl.stop() == sitl.proc.returncode  # type: ignore[union-attr]  # twice is fine


def _wait_for(cond, timeout_s: float = 10.0) -> None:  # type: ignore[no-untyped-def]
    end = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < end, "condition not met in time"
        time.sleep(0.05)


def test_given_workdir_must_be_fresh_and_is_kept(tmp_path: Path, instance: int) -> None:
    binary = stand_in(tmp_path / "src")
    used = tmp_path / "used"
    used.mkdir()
    (used / "eeprom.bin").write_bytes(b"x")
    with pytest.raises(SitlError, match="not an empty directory"):
        ArduCopterSitl(SitlConfig(binary, instance=instance), workdir=used).start()
    a_file = tmp_path / "file"
    a_file.write_text("")
    with pytest.raises(SitlError, match="not an empty directory"):
        ArduCopterSitl(SitlConfig(binary, instance=instance), workdir=a_file).start()
    assert not sitlmod.port_listening(sitlmod.mavlink_port(instance))  # refused before starting anything
    fresh = tmp_path / "new/sitl"
    with ArduCopterSitl(SitlConfig(binary, instance=instance), workdir=fresh) as sitl:
        assert sitl.workdir == fresh
    assert (fresh / sitlmod.LOG_NAME).is_file() and "bind port" in (fresh / sitlmod.LOG_NAME).read_text()


def test_bad_binary_and_defaults(tmp_path: Path, instance: int) -> None:
    with pytest.raises(SitlError, match="not an executable"):
        ArduCopterSitl(SitlConfig(tmp_path / "nope", instance=instance)).start()
    binary = stand_in(tmp_path / "src")
    with pytest.raises(SitlError, match="none.parm: no such parameter file"):
        ArduCopterSitl(SitlConfig(binary, instance=instance,
                                  defaults=(tmp_path / "none.parm",))).start()
    bare = stand_in(tmp_path / "bare", parm=False)
    with pytest.raises(SitlError, match="copter.parm"):
        ArduCopterSitl(SitlConfig(bare, instance=instance)).start()
    mine = tmp_path / "mine.parm"
    mine.write_text("SIM_SPEEDUP 1\n")
    other = tmp_path / "other.parm"
    other.write_text("")
    cmd = ArduCopterSitl(SitlConfig(bare, instance=instance, defaults=(mine, other),
                                    extra_args=("--wipe",))).command()
    assert cmd[cmd.index("--defaults") + 1] == f"{mine.resolve()},{other.resolve()}"
    assert cmd[-1] == "--wipe"


def test_exit_before_listening_reports_the_log(tmp_path: Path, instance: int) -> None:
    binary = stand_in(tmp_path / "src", extra='print("bad model", flush=True); sys.exit(3)')
    sitl = ArduCopterSitl(SitlConfig(binary, instance=instance))
    with pytest.raises(SitlError, match=r"exited with code 3 before listening[\s\S]*bad model"):
        sitl.start()
    assert not sitl.running() and sitl.workdir is not None and not sitl.workdir.exists()


def test_no_listen_in_time_is_stopped(tmp_path: Path, instance: int) -> None:
    binary = stand_in(tmp_path / "src", extra='print("waiting", flush=True); time.sleep(600)')
    sitl = ArduCopterSitl(SitlConfig(binary, instance=instance, start_timeout_s=1.0))
    with pytest.raises(SitlError, match=r"did not listen on TCP \d+ within 1 s[\s\S]*waiting"):
        sitl.start()
    assert not sitl.running() and sitl.proc is not None and sitl.proc.returncode == -15


def test_not_loopback_only_is_warned(tmp_path: Path, instance: int,
                                     monkeypatch: pytest.MonkeyPatch,
                                     caplog: pytest.LogCaptureFixture) -> None:
    # tests start no server on other interfaces: the unpatched SITL's every-interface
    # listener is what /proc would show
    real = sitlmod.listening_addresses
    monkeypatch.setattr(sitlmod, "listening_addresses",
                        lambda port, *a: real(port, *a) | ({"0.0.0.0"} if real(port, *a) else set()))
    with caplog.at_level(logging.WARNING, logger=sitlmod.__name__), \
            ArduCopterSitl(SitlConfig(stand_in(tmp_path / "src"), instance=instance)):
        pass
    assert any("not on loopback only" in r.getMessage() for r in caplog.records)
    caplog.clear()
    monkeypatch.setattr(sitlmod, "listening_addresses", real)
    with caplog.at_level(logging.WARNING, logger=sitlmod.__name__), \
            ArduCopterSitl(SitlConfig(stand_in(tmp_path / "src"), instance=instance)):
        pass
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]


def test_stop_ends_the_whole_group_and_escalates(tmp_path: Path, instance: int) -> None:
    # a stand-in that ignores SIGTERM and leaves a grandchild in its group
    extra = ('signal.signal(signal.SIGTERM, signal.SIG_IGN)\n'
             'c = subprocess.Popen(["sleep", "600"])\n'
             f'open({str(tmp_path / "child.pid")!r}, "w").write(str(c.pid))')
    sitl = ArduCopterSitl(SitlConfig(stand_in(tmp_path / "src", extra=extra), instance=instance))
    sitl.start()
    _wait_for(lambda: (tmp_path / "child.pid").is_file() and (tmp_path / "child.pid").read_text())
    child = int((tmp_path / "child.pid").read_text())
    assert os.getpgid(child) == sitl.pid
    t0 = time.monotonic()
    assert sitl.stop(timeout_s=1.0) == -9  # SIGTERM ignored: killed
    assert time.monotonic() - t0 >= 1.0
    _wait_for(lambda: _gone(child))


def test_claim_instance_locks_and_skips_busy_ports() -> None:
    with sitlmod.claim_instance(first=60, count=3) as a, sitlmod.claim_instance(first=60, count=3) as b:
        assert a != b and {a, b} <= {60, 61, 62}
        with sitlmod.claim_instance(first=60, count=3) as c:
            assert c not in (a, b)
            with pytest.raises(SitlError, match="no free SITL instance among 60..62"), \
                    sitlmod.claim_instance(first=60, count=3):
                pass
    with socket.socket() as s:  # something else listening on instance 60's port
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", sitlmod.mavlink_port(60)))
        s.listen(1)
        with sitlmod.claim_instance(first=60, count=3) as n:
            assert n != 60
    with sitlmod.claim_instance(first=60, count=1) as n:  # released again
        assert n == 60
    for first, count in ((-1, 2), (0, 0), (99, 2)):
        with pytest.raises(SitlError, match="expected a range"), sitlmod.claim_instance(first, count):
            pass
