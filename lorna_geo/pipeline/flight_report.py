"""What a closed-loop flight reports: landing.json's result (judged against the ground
truth), the run folder's outputs, report.json / report.md and summary.txt."""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lorna_geo.core.dem import Dem
from lorna_geo.core.io import atomic_write_json, atomic_write_text
from lorna_geo.core.landing_site import save_sites
from lorna_geo.core.run import write_report
from lorna_geo.flight.autonomy import Autonomy, FlightState
from lorna_geo.flight.mavlink_link import MavLink
from lorna_geo.flight.site_manager import LandingSiteManager
from lorna_geo.flight.vehicle import SimVehicle
from lorna_geo.pipeline.live import KeepUp
from lorna_geo.pipeline.perception import LivePerception
from lorna_geo.sim.ground_truth import hazard_maps
from lorna_geo.sim.terrain import Terrain

log = logging.getLogger(__name__)


@dataclass
class FlightRecord:
    """Time series of a flight: t (s), true position, state name; and events."""

    t: list[float] = field(default_factory=list)
    pos: list[tuple[float, float, float]] = field(default_factory=list)
    state: list[str] = field(default_factory=list)


def truth_safe_at(dem: Dem, lander: Any, x: float, y: float) -> bool:
    """Whether the terrain cell holding (x, y) is safe for ``lander`` in ground truth: the
    exact ``hazard_maps`` evaluation on a crop around the point (every cell of the
    footprint disk is in the crop, so the cell's result equals the whole map's)."""
    i, j = dem.world_to_cell(x, y)
    H, W = dem.shape
    if not (0 <= int(i) < H and 0 <= int(j) < W):
        return False
    h = lander.footprint_radius_m + 3 * dem.resolution
    try:
        crop = dem.crop(x - h, x + h, y - h, y + h)
    except ValueError:
        return False
    hz = hazard_maps(crop, lander)
    ci, cj = crop.world_to_cell(x, y)
    return bool(hz.safe[int(ci), int(cj)])


def landing_result(autonomy: Autonomy, vehicle: SimVehicle | None, link: MavLink,
                    truth: Dem | None, terrain_dem: Dem, lander: Any, sites: LandingSiteManager,
                    perception: LivePerception, t_end: float, wall: float,
                    took_off: bool = True,
                    track: Sequence[tuple[float, float, float]] = (),
                    ground_floor_z: float = -math.inf) -> dict[str, Any]:
    """landing.json's result. ``track``: the positions flown (world ENU m, the autopilot's
    reports against a real one) and ``ground_floor_z`` the autopilot's own ground (world z),
    for :func:`touchdown_point`."""
    if vehicle is not None:
        pos = tuple(float(v) for v in vehicle.pos)
        on_ground = bool(vehicle.on_ground)
    else:
        on_ground = link.state.landed_state is not None and link.state.landed_state.name == "ON_GROUND"
        pos = touchdown_point(track, terrain_dem, autonomy.ctx.landed_sites,
                              link.state.position or (math.nan,) * 3, ground_floor_z)
    outcome = autonomy.outcome or autonomy.state.value
    if not took_off:
        outcome = f"never took off: {outcome}"
    # landed_sites is filled only by ConfirmLanded, i.e. after a flight: no separate take-off check
    landed = on_ground and autonomy.state is FlightState.TERMINATE and outcome.startswith("landed") \
        and bool(autonomy.ctx.landed_sites)
    if truth is not None:
        i, j = truth.world_to_cell(pos[0], pos[1])
        H, W = truth.shape
        inside = 0 <= int(i) < H and 0 <= int(j) < W
        safe = bool(inside and truth.safe is not None and truth.safe[int(i), int(j)])
    else:
        safe = truth_safe_at(terrain_dem, lander, pos[0], pos[1]) if landed else False
    target = autonomy.ctx.touchdown
    # the verified site lies, in truth, at its map position minus the navigation offset of
    # the moment it was seen; the miss is measured against that
    off = perception.last_offset
    miss = math.hypot(pos[0] - (target[0] - off[0]), pos[1] - (target[1] - off[1])) \
        if target is not None else math.nan
    return {
        "landed": bool(landed),
        "position": list(pos),
        # a vehicle that never landed has no touchdown to judge
        "safe_in_ground_truth": bool(safe) if landed else None,
        "took_off": bool(took_off),
        # what the vehicle reports at the end (HEARTBEAT), not what it was told
        "disarmed": not link.state.armed,
        "landed_state": link.state.landed_state.name,
        "flight_seconds": float(t_end),
        "wall_seconds": float(wall),
        "sites_discarded": len(sites.discarded),
        "outcome": outcome,
        "miss_distance_m": miss,
        "target": list(target) if target is not None else None,
        "navigation_error_m": float(np.hypot(*perception.last_offset[:2])),
        "sites_known": len(sites),
        "lander": lander.name,
    }


