"""Landing-site manager (thesis §5.3.1): a thread-safe, ranked store of candidate sites.

Detections arrive from perception on another thread at any time; the landing behaviours
ask for the best site. Re-detections of a known site (within ``merge_radius_m``) merge
into it and keep the lowest detection altitude ("verification altitude"); discarded
sites are remembered and a detection near one is ignored: they never come back.

Loss (lower is better), with h the cruise altitude (100 m) used to normalise distances:

    loss = w_d·d_xy(vehicle, site)/h + w_r·roughness + w_u·uncertainty
           + w_s·(1 − size/max size) + w_v·verification altitude/h

``max size`` is the largest size ever received (thesis: "the maximum landing site size is
retained"). The distance term changes as the vehicle moves, so the heap is rebuilt from
the current position when a ranking is asked for (O(n) heapify; n is tens of sites).

Fall-backs are kept beside the sites: the least rough spot of every close look
(verifications, descent watches, final checks, emergency looks), whatever it decided.
When an emergency landing must happen, the best spot seen up close during the flight may
lie a short hop away, while the ground below (late in a search over rough terrain) may
hold none.
"""

from __future__ import annotations

import heapq
import itertools
import math
import threading
from collections.abc import Iterable
from dataclasses import dataclass, replace

from lorna_geo.core.landing_site import LandingSite
from lorna_geo.flight.config import SiteManagerConfig


@dataclass(frozen=True)
class ManagedSite:
    """A site as the manager keeps it: ``id`` is stable across merges."""

    id: int
    site: LandingSite
    detections: int
    verified: bool = False


