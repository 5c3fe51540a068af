"""Clocks the autonomy and the link are given (they never read wall-clock time themselves).

A clock is any ``Callable[[], float]`` returning seconds. Lock-step simulations pass
:meth:`lorna_geo.flight.vehicle.SimVehicle.clock`; a free-running vehicle at speed-up N is
matched by :class:`ScaledWallClock` (N); a real vehicle by ``ScaledWallClock(1.0)``.
"""

from __future__ import annotations

import time


class ScaledWallClock:
    """Monotonic wall time × ``speedup``, starting at 0 when created."""

    def __init__(self, speedup: float = 1.0) -> None:
        if not speedup > 0:
            raise ValueError(f"speedup must be > 0, got {speedup}")
        self.speedup = float(speedup)
        self._t0 = time.monotonic()

    def __call__(self) -> float:
        return (time.monotonic() - self._t0) * self.speedup