def touchdown_point(track: Sequence[tuple[float, float, float]], terrain_dem: Dem,
                    landed_at: Sequence[tuple[float, float, float]],
                    last: tuple[float, float, float],
                    ground_floor_z: float = -math.inf) -> tuple[float, float, float]:
    """Where a real autopilot's flight touched the ground (world ENU m): the first point of
    the final descent (after the track was last 0.5 m above the ground) at or below it,
    else where the autopilot reported ON_GROUND, else ``last``. The ground is our terrain
    or the autopilot's own (``ground_floor_z``: SITL's, flat at home's height), whichever
    is higher there.

    After contact the reports mean nothing here: PX4's SIH estimate slides on (1.3 m in
    the 7 s its land detector took on a rocky flight) while a vehicle on the ground stays
    put. ArduCopter's does not slide, and both rules give its touchdown."""
    fallback = tuple(float(v) for v in (landed_at[-1] if landed_at else last))
    pts = np.asarray(track, dtype=float).reshape(-1, 3)
    if len(pts) == 0:
        return fallback  # type: ignore[return-value]
    ground = np.asarray(terrain_dem.sample(pts[:, 0], pts[:, 1]), dtype=float)
    hag = pts[:, 2] - np.maximum(ground, ground_floor_z)  # NaN outside the terrain stays NaN
    high = np.flatnonzero(hag > 0.5)
    k = int(high[-1]) + 1 if high.size else 0
    below = np.flatnonzero(hag[k:] <= 0.0)
    if below.size:
        return tuple(float(v) for v in pts[k + int(below[0])])  # type: ignore[return-value]
    return fallback  # type: ignore[return-value]


def write_outputs(out: Path, result: dict[str, Any], rec: FlightRecord, perception: LivePerception,
                   sites: LandingSiteManager, autonomy: Autonomy, truth: Dem, terrain: Terrain,
                   scenario: str, seed: int) -> None:
    from lorna_geo.lsd.output import write_detection
    from lorna_geo.pipeline import plots

    atomic_write_json(out / "landing.json", result)
    m = perception.map
    m.write_layers(out)
    m.save(out / "map_state.npz")
    try:
        import open3d as o3d

        from lorna_geo.core.io import atomic_path

        cloud = m.export_cloud(-1)
        if cloud.is_empty():
            log.info("cloud.ply not written: the map observed no cell")
        else:
            with atomic_path(out / "cloud.ply") as tmp:
                o3d.t.io.write_point_cloud(str(tmp), cloud)
    except Exception as e:  # noqa: BLE001 - the cloud is a convenience export
        log.warning("cloud.ply not written: %s", e)
    ranked = [ms.site for _, ms in sites.ranked((result["position"][0], result["position"][1]))]
    save_sites(out / "sites.json", ranked)
    atomic_write_json(out / "sites_timeline.json", {
        "frame": "enu", "detected": perception.log.sites_detected,
        "discarded": [s.to_dict() for s in sites.discarded],
        "requests": perception.log.requests, "verifications": perception.log.verifications,
        "final_checks": perception.log.final_checks})
    if perception.log.verification_detection is not None:
        write_detection(out / "verification", perception.log.verification_detection)
    plots.trajectory_plot(out / "trajectory.png", truth, rec, perception.log.sites_detected,
                          sites.discarded, result)
    plots.altitude_plot(out / "altitude.png", rec, truth, autonomy.history)
    if (out / "verification" / "debug.png").is_file():
        (out / "verification_debug.png").write_bytes((out / "verification" / "debug.png").read_bytes())
    report = flight_report(result, perception, autonomy, scenario, seed)
    write_report(out, report, flight_report_md(report))


