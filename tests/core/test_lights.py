"""Singular lights against closed forms: Soft Falloff of point and spot lights (Cycles' disk).

Every scene is a black floor (and a black blocker), so H is the direct light alone: the tests
ask core.incoming_at for part="direct", the singular lights' own evaluation with shadow rays.
"""

import numpy as np
import pytest

import core
from core import lights as L
from scenes import quads_scene, rect_z

I = np.array([2.0, 1.0, 0.5])
R = 0.3
H0 = 1.0


def _plane_scene(light, extra_quads=(), extra_refl=()):
    """A black 20 x 20 m floor at z = 0 (so no interreflection), plus optional quads."""
    quads = [rect_z(-10, 10, -10, 10, 0.0)] + list(extra_quads)
    refl = [0.0] + list(extra_refl)
    s = quads_scene(quads, refl, [0.0] * len(quads), two_sided=[False] * len(quads))
    # (quads_scene would repeat a per-quad list of lights per triangle: add the light here.)
    return core.Scene(s.positions, s.triangles, s.reflectance, s.emission, object_id=s.object_id,
                      two_sided=s.two_sided, lights=[light])


def _disk_quadrature(light, x, n, samples=400):
    """H per unit intensity by brute-force integration over Cycles' receiver-facing disk:
    L cos_r cos_disk / t^2 dA with L = 1 / (pi R^2), on a polar grid (independent of the formula)."""
    axis = x - light.position
    axis /= np.linalg.norm(axis)
    a = np.cross(axis, [1.0, 0, 0] if abs(axis[0]) < 0.9 else [0, 1.0, 0])
    a /= np.linalg.norm(a)
    b = np.cross(axis, a)
    r = (np.arange(samples) + 0.5) / samples * light.radius
    phi = (np.arange(2 * samples) + 0.5) / (2 * samples) * 2 * np.pi
    rr, pp = np.meshgrid(r, phi)
    dA = rr * (light.radius / samples) * (2 * np.pi / (2 * samples))
    pts = light.position + rr[..., None] * (np.cos(pp)[..., None] * a + np.sin(pp)[..., None] * b)
    v = pts - x
    t = np.linalg.norm(v, axis=-1)
    cos_r = np.maximum(v @ n / t, 0)
    cos_l = np.abs(v @ axis) / t
    return float((cos_r * cos_l / t ** 2 * dA).sum() / (np.pi * light.radius ** 2))


def test_soft_falloff_point_light_over_a_plane_is_i_cos_over_d2_plus_r2():
    light = core.PointLight(position=(0.2, -0.1, H0), intensity=I, radius=R, soft_falloff=True)
    scene = _plane_scene(light)
    sol = core.solve(scene, core.Settings.from_quality("PREVIEW"))
    xy = np.array([[0.2, -0.1], [0.7, -0.1], [1.2, 0.9], [-2.0, 1.5], [4.0, -3.0]])
    x = np.column_stack([xy, np.zeros(len(xy))])
    n = np.tile([0.0, 0.0, 1.0], (len(x), 1))
    H = core.incoming_at(sol, x, n, part="direct")
    v = light.position - x
    d2 = np.einsum("ij,ij->i", v, v)
    cos = v[:, 2] / np.sqrt(d2)
    expected = (cos / (d2 + R ** 2))[:, None] * I
    assert np.allclose(H, expected, rtol=1e-6, atol=0)
    # Right under it: I / (h^2 + R^2), 8.3 % below the bare point light's I / h^2.
    assert H[0, 0] / (I[0] / H0 ** 2) == pytest.approx(1 / (1 + R ** 2), rel=1e-9)
    # And the same numbers by integrating Cycles' disk directly.
    for k in range(len(x)):
        assert H[k, 0] / I[0] == pytest.approx(_disk_quadrature(light, x[k], n[k]), rel=2e-4)


def test_soft_falloff_off_keeps_the_sphere_and_radius_zero_ignores_it():
    x = np.array([[0.5, 0.0, 0.0], [2.0, 1.0, 0.0]])
    n = np.tile([0.0, 0.0, 1.0], (2, 1))
    d2 = np.einsum("ij,ij->i", x - [0, 0, H0], x - [0, 0, H0])
    cos = H0 / np.sqrt(d2)
    for light, expected in [
            (core.PointLight(position=(0, 0, H0), intensity=I, radius=R), cos / d2),
            (core.PointLight(position=(0, 0, H0), intensity=I, radius=0.0, soft_falloff=True), cos / d2),
            (core.PointLight(position=(0, 0, H0), intensity=I, radius=R, soft_falloff=True), cos / (d2 + R ** 2))]:
        sol = core.solve(_plane_scene(light), core.Settings.from_quality("PREVIEW"))
        H = core.incoming_at(sol, x, n, part="direct")
        assert np.allclose(H, expected[:, None] * I, rtol=1e-6)


