"""numpy's huge-page advice is off inside ``numpy_hugepages_off`` and numpy's own setting
comes back after it, whatever it was, with nested and concurrent users and on errors."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from lorna_geo.pipeline.hugepages import _setter, numpy_hugepages_off

SET = _setter()
pytestmark = pytest.mark.skipif(SET is None, reason="this numpy has no _set_madvise_hugepage")


def _current() -> bool:
    v = bool(SET(True))
    SET(v)
    return v


@pytest.mark.parametrize("before", [True, False])
def test_off_inside_and_restored_after(before: bool) -> None:
    old = bool(SET(before))
    try:
        with numpy_hugepages_off():
            assert _current() is False
            with numpy_hugepages_off():  # nested: still off, and off after the inner one
                np.ones(1 << 20)  # (arrays are made as usual)
            assert _current() is False
        assert _current() is before
        with pytest.raises(RuntimeError), numpy_hugepages_off():
            raise RuntimeError("boom")
        assert _current() is before
    finally:
        SET(old)


def test_concurrent_users_restore_once_the_last_leaves() -> None:
    old = bool(SET(True))
    inside, leave = threading.Barrier(3), threading.Event()
    seen: list[bool] = []

    def user() -> None:
        with numpy_hugepages_off():
            inside.wait()
            leave.wait()
            seen.append(_current())

    try:
        ts = [threading.Thread(target=user) for _ in range(2)]
        for t in ts:
            t.start()
        inside.wait()
        assert _current() is False
        leave.set()
        for t in ts:
            t.join()
        assert seen == [False, False]  # each still inside: off for both
        assert _current() is True
    finally:
        SET(old)
