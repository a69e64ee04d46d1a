"""Hard cases at the core level: high albedo, scale, dynamic range, proximity, random soups."""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings as hsettings, strategies as st

import core
from core import samples
from scenes import object_mean, point_to_rect, quads_scene, rect_z


def closed_cornell(rho):
    objs = samples.cornell_box()
    objs["FrontWall"] = samples.quad([(-1, -1, 0), (-1, -1, 2), (1, -1, 2), (1, -1, 0)], samples.WHITE)
    for k in objs:
        objs[k] = dict(objs[k], reflectance=np.full(3, rho))
    objs["Light"]["emission"] = np.ones(3)
    return samples.scene_from_objects(objs)[0]


@pytest.mark.parametrize("rho", [0.9, 0.999])
def test_high_albedo_closed_room_converges_and_balances(rho):
    # Closed Cornell box, one albedo everywhere: sum pi A L = emitted / (1 - rho) (furnace).
    scene = closed_cornell(rho)
    sol = core.solve(scene, core.Settings.from_quality("PREVIEW", max_iterations=5000))
    total = np.pi * float(np.sum(sol.element_radiance[:, 0] * sol.element_area))
    emitted = sol.stats.emitted_power / 3
    assert sol.stats.converged
    assert np.all(np.isfinite(sol.element_radiance))
    assert total * (1 - rho) == pytest.approx(emitted, rel=5e-3)
    assert abs(sol.stats.energy_balance) < 5e-3


def test_bound_without_fallback_says_not_converged():
    scene = closed_cornell(0.99)
    sol = core.solve(scene, core.Settings.from_quality("PREVIEW", max_iterations=50, fallback=False))
    assert not sol.stats.converged and sol.stats.residual > 1e-3
    assert any(w.startswith("not converged: residual") for w in sol.stats.warnings)
    assert "NOT converged" in sol.stats.summary()


@pytest.mark.parametrize("scale", [1e-3, 1e3])
def test_same_radiance_at_any_scale(scale):
    # Float32 Embree is fed a scene shifted to its centre and scaled to unit size.
    def means(s, shift):
        objs = {k: dict(v, positions=v["positions"] * s + shift) for k, v in samples.cornell_box().items()}
        scene, names = samples.scene_from_objects(objs)
        sol = core.solve(scene, core.Settings.from_quality("PREVIEW", seed=4))
        return np.array([object_mean(sol, scene, i, "incoming") for i in range(len(names))])
    ref = means(1.0, 0.0)
    got = means(scale, np.array([5000.0, -300.0, 20.0]) * scale)
    assert np.allclose(got, ref, rtol=1e-2)


def test_dynamic_range_of_a_million():
    # Two emitters 1e6 apart in strength over one floor, far from each other: the dim one's light
    # must come out right beside the bright one's (no precision loss, no cross-talk).
    floor = rect_z(-10, 10, -1, 1, 0)
    bright = rect_z(-9.1, -8.9, -0.1, 0.1, 0.5, up=False)
    dim = rect_z(8.9, 9.1, -0.1, 0.1, 0.5, up=False)
    scene = quads_scene([floor, bright, dim], [0.5, 0, 0], [0, 1e6, 1.0], two_sided=[False] * 3)
    sol = core.solve(scene, core.Settings(element_size=0.25, adaptive=False))
    H = core.incoming_at(sol, np.array([[9.0, 0.0, 0.0], [-9.0, 0.0, 0.0]]), np.array([[0, 0, 1.0]] * 2))
    near = point_to_rect(0.0, 0.0, -0.1, 0.1, -0.1, 0.1, 0.5)
    far = point_to_rect(0.0, 0.0, 17.9, 18.1, -0.1, 0.1, 0.5)      # 18 m away, at grazing angles
    # At the dim emitter: its own light plus the bright one's, 1e6 x 3e-8, of the same size.
    assert H[0, 0] == pytest.approx(near + 1e6 * far, rel=2e-2)
    assert H[1, 0] == pytest.approx(1e6 * near + far, rel=2e-2)
    assert 0.3 < 1e6 * far / near < 1.0


