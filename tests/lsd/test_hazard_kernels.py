"""The fused kernels of the hazard maps give the bits of the formulations they replaced."""

import numpy as np
import pytest

from lorna_geo.lsd.hazards_dilate import _box_maxima, _box_plan


def _numpy_box_maxima(hm, shapes):  # noqa: ANN001, ANN202
    """The whole-map formulation the row kernel replaced: one shifted np.maximum per op."""
    order, ops = _box_plan(frozenset(shapes))
    stack = np.empty((len(order), *hm.shape), np.float32)
    stack[0] = hm
    for d, sr, sh, axis, _ in ops:
        src, out = stack[sr], stack[d]
        if axis == 0:
            np.maximum(src[:-sh], src[sh:], out=out[:-sh])
            out[-sh:] = src[-sh:]
        else:
            np.maximum(src[:, :-sh], src[:, sh:], out=out[:, :-sh])
            out[:, -sh:] = src[:, -sh:]
    return order, stack


@pytest.mark.parametrize("shapes,size", [
    ({(7, 7), (6, 6), (4, 4), (2, 4), (4, 2), (1, 2), (2, 1), (2, 2)}, (53, 61)),
    ({(3, 5), (9, 2), (1, 1)}, (20, 7)),
    ({(12, 3), (4, 16)}, (5, 9)),  # boxes larger than the grid
])
def test_box_rows_bits_of_numpy_maximum(shapes, size):
    # same values and the same sign of zero as np.maximum (x > y ? x : y) op by op: the
    # maps hold ±0 and the unknown-cell height
    rng = np.random.default_rng(5)
    hm = rng.standard_normal(size).astype(np.float32)
    hm[rng.random(size) < 0.2] = 0.0
    hm[rng.random(size) < 0.2] = -0.0
    hm[rng.random(size) < 0.1] = np.float32(-1e30)
    order, want = _numpy_box_maxima(hm, shapes)
    maps, stack, slot = _box_maxima(hm, shapes)
    assert [k for k, _ in sorted(slot.items(), key=lambda kv: kv[1])] == list(order)
    assert np.array_equal(stack.view(np.int32), want.view(np.int32))
    for kk in shapes:
        assert np.array_equal(maps[kk].view(np.int32), want[slot[kk]].view(np.int32))


def test_box_maxima_refuses_nothing_it_cannot_hold():
    # a single-cell map: only the copy of the heights
    hm = np.array([[1.5]], np.float32)
    maps, stack, slot = _box_maxima(hm, {(1, 1)})
    assert slot == {(1, 1): 0} and stack.shape == (1, 1, 1) and stack[0, 0, 0] == np.float32(1.5)
