"""The warm-up compiles every numba kernel a flight runs, for the types a flight passes."""

from __future__ import annotations

import importlib

from numba.core.registry import CPUDispatcher

from lorna_geo.pipeline.warmup import warm_up

KERNEL_MODULES = ("lorna_geo.sim.render", "lorna_geo.map.multires", "lorna_geo.lsd.hazards",
                  "lorna_geo.lsd.peaks")
# called only from other kernels (compiled into them, no signature of their own once the
# callers come from numba's on-disk cache)
INNER = {"lorna_geo.sim.render._log2_at_least_1", "lorna_geo.sim.render._fold",
         "lorna_geo.lsd.peaks._weights_tile", "lorna_geo.lsd.peaks._pairwise"}


def _kernels() -> dict[str, CPUDispatcher]:
    out = {}
    for name in KERNEL_MODULES:
        mod = importlib.import_module(name)
        out.update({f"{name}.{k}": v for k, v in vars(mod).items() if isinstance(v, CPUDispatcher)})
    # inline="always" kernels are compiled into their callers only
    return {k: v for k, v in out.items()
            if k not in INNER and v.targetoptions.get("inline") != "always"}


def test_warm_up_compiles_every_kernel_once_and_a_second_run_adds_none():
    assert warm_up() > 0
    kernels = _kernels()
    assert len(kernels) >= 10
    compiled = {k: len(d.signatures) for k, d in kernels.items()}
    assert all(n >= 1 for n in compiled.values()), [k for k, n in compiled.items() if n == 0]
    warm_up()
    assert {k: len(d.signatures) for k, d in kernels.items()} == compiled


_FAULTS = r"""
import resource, sys
import numpy as np
from lorna_geo.pipeline.warmup import restore_malloc_thresholds
restored = sys.argv[1] != "keep" and restore_malloc_thresholds(always=sys.argv[1] == "always")
for _ in range(3):  # let the heap settle
    np.ones(1 << 17)
f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(50):
    np.ones(1 << 17)  # 1 MiB, written once and freed
print(restored, resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
"""


def _faults(env: dict[str, str], restore: bool | str = True) -> tuple[bool, int]:
    import os
    import subprocess
    import sys

    e = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")} | env
    argv = [sys.executable, "-c", _FAULTS, restore if isinstance(restore, str) else
            "restore" if restore else "keep"]
    out = subprocess.run(argv, env=e, capture_output=True, text=True, check=True).stdout.split()
    return out[0] == "True", int(out[1])


def test_a_dask_style_malloc_trim_threshold_is_undone_and_arrays_stop_faulting_anew():
    import sys

    import pytest

    if not sys.platform.startswith("linux"):
        pytest.skip("glibc's mallopt")
    restored, plain = _faults({})
    assert not restored  # nothing to undo: glibc's dynamic thresholds stay
    # a fixed threshold (what a Dask nanny sets) maps each 1 MiB array anew: 256 pages each
    _, fixed = _faults({"MALLOC_TRIM_THRESHOLD_": "65536"}, restore=False)
    restored, undone = _faults({"MALLOC_TRIM_THRESHOLD_": "65536"})
    assert restored
    assert fixed > 50 * 200, fixed
    assert undone < 50 * 20 and plain < 50 * 20, (undone, plain)


def test_a_flight_sets_the_thresholds_whatever_the_environment():
    """``always`` (every flight): set without a variable too, and a 1 MiB array is then
    reused from the kept heap instead of faulting its pages anew."""
    import sys

    import pytest

    if not sys.platform.startswith("linux"):
        pytest.skip("glibc's mallopt")
    restored, faults = _faults({}, restore="always")
    assert restored and faults < 50 * 20, faults
    restored, faults = _faults({"MALLOC_TRIM_THRESHOLD_": "65536"}, restore="always")
    assert restored and faults < 50 * 20, faults
