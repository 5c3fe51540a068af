"""A run folder (DESIGN §4): every command that writes outputs makes one, saves the
resolved config in it and writes ``report.json`` / ``report.md`` atomically."""

from __future__ import annotations

import platform
import time
from pathlib import Path
from typing import Any

from lorna_geo import __version__
from lorna_geo.core import config as cfg
from lorna_geo.core.io import atomic_write_json, atomic_write_text


def prepare_run_dir(out: str | Path, config: Any | None = None) -> Path:
    """Create ``out`` (parents too) and save ``config.yaml`` (the resolved config) in it."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if config is not None:
        cfg.save(config, out / "config.yaml")
    return out


# the libraries whose numbers a result depends on: a new OpenCV or Open3D release changes
# features, disparities or rendered pixels, and with them a closed-loop flight's path
_RESULT_PACKAGES = ("numpy", "scipy", "opencv-contrib-python-headless", "open3d", "gtsam",
                    "pycolmap", "numba", "pymavlink", "py_trees")


def package_versions() -> dict[str, str]:
    """Installed versions of the libraries results depend on ("absent" when missing)."""
    from importlib import metadata

    out = {}
    for name in _RESULT_PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "absent"
    return out


def write_report(out: str | Path, report: dict[str, Any], markdown: str | None = None) -> None:
    """``report.json`` (with version/host metadata and the library versions added) and, if
    given, ``report.md``."""
    out = Path(out)
    meta = {"lorna_geo_version": __version__, "python": platform.python_version(),
            "packages": package_versions(),
            "written_at": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    atomic_write_json(out / "report.json", {"meta": meta, **report})
    if markdown is not None:
        atomic_write_text(out / "report.md", markdown)


class StageTimer:
    """Collects wall-clock seconds per named stage: ``with timer("ba"): ...``."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    def __call__(self, name: str) -> _Stage:
        return _Stage(self, name)


class _Stage:
    def __init__(self, timer: StageTimer, name: str) -> None:
        self.timer, self.name = timer, name

    def __enter__(self) -> _Stage:
        self.t0 = time.perf_counter()
        return self

    def __exit__(self, *exc: object) -> None:
        dt = time.perf_counter() - self.t0
        self.timer.seconds[self.name] = self.timer.seconds.get(self.name, 0.0) + dt
