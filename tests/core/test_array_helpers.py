"""core.sampling's array helpers against the numpy functions they stand in for: the same values
bit for bit (the solves and bakes depend on it), on random data over many magnitudes."""

import numpy as np
import pytest

from core import mesh as meshm
from core import sampling


@pytest.mark.parametrize("shape", [(1000, 3), (200, 6, 3), (50, 3, 3), (0, 3)])
def test_norm3_is_numpy_norm(shape):
    rng = np.random.default_rng(1)
    v = rng.standard_normal(shape) * 10.0 ** rng.uniform(-6, 6, shape[:-1] + (1,))
    assert np.array_equal(sampling.norm3(v), np.linalg.norm(v, axis=-1))


@pytest.mark.parametrize("shape", [(1000, 3), (200, 6, 3)])
def test_cross3_is_numpy_cross(shape):
    rng = np.random.default_rng(2)
    a = rng.standard_normal(shape) * 10.0 ** rng.uniform(-6, 6, shape[:-1] + (1,))
    b = rng.standard_normal(shape)
    assert np.array_equal(sampling.cross3(a, b), np.cross(a, b))
    # A broadcast second operand (one axis for every row), as fixed_frames passes it.
    axis = np.array([[1.0, 0.0, 0.0]])
    assert np.array_equal(sampling.cross3(a.reshape(-1, 3), axis), np.cross(a.reshape(-1, 3), axis))


def test_row_ids_is_numpy_unique_inverse():
    rng = np.random.default_rng(3)
    rows = rng.integers(-5, 5, (300, 4))
    keys = rows[rng.integers(0, len(rows), 5000)]          # many repeated rows
    _, inverse = np.unique(keys, axis=0, return_inverse=True)
    assert np.array_equal(sampling.row_ids(keys), inverse.reshape(-1))
    assert sampling.row_ids(np.zeros((0, 2), np.int64)).shape == (0,)


def test_bary_to_points_is_the_corner_formula():
    """c0 + u (c1 - c0) + v (c2 - c0), per point, for (N, 2), (N, S, 2) and broadcast uv."""
    rng = np.random.default_rng(5)
    corners = rng.uniform(-50, 50, (400, 3, 3))
    for uv in (rng.random((400, 2)), rng.random((400, 7, 2)), rng.random((1, 5, 2))):
        shape = (len(corners),) + (1,) * (uv.ndim - 2) + (3,)
        c0 = corners[:, 0].reshape(shape)
        expect = c0 + uv[..., 0:1] * (corners[:, 1] - corners[:, 0]).reshape(shape) \
            + uv[..., 1:2] * (corners[:, 2] - corners[:, 0]).reshape(shape)
        assert np.array_equal(meshm.bary_to_points(corners, uv), expect)


def test_the_thread_pool_maps_inline_in_its_own_workers():
    # Work that maps on the pool from inside one of its workers runs in that worker, in order: a
    # nested map on a pool whose workers all wait would never finish.
    from core.raycast import thread_pool

    def outer(i):
        return list(thread_pool(2).map(lambda j: (i, j), range(3)))

    got = list(thread_pool(2).map(outer, range(4)))
    assert got == [[(i, j) for j in range(3)] for i in range(4)]
