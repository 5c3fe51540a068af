"""Landing-site detection against pydem's ``dhd`` timed on the same machine in the same run.

pydem (github.com/kentotomita/pydem) is not a dependency: its ``dhd.py`` needs numpy < 1.24
(``np.int``) and numba, so it runs in its own interpreter, one numba thread, as a subprocess;
our detection runs in this process on one OpenCV thread. Printed: median wall and CPU ms of
each (5 repeats after a warm-up that compiles pydem's numba code) and the ratio.

Setup used for the closing-note figures (session 13): a venv with numpy 1.23.5, numba
0.57.1, scipy 1.10.1; ``pydem/HazardDetection/dhd.py`` (the footprint_checker version) and
``_util.py`` (commit 2e60f84), with the one change that makes the stored ``dhd`` callable:
the stray ``s_rpad`` argument removed from its ``dem_slope_rghns`` call. That build
reproduces pydem's published challenge scores (0.968/0.976/0.985, 0.941/0.887/0.597).

    .venv/bin/python tools/bench_pydem.py --pydem-root /tmp/pydem --python /tmp/pydemenv/bin/python
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

# Runs under pydem's interpreter. Bare package modules stand in for pydem's __init__ files,
# which import the rest of that repository (trimesh, pyvista) the detector never uses.
_DRIVER = r"""
import json, os, sys, time, types
import numpy as np
root = sys.argv[1]
for name, sub in (("pydem", "pydem"), ("pydem.HazardDetection", "pydem/HazardDetection")):
    m = types.ModuleType(name); m.__path__ = [os.path.join(root, sub)]; sys.modules[name] = m
from pydem.HazardDetection.dhd import dhd
jobs = json.loads(sys.argv[2])
out = {}
for tag, (path, rmpp, dl, dp, scrit_deg, rcrit) in jobs.items():
    dem = np.load(path).astype(np.float64)
    run = lambda: dhd(dem, rmpp=rmpp, negative_rghns_unsafe=False, lander_type="square",
                      dl=dl, dp=dp, scrit=np.deg2rad(scrit_deg), rcrit=rcrit)
    run()
    w, c = [], []
    for _ in range(5):
        c0, t0 = time.process_time(), time.perf_counter(); run()
        w.append(time.perf_counter() - t0); c.append(time.process_time() - c0)
    out[tag] = [float(np.median(w)), float(np.median(c))]
print(json.dumps(out))
"""


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--pydem-root", required=True, type=Path,
                   help="folder holding pydem/HazardDetection/{dhd,_util}.py")
    p.add_argument("--python", required=True, help="interpreter with pydem's dependencies")
    a = p.parse_args()
    dhd_py = a.pydem_root / "pydem" / "HazardDetection" / "dhd.py"
    if not dhd_py.is_file():
        p.error(f"--pydem-root: no {dhd_py} (expected pydem's repository layout)")

    import cv2
    import numpy as np

    from lorna_geo.bench.lsd import _data_dir, _median_times
    from lorna_geo.core.lander import load_lander
    from lorna_geo.lsd.challenge import load_challenge_dem
    from lorna_geo.lsd.config import LsdConfig
    from lorna_geo.lsd.detect import detect_sites
    from lorna_geo.sim.scenarios import build_terrain, load_scenario

    cv2.setNumThreads(1)
    cfg = LsdConfig()
    default, jpl = load_lander("default"), load_lander("jpl2015")
    sim = build_terrain(load_scenario("jezero"), seed=0, size_m=100.0).dem
    maps = {f"jezero_{sim.shape[0]}x{sim.shape[1]}_{default.name}_lander": (sim, default)}
    for raw in sorted(_data_dir().glob("terrain*/*.raw")):
        maps[f"challenge_{raw.parent.name}"] = (load_challenge_dem(raw), jpl)
    ours: dict[str, tuple[float, float]] = {}
    jobs: dict[str, list] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for tag, (dem, lander) in maps.items():
            npy = Path(tmp) / f"{tag}.npy"
            np.save(npy, dem.height)
            # pydem knows only square four-pad landers: the same diameter, and for a lander
            # without footpads (ours is a disc) pads of two cells
            pad_d = 2 * lander.footpad_radius_m if lander.n_footpads else 2 * dem.resolution
            jobs[tag] = [str(npy), dem.resolution, 2 * lander.footprint_radius_m, pad_d,
                         lander.max_slope_deg, lander.max_roughness_m]
            t, c, _ = _median_times(lambda d=dem, ld=lander: detect_sites(d, ld, cfg), 5)
            ours[tag] = (t, c)
        env = {**os.environ, "NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
        res = subprocess.run([a.python, "-c", _DRIVER, str(a.pydem_root), json.dumps(jobs)],
                             capture_output=True, text=True, env=env, check=False)
    if res.returncode != 0:
        print(res.stderr[-2000:], file=sys.stderr)
        return 1
    theirs = json.loads(res.stdout.strip().splitlines()[-1])
    for tag, (t, c) in ours.items():
        pt, pc = theirs[tag]
        print(f"{tag}: lorna_geo {1e3 * c:.1f} ms CPU ({1e3 * t:.1f} wall), pydem {1e3 * pc:.0f} ms "
              f"CPU ({1e3 * pt:.0f} wall), pydem / lorna_geo {pc / c:.1f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
