from __future__ import annotations

import threading

from hypothesis import given, settings
from hypothesis import strategies as st

from lorna_geo.flight.config import SiteManagerConfig
from lorna_geo.flight.site_manager import LandingSiteManager
from tests.flight.conftest import make_site


def test_redetections_merge_and_keep_the_lowest_altitude() -> None:
    m = LandingSiteManager(SiteManagerConfig(merge_radius_m=2.0))
    a = m.add(make_site(10, 0, altitude=100))[0]
    b = m.add(make_site(11, 0.5, altitude=12, roughness=0.02))[0]
    c = m.add(make_site(10.5, 0, altitude=50, roughness=0.3))[0]
    assert a == b == c and len(m) == 1
    s = m.get(a)
    assert s is not None and s.detections == 3
    assert s.site.detection_altitude_m == 12
    assert s.site.roughness_m == 0.02  # properties of the lowest detection are kept
    assert m.add(make_site(20, 0))[0] != a and len(m) == 2


def test_ranking_follows_the_thesis_loss() -> None:
    m = LandingSiteManager(SiteManagerConfig(cruise_altitude_m=100.0))
    near = make_site(5, 0, size=2.0)
    far = make_site(80, 0, size=2.0)
    big = make_site(40, 0, size=4.0)
    m.add([near, far, big])
    ranked = m.ranked((0.0, 0.0))
    # loss = d/100 + roughness + uncertainty + (1 - size/max) + alt/100
    expect = {5: 0.05 + 0.05 + 0.1 + 0.5 + 1.0, 80: 0.8 + 0.05 + 0.1 + 0.5 + 1.0,
              40: 0.4 + 0.05 + 0.1 + 0 + 1.0}
    for loss, s in ranked:
        assert abs(loss - expect[int(s.site.position[0])]) < 1e-9
    assert [int(s.site.position[0]) for _, s in ranked] == [40, 5, 80]  # size outweighs 35 m
    # the distance term moves with the vehicle
    assert [int(s.site.position[0]) for _, s in m.ranked((80.0, 0.0))] == [40, 80, 5]


def test_discarded_sites_never_come_back() -> None:
    m = LandingSiteManager()
    i = m.add(make_site(10, 10))[0]
    m.discard(i)
    assert len(m) == 0 and m.best((0, 0)) is None
    assert m.add(make_site(10.5, 10, altitude=5))[0] == -1
    assert len(m) == 0 and m.is_discarded_near(10, 10)


def test_concurrent_adds_are_safe() -> None:
    m = LandingSiteManager(SiteManagerConfig(merge_radius_m=0.1))

    def worker(k: int) -> None:
        for j in range(200):
            m.add(make_site(k * 1000 + j, 0))
            m.best((0.0, 0.0))

    threads = [threading.Thread(target=worker, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(m) == 800


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.floats(-200, 200), st.floats(-200, 200), st.floats(0.1, 10),
                          st.floats(0, 1), st.floats(0, 1), st.floats(1, 100)), min_size=1, max_size=20),
       st.floats(-100, 100), st.floats(-100, 100))
def test_best_is_the_minimum_loss(rows: list[tuple[float, ...]], vx: float, vy: float) -> None:
    m = LandingSiteManager(SiteManagerConfig(merge_radius_m=0.0))
    m.add([make_site(x, y, size=s, roughness=r, uncertainty=u, altitude=a) for x, y, s, r, u, a in rows])
    ranked = m.ranked((vx, vy))
    losses = [loss for loss, _ in ranked]
    assert losses == sorted(losses)
    best = m.best((vx, vy))
    assert best is not None and abs(m.loss(best.site, (vx, vy)) - losses[0]) < 1e-12
