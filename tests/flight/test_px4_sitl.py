"""A flight against a real PX4 SITL (SIH quadrotor, no Gazebo): OFFBOARD with a setpoint
stream, arm, the landing tree, LAND, the disarm. Runs when LORNA_PX4_SITL names a PX4
tree built with ``tools/px4_sitl.sh build``; each test starts a fresh instance with
``tools/px4_sitl.sh start`` and always stops it. PX4's SIH hover wanders ±0.3 m, so the
run must judge its hold by that wander (docs/flight.md) to land at all."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.quick_mission import quick_mission_yaml

ROOT = Path(__file__).resolve().parents[2]
PX4 = os.environ.get("LORNA_PX4_SITL")
pytestmark = pytest.mark.skipif(
    not PX4 or not (Path(PX4) / "build/px4_sitl_lorna/bin/px4").is_file(),
    reason="LORNA_PX4_SITL does not name a PX4 tree built with tools/px4_sitl.sh build")
INSTANCE = 7  # UDP 14547, system id 8: clear of interactive runs on 0..6


def _sh(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["bash", str(ROOT / "tools/px4_sitl.sh"), *args], capture_output=True,
                          text=True, timeout=120)


def test_px4_sih_flies_the_landing_tree_and_lands(tmp_path: Path) -> None:
    start = _sh("start", str(PX4), str(INSTANCE))
    assert start.returncode == 0, start.stderr
    url = start.stdout.strip().splitlines()[-1]
    assert url == f"udpin:127.0.0.1:{14540 + INSTANCE}"
    try:
        cfg = tmp_path / "cfg.yaml"
        cfg.write_text(quick_mission_yaml() + f"flight:\n  link:\n    target_system: {INSTANCE + 1}\n")
        r = subprocess.run([sys.executable, "-m", "lorna_geo.cli.main", "fly", "--scenario", "jezero",
                            "--seed", "0", "--config", str(cfg), "--connect", url,
                            "--out", str(tmp_path / "run")], capture_output=True, text=True, timeout=1200)
    finally:
        stop = _sh("stop", str(INSTANCE))
    assert stop.returncode == 0, stop.stderr
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads((tmp_path / "run" / "landing.json").read_text())
    # what PX4 reported: airborne, on the ground by EXTENDED_SYS_STATE, disarmed
    assert res["took_off"] and res["landed"] and res["landed_state"] == "ON_GROUND", res["outcome"]
    assert res["disarmed"] is True
    # the hold widened to what the wander allowed, inside the verified site's safe radius
    log = r.stderr
    if res["outcome"] == "landed":
        assert "the hover wanders" in log
        assert res["safe_in_ground_truth"] is True
        assert res["miss_distance_m"] < 0.8  # SIH's descent drifts; campaign: 0.10-0.34 m
    else:  # an emergency landing must still say why and be judged
        assert res["outcome"] == "landed (emergency)" and res["safe_in_ground_truth"] is not None
