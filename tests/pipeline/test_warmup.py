"""The warm-up compiles every numba kernel a flight runs, for the types a flight passes."""

from __future__ import annotations

import importlib

from numba.core.registry import CPUDispatcher

from lorna_geo.pipeline.warmup import warm_up

KERNEL_MODULES = ("lorna_geo.sim.render", "lorna_geo.map.multires", "lorna_geo.lsd.hazards",
                  "lorna_geo.lsd.detect")
# called only from other kernels (compiled into them, no signature of their own)
INNER = {"lorna_geo.sim.render._log2_at_least_1", "lorna_geo.sim.render._fold"}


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
