"""Closed-loop benchmark (issue 26): the real-time factor of one short lock-step Monte Carlo
trial (simulated seconds flown per wall second and per CPU second), with the wall seconds of
each of its stages (:func:`lorna_geo.pipeline.runner.fly`'s ``stage_seconds``: terrain,
scene build, rendering, SfM, the stereo rig, the map, detection, the simulated vehicle,
the autonomy with its MAVLink link).

Reference measured in the same run: the simulated vehicle and its MAVLink link alone,
stepped in lock-step for the same simulated seconds at the same control period and
telemetry rates, no camera and no perception — the ceiling of the closed loop's real-time
factor on this machine now. The issue's target (30×) is a stated figure beside them.

One thread per flight, as a Monte Carlo run with two workers on two cores gives each.
"""

from __future__ import annotations

import logging
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

from lorna_geo.config import LornaConfig
from lorna_geo.flight.mavlink_link import MavLink
from lorna_geo.flight.vehicle import SimVehicle
from lorna_geo.pipeline.montecarlo import MonteCarloConfig, plan_trials
from lorna_geo.pipeline.runner import fly_trial
from lorna_geo.sim.scenarios import clear_terrain_cache

log = logging.getLogger(__name__)

#: the default plan's trial flown (cratered, no fault: lands after ~2 simulated minutes)
TRIAL_INDEX = 2
#: issue 26's target for the closed loop (simulated seconds per wall second, MC median)
TARGET_RTF = 30.0


def _vehicle_link_rtf(sim_s: float) -> float:
    """Simulated seconds per wall second of the lock-step vehicle and link alone."""
    cfg = LornaConfig()
    dt = cfg.runner.control_dt_s
    with SimVehicle(cfg.flight.vehicle, listen="udpin:127.0.0.1:0") as v, \
            MavLink(v.client_url, clock=v.clock) as link:
        link.set_telemetry_rates(cfg.flight.link.telemetry_rate_hz)
        w0, t0 = time.perf_counter(), v.t
        while v.t - t0 < sim_s:
            v.advance(dt)
            link.poll()
        return (v.t - t0) / (time.perf_counter() - w0)


def run(quick: bool = False) -> dict[str, Any]:
    spec = plan_trials(TRIAL_INDEX + 1, MonteCarloConfig())[TRIAL_INDEX]
    repeats = 1 if quick else 3
    walls, cpus, refs, stages, landings = [], [], [], [], []
    flown = 0.0
    for _ in range(repeats):
        clear_terrain_cache()  # each repeat builds its terrain, as a trial of a new seed does
        with tempfile.TemporaryDirectory() as d:
            c0 = time.process_time()
            r = fly_trial(spec, Path(d) / "run", quick=quick, outputs="light", threads=1)
            cpus.append(time.process_time() - c0)
        walls.append(float(r["wall_seconds"]))
        stages.append(r["stage_seconds"])
        landings.append((r["outcome"], tuple(r["position"])))
        flown = float(r["flight_seconds"])
        refs.append(_vehicle_link_rtf(flown))
    wall, cpu = statistics.median(walls), statistics.median(cpus)
    ref = statistics.median(refs)
    res: dict[str, Any] = {
        "trial": f"{spec.scenario} seed {spec.seed} (default plan #{TRIAL_INDEX}"
                 f"{', quick mission' if quick else ''}), {landings[0][0]}",
        "flight_seconds_simulated": flown,
        "closed_loop_wall_s": wall,
        "closed_loop_cpu_s": cpu,
        "closed_loop_rtf_wall": flown / wall,
        "closed_loop_rtf_cpu": flown / cpu,
        "vehicle_link_only_rtf (reference)": ref,
        "closed_loop / vehicle_link_only": (flown / wall) / ref,
        "issue26_target_rtf (stated)": TARGET_RTF,
    }
    for k in stages[0]:
        s = statistics.median(st.get(k, 0.0) for st in stages)
        res[f"stage_{k}_s"] = s
        res[f"stage_{k}_share"] = s / wall
    # lock-step flights are reproducible: every repeat lands at the same point
    res["repeats_identical"] = len(set(landings)) == 1
    res["repeats"] = repeats
    log.info("loop bench: real-time factor %.1f (wall), %.1f (CPU); vehicle and link alone %.0f",
             res["closed_loop_rtf_wall"], res["closed_loop_rtf_cpu"], ref)
    return res
