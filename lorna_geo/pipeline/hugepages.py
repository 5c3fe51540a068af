"""numpy's transparent-huge-page advice, switched off while the offline pipeline runs.

On Linux numpy asks the kernel (madvise MADV_HUGEPAGE) to back every array of 4 MiB or
more with 2 MiB pages. With the kernel's THP in "madvise" mode and its defrag in "madvise"
(this machine's, and a common default) each first touch of such a page zeroes 2 MiB and may
compact memory synchronously to find one. A reconstruct of the auto profile makes its dense
pairs' arrays (~1 M points each, σ, errors, clouds: gigabytes over a flight) fresh, and the
kernel time was a fifth of its CPU: jezero 30 m, 640×480 f 400, 20 frames, interleaved in
one process, median of 3, load ~5 on 2 cores: system 2.14 → 0.38 s, user 7.99 → 7.04 s,
wall 10.4 → 8.6 s; profile fast (small arrays) unchanged. Only the memory changes, never
a value: the run folders are the same bytes.

The advice is numpy-global state (``numpy._core.multiarray._set_madvise_hugepage``, the
runtime form of ``NUMPY_MADVISE_HUGEPAGE``): :func:`numpy_hugepages_off` counts nested and
concurrent users, switches it off for the first and restores numpy's setting after the last.
Without the function (another numpy) it does nothing.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

_lock = threading.Lock()
_users = 0
_saved: bool | None = None


def _setter() -> Any:
    try:
        from numpy._core import multiarray
    except ImportError:  # numpy < 2
        from numpy.core import multiarray  # type: ignore[no-redef]
    return getattr(multiarray, "_set_madvise_hugepage", None)


@contextmanager
def numpy_hugepages_off() -> Iterator[None]:
    """numpy allocates without the huge-page advice inside the block (all threads)."""
    global _users, _saved
    setter = _setter()
    if setter is None:
        yield
        return
    with _lock:
        if _users == 0:
            _saved = bool(setter(False))  # returns the previous setting
        _users += 1
    try:
        yield
    finally:
        with _lock:
            _users -= 1
            if _users == 0 and _saved is not None:
                setter(_saved)
                _saved = None