class LandingSiteManager:
    """Thread-safe ranked store of landing sites (all positions world ENU metres)."""

    def __init__(self, cfg: SiteManagerConfig | None = None) -> None:
        self.cfg = cfg or SiteManagerConfig()
        if not self.cfg.merge_radius_m >= 0 or not self.cfg.cruise_altitude_m > 0:
            raise ValueError("SiteManagerConfig: merge_radius_m must be >= 0 and cruise_altitude_m > 0")
        self._lock = threading.Lock()
        self._sites: dict[int, ManagedSite] = {}
        self._discarded: list[LandingSite] = []
        self._ids = itertools.count()
        self._max_size = 0.0
        self._fallbacks: list[LandingSite] = []

    # ---- input
    def add(self, sites: LandingSite | Iterable[LandingSite]) -> list[int]:
        """Add detections; returns the id each merged into (-1 when ignored as discarded)."""
        batch = [sites] if isinstance(sites, LandingSite) else list(sites)
        out = []
        with self._lock:
            for s in batch:
                out.append(self._add_one(s))
        return out

    def _add_one(self, s: LandingSite) -> int:
        r = self.cfg.merge_radius_m
        if any(d.distance_xy(s.position[0], s.position[1]) <= r for d in self._discarded):
            return -1
        self._max_size = max(self._max_size, float(s.size_m))
        near = [m for m in self._sites.values() if m.site.distance_xy(s.position[0], s.position[1]) <= r]
        if not near:
            i = next(self._ids)
            self._sites[i] = ManagedSite(i, s, 1)
            return i
        m = min(near, key=lambda m: m.site.distance_xy(s.position[0], s.position[1]))
        alt = min(m.site.detection_altitude_m, s.detection_altitude_m)
        # the detection from lower down saw the ground better: take its properties
        base = s if s.detection_altitude_m <= m.site.detection_altitude_m else m.site
        merged = replace(base, detection_altitude_m=alt, timestamp=max(m.site.timestamp, s.timestamp))
        self._sites[m.id] = ManagedSite(m.id, merged, m.detections + 1, m.verified)
        return m.id

    def confirm(self, site_id: int, redetection: LandingSite) -> ManagedSite:
        """Merge a verifying re-detection into ``site_id`` and mark it verified."""
        with self._lock:
            m = self._sites.get(site_id)
            if m is None:
                raise KeyError(f"landing site {site_id} is not managed (discarded or unknown)")
            alt = min(m.site.detection_altitude_m, redetection.detection_altitude_m)
            merged = replace(redetection, detection_altitude_m=alt)
            self._max_size = max(self._max_size, float(redetection.size_m))
            self._sites[site_id] = ManagedSite(site_id, merged, m.detections + 1, True)
            return self._sites[site_id]

    def discard(self, site_id: int) -> None:
        """Drop a site for good: later detections near it are ignored."""
        with self._lock:
            m = self._sites.pop(site_id, None)
            if m is not None:
                self._discarded.append(m.site)

    def add_fallback(self, site: LandingSite) -> None:
        """Remember a spot seen up close as an emergency fall-back; ``site.roughness_m`` is
        the touchdown roughness read there (m). Discarding a site does not remove it: a
        fall-back is the least bad spot, not a verified one."""
        if not math.isfinite(site.roughness_m):
            return
        with self._lock:
            self._fallbacks.append(site)

    def best_fallback(self, vehicle_xy: tuple[float, float], max_distance_m: float) -> LandingSite | None:
        """The least rough fall-back within ``max_distance_m`` (horizontal, m) of
        ``vehicle_xy``, the nearer one on a tie; None if there is none."""
        with self._lock:
            near = [(s.roughness_m, s.distance_xy(*vehicle_xy), k, s)
                    for k, s in enumerate(self._fallbacks) if s.distance_xy(*vehicle_xy) <= max_distance_m]
        return min(near)[3] if near else None

    @property
    def fallbacks(self) -> list[LandingSite]:
        with self._lock:
            return list(self._fallbacks)

    # ---- ranking
    def loss(self, site: LandingSite, vehicle_xy: tuple[float, float]) -> float:
        """The thesis loss of ``site`` seen from ``vehicle_xy`` (ENU m)."""
        with self._lock:
            return self._loss(site, vehicle_xy)

    def _loss(self, s: LandingSite, vehicle_xy: tuple[float, float]) -> float:
        c, h = self.cfg, self.cfg.cruise_altitude_m
        size_term = 1.0 - s.size_m / self._max_size if self._max_size > 0 else 1.0
        unc = s.uncertainty_m if math.isfinite(s.uncertainty_m) else 1e3
        return (c.w_distance * s.distance_xy(*vehicle_xy) / h + c.w_roughness * s.roughness_m
                + c.w_uncertainty * unc + c.w_size * size_term
                + c.w_verification_altitude * s.detection_altitude_m / h)

    def ranked(self, vehicle_xy: tuple[float, float]) -> list[tuple[float, ManagedSite]]:
        """(loss, site) best first, from a heap built at the vehicle's position."""
        with self._lock:
            heap = [(self._loss(m.site, vehicle_xy), m.id, m) for m in self._sites.values()]
            heapq.heapify(heap)
            return [(loss, m) for loss, _, m in (heapq.heappop(heap) for _ in range(len(heap)))]

    def best(self, vehicle_xy: tuple[float, float]) -> ManagedSite | None:
        """The lowest-loss site from ``vehicle_xy``, or None when none is left."""
        with self._lock:
            heap = [(self._loss(m.site, vehicle_xy), m.id, m) for m in self._sites.values()]
            if not heap:
                return None
            heapq.heapify(heap)
            return heap[0][2]

    def rank_sites(self, sites: Iterable[LandingSite], vehicle_xy: tuple[float, float]) -> list[LandingSite]:
        """Order arbitrary sites (not stored) by the same loss; the max size includes them."""
        sites = list(sites)
        with self._lock:
            keep = self._max_size
            self._max_size = max([keep] + [s.size_m for s in sites])
            out = sorted(sites, key=lambda s: self._loss(s, vehicle_xy))
            self._max_size = keep
            return out

    def get(self, site_id: int) -> ManagedSite | None:
        with self._lock:
            return self._sites.get(site_id)

    def is_discarded_near(self, x: float, y: float) -> bool:
        with self._lock:
            return any(d.distance_xy(x, y) <= self.cfg.merge_radius_m for d in self._discarded)

    @property
    def discarded(self) -> list[LandingSite]:
        with self._lock:
            return list(self._discarded)

    def __len__(self) -> int:
        with self._lock:
            return len(self._sites)
