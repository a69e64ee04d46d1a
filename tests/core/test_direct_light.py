"""Direct light at texels from many emitters and from the sky: the kernels whose cost grows with
the points, not with points x emitters (``formfactors.far_form_factors``, ``formfactors.pooled_light``,
``gather._direct_from_patches``, the stratified sky of ``lights.direct_from_lights``), and the
faster paths that must keep the solvers' figures bit for bit (``sampling._cosine_dirs``,
``mesh._covered``)."""

import numpy as np
import pytest

import core
from core import formfactors as ffm
from core import gather
from core import lights as L
from core import mesh as meshm
from core import sampling
from core.raycast import RayCaster
from scenes import point_to_rect, quads_scene, rect_z


def _grid_quads(x0, x1, y0, y1, z, n, up=False):
    """n x n quads tiling [x0, x1] x [y0, y1] at height z."""
    xs, ys = np.linspace(x0, x1, n + 1), np.linspace(y0, y1, n + 1)
    return [rect_z(xs[i], xs[i + 1], ys[j], ys[j + 1], z, up=up) for i in range(n) for j in range(n)]


def test_far_form_factors_match_lambert_beyond_three_radii():
    # Random (often elongated) triangles, receivers at 3-20 radii facing them within about 60
    # degrees: the four-point kernel against Lambert's formula. Measured (600 pairs): mean
    # -0.05 %, 99th percentile 1.8 %, at most 4 %.
    rng = np.random.default_rng(4)
    n = 600
    tri = rng.normal(size=(n, 3, 3)) * 0.1
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    centre = tri.mean(axis=1)
    radius = np.linalg.norm(tri - centre[:, None], axis=2).max(axis=1)
    out = normal + 0.5 * rng.normal(size=(n, 3))
    out /= np.linalg.norm(out, axis=1, keepdims=True)
    out *= np.sign(np.einsum("ij,ij->i", out, normal))[:, None]
    x = centre + (radius * rng.uniform(3.0, 20.0, n))[:, None] * out
    nx = -out + 0.3 * rng.normal(size=(n, 3))
    nx /= np.linalg.norm(nx, axis=1, keepdims=True)
    err = []
    for i in range(n):
        seen, far, F = ffm.far_form_factors(x[i:i + 1], nx[i:i + 1], tri[i:i + 1], normal[i:i + 1], 3.0)
        exact = ffm.lambert_clipped(tri[i:i + 1] - x[i], nx[i:i + 1])[0]
        if far[0, 0] and exact > 0:
            err.append(F[0, 0] / exact - 1)
        assert seen[0, 0] or exact == 0
    err = np.array(err)
    assert len(err) > 300
    assert abs(err.mean()) < 0.002
    assert np.percentile(np.abs(err), 99) < 0.03 and np.abs(err).max() < 0.06


def test_pooled_light_without_occluders_is_the_unoccluded_light():
    rng = np.random.default_rng(0)
    x = rng.uniform(-1, 1, (50, 3))
    x[:, 2] = 0
    nx = np.tile([0, 0, 1.0], (50, 1))
    V = np.array(_grid_quads(-1, 1, -1, 1, 2.0, 3))[:, [0, 1, 2]]
    F = rng.random((50, len(V)))
    E = rng.random((len(V), 3))
    empty = RayCaster(np.zeros((0, 3, 3)), np.zeros(0, np.int64), np.zeros(3), 1.0)
    assert np.allclose(ffm.pooled_light(x, nx, V, F, E, 16, empty, 1e-4, rng), F @ E)


def test_pooled_light_matches_per_pair_visibility_behind_a_blocker():
    # 32 emitters of two colours 2 m over a floor, a blocker at 1 m over part of it: the pool's
    # estimate (2048 rays per point) against each pair's own 256 stratified rays.
    rng = np.random.default_rng(1)
    V = np.array([q[:3] for q in _grid_quads(-2, 2, -2, 2, 2.0, 4)] + [[q[0], q[2], q[3]] for q in _grid_quads(-2, 2, -2, 2, 2.0, 4)])
    n = np.tile([0, 0, -1.0], (len(V), 1))
    E = np.where(np.arange(len(V))[:, None] % 2 == 0, [1.0, 0.5, 0.2], [0.2, 0.5, 1.0])
    block = np.array(rect_z(-1.5, 0.3, -0.8, 1.2, 1.0))
    caster = RayCaster(np.stack([block[[0, 1, 2]], block[[0, 2, 3]]]), None, np.zeros(3), 10.0)
    x = np.c_[np.linspace(-2.5, 2.5, 40), np.full(40, 0.2), np.zeros(40)]
    nx = np.tile([0, 0, 1.0], (40, 1))
    ref, _ = ffm.form_factor_block(x, nx, V, n, 256, None, caster, 1e-4, rng)
    F0, _ = ffm.form_factor_block(x, nx, V, n, 0, None, caster, 1e-4, rng)
    got = ffm.pooled_light(x, nx, V, F0, E, 2048, caster, 1e-4, rng)
    want = ref @ E
    assert np.abs(got - want).max() < 0.04 * want.max()
    assert got.sum() == pytest.approx(want.sum(), rel=5e-3)