def test_soft_falloff_never_diverges_at_the_light():
    # The bare 1/d^2 is infinite at the light; the disk's value there is finite.
    light = core.PointLight(position=(0, 0, 1e-4), intensity=I, radius=R, soft_falloff=True)
    val = L._falloff(light, np.array([1.0]), np.array([1e-8]))
    assert np.isfinite(val).all() and val[0] == pytest.approx(1 / (1e-8 + R ** 2), rel=1e-6)


def test_soft_falloff_at_grazing_receivers_matches_the_clipped_disk():
    # Receivers whose horizon cuts the disk: the closed form of the clipped cone, against a
    # quadrature over the disk. A tilted normal at a point under the light sweeps theta.
    light = core.PointLight(position=(0, 0, 0.5), intensity=(1, 1, 1), radius=0.4, soft_falloff=True)
    x = np.zeros(3)
    for theta in np.radians([0, 30, 60, 75, 85, 90, 95, 105, 125]):
        n = np.array([np.sin(theta), 0.0, np.cos(theta)])
        d2 = 0.25
        got = float(L._falloff(light, np.array([np.cos(theta)]), np.array([d2]))[0])
        assert got == pytest.approx(_disk_quadrature(light, x, n), rel=1e-3, abs=1e-5)


def test_soft_falloff_spot_light_is_the_point_light_times_its_cone():
    spot = core.SpotLight(position=(0, 0, H0), direction=(0, 0, -1), intensity=I, spot_size=np.radians(90),
                          spot_blend=0.3, radius=R, soft_falloff=True)
    sol = core.solve(_plane_scene(spot), core.Settings.from_quality("PREVIEW"))
    x = np.array([[0.0, 0.0, 0.0], [0.5, 0.3, 0.0], [0.8, 0.0, 0.0], [2.0, 0.0, 0.0]])
    n = np.tile([0.0, 0.0, 1.0], (len(x), 1))
    H = core.incoming_at(sol, x, n, part="direct")
    v = spot.position - x
    d2 = np.einsum("ij,ij->i", v, v)
    to_light = v / np.sqrt(d2)[:, None]
    expected = (to_light[:, 2] / (d2 + R ** 2) * spot.cone_factor(-to_light))[:, None] * I
    assert np.allclose(H, expected, rtol=1e-6, atol=1e-12)
    assert H[-1].max() == 0.0 and H[0].min() > 0


def test_soft_falloff_shadow_of_a_half_plane_halves_the_disk():
    # A blocker over x < 0 at z = 0.5 with its edge under the light: the plane through a
    # receiver at x = 0 and the edge passes through the disk's centre and cuts it in half,
    # so H there is half the unshadowed value; far on either side it is 0 or all of it.
    light = core.PointLight(position=(0, 0, H0), intensity=(1, 1, 1), radius=R, soft_falloff=True)
    blocker = [(-5, -5, 0.5), (0, -5, 0.5), (0, 5, 0.5), (-5, 5, 0.5)][::-1]   # facing down
    scene = _plane_scene(light, [blocker], [0.0])
    sol = core.solve(scene, core.Settings.from_quality("PREVIEW", light_samples=1024))
    x = np.array([[0.0, 0.0, 0.0], [0.0, 0.5, 0.0], [-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    n = np.tile([0.0, 0.0, 1.0], (len(x), 1))
    H = core.incoming_at(sol, x, n, part="direct")[:, 0]
    v = light.position - x
    d2 = np.einsum("ij,ij->i", v, v)
    free = v[:, 2] / np.sqrt(d2) / (d2 + R ** 2)
    assert H[0] / free[0] == pytest.approx(0.5, abs=0.04)
    assert H[1] / free[1] == pytest.approx(0.5, abs=0.04)
    assert H[2] == 0.0
    assert H[3] == pytest.approx(free[3], rel=1e-9)


@pytest.mark.parametrize("cls,kw", [(core.PointLight, {}), (core.SpotLight, {"direction": (0, 0, -1)})])
def test_soft_falloff_and_radius_are_validated(cls, kw):
    base = dict(position=(0, 0, 1), intensity=(1, 1, 1), **kw)
    assert cls(**base).soft_falloff is False
    assert cls(**base, soft_falloff=np.bool_(True)).soft_falloff is True
    for bad in ("False", 1, None, 0.0):
        with pytest.raises(core.InputError, match="soft_falloff"):
            cls(**base, soft_falloff=bad)
    for bad in (float("nan"), float("inf"), "wide"):
        with pytest.raises(core.InputError, match="radius"):
            cls(**base, radius=bad)
    assert cls(**base, radius=-1.0).radius == 0.0
