"""Hard cases at the core level: high albedo, scale, dynamic range, proximity, random soups."""

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings as hsettings, strategies as st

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


@hsettings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True)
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


# derandomize: CI draws the same 8 seeds every run (a fresh machine has no example database, and
# a seed like 90 turned up only there).
@hsettings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True)
@given(st.integers(0, 10_000))
@example(90)
def test_random_pairs_are_reciprocal(seed):
    # Two random triangles among random occluders: A_i F_ij = A_j F_ji, each measured as the
    # light a black emitter of Le = 1 gives the other (albedo 1/2), through solve.
    rng = np.random.default_rng(seed)
    n = 6
    P = rng.random((3 * n, 3)) * 2
    T = np.arange(3 * n).reshape(n, 3)

    def transfer(src, dst, size):
        refl = np.zeros((n, 3))
        em = np.zeros((n, 3))
        refl[dst] = 0.5
        em[src] = 1.0
        scene = core.Scene(P, T, refl, em)
        sol = core.solve(scene, core.Settings(element_size=size, adaptive=False, emitter_rays=64, seed=seed))
        sel = sol.element_triangle == dst
        return float(np.sum(sol.element_incoming[sel, 0] * sol.element_area[sel]))  # = A_dst F_dst,src
    a, b = transfer(0, 1, 0.08), transfer(1, 0, 0.08)
    scale = max(a, b)
    if scale < 1e-4:
        return                       # the two hardly see each other: nothing to compare
    # Discretisation, not noise: elements receive at points, patches shoot from areas, and a
    # partly occluded pair differs most (seed 2209: 8.5 %; 64 -> 256 rays: 7.7 %). A pair the
    # 8 cm elements do not resolve must come within the bound at 4 cm (seed 90, two triangles
    # close together: 29.6 % at 8 cm, the same before this session's changes; 4.7 % at 4 cm).
    if abs(a - b) > 0.10 * scale + 1e-5:
        a, b = transfer(0, 1, 0.04), transfer(1, 0, 0.04)
        scale = max(a, b)
    assert abs(a - b) <= 0.10 * scale + 1e-5


# --------------------------------------------------------------------------------------------
# Leaks: zero-thickness walls lit from outside, objects passing through each other
# --------------------------------------------------------------------------------------------

from core import lightmap as lm  # noqa: E402

ROOM = (3.0, 3.0, 2.0)
WINDOW = (1.2, 2.2, 0.8, 1.6)          # y0, y1, z0, z1 of the hole in the x = 3 wall


def _sun(elevation_deg, azimuth_deg=30.0, angle_deg=0.0):
    """A sun of H = 1 on a surface facing it, shining from +x (azimuth about z from -x)."""
    el, az = np.radians(elevation_deg), np.radians(azimuth_deg)
    d = (-np.cos(el) * np.cos(az), -np.cos(el) * np.sin(az), -np.sin(el))
    return core.SunLight(direction=d, irradiance=(1.0, 1.0, 1.0), angle=np.radians(angle_deg))


def room_faces(window=False):
    """Inward-facing zero-thickness quads of the room [0, 3] x [0, 3] x [0, 2], corners shared
    exactly (no T-junctions); with ``window`` the x = 3 wall is a 3 x 3 grid of quads without
    its centre (the hole WINDOW), still T-junction free."""
    sx, sy, sz = ROOM
    f = {"Floor": [rect_z(0, sx, 0, sy, 0)], "Ceiling": [rect_z(0, sx, 0, sy, sz, up=False)],
         "WallY0": [[(0, 0, 0), (0, 0, sz), (sx, 0, sz), (sx, 0, 0)]],
         "WallY1": [[(0, sy, 0), (sx, sy, 0), (sx, sy, sz), (0, sy, sz)]],
         "WallX0": [[(0, 0, 0), (0, sy, 0), (0, sy, sz), (0, 0, sz)]]}
    ys, zs = [0, WINDOW[0], WINDOW[1], sy], [0, WINDOW[2], WINDOW[3], sz]
    f["WallX1"] = [[(sx, ys[i], zs[j]), (sx, ys[i], zs[j + 1]), (sx, ys[i + 1], zs[j + 1]), (sx, ys[i + 1], zs[j])]
                   for i in range(3) for j in range(3) if not (window and i == 1 and j == 1)]
    return f