def _ceiling_of_emitters(blocker=False):
    """A black floor 8 x 8 m under a ceiling of 16 x 16 emitting quads (512 triangles) at 2.5 m,
    optionally a black 1 x 1 m blocker 1 m over the floor's middle."""
    quads = [rect_z(-4, 4, -4, 4, 0.0)] + _grid_quads(-4, 4, -4, 4, 2.5, 16)
    refl, emit = [0.0] * len(quads), [0.0] + [1.0] * (len(quads) - 1)
    if blocker:
        quads += [rect_z(-0.5, 0.5, -0.5, 0.5, 1.0, up=False)]
        refl.append(0.0)
        emit.append(0.0)
    return quads_scene(quads, refl, emit, two_sided=[False] * len(quads))


def test_direct_light_from_many_emitters_is_exact_where_unoccluded():
    # Every point sees all 512 emitting triangles, each with a small share: Lambert near, the
    # four-point kernel far, visibility from the pool. The sum is the point-to-rectangle form
    # factor of the whole ceiling (Howell B-3 by superposition) to 0.2 %.
    scene = _ceiling_of_emitters()
    sol = core.solve(scene, core.Settings(element_size=0.5, adaptive=False))
    px, py = np.meshgrid(np.linspace(-3.5, 3.5, 8), np.linspace(-3.5, 3.5, 8))
    pts = np.c_[px.ravel(), py.ravel(), np.zeros(px.size)]
    H = core.incoming_at(sol, pts, np.tile([0, 0, 1.0], (len(pts), 1)), part="direct", direct_samples=16)[:, 0]
    exact = point_to_rect(pts[:, 0], pts[:, 1], -4, 4, -4, 4, 2.5)
    assert np.abs(H / exact - 1).max() < 2e-3


def test_direct_light_from_many_emitters_under_a_blocker_converges():
    # The shadow of a blocker under 512 emitters, each a 0.2 % share: 16 samples per pair (the
    # lightmaps' default: 256 pooled rays per point) against 256 (4096), at points across the
    # shadow: within 4 % of the unshadowed light at each point, 0.3 % on average.
    scene = _ceiling_of_emitters(blocker=True)
    sol = core.solve(scene, core.Settings(element_size=0.5, adaptive=False))
    pts = np.c_[np.linspace(-2, 2, 60), np.zeros(60), np.zeros(60)]
    nrm = np.tile([0, 0, 1.0], (len(pts), 1))
    lo = core.incoming_at(sol, pts, nrm, part="direct", direct_samples=16, seed=3)[:, 0]
    hi = core.incoming_at(sol, pts, nrm, part="direct", direct_samples=256, seed=4)[:, 0]
    full = point_to_rect(pts[:, 0], pts[:, 1], -4, 4, -4, 4, 2.5)
    assert hi.min() < 0.8 * full.min()                      # the shadow is there
    assert np.abs(lo - hi).max() < 0.04 * full.max()
    assert lo.mean() == pytest.approx(hi.mean(), rel=3e-3)


@pytest.mark.parametrize("stratified", [False, True])
def test_sky_under_a_roof_is_the_open_fraction(stratified):
    # A black 2 x 2 m roof 1 m over a point: the sky reaches it with 1 - F(point, roof).
    roof = rect_z(-1, 1, -1, 1, 1.0, up=False)
    s = quads_scene([rect_z(-20, 20, -20, 20, 0.0), roof], [0.0, 0.0], [0.0, 0.0], two_sided=[False, False])
    scene = core.Scene(s.positions, s.triangles, s.reflectance, s.emission, object_id=s.object_id,
                       two_sided=s.two_sided, sky=L.Sky(np.ones(3)))
    caster = RayCaster(scene.corners, None, np.zeros(3), 40.0)
    pts = np.zeros((4000, 3))
    H = L.direct_from_lights(scene, caster, pts, np.tile([0, 0, 1.0], (4000, 1)), 1e-4, np.random.default_rng(2),
                             16, 64, stratified_sky=stratified)[:, 0]
    assert H.mean() == pytest.approx(1 - point_to_rect(0.0, 0.0, -1, 1, -1, 1, 1.0), abs=2e-3)


