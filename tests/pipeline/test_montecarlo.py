"""Monte Carlo on dask.distributed with real (short) closed-loop trials: a run against a
scheduler + two workers started on 127.0.0.1 equals the local run for the same seeds, and
a run killed midway finishes only the remaining trials when started again."""

from __future__ import annotations

import csv
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from lorna_geo.pipeline.montecarlo import (
    MonteCarloConfig,
    pending_trials,
    plan_trials,
    run_montecarlo,
)

# Short real flights: take-off, cruise and the start of the landing on a small terrain.
OPTIONS = {"quick": True, "max_flight_s": 45.0}
CFG = MonteCarloConfig(seed=11, scenarios=("jezero", "cratered"), faults=(None, "command_delay"))
BIN = Path(sys.executable).parent
COMPARED = ["trial", "seed", "scenario", "fault", "outcome", "landed", "safe_in_ground_truth",
            "flight_seconds", "sites_discarded", "x", "y", "z"]


def _rows(out: Path) -> list[dict[str, str]]:
    with open(out / "results.csv") as f:
        return [{k: r[k] for k in COMPARED} for r in csv.DictReader(f)]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def local_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("mc_local")
    summary = run_montecarlo(2, out, CFG, workers=2, options=OPTIONS)
    return out, summary


def test_local_run_writes_table_summary_and_plots(local_run):
    out, s = local_run
    assert s["trials"] == 2 and len(_rows(out)) == 2
    for name in ("results.csv", "summary.json", "summary.md", "montecarlo.png", "plan.json"):
        assert (out / name).is_file(), name
    assert "Wilson" in (out / "summary.md").read_text()
    # two local workers share the cores instead of each taking all of them
    plan = json.loads((out / "plan.json").read_text())
    assert plan["options"]["threads"] == max(1, (os.cpu_count() or 1) // 2)
    # the library versions are kept with the trials and summed up
    assert s["packages"][0]["trials"] == 2
    assert s["packages"][0]["packages"]["opencv-contrib-python-headless"] != "absent"
    assert "libraries of 2 trial(s): numpy" in (out / "summary.md").read_text()
    assert all(float(r["flight_seconds"]) > 0 for r in _rows(out))


def test_scheduler_run_equals_local_run(local_run, tmp_path):
    out_local, _ = local_run
    port = _free_port()
    addr = f"tcp://127.0.0.1:{port}"
    env = {**os.environ, "DASK_DISTRIBUTED__WORKER__DAEMON": "False"}
    procs = [subprocess.Popen([str(BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port",
                               str(port), "--no-dashboard"], env=env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, start_new_session=True)]
    try:
        time.sleep(2.0)
        for _ in range(2):
            procs.append(subprocess.Popen(
                [str(BIN / "dask"), "worker", addr, "--nthreads", "1", "--nworkers", "1",
                 "--no-dashboard"], env=env, stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL, start_new_session=True))
        from distributed import Client

        with Client(addr, timeout=60) as c:
            c.wait_for_workers(2, timeout=120)
            assert len(c.scheduler_info()["workers"]) == 2
        run_montecarlo(2, tmp_path, CFG, scheduler=addr, options=OPTIONS)
        assert _rows(tmp_path) == _rows(out_local)
    finally:
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in procs:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(timeout=10)


def test_killed_run_resumes_with_the_remaining_trials_only(tmp_path):
    n = 3
    cmd = [str(BIN / "lorna-geo"), "-q", "montecarlo", "--trials", str(n), "--workers", "1",
           "--out", str(tmp_path), "--seed", str(CFG.seed), "--scenarios", "jezero,cratered",
           "--no-faults", "--quick", "--max-flight-s", str(OPTIONS["max_flight_s"])]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    trials = tmp_path / "trials"
    try:
        deadline = time.monotonic() + 400
        while time.monotonic() < deadline and not list(trials.glob("trial_*.json")):
            assert proc.poll() is None, "the run ended before it could be killed"
            time.sleep(0.5)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    done_before = {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in trials.glob("trial_*.json")}
    assert 1 <= len(done_before) < n
    assert not list(trials.glob("*.tmp*"))
    cfg = MonteCarloConfig(seed=CFG.seed, scenarios=("jezero", "cratered"), faults=(None,))
    specs = plan_trials(n, cfg)
    todo = pending_trials(tmp_path, specs)
    assert {s.name + ".json" for s in todo} == {s.name + ".json" for s in specs} - set(done_before)
    summary = run_montecarlo(n, tmp_path, cfg, workers=1, options=OPTIONS)
    assert summary["trials"] == n
    for name, (mtime, data) in done_before.items():
        p = trials / name
        assert p.stat().st_mtime_ns == mtime and p.read_bytes() == data, f"{name} was rerun"