def _object(quads, reflectance):
    """One object from quads, corners welded (shared vertices along every shared edge)."""
    P = np.array([p for q in quads for p in q], float)
    pos, inv = np.unique(np.round(P, 9), axis=0, return_inverse=True)
    inv = inv.reshape(-1, 4)
    tris = np.concatenate([inv[:, [0, 1, 2]], inv[:, [0, 2, 3]]])
    return {"positions": pos, "triangles": tris, "reflectance": np.asarray(reflectance, float),
            "emission": np.zeros(3)}


def room_scene(sun, two_sided=True, welded=False, window=False, reflectance=0.5, ground=False):
    faces = room_faces(window)
    if welded:
        objs = {"Room": _object([q for qs in faces.values() for q in qs], reflectance)}
    else:
        objs = {k: _object(v, reflectance) for k, v in faces.items()}
    interior = list(objs)
    if ground:
        # A lit ground all round the room (not under it), its inner edges on the walls' feet.
        sx, sy, m = ROOM[0], ROOM[1], 3.0
        objs["Ground"] = _object([rect_z(-m, sx + m, -m, 0, 0), rect_z(-m, sx + m, sy, sy + m, 0),
                                  rect_z(-m, 0, 0, sy, 0), rect_z(sx, sx + m, 0, sy, 0)], reflectance)
    scene, names = samples.scene_from_objects(objs, lights=[sun])
    if not two_sided:
        scene = core.Scene(scene.positions, scene.triangles, scene.reflectance, scene.emission,
                           object_id=scene.object_id, two_sided=np.zeros(scene.T, bool), lights=[sun])
    return scene, names, [names.index(n) for n in interior]


def _texels(res, scene, a, st):
    """Per texel of lightmap ``a``: mean sample position (H*W, 3), sample count (H*W,), and the
    samples themselves (TexelSamples) exactly as the bake rasterised them."""
    smp = lm.rasterize(scene, res.unwrap, a, st.supersample, st.footprint, st.centre_triangle)
    n = smp.width * smp.height
    cnt = np.bincount(smp.texel, minlength=n)
    pos = np.stack([np.bincount(smp.texel, smp.position[:, k], minlength=n) for k in range(3)], 1)
    return pos / np.maximum(cnt, 1)[:, None], cnt, smp


def _near_edges(pos, texel):
    """(N,) bool: texel positions within 1.5 texels of the room's corner lines (any two of
    x in {0, 3}, y in {0, 3}, z in {0, 2} at once: wall/floor, wall/ceiling, wall/wall)."""
    close = [np.minimum(np.abs(pos[:, k]), np.abs(pos[:, k] - ROOM[k])) < 1.5 * texel for k in range(3)]
    return (close[0] & close[1]) | (close[0] & close[2]) | (close[1] & close[2])


@pytest.mark.parametrize("two_sided,welded,elevation,angle", [
    (True, False, 10.0, 0.0), (False, False, 10.0, 0.0), (True, True, 3.0, 0.0), (True, False, 25.0, 5.0)])
def test_sealed_room_of_zero_thickness_walls_stays_dark_under_an_outside_sun(two_sided, welded, elevation, angle):
    # A closed room of zero-thickness quads (separate objects with shared corners, or one welded
    # object), a sun outside at 3-25 degrees above the horizon, no sky: nothing inside, not in
    # the elements, not in any texel, in particular not along the corner lines where walls meet
    # the floor, the ceiling and each other (the classic leak spot).
    sun = _sun(elevation, angle_deg=angle)
    scene, names, interior = room_scene(sun, two_sided=two_sided, welded=welded)
    sol = core.solve(scene, core.Settings.from_quality("PREVIEW"))
    inside = sol.element_side == 1            # every face's front is the room's inside
    outside = sol.element_side == -1
    assert sol.element_incoming[inside].max() == 0.0
    assert sol.element_radiance[inside].max() == 0.0
    if two_sided:
        # The outside is lit: the sunward wall x = 3 gets cos(elevation) cos(30 deg).
        assert sol.element_incoming[outside, 0].max() == pytest.approx(
            np.cos(np.radians(elevation)) * np.cos(np.radians(30.0)), rel=1e-3)
    st = lm.LightmapSettings(texels_per_meter=16)
    res = lm.bake_lightmaps(sol, scene, st, names)
    texel = 1.0 / 16
    corner_texels = 0
    for a, lmap in enumerate(res.lightmaps):
        assert lmap.image.max() == 0.0, f"{names[lmap.objects[0]]}: light inside the sealed room"
        pos, cnt, _ = _texels(res, scene, a, st)
        near = _near_edges(pos, texel) & (cnt > 0)
        kind = lmap.kind.reshape(-1)[near]
        # The corner texels were evaluated (not dropped as "inside geometry" and left black).
        assert np.all((kind == lm.KIND_COVERED) | (kind == lm.KIND_TOUCHED))
        corner_texels += int(near.sum())
    assert corner_texels > 500
    assert res.stats["dropped_inside"] == 0 and res.stats["pierced"] == 0


