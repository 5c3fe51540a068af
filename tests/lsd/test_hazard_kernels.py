"""The fused kernels of the hazard maps give the bits of the formulations they replaced."""

import numpy as np
import pytest
from numba import njit

from lorna_geo.lsd.hazards_dilate import _box_maxima, _box_plan, _key_bound, _key_bound_at


@njit(cache=False)
def _bound_cells(keys, b, q, gamma, out, plain=None):  # noqa: ANN001, ANN202
    for k in range(keys.size):
        f, p = _key_bound_at(keys[k], b, q, gamma)
        out[k] = f
        if plain is not None:
            plain[k] = p


@pytest.mark.parametrize("b", [8, 15, 21])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_key_bound_at_is_opencv_addweighted(b, seed):
    # the level-0 kernel reads the whole-disk bound from the argmax keys cell by cell:
    # bit for bit cv2.addWeighted(hq, q, hq, 0, gamma) of hq = keys >> b, over the key
    # range the packing gives (2^23 up to 2^30) and quanta / offsets of several scales
    rng = np.random.default_rng(seed)
    keys = rng.integers(1 << 23, 1 << 30, size=(257, 311), dtype=np.int64).astype(np.int32)
    keys[0, :3] = [1 << 23, (1 << 30) - 1, (1 << 23) + (1 << b)]
    keys[-1, -3:] = keys[185, 290]  # (the scalar tail of OpenCV's loop too)
    for q, gamma in [(1e-5, -3.25), (float(rng.random()) * 1e-2, float(rng.normal()) * 100),
                     (7.3e-9, 1234.5), (0.37, -0.001)]:
        want = _key_bound(keys, b, q, gamma)
        got = np.empty(keys.size, np.float32)
        _bound_cells(keys.ravel(), b, q, gamma, got)
        assert np.array_equal(got.view(np.int32), want.ravel().view(np.int32)), (q, gamma)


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


@pytest.mark.parametrize("n", [1, 7, 16, 1001])
def test_key_bound_at_cancellation(n):
    # γ = −hq0·q: the bound is the rounding error of hq0·q alone, which a fused multiply-add
    # keeps and the plain formula loses; OpenCV's SIMD loop (rows of 16 and more) fuses,
    # its scalar loop does not. Where the two forms differ the level-0 kernel falls back
    # to OpenCV's own map (_clearance): what it takes from the kernel is where they agree.
    b = 15
    rng = np.random.default_rng(n)
    hq0 = rng.integers(1, 1 << 14, size=n)
    keys = ((hq0 << b) + rng.integers(0, 1 << b, size=n) + (1 << 23)).astype(np.int32)
    hq = keys >> b
    n_differ = 0
    for q in (1e-5, 3.3e-4, 0.1):
        for g0 in hq[:3]:
            gamma = -float(g0) * q
            want = _key_bound(keys.reshape(1, -1), b, q, gamma).ravel()
            fused = np.empty(n, np.float32)
            plain = np.empty(n, np.float32)
            _bound_cells(keys, b, q, gamma, fused, plain)
            agree = fused.view(np.int32) == plain.view(np.int32)
            assert np.array_equal(fused[agree].view(np.int32), want[agree].view(np.int32))
            assert np.all(np.isin(want[~agree].view(np.int32),
                                  np.concatenate([fused[~agree], plain[~agree]]).view(np.int32)))
            n_differ += int((~agree).sum())
    assert n_differ > 0  # (the cases this test is about)


def test_level0_falls_back_where_the_key_bound_forms_differ():
    # a map whose disk maxima cancel the offset γ: the fused and plain forms differ there,
    # and the hazards are still those of OpenCV's bound map (the level-0 upper bounds of
    # every undecided-free cell are its values)
    from lorna_geo.lsd import hazards_bnb as hb
    from lorna_geo.lsd.hazards import disk_offsets
    from lorna_geo.lsd.hazards_tree import _DiskBlocks

    rng = np.random.default_rng(7)
    hm = rng.standard_normal((80, 90)).astype(np.float32)
    di, dj = disk_offsets(0.5, 0.1)
    blocks = _DiskBlocks(hm, di, dj, 5, 0.1, 4, 0)
    assert blocks.Mbits is not None
    a = np.zeros(hm.shape, np.float32)
    g = np.zeros(hm.shape, np.float32)
    consider = np.zeros(hm.shape, bool)
    # choose γ so that one cell's bound cancels: hq·q + γ ≈ 0 there
    hq = blocks.Mbits >> blocks._pos_bits
    blocks.M_gamma = -float(hq[40, 45]) * blocks.M_q
    blocks.__dict__.pop("M", None)
    got, _, _ = hb._clearance(blocks, a, g, g, consider, 0.1, 0.0, g)
    want = blocks.M - a + g * np.float32(blocks.rho_all)
    fused = np.empty(hq.size, np.float32)
    plain = np.empty(hq.size, np.float32)
    _bound_cells(blocks.Mbits.ravel(), blocks._pos_bits, blocks.M_q, blocks.M_gamma, fused, plain)
    assert np.any(fused != plain)  # (the case of this test)
    assert np.array_equal(got.view(np.int32), want.view(np.int32))
