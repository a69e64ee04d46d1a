"""Corner detail in the final gather (core.incoming_at(corner_detail=), LightmapSettings.corner_detail):
elements near a concave corner stand in as finer pieces with their own gathered light."""

import numpy as np
import pytest

import core
from core import lightmap as lm
from core import samples


@pytest.fixture(scope="module")
def cornell():
    scene, _ = samples.cornell_box_scene()
    return scene, core.solve(scene, core.Settings.from_quality("MEDIUM"))


def _ceiling_points(x, y):
    P = np.stack([x, y, np.full_like(x, 2.0 - 1e-4)], axis=1)
    return P, np.tile([0.0, 0.0, -1.0], (len(P), 1))


def test_the_ceiling_next_to_a_wall_darkens_and_the_middle_does_not_move(cornell):
    # Along the back wall, 1 cm from it (Cycles there: 9-12 % below the elements-as-they-are
    # gather, tests/blender/test_proximity_cycles.py); and 0.5-0.7 m from every wall.
    scene, sol = cornell
    x = np.linspace(-0.6, 0.6, 25)
    near, n = _ceiling_points(x, np.full_like(x, 0.99))
    far, nf = _ceiling_points(np.linspace(0.3, 0.5, 9), np.full(9, -0.45))
    H0 = core.incoming_at(sol, near, n, final_gather=True).sum(axis=1)
    H2 = core.incoming_at(sol, near, n, final_gather=True, corner_detail=2).sum(axis=1)
    assert np.all(np.isfinite(H2)) and np.all(H2 > 0)
    assert H2.mean() < 0.95 * H0.mean()                    # measured 0.90 (0.85-0.95 per point)
    F0 = core.incoming_at(sol, far, nf, final_gather=True).sum(axis=1)
    F2 = core.incoming_at(sol, far, nf, final_gather=True, corner_detail=2).sum(axis=1)
    assert np.allclose(F2, F0, rtol=0.02)


def test_the_detail_pieces_keep_the_elements_area_and_lie_on_them(cornell):
    from core.gather import _corner_detail
    scene, sol = cornell
    d = _corner_detail(sol, 2, np.random.default_rng(0))
    assert d.has.any() and not d.has.all()
    q = np.flatnonzero(d.has)
    frac = np.add.reduceat(d.fraction, d.start[q])
    assert np.allclose(frac, 1.0)
    # Every piece's centre lies in its element's plane.
    V = sol.element_vertices[d.owner]
    off = np.einsum("nd,nd->n", d.centre - V[:, 0], sol.element_normal[d.owner])
    assert np.abs(off).max() < 1e-9
    # Pieces are finer near the corner: some elements got two levels (sixteenths).
    assert np.isclose(d.fraction.min(), 1 / 16)


def test_corner_detail_is_checked():
    with pytest.raises(core.InputError, match="corner_detail"):
        lm.LightmapSettings(corner_detail=5)
    assert lm.LightmapSettings(corner_detail=2).corner_detail == 2