def _interior_max(sol, scene, interior):
    sel = np.isin(scene.object_id[sol.element_triangle], interior) & (sol.element_side == 1)
    return float(sol.element_incoming[sel].max()), float(sol.element_incoming[~sel].max())


def test_sealed_room_on_lit_ground_geometry_is_tight():
    # The same room standing on a lit ground (light now bounces around outside): with the
    # ambient term off, the inside is exactly black (ray-cast form factors and shadow rays never
    # pass the zero-thickness walls or their feet on the ground).
    scene, names, interior = room_scene(_sun(10.0), ground=True)
    sol = core.solve(scene, core.Settings.from_quality("PREVIEW", ambient=False))
    inside, outside = _interior_max(sol, scene, interior)
    assert inside == 0.0 and outside > 0.5
    st = lm.LightmapSettings(texels_per_meter=16, objects=tuple(interior))
    res = lm.bake_lightmaps(sol, scene, st, names)
    assert max(m.image.max() for m in res.lightmaps) == 0.0


def test_sealed_room_on_lit_ground_gets_no_ambient_light():
    # The ambient term goes only to elements light has reached (it put 3.2e-5 of the outside's
    # 0.92 into the sealed room when it went to every element).
    scene, names, interior = room_scene(_sun(10.0), ground=True)
    sol = core.solve(scene, core.Settings.from_quality("PREVIEW"))
    inside, outside = _interior_max(sol, scene, interior)
    assert inside <= 1e-6 * outside


def _window_lit(points, sun):
    """(N,) bool: floor points the sun reaches through WINDOW (the walls are opaque)."""
    back = -sun.direction                               # towards the sun
    s = (ROOM[0] - points[:, 0]) / back[0]              # distance to the window's plane x = 3
    y = points[:, 1] + s * back[1]
    z = points[:, 2] + s * back[2]
    return (y > WINDOW[0]) & (y < WINDOW[1]) & (z > WINDOW[2]) & (z < WINDOW[3])


