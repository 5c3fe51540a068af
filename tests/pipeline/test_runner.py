"""The closed loop of the demo (jezero, 100 m cruise): it must land on a spot that is safe in
the ground truth, and leave a complete run folder (tlog readable by pymavlink's mavlogdump)."""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lorna_geo.config import LornaConfig
from lorna_geo.core.dem import Dem
from lorna_geo.core.landing_site import load_sites
from lorna_geo.pipeline.flight_report import summary_text
from lorna_geo.pipeline.live import place_under_home
from lorna_geo.pipeline.runner import PoseDrift, faults_for, fly
from lorna_geo.sim.terrain import TerrainConfig, generate_terrain

LANDING_KEYS = {"landed", "position", "safe_in_ground_truth", "flight_seconds", "wall_seconds",
                "sites_discarded", "outcome"}


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    # the demo's own mission: 100 m cruise over the 150 m jezero terrain, seed 0
    out = tmp_path_factory.mktemp("fly") / "run"
    result = fly("jezero", out, LornaConfig(), seed=0)
    return out, result


def test_lands_safely_in_ground_truth(flight):
    out, r = flight
    assert set(r) >= LANDING_KEYS
    assert r["landed"] and r["outcome"].startswith("landed")
    assert r["safe_in_ground_truth"], f"touchdown {r['position']} is a hazard in ground truth"
    truth = Dem.load_npz(out / "ground_truth" / "dem.npz")
    i, j = truth.world_to_cell(r["position"][0], r["position"][1])
    assert truth.safe[int(i), int(j)]
    # touched down on the terrain, near the site it verified
    assert abs(r["position"][2] - truth.sample(r["position"][0], r["position"][1])) < 0.1
    # terrain-relative navigation over the site: the rig images measure the drift of the
    # estimate since the verification began, and the touchdown follows it
    assert r["miss_distance_m"] < 0.15
    reg = json.loads((out / "report.json").read_text())["registrations"]
    ok = [g for g in reg if g["ok"]]
    assert len(ok) >= 3
    err = [np.hypot(*np.subtract(g["delta_xy"], g["true_delta_xy"])) for g in ok]
    assert np.median(err) < 0.02 and max(err) < 0.08, err
    # lock-step never waits on the wall clock: the flight costs less CPU than it simulates
    # (CPU, not wall, time: the machine is shared)
    assert r["flight_seconds"] > r["cpu_seconds"]
    # the stages partition the flight's wall time (the run folder's writing is not in it)
    st = r["stage_seconds"]
    assert {"terrain", "scene", "setup", "vehicle", "render", "sfm", "stereo", "map", "detect",
            "perception_other", "autonomy"} == set(st)
    assert all(v >= 0 for v in st.values())
    assert sum(st.values()) == pytest.approx(r["wall_seconds"], abs=0.05)


def test_mono_rangefinder_feeds_the_cruise_sfm(flight, tmp_path):
    """runner.mono_rangefinder: every cruise keyframe starts a laser-spot track (its range
    enters the window BA), and the demo's flight still lands safe; off (the default), none."""
    out, _ = flight
    off = json.loads((out / "report.json").read_text())["perception"]
    assert off["sfm_laser_keyframes"] == 0 < off["sfm_keyframes"]
    cfg = LornaConfig()
    cfg = dataclasses.replace(cfg, runner=dataclasses.replace(cfg.runner, mono_rangefinder=True))
    r = fly("jezero", tmp_path / "rf", cfg, seed=0)
    assert r["landed"] and r["safe_in_ground_truth"]
    on = json.loads((tmp_path / "rf" / "report.json").read_text())["perception"]
    assert on["sfm_laser_keyframes"] == on["sfm_keyframes"] > 0


def test_run_folder_is_complete(flight):
    out, r = flight
    for name in ("landing.json", "sites.json", "sites_timeline.json", "trajectory.png",
                 "altitude.png", "flight.tlog", "config.yaml", "report.json", "report.md",
                 "dem_layer0.npz", "dem_layer3.npz", "ground_truth/dem.npz", "cloud.ply"):
        assert (out / name).is_file(), name
    assert json.loads((out / "landing.json").read_text())["position"] == r["position"]
    load_sites(out / "sites.json")
    layer = Dem.load_npz(out / "dem_layer3.npz")
    assert layer.observed is not None and layer.observed.any()
    assert not list(out.rglob("*.tmp*")), "temporary files left behind"