def test_stratified_sky_directions_are_cosine_distributed():
    rng = np.random.default_rng(0)
    n = rng.normal(size=(500, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    d = sampling._stratified_cosine_block(sampling.fixed_frames(n), rng.random((500, 2)), 0, 500, 64).reshape(500, 64, 3)
    c = np.einsum("nsd,nd->ns", d, n)
    assert np.allclose(np.linalg.norm(d, axis=2), 1.0)
    assert c.min() >= 0
    assert c.mean() == pytest.approx(2 / 3, abs=2e-3) and (c ** 2).mean() == pytest.approx(0.5, abs=2e-3)


@pytest.mark.parametrize("N, repeat", [(1, 1), (7, 3), (5000, 16), (3000, 64)])
def test_cosine_dirs_and_disk_jitter_are_bit_for_bit_the_repeated_frames(N, repeat):
    # The solvers' element light takes these directions: the blocked kernels must reproduce the
    # repeated, stacked frames of sampling.random_frames exactly.
    rng = np.random.default_rng(N)
    nrm = rng.normal(size=(N, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    r1 = np.random.default_rng(5)
    frame = sampling.random_frames(nrm, r1, repeat)
    a, b = r1.random(len(frame)), r1.random(len(frame))
    local = np.stack([np.sqrt(a) * np.cos(2 * np.pi * b), np.sqrt(a) * np.sin(2 * np.pi * b),
                      np.sqrt(np.maximum(1 - a, 0))], 1)
    assert np.array_equal(sampling._cosine_dirs(nrm, np.random.default_rng(5), repeat), np.einsum("nk,nkd->nd", local, frame))
    r2 = np.random.default_rng(6)
    frame = sampling.random_frames(nrm, r2, repeat)
    rad = 0.3 * np.sqrt(r2.random(len(frame)))
    phi = 2 * np.pi * r2.random(len(frame))
    want = rad[:, None] * (np.cos(phi)[:, None] * frame[:, 0] + np.sin(phi)[:, None] * frame[:, 1])
    assert np.array_equal(sampling._disk_jitter(nrm, 0.3, N * repeat, np.random.default_rng(6), repeat), want)


def test_covered_sweep_is_the_dense_test():
    # mesh._covered pairs points with the triangles whose extents hold them; every point against
    # every triangle must give the same answer (small feet on a floor and one long wall top).
    rng = np.random.default_rng(3)
    feet = [rect_z(x, x + 0.05, y, y + 0.05, 0.0, up=False) for x, y in rng.uniform(-3, 3, (60, 2))]
    quads = [rect_z(-4, 4, -4, 4, 0.0)] + feet + [rect_z(-4, 4, -4, -3.9, 0.0, up=False)]
    scene = quads_scene(quads, [0.5] * len(quads), [0.0] * len(quads), two_sided=[False] * len(quads))
    x = np.c_[rng.uniform(-4, 4, (3000, 2)), np.zeros(3000)]
    x[:300, :2] = np.array([np.mean(f, axis=0)[:2] for f in feet])[rng.integers(0, 60, 300)]
    own = np.zeros(len(x), np.int64)
    others = np.arange(2, scene.T)
    eps = 1e-5
    C = scene.corners[others]
    e1, e2 = C[:, 1] - C[:, 0], C[:, 2] - C[:, 0]
    w = x[:, None, :] - C[None, :, 0]
    g11, g12, g22 = (e1 * e1).sum(1), (e1 * e2).sum(1), (e2 * e2).sum(1)
    det = g11 * g22 - g12 * g12
    a, b = np.einsum("rqd,qd->rq", w, e1), np.einsum("rqd,qd->rq", w, e2)
    u, v = (g22 * a - g12 * b) / det, (g11 * b - g12 * a) / det
    flat = np.abs(np.einsum("rqd,qd->rq", w, scene.normals[others])) <= eps
    dense = ((u >= -1e-9) & (v >= -1e-9) & (u + v <= 1 + 1e-9) & flat).any(axis=1)
    got = meshm._covered(scene, own, x, others, eps)
    assert dense[:300].all() and not dense.all()
    assert np.array_equal(got, dense)


def test_direct_from_patches_has_no_emitters_to_sum():
    scene = quads_scene([rect_z(0, 1, 0, 1, 0.0), rect_z(0, 1, 0, 1, 1.0, up=False)], [0.5, 0.0], [0.0, 1.0])
    sol = core.solve(scene, core.Settings(element_size=0.25, adaptive=False))
    none = np.zeros(0, np.int64)
    assert gather._direct_from_patches(sol, np.zeros((3, 3)), np.tile([0, 0, 1.0], (3, 1)), none, 16,
                                       np.random.default_rng(0)).shape == (3, 3)