def test_room_with_a_window_is_lit_only_through_it():
    # The sealed room with a 1 x 0.8 m hole in its sunward wall. Black walls (no bounces): the
    # floor is exactly the sun's patch through the window, texel by texel, and every other
    # interior surface is black. With reflectance 0.5 the patch lights the rest of the room
    # by bounces, far below the patch itself.
    sun = _sun(35.0, azimuth_deg=15.0)                  # its patch falls on the floor alone
    H_sun = np.sin(np.radians(35.0))                    # on the floor
    st = lm.LightmapSettings(texels_per_meter=16)
    scene, names, interior = room_scene(sun, window=True, reflectance=0.0)
    sol = core.solve(scene, core.Settings.from_quality("PREVIEW"))
    floor = names.index("Floor")
    # Elements: wholly inside the window's patch H_sun, wholly outside it 0, between in between
    # (tested on a fine barycentric grid of points per element).
    el_floor = (scene.object_id[sol.element_triangle] == floor) & (sol.element_side == 1)
    g = np.array([(i, j) for i in range(9) for j in range(9 - i)]) / 8.0
    bary = np.c_[g, 1.0 - g.sum(axis=1)]
    pts = np.einsum("gk,ekd->egd", bary, sol.element_vertices[el_floor])
    frac = _window_lit(pts.reshape(-1, 3), sun).reshape(len(pts), -1).mean(axis=1)
    direct = sol.element_direct[el_floor, 0]
    assert np.allclose(direct[frac == 1], H_sun, rtol=1e-9) and np.all(direct[frac == 0] == 0.0)
    assert (frac == 1).sum() >= 5 and (frac == 0).sum() >= 50
    assert np.all((direct >= 0) & (direct <= H_sun * (1 + 1e-9)))
    res = lm.bake_lightmaps(sol, scene, st, names)
    lit_texels = 0
    for a, lmap in enumerate(res.lightmaps):
        img = lmap.image[..., 0].reshape(-1)
        if lmap.objects != [floor]:
            assert img.max() == 0.0, f"{names[lmap.objects[0]]}: light that did not come through the window"
            continue
        # Floor texels: the mean over the bake's own samples of "the sun reaches it", x H_sun.
        _, cnt, smp = _texels(res, scene, a, st)
        frac = np.bincount(smp.texel, _window_lit(smp.position, sun), minlength=cnt.size) / np.maximum(cnt, 1)
        covered = lmap.kind.reshape(-1) == lm.KIND_COVERED
        per_sample = 1.0 / st.supersample ** 2
        err = np.abs(img[covered] - frac[covered] * H_sun)
        assert np.percentile(err, 99) < 1e-6 and err.max() <= per_sample * H_sun + 1e-6
        assert np.all(img[covered & (frac == 0)] == 0.0)
        lit_texels = int(np.count_nonzero(covered & (frac == 1)))
        assert np.allclose(img[covered & (frac == 1)], H_sun, rtol=1e-6)
    # The patch is a 1 m x (0.8 / tan 35 deg) m parallelogram: about 290 texels at 16 texels/m.
    assert lit_texels > 150

    # With bounces: everything inside is lit a little, the patch a lot more.
    scene, names, interior = room_scene(sun, window=True, reflectance=0.5)
    sol = core.solve(scene, core.Settings.from_quality("PREVIEW"))
    res = lm.bake_lightmaps(sol, scene, st, names)
    for a, lmap in enumerate(res.lightmaps):
        img = lmap.image[..., 0].reshape(-1)
        covered = lmap.kind.reshape(-1) == lm.KIND_COVERED
        assert img[covered].min() > 0, f"{names[lmap.objects[0]]}: a texel without bounce light"
        if lmap.objects == [floor]:
            _, cnt, smp = _texels(res, scene, a, st)
            frac = np.bincount(smp.texel, _window_lit(smp.position, sun), minlength=cnt.size) / np.maximum(cnt, 1)
            patch, dark = img[covered & (frac == 1)], img[covered & (frac == 0)]
            # Measured: the patch at least 0.58, the rest of the floor at most 0.0103.
            assert patch.min() > H_sun and patch.min() > 20 * dark.max()


def sunk_box_bake(z0, tpm=12.0, **lightmap_kw):
    """A 4 x 4 m floor, a 2.5 m wall along its back edge y = 2, and a closed 1 m box centred on
    the wall (y 1.5-2.5, so the wall passes through it) whose bottom is at ``z0``: -0.3 sinks
    it 0.3 m into the floor, 0 rests it on the floor. Reflectance 0.5, a sun from the front."""
    floor = samples.quad([(-2, -2, 0), (2, -2, 0), (2, 2, 0), (-2, 2, 0)], (0.5, 0.5, 0.5))
    wall = samples.quad([(-2, 2, 0), (2, 2, 0), (2, 2, 2.5), (-2, 2, 2.5)], (0.5, 0.5, 0.5))
    box = samples.box((0.0, 2.0, z0), (1.0, 1.0, 1.0), 0.0, (0.5, 0.5, 0.5), bottom=True)
    sun = core.SunLight(direction=(0.3, 0.6, -0.75), irradiance=(1.0, 1.0, 1.0))
    scene, names = samples.scene_from_objects({"Floor": floor, "Wall": wall, "Box": box}, lights=[sun])
    sol = core.solve(scene, core.Settings.from_quality("PREVIEW"))
    st = lm.LightmapSettings(texels_per_meter=tpm, **lightmap_kw)
    res = lm.bake_lightmaps(sol, scene, st, names)
    out = {}
    for a, lmap in enumerate(res.lightmaps):
        pos, cnt, _ = _texels(res, scene, a, st)
        out[names[lmap.objects[0]]] = (pos, cnt > 0, lmap.image[..., 0].reshape(-1), lmap.kind.reshape(-1))
    return out, 1.0 / tpm, res, sol, scene


def _band_mean(pos, has, img, axis, lo, hi, **ranges):
    sel = has & (pos[:, axis] > lo) & (pos[:, axis] < hi)
    for ax, (a, b) in ranges.items():
        k = "xyz".index(ax)
        sel &= (pos[:, k] > a) & (pos[:, k] < b)
    assert sel.sum() >= 3
    return float(img[sel].mean())


@pytest.fixture(scope="module")
def sunk_and_resting():
    return sunk_box_bake(-0.3), sunk_box_bake(0.0)


