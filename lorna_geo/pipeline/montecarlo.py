"""Monte Carlo evaluation of whole landings (DESIGN §1.4), on dask.distributed.

Trials are planned deterministically from one seed (terrain seed and scenario, pose-prior
noise, sun angle, start point, injected fault). Each finished trial is written at once to
``trials/trial_NNNN.json`` (atomically), so an interrupted run loses nothing and a rerun
only runs the trials that are missing. The summary (CSV table, success rate with a 95 %
Wilson interval, landings on hazards, miss distance, time to land, discarded sites,
outcomes per fault) and plots are rebuilt from the trial files.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from lorna_geo.core.errors import LornaError
from lorna_geo.core.io import atomic_path, atomic_write_json, atomic_write_text
from lorna_geo.core.progress import ProgressFn, null_progress
from lorna_geo.core.run import package_versions

log = logging.getLogger(__name__)

DEFAULT_SCENARIOS = ("jezero", "rocky", "cratered")
# Transient or degraded-but-flyable faults a landing system must come through safely; a
# lasting estimator fault ends in a landing in place (see the README) and is left to runs
# that ask for it.
DEFAULT_FAULTS = (None, None, None, "heartbeat_loss", "command_reject", "command_delay",
                  "battery_drop", "camera_drop")


@dataclass(frozen=True)
class TrialSpec:
    """One randomized flight. Angles in degrees, lengths in metres."""

    index: int
    seed: int
    scenario: str
    pose_noise_scale: float
    sun_azimuth_deg: float
    sun_elevation_deg: float
    start_offset_m: tuple[float, float]
    fault: str | None
    lander: str | None = None  # a lander preset or file; None: the scenario's own

    @property
    def name(self) -> str:
        return f"trial_{self.index:04d}"


@dataclass(frozen=True)
class MonteCarloConfig:
    """What is randomized and how much."""

    seed: int = 2026
    scenarios: tuple[str, ...] = DEFAULT_SCENARIOS
    faults: tuple[str | None, ...] = DEFAULT_FAULTS
    pose_noise_scale: tuple[float, float] = (0.5, 1.5)
    sun_azimuth_deg: tuple[float, float] = (0.0, 360.0)
    sun_elevation_deg: tuple[float, float] = (25.0, 70.0)
    start_offset_m: float = 10.0
    # landers flown (presets or files), None = each scenario's own: trial k flies
    # scenario k mod S with lander (k div S) mod L, so every scenario meets every lander
    landers: tuple[str | None, ...] = (None,)


def check_plan(cfg: MonteCarloConfig) -> None:
    """Raise a ConfigError naming the scenario or lander that is not a preset or file
    (before any trial is flown, not as crashed trials)."""
    from lorna_geo.core.lander import load_lander
    from lorna_geo.sim.scenarios import load_scenario

    if not cfg.scenarios:
        raise LornaError("the Monte Carlo plan needs at least one scenario")
    if not cfg.landers:
        raise LornaError("the Monte Carlo plan needs at least one lander (None: the scenario's)")
    for sc in cfg.scenarios:
        load_scenario(sc)
    for ln in cfg.landers:
        if ln is not None:
            load_lander(ln)


def plan_trials(n: int, cfg: MonteCarloConfig) -> list[TrialSpec]:
    """``n`` trial specs; trial k is the same for every n ≥ k (so runs can grow)."""
    if n < 1:
        raise LornaError(f"--trials must be at least 1, got {n}")
    specs = []
    for k in range(n):
        rng = np.random.default_rng([cfg.seed, k])
        off = rng.uniform(-cfg.start_offset_m, cfg.start_offset_m, size=2)
        specs.append(TrialSpec(
            index=k,
            seed=int(rng.integers(0, 2**31 - 1)),
            scenario=cfg.scenarios[k % len(cfg.scenarios)],
            pose_noise_scale=float(rng.uniform(*cfg.pose_noise_scale)),
            sun_azimuth_deg=float(rng.uniform(*cfg.sun_azimuth_deg)),
            sun_elevation_deg=float(rng.uniform(*cfg.sun_elevation_deg)),
            start_offset_m=(float(off[0]), float(off[1])),
            fault=cfg.faults[int(rng.integers(0, len(cfg.faults)))] if cfg.faults else None,
            lander=cfg.landers[(k // len(cfg.scenarios)) % len(cfg.landers)] if cfg.landers else None,
        ))
    return specs


TrialFn = Callable[[TrialSpec, dict[str, Any]], dict[str, Any]]


def run_trial(spec: TrialSpec, options: dict[str, Any]) -> dict[str, Any]:
    """A full closed-loop flight for ``spec`` (the default trial function; runs on a
    worker). ``options`` may hold ``out_dir`` (keep the trial's run folder there),
    ``quick`` (small terrain and images, for tests), ``max_flight_s`` (cap on the
    simulated time of a flight) and ``threads`` (CPU threads of one flight, 0 = all
    cores; :func:`run_montecarlo` gives each of its local workers cores ÷ workers)."""
    import tempfile

    from lorna_geo.pipeline.runner import fly_trial

    keep = options.get("out_dir")
    sitl = options.get("autopilot")
    with tempfile.TemporaryDirectory(prefix=f"lorna-{spec.name}-") as tmp:
        out = Path(keep) / spec.name if keep else Path(tmp)
        if spec.lander is not None:
            spec = with_lander_scenario(spec, Path(tmp))
        kw = dict(quick=bool(options.get("quick", False)), max_flight_s=options.get("max_flight_s"),
                  outputs="full" if keep else "light", threads=int(options.get("threads", 0)))
        if not sitl:
            return fly_trial(spec, out, **kw)
        # a fresh ArduCopter SITL per trial, on an instance (port) no other worker holds
        from lorna_geo.flight.sitl import ArduCopterSitl, SitlConfig, claim_instance

        with claim_instance() as n, ArduCopterSitl(
                SitlConfig(Path(sitl["binary"]), instance=n, speedup=float(sitl["speedup"])),
                workdir=Path(tmp) / "sitl") as ap:
            result = fly_trial(spec, out, connect=ap.url, **kw)
            result["autopilot"] = {"kind": "ardupilot-sitl", "instance": n,
                                   "speedup": float(sitl["speedup"])}
            return result


def with_lander_scenario(spec: TrialSpec, folder: Path) -> TrialSpec:
    """``spec`` flying its scenario with its lander: the scenario, resolved, with the
    lander replaced, written to ``folder`` as a scenario file of the same name (the
    flight reads its lander from its scenario)."""
    from lorna_geo.core import config as cfgmod
    from lorna_geo.sim.scenarios import load_scenario

    scn = load_scenario(spec.scenario, overrides={"lander": spec.lander})
    path = folder / f"{scn.name}.yaml"
    cfgmod.save(scn, path)
    return replace(spec, scenario=str(path))


def _warm_up() -> float:
    from lorna_geo.pipeline.warmup import restore_malloc_thresholds, warm_up

    restore_malloc_thresholds(always=True)
    return warm_up()


def _trial_path(out: Path, spec: TrialSpec) -> Path:
    return out / "trials" / f"{spec.name}.json"


def _save_trial(out: Path, spec: TrialSpec, result: dict[str, Any]) -> None:
    # the worker's library versions: a trial is reproducible with these only
    atomic_write_json(_trial_path(out, spec), {"spec": asdict(spec), "result": result,
                                               "packages": package_versions()})


def _run_and_save(spec: TrialSpec, options: dict[str, Any], trial_fn: TrialFn, out: str) -> str:
    """Worker side: run one trial and save its result file, so completion is durable even
    when the client dies right after."""
    t0 = time.perf_counter()
    try:
        result = trial_fn(spec, options)
    except Exception as e:  # noqa: BLE001 - a crashed trial is a result, not the end of the run
        log.exception("trial %s crashed", spec.name)
        result = {"landed": False, "safe_in_ground_truth": False, "outcome": "crashed",
                  "error": f"{type(e).__name__}: {e}"}
    result.setdefault("trial_wall_seconds", time.perf_counter() - t0)
    _save_trial(Path(out), spec, result)
    return spec.name


def pending_trials(out: Path, specs: list[TrialSpec]) -> list[TrialSpec]:
    """Specs whose result file does not exist yet (or holds a different spec)."""
    todo = []
    for s in specs:
        p = _trial_path(out, s)
        if p.is_file():
            try:
                if json.loads(p.read_text())["spec"]["seed"] == s.seed:
                    continue
            except (json.JSONDecodeError, KeyError):
                pass
        todo.append(s)
    return todo


def run_montecarlo(
    n_trials: int,
    out_dir: str | Path,
    cfg: MonteCarloConfig = MonteCarloConfig(),
    workers: int | None = None,
    scheduler: str | None = None,
    options: dict[str, Any] | None = None,
    trial_fn: TrialFn = run_trial,
    progress: ProgressFn = null_progress,
) -> dict[str, Any]:
    """Run the missing trials on dask.distributed, then summarise all of them.

    ``scheduler`` (``tcp://host:port``) uses an existing cluster; otherwise a LocalCluster
    of ``workers`` single-threaded processes (default: number of cores) is started."""
    from distributed import Client, LocalCluster, as_completed

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    specs = plan_trials(n_trials, cfg)
    todo = pending_trials(out, specs)
    opts = dict(options or {})
    # One flight per worker process: each takes its share of the cores, not all of them
    # (a scheduler's workers are one thread each unless told otherwise).
    cores = os.cpu_count() or 1
    nw = workers or cores
    opts.setdefault("threads", 1 if scheduler else max(1, cores // nw))
    atomic_write_json(out / "plan.json", {"config": asdict(cfg), "n_trials": n_trials,
                                          "options": opts, "packages": package_versions()})
    log.info("%d trials planned, %d already done, %d to run", len(specs),
             len(specs) - len(todo), len(todo))
    done = len(specs) - len(todo)
    progress(done, len(specs), "resuming" if done else "starting")
    if todo:
        cluster = None
        try:
            if scheduler:
                client = Client(scheduler, timeout=30)
            else:
                cluster = LocalCluster(n_workers=nw, threads_per_worker=1, processes=True,
                                       dashboard_address=None)
                client = Client(cluster)
        except OSError as e:
            raise LornaError(f"cannot reach the Dask scheduler {scheduler}: {e}") from e
        try:
            if trial_fn is run_trial:
                # each worker compiles (or loads) the flight's numba kernels before its first
                # trial, so that no trial's timing holds the JIT compiler
                warm = client.run(_warm_up)
                log.info("workers warmed up: %s CPU s", ", ".join(f"{v:.1f}" for v in warm.values()))
            futures = [client.submit(_run_and_save, s, opts, trial_fn, str(out.resolve()),
                                     key=f"lorna-{s.name}-{s.seed}", pure=False, retries=0)
                       for s in todo]
            for fut in as_completed(futures):
                name = fut.result()
                done += 1
                progress(done, len(specs), name)
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    return summarize(out, specs)


def wilson_interval(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """95 % Wilson score interval of a binomial proportion."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, centre - half), min(1.0, centre + half))


COLUMNS = ["trial", "seed", "scenario", "lander", "fault", "pose_noise_scale", "sun_elevation_deg",
           "outcome", "landed", "verified", "emergency", "safe_in_ground_truth", "landed_on_hazard",
           "miss_distance_m",
           "flight_seconds", "wall_seconds", "realtime_factor", "cpu_seconds",
           "realtime_factor_cpu", "sites_discarded", "x", "y", "z"]


def _read_trials(out: Path, specs: list[TrialSpec]) -> list[tuple[TrialSpec, dict[str, Any]]]:
    """The saved trial files of ``specs`` that exist, parsed."""
    docs = []
    for s in specs:
        p = _trial_path(out, s)
        if p.is_file():
            docs.append((s, json.loads(p.read_text())))
    return docs


def load_results(out: Path, specs: list[TrialSpec],
                 docs: list[tuple[TrialSpec, dict[str, Any]]] | None = None) -> list[dict[str, Any]]:
    """One table row per finished trial (``docs``: the trial files already read)."""
    rows = []
    for s, doc in (docs if docs is not None else _read_trials(out, specs)):
        r = doc["result"]
        pos = r.get("position") or [math.nan] * 3
        fs, ws = r.get("flight_seconds", math.nan), r.get("wall_seconds", math.nan)
        landed = bool(r.get("landed", False))
        outcome = r.get("outcome", "unknown")
        rows.append({
            "trial": s.index, "seed": s.seed, "scenario": s.scenario,
            "lander": r.get("lander") or s.lander or "scenario's", "fault": s.fault or "none",
            "pose_noise_scale": round(s.pose_noise_scale, 4),
            "sun_elevation_deg": round(s.sun_elevation_deg, 2),
            "outcome": outcome, "landed": landed,
            # on a site that passed its verification (and final check), or anywhere else
            "verified": landed and outcome == "landed",
            "emergency": landed and outcome != "landed",
            "safe_in_ground_truth": bool(r.get("safe_in_ground_truth", False)),
            "landed_on_hazard": bool(r.get("landed", False))
            and not bool(r.get("safe_in_ground_truth", False)),
            "miss_distance_m": r.get("miss_distance_m", math.nan),
            "flight_seconds": fs, "wall_seconds": ws,
            "realtime_factor": fs / ws if ws and ws > 0 else math.nan,
            "cpu_seconds": r.get("cpu_seconds", math.nan),
            "realtime_factor_cpu": fs / r["cpu_seconds"] if r.get("cpu_seconds") else math.nan,
            "sites_discarded": r.get("sites_discarded", 0),
            "x": pos[0], "y": pos[1], "z": pos[2],
        })
    return rows


def summarize(out: Path, specs: list[TrialSpec]) -> dict[str, Any]:
    """Write ``results.csv``, ``summary.json``, ``summary.md`` and plots; return the summary."""
    docs = _read_trials(out, specs)
    rows = load_results(out, specs, docs)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COLUMNS, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow(r)
    atomic_write_text(out / "results.csv", buf.getvalue())
    n = len(rows)
    succ = sum(r["landed"] and r["safe_in_ground_truth"] for r in rows)
    lo, hi = wilson_interval(succ, n)

    def stats(key: str) -> dict[str, float]:
        v = np.array([r[key] for r in rows if r["landed"]], dtype=float)
        v = v[np.isfinite(v)]
        if v.size == 0:
            return {}
        return {"median": float(np.median(v)), "p5": float(np.percentile(v, 5)),
                "p95": float(np.percentile(v, 95)), "max": float(v.max()),
                "mean": float(v.mean())}

    per_fault: dict[str, dict[str, Any]] = {}
    for r in rows:
        d = per_fault.setdefault(r["fault"], {"trials": 0, "success": 0, "outcomes": {}})
        d["trials"] += 1
        d["success"] += int(r["landed"] and r["safe_in_ground_truth"])
        d["outcomes"][r["outcome"]] = d["outcomes"].get(r["outcome"], 0) + 1
    per_scenario: dict[str, dict[str, int]] = {}
    for r in rows:
        d = per_scenario.setdefault(r["scenario"], {"trials": 0, "success": 0})
        d["trials"] += 1
        d["success"] += int(r["landed"] and r["safe_in_ground_truth"])
    verified = sum(r["verified"] for r in rows)
    vlo, vhi = wilson_interval(verified, n)
    summary = {
        "trials": n, "planned": len(specs), "successes": succ,
        "success_rate": succ / n if n else math.nan, "success_rate_wilson95": [lo, hi],
        "landings_on_hazard": sum(r["landed_on_hazard"] for r in rows),
        "not_landed": sum(not r["landed"] for r in rows),
        "miss_distance_m": stats("miss_distance_m"), "time_to_land_s": stats("flight_seconds"),
        "realtime_factor": stats("realtime_factor"),
        "realtime_factor_cpu": stats("realtime_factor_cpu"),
        "sites_discarded_total": int(sum(r["sites_discarded"] for r in rows)),
        "verified_landings": verified,
        "verified_rate": verified / n if n else math.nan,
        "verified_rate_wilson95": [vlo, vhi],
        # sites discarded before each landing (verified or emergency)
        "discards_per_landing": stats("sites_discarded"),
        "emergency": emergency_summary(rows),
        "per_fault": per_fault, "per_scenario": per_scenario,
        "per_scenario_lander": per_group(rows),
        "packages": _package_sets(docs),
        "stage_seconds": stage_totals(docs),
    }
    atomic_write_json(out / "summary.json", summary)
    atomic_write_text(out / "summary.md", _summary_md(summary))
    if rows:
        _plots(out, rows)
    return summary


def emergency_summary(rows: list[dict[str, Any]]) -> dict[str, int]:
    """Emergency landings (landed, not on a verified site) and whether each was safe in
    ground truth."""
    em = [r for r in rows if r["emergency"]]
    return {"landings": len(em), "safe": sum(bool(r["safe_in_ground_truth"]) for r in em),
            "on_hazard": sum(not r["safe_in_ground_truth"] for r in em)}


def per_group(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (scenario, lander): trials, safe landings, verified landings and their rate,
    median sites discarded per landing, emergency landings safe / on a hazard, hazard
    landings in all, not landed."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["scenario"], r["lander"]), []).append(r)
    out = []
    for (sc, ln), rs in sorted(groups.items()):
        landed = [r for r in rs if r["landed"]]
        em = emergency_summary(rs)
        ver = sum(r["verified"] for r in rs)
        out.append({
            "scenario": sc, "lander": ln, "trials": len(rs),
            "success": sum(bool(r["landed"] and r["safe_in_ground_truth"]) for r in rs),
            "verified": ver, "verified_rate": ver / len(rs),
            "median_discards": float(np.median([r["sites_discarded"] for r in landed]))
            if landed else math.nan,
            "emergency_safe": em["safe"], "emergency_on_hazard": em["on_hazard"],
            "on_hazard": sum(r["landed_on_hazard"] for r in rs),
            "not_landed": sum(not r["landed"] for r in rs)})
    return out


def stage_totals(docs: list[tuple[TrialSpec, dict[str, Any]]]) -> dict[str, float]:
    """Wall seconds by stage of the flights (``stage_seconds`` of their results), summed
    over the trials, largest first: where a Monte Carlo run's time goes."""
    tot: dict[str, float] = {}
    for _, doc in docs:
        for k, v in (doc["result"].get("stage_seconds") or {}).items():
            tot[k] = tot.get(k, 0.0) + float(v)
    return dict(sorted(tot.items(), key=lambda kv: -kv[1]))


def _package_sets(docs: list[tuple[TrialSpec, dict[str, Any]]]) -> list[dict[str, Any]]:
    """The distinct library version sets the trials ran with, each with its trial count."""
    sets: dict[str, dict[str, Any]] = {}
    for _, doc in docs:
        pk = doc.get("packages") or {}
        d = sets.setdefault(json.dumps(pk, sort_keys=True), {"packages": pk, "trials": 0})
        d["trials"] += 1
    return list(sets.values())


def _stages_md(st: dict[str, float]) -> list[str]:
    tot = sum(st.values())
    if tot <= 0:
        return []
    return ["- flights' wall seconds by stage, all trials: "
            + ", ".join(f"{k} {v:.1f} s ({100 * v / tot:.0f} %)" for k, v in st.items())]


def _summary_md(s: dict[str, Any]) -> str:
    lo, hi = s["success_rate_wilson95"]
    lines = [
        "# Monte Carlo summary", "",
        f"- trials: {s['trials']} of {s['planned']} planned",
        f"- landing success: {s['successes']}/{s['trials']} = {100 * s['success_rate']:.1f} % "
        f"(95 % Wilson interval {100 * lo:.1f}–{100 * hi:.1f} %)",
        f"- landings on a hazard: {s['landings_on_hazard']}; not landed: {s['not_landed']}",
        f"- landed on a verified site: {s['verified_landings']}/{s['trials']} = "
        f"{100 * s['verified_rate']:.1f} % (95 % Wilson interval "
        f"{100 * s['verified_rate_wilson95'][0]:.1f}–{100 * s['verified_rate_wilson95'][1]:.1f} %)",
        f"- emergency landings: {s['emergency']['landings']} ({s['emergency']['safe']} safe in "
        f"ground truth, {s['emergency']['on_hazard']} on a hazard)",
        f"- sites discarded per landing: {_fmt(s['discards_per_landing'])}",
        f"- miss distance (m): {_fmt(s['miss_distance_m'])}",
        f"- time to land (s, simulated): {_fmt(s['time_to_land_s'])}",
        f"- real-time factor (simulated s per wall s): {_fmt(s['realtime_factor'])}",
        f"- real-time factor on CPU time (simulated s per CPU s of the trial's process): "
        f"{_fmt(s.get('realtime_factor_cpu', {}))}",
        f"- sites discarded in all: {s['sites_discarded_total']}",
        *_stages_md(s.get("stage_seconds") or {}), "",
        "| fault | trials | success | outcomes |", "|---|---|---|---|",
    ]
    for f, d in sorted(s["per_fault"].items()):
        oc = ", ".join(f"{k}: {v}" for k, v in sorted(d["outcomes"].items()))
        lines.append(f"| {f} | {d['trials']} | {d['success']} | {oc} |")
    lines += ["", "| scenario | lander | trials | safe | verified | median discards | "
              "emergency safe / on hazard | on hazard | not landed |",
              "|---|---|---|---|---|---|---|---|---|"]
    for g in s["per_scenario_lander"]:
        lines.append(f"| {g['scenario']} | {g['lander']} | {g['trials']} | {g['success']} | "
                     f"{g['verified']} ({100 * g['verified_rate']:.0f} %) | {g['median_discards']:.1f} | "
                     f"{g['emergency_safe']} / {g['emergency_on_hazard']} | {g['on_hazard']} | "
                     f"{g['not_landed']} |")
    lines.append("")
    for d in s.get("packages", []):
        pk = ", ".join(f"{k} {v}" for k, v in d["packages"].items()) or "not recorded"
        lines.append(f"- libraries of {d['trials']} trial(s): {pk}")
    return "\n".join(lines) + "\n"


def _fmt(d: dict[str, float]) -> str:
    return ", ".join(f"{k} {v:.2f}" for k, v in d.items()) if d else "n/a"


def _plots(out: Path, rows: list[dict[str, Any]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, 3, figsize=(16, 8))
    ok = [r for r in rows if r["landed"]]
    colours = ["tab:green" if r["safe_in_ground_truth"] else "tab:red" for r in ok]
    ax[0, 0].scatter([r["x"] for r in ok], [r["y"] for r in ok], c=colours, s=14)
    ax[0, 0].set(title="touchdown points (green = safe in truth)", xlabel="x east (m)",
                 ylabel="y north (m)", aspect="equal")
    md = [r["miss_distance_m"] for r in ok if np.isfinite(r["miss_distance_m"])]
    ax[0, 1].hist(md, bins=20, color="tab:blue")
    ax[0, 1].set(title="miss distance to the chosen site", xlabel="m", ylabel="trials")
    tl = [r["flight_seconds"] for r in ok if np.isfinite(r["flight_seconds"])]
    ax[1, 0].hist(tl, bins=20, color="tab:orange")
    ax[1, 0].set(title="time to land (simulated)", xlabel="s", ylabel="trials")
    faults = sorted({r["fault"] for r in rows})
    succ = [np.mean([r["landed"] and r["safe_in_ground_truth"] for r in rows if r["fault"] == f])
            for f in faults]
    ax[1, 1].bar(range(len(faults)), succ, color="tab:green")
    ax[1, 1].set_xticks(range(len(faults)), faults, rotation=30, ha="right")
    ax[1, 1].set(title="success rate per injected fault", ylim=(0, 1.05))
    # how each (scenario, lander) landed: verified, emergency safe / on a hazard, not at all
    groups = per_group(rows)
    names = [f"{g['scenario']}\n{g['lander']}" for g in groups]
    ver = np.array([g["verified"] for g in groups], dtype=float)
    es = np.array([g["emergency_safe"] for g in groups], dtype=float)
    eh = np.array([g["emergency_on_hazard"] for g in groups], dtype=float)
    tot = np.array([g["trials"] for g in groups], dtype=float)
    x = np.arange(len(groups))
    ax[0, 2].bar(x, ver / tot, color="tab:green", label="verified site")
    ax[0, 2].bar(x, es / tot, bottom=ver / tot, color="tab:olive", label="emergency, safe")
    ax[0, 2].bar(x, eh / tot, bottom=(ver + es) / tot, color="tab:red", label="emergency, hazard")
    ax[0, 2].set_xticks(x, names, fontsize=7, rotation=30, ha="right")
    ax[0, 2].set(title="landings per scenario and lander", ylim=(0, 1.05), ylabel="share of trials")
    ax[0, 2].legend(fontsize=7, loc="lower right")
    dl = [r["sites_discarded"] for r in ok]
    ax[1, 2].hist(dl, bins=np.arange(0, max(dl, default=0) + 2) - 0.5, color="tab:purple")
    ax[1, 2].set(title="sites discarded per landing", xlabel="sites", ylabel="trials")
    fig.tight_layout()
    with atomic_path(out / "montecarlo.png") as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