def test_emitter_one_centimetre_under_a_ceiling():
    # The point of the ceiling right above the light's centre sees the light fill most of its
    # hemisphere: exact H = Le x F(point -> 0.47 x 0.38 rectangle at 1 cm).
    ceiling = rect_z(-1, 1, -1, 1, 2.0, up=False)
    light = rect_z(-0.235, 0.235, -0.19, 0.19, 1.99, up=True)      # its top faces the ceiling
    scene = quads_scene([ceiling, light], [0.5, 0.0], [0.0, 17.0], two_sided=[False, False])
    sol = core.solve(scene, core.Settings(element_size=0.1, adaptive=False))
    H = core.incoming_at(sol, np.array([[0.0, 0.0, 2.0], [0.3, 0.0, 2.0]]), np.array([[0, 0, -1.0]] * 2))
    exact0 = 17.0 * point_to_rect(0.0, 0.0, -0.235, 0.235, -0.19, 0.19, 0.01)
    exact1 = 17.0 * point_to_rect(0.3, 0.0, -0.235, 0.235, -0.19, 0.19, 0.01)
    assert H[0, 0] == pytest.approx(exact0, rel=1e-2)
    assert H[1, 0] == pytest.approx(exact1, rel=5e-2)
    # Documented limit: elements are point-collocated at their centres and here 10x the gap, and
    # the closed gap's power is normalised to land on the ceiling elements near it, so a few of
    # them read above what the light can give (measured December 2026: 19.5 % at the footprint's
    # edge). Texel values (incoming_at above) are exact; the bound keeps the spike from growing.
    assert sol.element_incoming[:, 0].max() <= 17.0 * 1.25


def test_walls_meeting_at_one_degree_stay_finite_and_bounded():
    a = np.radians(1.0)
    floor = rect_z(0, 1, 0, 1, 0)
    lid = [(0, 0, 0), (0, 1, 0), (np.cos(a), 1, np.sin(a)), (np.cos(a), 0, np.sin(a))][::-1]
    light = rect_z(0, 1, 0, 1, 2.0, up=False)
    scene = quads_scene([floor, lid, light], [0.5, 0.5, 0.0], [0, 0, 1.0])
    sol = core.solve(scene, core.Settings(element_size=0.05, adaptive=True))
    H = sol.element_incoming[:, 0]
    assert np.all(np.isfinite(H)) and H.min() >= 0
    # Nothing can receive more than a full hemisphere of the brightest radiance in the scene.
    assert H.max() <= sol.element_radiance[:, 0].max() * 1.0001


def soups():
    """Random triangle soups in a unit box with random albedo and one or two emitters."""
    def build(seed, n, rho_max):
        rng = np.random.default_rng(seed)
        P = rng.random((3 * n, 3))
        T = np.arange(3 * n).reshape(n, 3)
        refl = rng.random((n, 3)) * rho_max
        em = np.zeros((n, 3))
        em[: max(1, n // 8)] = rng.random((max(1, n // 8), 3)) * 5 + 0.1
        refl[: max(1, n // 8)] = 0.0
        return core.Scene(P, T, refl, em)
    return st.builds(build, st.integers(0, 10_000), st.integers(4, 24), st.floats(0.1, 0.95))


@hsettings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(soups())
def test_random_soups_are_finite_nonnegative_and_energy_bounded(scene):
    sol = core.solve(scene, core.Settings(element_size=0.2, adaptive=False, rays_per_ff=2, emitter_rays=8))
    L = sol.element_radiance
    assert np.all(np.isfinite(L)) and L.min() >= 0
    assert np.all(np.isfinite(sol.element_incoming)) and sol.element_incoming.min() >= 0
    # Power leaving all surfaces <= emitted / (1 - max albedo) (equality only in a closed furnace).
    out = np.pi * float(np.sum(L.sum(axis=1) * sol.element_area))
    rho_max = float(scene.reflectance.max())
    assert out <= sol.stats.emitted_power / (1 - rho_max) * 1.02 + 1e-9


@hsettings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(0, 10_000))
def test_random_pairs_are_reciprocal(seed):
    # Two random triangles among random occluders: A_i F_ij = A_j F_ji, each measured as the
    # light a black emitter of Le = 1 gives the other (albedo 1/2), through solve.
    rng = np.random.default_rng(seed)
    n = 6
    P = rng.random((3 * n, 3)) * 2
    T = np.arange(3 * n).reshape(n, 3)

    def transfer(src, dst):
        refl = np.zeros((n, 3))
        em = np.zeros((n, 3))
        refl[dst] = 0.5
        em[src] = 1.0
        scene = core.Scene(P, T, refl, em)
        sol = core.solve(scene, core.Settings(element_size=0.08, adaptive=False, emitter_rays=64, seed=seed))
        sel = sol.element_triangle == dst
        return float(np.sum(sol.element_incoming[sel, 0] * sol.element_area[sel]))  # = A_dst F_dst,src
    a, b = transfer(0, 1), transfer(1, 0)
    scale = max(a, b)
    if scale < 1e-4:
        return                       # the two hardly see each other: nothing to compare
    assert abs(a - b) <= 0.08 * scale + 1e-5