@pytest.fixture(scope="module")
def sunk_and_resting_gathered():
    return sunk_box_bake(-0.3, final_gather=True), sunk_box_bake(0.0, final_gather=True)


def test_box_through_floor_and_wall_leaks_nothing_inside_or_behind(sunk_and_resting):
    (maps, texel, res, sol, scene), _ = sunk_and_resting
    pos, has, img, kind = maps["Floor"]
    # Floor under the box (its footprint x in [-0.5, 0.5], y in [1.5, 2]): black deeper than
    # 1.5 texels in (the texels nearer the edge carry the visible neighbours' light for
    # bilinear lookups, by design), and dropped as inside geometry, not evaluated.
    deep = has & (np.abs(pos[:, 0]) < 0.5 - 1.5 * texel) & (pos[:, 1] > 1.5 + 1.5 * texel)
    assert deep.sum() >= 10
    assert img[deep].max() == 0.0 and np.all(kind[deep] == lm.KIND_INSIDE)
    # The wall inside the box (x in [-0.5, 0.5], z below the box's top at 0.7): black too.
    pos, has, img, kind = maps["Wall"]
    deep = has & (np.abs(pos[:, 0]) < 0.5 - 1.5 * texel) & (pos[:, 2] < 0.7 - 1.5 * texel)
    assert deep.sum() >= 10 and img[deep].max() == 0.0
    # The box below the floor and behind the wall gets (almost) nothing: no direct light there,
    # and no indirect light interpolated across the intersection lines (pierced samples gather).
    pos, has, img, kind = maps["Box"]
    lit = img[has & (pos[:, 2] > 0.1) & (pos[:, 1] < 1.9)].mean()
    below = has & (pos[:, 2] < -1.5 * texel)
    behind = has & (pos[:, 1] > 2 + 1.5 * texel)
    assert below.sum() > 100 and behind.sum() > 100
    assert img[below].max() < 1e-3 * lit, f"light under the floor: {img[below].max() / lit:.2e} of the lit box"
    assert img[behind].max() < 5e-3 * lit, f"light behind the wall: {img[behind].max() / lit:.2e} of the lit box"
    assert res.stats["pierced"] > 0


def test_box_through_floor_and_wall_has_no_halo_along_the_lines(sunk_and_resting, sunk_and_resting_gathered):
    (sunk, texel, *_), (rest, *_) = sunk_and_resting
    (sunk_fg, *_), (rest_fg, *_) = sunk_and_resting_gathered
    t = texel
    for maps, truth in ((sunk, sunk_fg), (rest, rest_fg)):
        pos, has, img, _ = maps["Floor"]
        _, _, img_fg, _ = truth["Floor"]
        # Floor in front of the box's sunlit front face (y = 1.5) and beside its lit side
        # (x = -0.5): the texel row along the line matches the same bake with final gather at
        # every texel (no interpolation across the line, so no halo), within 3 %; the lit face
        # really does brighten the floor at its foot (a heuristic "not brighter than the rows
        # further out" was wrong there by 8 %).
        for axis, lo, hi, rng in ((1, 1.5 - t, 1.5, dict(x=(-0.4, 0.4))), (0, -0.5 - t, -0.5, dict(y=(1.55, 1.95)))):
            line = _band_mean(pos, has, img, axis, lo, hi, **rng)
            ref = _band_mean(pos, has, img_fg, axis, lo, hi, **rng)
            assert abs(line / ref - 1) < 0.03, (line, ref)
        # The box's front face just above the floor, and the wall beside the box's side: the
        # same against the final-gather bake.
        for name, axis, lo, hi, rng in (("Box", 2, 0.0, t, dict(y=(1.5 - t, 1.5 + 1e-3), x=(-0.4, 0.4))),
                                        ("Wall", 0, -0.5 - t, -0.5, dict(z=(0.1, 0.6)))):
            pos, has, img, _ = maps[name]
            line = _band_mean(pos, has, img, axis, lo, hi, **rng)
            ref = _band_mean(pos, has, truth[name][2], axis, lo, hi, **rng)
            assert abs(line / ref - 1) < 0.03, (name, line, ref)
    # Sunk or resting, the floor along the box's front reads the same within 10%.
    lines = [_band_mean(m["Floor"][0], m["Floor"][1], m["Floor"][2], 1, 1.5 - t, 1.5, x=(-0.4, 0.4))
             for m in (sunk, rest)]
    assert lines[0] == pytest.approx(lines[1], rel=0.1)