def flight_report(result: dict[str, Any], perception: LivePerception, autonomy: Autonomy,
            scenario: str, seed: int) -> dict[str, Any]:
    lg = perception.log
    return {
        "scenario": scenario, "seed": seed, "landing": result,
        "perception": {"mono_frames": lg.mono_frames, "stereo_frames": lg.stereo_frames,
                       "dropped_frames": lg.dropped_frames, "idle_frames": lg.idle_frames,
                       "sfm_clouds": lg.sfm_clouds, "detections": lg.detections,
                       "points_fused": lg.points_fused, "stereo_z_max_m": perception.z_max,
                       "sfm_keyframes": perception.sfm.stats.n_keyframes,
                       "sfm_laser_keyframes": perception.sfm.stats.n_laser_keyframes,
                       "seconds": lg.seconds},
        "states": [{"t": t, "state": s.value, "reason": r} for t, s, r in autonomy.history],
        "events": [{"t": t, "text": x} for t, x in autonomy.ctx.events],
        "verifications": lg.verifications,
        "final_checks": lg.final_checks,
        "emergency_looks": lg.emergency_looks,
        "fallbacks": lg.fallbacks,
        "registrations": lg.registrations,
    }


def flight_report_md(r: dict[str, Any]) -> str:
    L = r["landing"]
    p = r["perception"]
    lines = [
        f"# Flight over `{r['scenario']}` (seed {r['seed']})", "",
        f"- outcome: **{L['outcome']}**; landed: {L['landed']}; safe in ground truth: "
        f"**{L['safe_in_ground_truth']}**",
        f"- touchdown: ({L['position'][0]:.2f}, {L['position'][1]:.2f}, {L['position'][2]:.2f}) m; "
        f"miss distance to the verified site: {L['miss_distance_m']:.2f} m",
        f"- flight time {L['flight_seconds']:.1f} s simulated in {L['wall_seconds']:.1f} s wall "
        f"({L['flight_seconds'] / max(L['wall_seconds'], 1e-9):.1f}× real time)",
        f"- sites known at the end: {L['sites_known']}; discarded: {L['sites_discarded']}",
        f"- perception: {p['mono_frames']} mono frames ({p['sfm_clouds']} SfM clouds), "
        f"{p['stereo_frames']} stereo frames (z_max {p['stereo_z_max_m']:.2f} m), "
        f"{p['detections']} detections, {p['points_fused']} points fused",
        "- seconds: " + ", ".join(f"{k} {v:.1f}" for k, v in p["seconds"].items()),
        f"- {KeepUp.verdict(L['perception_keeps_up'])}" if "perception_keeps_up" in L else "", "",
        "## States", "",
    ]
    lines += [f"- {s['t']:.1f} s: {s['state']} ({s['reason']})" for s in r["states"]]
    lines += ["", "Plots: `trajectory.png`, `altitude.png`, `verification_debug.png`."]
    return "\n".join(lines) + "\n"


def write_summary(out: str | Path, result: dict[str, Any]) -> None:
    """A short human summary (the demo's terminal text) as ``summary.txt``."""
    atomic_write_text(Path(out) / "summary.txt", summary_text(result) + "\n")


def summary_text(result: dict[str, Any]) -> str:
    x, y, z = result["position"]
    return (f"outcome: {result['outcome']}\n"
            f"landed at ({x:.2f}, {y:.2f}, {z:.2f}) m ENU; safe in ground truth: "
            f"{_yes_no(result['safe_in_ground_truth'])}\n"
            f"sites discarded: {result['sites_discarded']}; miss distance "
            f"{result['miss_distance_m']:.2f} m\n"
            f"flight time {result['flight_seconds']:.1f} s (simulated), wall time "
            f"{result['wall_seconds']:.1f} s")


def _yes_no(v: bool | None) -> str:
    return "n/a (no touchdown)" if v is None else ("YES" if v else "NO")