def test_tlog_reads_with_mavlogdump(flight):
    out, _ = flight
    tool = shutil.which("mavlogdump.py") or str(Path(sys.executable).parent / "mavlogdump.py")
    r = subprocess.run([sys.executable, tool, "--types", "HEARTBEAT,EXTENDED_SYS_STATE",
                        str(out / "flight.tlog")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "HEARTBEAT" in r.stdout and "EXTENDED_SYS_STATE" in r.stdout
    assert "MAV_LANDED_STATE_ON_GROUND" in r.stdout or "landed_state : 1" in r.stdout \
        or "'landed_state': 1" in r.stdout or "landed_state=1" in r.stdout.replace(" ", "")


def test_summary_text_names_the_outcome(flight):
    _, r = flight
    text = summary_text(r)
    assert "safe in ground truth: YES" in text and "wall time" in text


def test_pose_drift_grows_like_a_random_walk():
    finals = []
    for s in range(200):
        d = PoseDrift(np.random.default_rng(s), 0.5, 1.0, 60.0)
        for t in np.arange(0.5, 240.01, 0.5):
            d.advance(float(t))
        finals.append(d.dpos[0])
    # σ after 240 s = 0.5 m · √(240/60) = 1.0 m
    assert 0.8 < float(np.std(finals)) < 1.2


def test_unknown_fault_is_a_user_error():
    from lorna_geo.core.errors import LornaError

    with pytest.raises(LornaError, match="unknown fault"):
        faults_for("gremlins", np.random.default_rng(0))


def test_demo_and_fly_commands_parse_and_write_summary(flight, tmp_path):
    from lorna_geo.cli.main import build_parser
    from lorna_geo.pipeline.flight_report import write_summary

    _, r = flight
    write_summary(str(tmp_path), r)  # a str path, as the CLI passes it
    assert "safe in ground truth" in (tmp_path / "summary.txt").read_text()
    args = build_parser().parse_args(["demo", "--out", str(tmp_path / "d"), "--seed", "2"])
    assert args.command == "demo" and args.seed == 2
    args = build_parser().parse_args(["fly", "--scenario", "rocky", "--fault", "battery_drop@30,value=25"])
    assert args.fault == ["battery_drop@30,value=25"]


def test_place_under_home_moves_dem_rocks_and_craters_together() -> None:
    ter = generate_terrain(TerrainConfig(size_m=20.0, resolution_m=0.2, rock_abundance_k=0.05,
                                         crater_density_per_km2=2.0e4),
                           np.random.default_rng(3))
    assert ter.rocks, "the test terrain needs rocks"
    home = (105.0, -42.0, 7.5)
    moved = place_under_home(ter, home)
    assert float(moved.dem.sample(home[0], home[1])) == pytest.approx(home[2], abs=1e-4)
    dx, dy = moved.dem.x0 - ter.dem.x0, moved.dem.y0 - ter.dem.y0
    assert (dx, dy) == pytest.approx((105.0, -42.0))
    for a, b in zip(ter.rocks, moved.rocks, strict=True):
        assert (b.x - a.x, b.y - a.y) == pytest.approx((dx, dy))
        # the rock's top is still on the moved DEM where it was on the original
        assert float(moved.dem.sample(b.x, b.y)) - float(ter.dem.sample(a.x, a.y)) == \
            pytest.approx(home[2] - float(ter.dem.sample(0.0, 0.0)), abs=1e-3)
    assert len(moved.craters) == len(ter.craters)
    for a, b in zip(ter.craters, moved.craters, strict=True):
        assert (b.x - a.x, b.y - a.y) == pytest.approx((dx, dy))


def test_montecarlo_flights_end_by_the_battery_not_by_the_harness() -> None:
    """A Monte Carlo flight that keeps searching must meet the battery failsafe (an
    emergency landing) before the harness's time cap: the cap lies beyond the time the
    battery takes to empty at hover current."""
    from lorna_geo.flight.config import VehicleConfig
    from lorna_geo.pipeline.runner import montecarlo_runner_config

    v = VehicleConfig()
    empty_s = v.battery_capacity_mah * 3.6 / v.hover_current_a
    assert montecarlo_runner_config().max_flight_s > empty_s


def test_runner_config_refuses_a_negative_thread_count():
    from lorna_geo.pipeline.config import RunnerConfig

    with pytest.raises(ValueError, match="threads"):
        RunnerConfig(threads=-1)


def test_fit_mission_moves_a_leg_into_a_small_terrain() -> None:
    """hirise is 71 m wide: the default mission (start (-40, 0), 80 m east) is moved and
    shortened to lie inside it less the margin; a mission that fits is left alone."""
    from lorna_geo.pipeline.config import RunnerConfig
    from lorna_geo.pipeline.live import fit_mission

    rc = RunnerConfig()
    small = fit_mission(rc, (-35.35, 35.35, -60.5, 60.5), 8.0)
    (sx, sy), L = small.start_xy, small.cruise_length_m
    assert sx >= -35.35 + 8.0 - 1e-9 and sx + L <= 35.35 - 8.0 + 1e-9
    assert pytest.approx(70.7 - 16.0) == L
    assert sy == 0.0
    assert fit_mission(rc, (-75.0, 75.0, -75.0, 75.0), 8.0) is rc
    north = fit_mission(dataclasses.replace(rc, cruise_heading_deg=90.0, start_xy=(0.0, 50.0)),
                         (-35.35, 35.35, -60.5, 60.5), 8.0)
    assert north.start_xy[1] + north.cruise_length_m <= 60.5 - 8.0 + 1e-9
