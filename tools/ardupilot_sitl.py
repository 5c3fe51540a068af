#!/usr/bin/env python3
"""Build ArduCopter SITL (software in the loop), and start and stop it by PID, for flying
lorna_geo against a real autopilot.

    python tools/ardupilot_sitl.py build --src /work/ardupilot
    python tools/ardupilot_sitl.py start --binary BIN --instance 0 --speedup 1 \\
        --home=-35.363261,149.165230,584,353
    lorna-geo fly --scenario jezero --connect tcp:127.0.0.1:5760
    python tools/ardupilot_sitl.py status
    python tools/ardupilot_sitl.py stop --instance 0

``build`` needs an ArduPilot checkout whose submodules are already there (this script never
touches the network; see docs/ardupilot-sitl.md for getting the sources with git). It
applies ``tools/ardupilot_sitl_loopback.patch`` (SITL listens on 127.0.0.1 only), then runs
``waf configure --board sitl`` and ``waf copter``; run it with a Python that has ArduPilot's
build modules (empy 3.3.4, pexpect, future, lxml, pyserial, numpy, dronecan, pymavlink).

Starting SITL is :mod:`lorna_geo.flight.sitl`'s job (the project's one launcher: fresh
working directory, port checks, the wait until it listens, the loopback check, process
group stop); this script only adds the supervised, PID-file form. SITL exits when its
parent process goes away (it polls ``kill(parent_pid, 0)``), so ``start`` leaves a small
supervisor process as that parent; ``stop`` signals the supervisor, which stops SITL. In
Python use :class:`lorna_geo.flight.sitl.ArduCopterSitl` (the calling process is the
parent); :func:`SitlInstance` here is its keyword-argument shorthand::

    with SitlInstance(binary, instance=5, speedup=5, defaults=copter_defaults(src)) as sitl:
        link = MavLink(sitl.url)

MAVLink is on TCP 5760 + 10·instance. SITL waits for its first TCP client before it boots,
so the EKF's wait for GPS (about 41 s at speed-up 1, 8 s at 5) starts at that connect.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from types import FrameType

# the launcher lives in the package; this script also runs from a checkout with a Python
# that does not have lorna_geo installed (ArduPilot's build venv, which has numpy)
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from lorna_geo.flight.sitl import DEFAULT_HOME as _HOME  # noqa: E402
from lorna_geo.flight.sitl import (  # noqa: E402
    ArduCopterSitl,
    SitlConfig,
    SitlError,
    copter_defaults,
    defaults_beside,
    listening_addresses,
    mavlink_port,
    mavlink_url,
    parse_home,
    port_free,
    signal_group,
)

__all__ = ["SitlError", "SitlInstance", "build", "copter_defaults", "defaults_beside",
           "listening_addresses", "main", "mavlink_port", "mavlink_url", "parse_home", "port_free"]

log = logging.getLogger("ardupilot_sitl")

DEFAULT_HOME = ",".join(str(v) for v in _HOME)  # --home text: ArduPilot's own test field (CMAC)
PATCH = Path(__file__).resolve().with_name("ardupilot_sitl_loopback.patch")
RUN_DIR = Path(tempfile.gettempdir()) / "ardupilot-sitl"
# a file of each submodule `waf copter` needs: checked before building, to fail clearly
SUBMODULE_FILES = (
    "modules/waf/waf-light",
    "modules/mavlink/message_definitions/v1.0/ardupilotmega.xml",
    "modules/mavlink/pymavlink/setup.py",
    "modules/littlefs/lfs.h",
    "modules/lwip/src/include/lwip/opt.h",
    "modules/DroneCAN/libcanard/canard.h",
    "modules/DroneCAN/DSDL/uavcan",
    "modules/DroneCAN/dronecan_dsdlc/dronecan_dsdlc.py",
    "modules/DroneCAN/pydronecan/setup.py",
)


def SitlInstance(binary: str | Path, *, instance: int = 0, speedup: float = 1.0,
                 home: str = DEFAULT_HOME, defaults: str | Path | None = None,
                 workdir: str | Path | None = None, model: str = "+",
                 extra_args: Sequence[str] = (), listen_timeout_s: float = 30.0) -> ArduCopterSitl:
    """An :class:`ArduCopterSitl` from keyword arguments and a ``--home`` text (the form this
    script's command line and tools/record_sitl_tlog.py use). ``defaults`` None: copter.parm
    of the tree the binary was built in."""
    cfg = SitlConfig(Path(binary), defaults=(Path(defaults),) if defaults is not None else (),
                     instance=instance, speedup=speedup, model=model, home=parse_home(home),
                     start_timeout_s=listen_timeout_s, extra_args=tuple(extra_args))
    return ArduCopterSitl(cfg, workdir=workdir)


# ---------------------------------------------------------------- build

def check_sources(src: Path) -> None:
    if not (src / "wscript").is_file() or not (src / "ArduCopter").is_dir():
        raise SitlError(f"{src}: not an ArduPilot source tree (no wscript / ArduCopter)")
    missing = [f for f in SUBMODULE_FILES if not (src / f).exists()]
    if missing:
        raise SitlError(f"{src}: submodule sources missing: {', '.join(missing)}; check out each "
                        "submodule at the commit `git ls-tree HEAD modules/...` records "
                        "(docs/ardupilot-sitl.md)")


def apply_loopback_patch(src: Path, patch: Path = PATCH) -> str:
    """Apply the bind-to-127.0.0.1 patch once: 'applied' or 'already applied'."""
    def git_apply(*args: str) -> bool:
        r = subprocess.run(["git", "-C", str(src), "apply", *args, str(patch)],
                           capture_output=True, text=True)
        return r.returncode == 0

    if git_apply("--reverse", "--check"):
        return "already applied"
    if not git_apply("--check"):
        raise SitlError(f"{patch.name} applies neither forwards nor backwards to {src}; "
                        "is this ArduPilot 4.7 (90700977c5)? Re-make the patch for this version")
    if not git_apply():
        raise SitlError(f"git apply {patch} failed in {src}")
    return "applied"


def build(src: str | Path, python: str = sys.executable, jobs: int | None = None) -> Path:
    """Patch, configure (board sitl) and build ArduCopter; returns the binary. Idempotent:
    a second run finds the patch applied and waf rebuilds nothing."""
    src = Path(src).resolve()
    check_sources(src)
    log.info("loopback patch: %s", apply_loopback_patch(src))
    env = dict(os.environ)
    # waf and the generators it runs (mavgen, dronecan_dsdlc, empy) use this Python
    env["PATH"] = f"{Path(python).parent}{os.pathsep}{env.get('PATH', '')}"
    waf = [python, str(src / "waf")]
    steps = [waf + ["configure", "--board", "sitl", "--no-submodule-update"],
             waf + ["copter"] + ([f"-j{jobs}"] if jobs else [])]
    for cmd in steps:
        log.info("running %s", " ".join(cmd))
        if subprocess.run(cmd, cwd=src, env=env).returncode != 0:
            raise SitlError(f"{' '.join(cmd[1:])} failed in {src} (see its output above)")
    binary = src / "build/sitl/bin/arducopter"
    if not binary.is_file():
        raise SitlError(f"build finished but {binary} is missing")
    return binary


# ---------------------------------------------------------------- CLI: supervised instances

def pid_file(instance: int, run_dir: Path = RUN_DIR) -> Path:
    return run_dir / f"instance-{instance}.json"


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def read_pid_file(instance: int, run_dir: Path = RUN_DIR) -> dict[str, object] | None:
    p = pid_file(instance, run_dir)
    if not p.is_file():
        return None
    try:
        info = json.loads(p.read_text())
    except (OSError, ValueError) as e:
        raise SitlError(f"{p}: unreadable PID file ({e})") from e
    if not isinstance(info, dict):
        raise SitlError(f"{p}: expected a JSON object")
    return info


def _alive(pid: object, needle: str) -> bool:
    """Process ``pid`` runs and is what we started (its command line names ``needle``):
    a PID reused by an unrelated process after a crash is never signalled."""
    return isinstance(pid, int) and pid > 0 and needle in _cmdline(pid)


def supervise(args: argparse.Namespace) -> int:
    """Parent of one SITL (which exits when its parent goes away): start it, record the PIDs,
    wait; on SIGTERM/SIGINT stop it."""
    run_dir = Path(args.run_dir)
    sitl = SitlInstance(args.binary, instance=args.instance, speedup=args.speedup, home=args.home,
                        defaults=args.defaults, workdir=args.workdir, model=args.model)
    stopping = False

    def on_signal(signum: int, frame: FrameType | None) -> None:
        nonlocal stopping
        stopping = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    pf = pid_file(args.instance, run_dir)
    try:
        sitl.start()
        _write_json(pf, {"instance": sitl.instance, "url": sitl.url, "supervisor_pid": os.getpid(),
                         "sitl_pid": sitl.pid, "workdir": str(sitl.workdir),
                         "binary": str(sitl.binary.resolve()), "command": sitl.command()})
        while not stopping and sitl.running():
            time.sleep(0.2)
        return 0
    except SitlError as e:
        _write_json(pf.with_suffix(".error"), {"error": str(e)})
        return 2
    finally:
        sitl.stop()
        pf.unlink(missing_ok=True)


def _write_json(path: Path, obj: object) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1) + "\n")
    os.replace(tmp, path)


def cmd_build(args: argparse.Namespace) -> int:
    print(build(args.src, python=args.python, jobs=args.jobs))
    return 0


def cmd_start(args: argparse.Namespace) -> int:
    run_dir = Path(args.run_dir)
    info = read_pid_file(args.instance, run_dir)
    if info is not None and _alive(info.get("supervisor_pid"), "ardupilot_sitl.py"):
        raise SitlError(f"instance {args.instance} already runs (supervisor pid "
                        f"{info['supervisor_pid']}); stop it first")
    pid_file(args.instance, run_dir).unlink(missing_ok=True)
    err = pid_file(args.instance, run_dir).with_suffix(".error")
    err.unlink(missing_ok=True)
    parse_home(args.home)
    workdir = args.workdir or tempfile.mkdtemp(prefix=f"instance-{args.instance}-",
                                               dir=_mkdir(run_dir))
    cmd = [sys.executable, str(Path(__file__).resolve()), "--run-dir", str(run_dir), "_supervise",
           "--binary", args.binary, "--instance", str(args.instance), "--speedup", str(args.speedup),
           f"--home={args.home}", "--model", args.model, "--workdir", str(workdir)]
    defaults = args.defaults or defaults_beside(args.binary)
    if defaults:
        cmd += ["--defaults", str(defaults)]
    sup_log = pid_file(args.instance, run_dir).with_suffix(".log")
    # the supervisor outlives this command: a session of its own, no terminal
    sup = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                           stderr=open(sup_log, "wb"),  # noqa: SIM115
                           start_new_session=True)
    end = time.monotonic() + 40.0
    while time.monotonic() < end:
        if pid_file(args.instance, run_dir).is_file():
            info = read_pid_file(args.instance, run_dir) or {}
            print(f"SITL instance {args.instance} pid {info.get('sitl_pid')} (supervisor {sup.pid}), "
                  f"workdir {workdir}")
            print(info.get("url"))
            return 0
        if sup.poll() is not None:
            why = json.loads(err.read_text())["error"] if err.is_file() else \
                sup_log.read_text(errors="replace")[-2000:]
            raise SitlError(f"SITL instance {args.instance} did not start: {why}")
        time.sleep(0.1)
    signal_group(sup.pid, signal.SIGTERM)
    raise SitlError(f"SITL instance {args.instance} did not start within 40 s (workdir {workdir})")


def _mkdir(d: Path) -> Path:
    d.mkdir(parents=True, exist_ok=True)
    return d


def cmd_stop(args: argparse.Namespace) -> int:
    run_dir = Path(args.run_dir)
    info = read_pid_file(args.instance, run_dir)
    if info is None:
        raise SitlError(f"instance {args.instance}: no PID file {pid_file(args.instance, run_dir)} "
                        "(not started with this tool, or already stopped)")
    sup, sitl = info.get("supervisor_pid"), info.get("sitl_pid")
    if _alive(sup, "ardupilot_sitl.py"):
        assert isinstance(sup, int)
        os.kill(sup, signal.SIGTERM)  # the supervisor stops SITL, then exits
        end = time.monotonic() + 15.0
        while time.monotonic() < end and _alive(sup, "ardupilot_sitl.py"):
            time.sleep(0.1)
    if _alive(sitl, "arducopter"):  # supervisor killed hard: end SITL's own group
        assert isinstance(sitl, int)
        signal_group(sitl, signal.SIGTERM)
        time.sleep(1.0)
        if _alive(sitl, "arducopter"):
            signal_group(sitl, signal.SIGKILL)
    pid_file(args.instance, run_dir).unlink(missing_ok=True)
    print(f"stopped SITL instance {args.instance}")
    return 0


def cmd_status(args: argparse.Namespace) -> int:
    run_dir = Path(args.run_dir)
    files = sorted(run_dir.glob("instance-*.json")) if run_dir.is_dir() else []
    if not files:
        print("no SITL instance started by this tool")
    for f in files:
        info = json.loads(f.read_text())
        n = int(info["instance"])
        up = _alive(info.get("sitl_pid"), "arducopter")
        addrs = sorted(listening_addresses(mavlink_port(n))) if up else []
        print(f"instance {n}: {'running' if up else 'dead'} pid {info.get('sitl_pid')} "
              f"url {info.get('url')} listening on {addrs or '-'} workdir {info.get('workdir')}")
    return 0


def make_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run-dir", default=str(RUN_DIR), help=f"PID files (default {RUN_DIR})")
    sub = ap.add_subparsers(dest="cmd", required=True, metavar="{build,start,stop,status}")
    b = sub.add_parser("build", help="patch (loopback), configure and build ArduCopter SITL")
    b.add_argument("--src", required=True, help="ArduPilot source tree with its submodules")
    b.add_argument("--python", default=sys.executable,
                   help="Python with ArduPilot's build modules (default: this one)")
    b.add_argument("--jobs", type=int, default=None, help="parallel compile jobs (waf -j)")
    b.set_defaults(func=cmd_build)
    for name in ("start", "_supervise"):  # _supervise: the parent process `start` leaves
        s = sub.add_parser(name, **({"help": "start a supervised SITL, print its MAVLink URL"}
                                    if name == "start" else {}))
        s.add_argument("--binary", required=True, help="build/sitl/bin/arducopter")
        s.add_argument("--instance", type=int, default=0, help="-I N: MAVLink on TCP 5760+10N")
        s.add_argument("--speedup", type=float, default=1.0, help="simulation speed-up")
        s.add_argument("--home", default=DEFAULT_HOME,
                       help="LAT,LON,ALT,HDG; write --home=-35.3,... when it starts with a minus")
        s.add_argument("--defaults", help="parameter defaults (default: Tools/autotest/default_params/"
                       "copter.parm of the tree the binary was built in, if there)")
        s.add_argument("--workdir", help="fresh working directory (default: a new one)")
        s.add_argument("--model", default="+", help="SITL frame model")
        s.set_defaults(func=cmd_start if name == "start" else supervise)
    st = sub.add_parser("stop", help="stop the instance started with `start`")
    st.add_argument("--instance", type=int, required=True)
    st.set_defaults(func=cmd_stop)
    sub.add_parser("status", help="list instances started with `start`").set_defaults(func=cmd_status)
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    args = make_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except SitlError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
