"""Materials per point (core.textures): texture lookups, per-texel COMBINED, cut-outs and glass
that shadow and visibility rays pass (core.raycast's see-through re-cast)."""

import numpy as np
import pytest

import core
from core import lightmap as lm
from core import textures as tx
from core.raycast import RayCaster

from scenes import quads_scene, rect_z


SUN = core.SunLight(direction=(0, 0, -1), irradiance=(1, 1, 1))


def quad_uv(T_quads):
    """(2 Q, 3, 2) UVs of quads_scene's triangles [0,1,2], [0,2,3] for unit-square UVs."""
    corner = np.array([(0, 0), (1, 0), (1, 1), (0, 1)], float)
    per = np.stack([corner[[0, 1, 2]], corner[[0, 2, 3]]])
    return np.tile(per, (T_quads, 1, 1))


def halves(left, right):
    """A 2 x 1 RGBA image: the left pixel ``left``, the right one ``right`` (each (4,))."""
    return np.array([[left, right]], np.float32)


def test_image_lookup_follows_cycles_conventions():
    px = np.array([[(0, 0, 0, 1), (1, 1, 1, 1)], [(0.5, 0.5, 0.5, 1), (0.25, 0.25, 0.25, 0)]], np.float32)
    vec = tx.Attribute("uv:")
    pts = lambda uv: tx.Points(np.arange(len(uv)), np.c_[np.ones(len(uv)), np.zeros((len(uv), 2))],
                               {"uv:": np.repeat(np.asarray(uv, float)[:, None, :], 3, axis=1)})  # noqa: E731
    # Pixel centres read the pixels exactly (row 0 at v = 0); the image's centre their mean.
    closest = tx.ImageTexture(px, vec, "Closest")
    linear = tx.ImageTexture(px, vec, "Linear")
    centres = [(0.25, 0.25), (0.75, 0.25), (0.25, 0.75), (0.75, 0.75)]
    assert np.allclose(closest(pts(centres))[:, 0], [0, 1, 0.5, 0.25])
    assert np.allclose(linear(pts(centres))[:, 0], [0, 1, 0.5, 0.25])
    assert np.allclose(linear(pts([(0.5, 0.5)]))[0, 0], (0 + 1 + 0.5 + 0.25) / 4)
    # Repeat wraps, Extend clamps, Clip is black outside; the alpha channel on its own.
    assert np.allclose(tx.ImageTexture(px, vec, "Closest", "REPEAT")(pts([(1.25, 0.25)]))[0, 0], 0.0)
    assert np.allclose(tx.ImageTexture(px, vec, "Closest", "EXTEND")(pts([(1.25, 0.25)]))[0, 0], 1.0)
    assert np.allclose(tx.ImageTexture(px, vec, "Closest", "CLIP")(pts([(1.25, 0.25)]))[0], 0.0)
    assert np.allclose(tx.ImageTexture(px, vec, "Closest", channel="alpha")(pts(centres))[:, 0], [1, 1, 1, 0])
    with pytest.raises(core.InputError, match=r"expected \(H, W, 4\) RGBA, got \(2, 2\)"):
        tx.ImageTexture(np.zeros((2, 2)), vec)


def test_mix_blends_as_blender():
    a, b, f = tx.Const([0.2, 0.4, 0.8]), tx.Const([0.5, 0.5, 0.5]), tx.Const(0.5)
    pts = tx.Points(np.zeros(1, np.int64), np.ones((1, 3)) / 3, {})
    assert np.allclose(tx.Mix(f, a, b, "MIX")(pts), [0.35, 0.45, 0.65])
    assert np.allclose(tx.Mix(f, a, b, "MULTIPLY")(pts), np.array([0.2, 0.4, 0.8]) * 0.75)
    assert np.allclose(tx.Mix(f, a, b, "ADD", clamp=True)(pts), [0.45, 0.65, 1.0])
    with pytest.raises(core.InputError, match="expected one of .* got 'OVERLAY'"):
        tx.Mix(f, a, b, "OVERLAY")


def test_fresnel_of_a_pane():
    # Normal incidence on n = 1.5: R = ((n - 1) / (n + 1))^2 = 0.04; grazing: everything reflects.
    assert np.allclose(tx.dielectric_fresnel([1.0], 1.5), 0.04)
    assert tx.dielectric_fresnel([1e-6], 1.5)[0] > 0.999
    # 45 degrees: Rs = 0.0920, Rp = 0.0085 (textbook values), unpolarised their mean.
    assert np.allclose(tx.dielectric_fresnel([np.cos(np.pi / 4)], 1.5), 0.5 * (0.0920 + 0.0085), atol=3e-4)


def card_textures(T, card_rows, transmit, clip=None):
    """SurfaceTextures: ``card_rows`` get one material whose transmit is ``transmit``."""
    material = np.full(T, -1)
    material[card_rows] = 0
    uv = np.zeros((T, 3, 2))
    uv[card_rows] = quad_uv(len(card_rows) // 2)
    return tx.SurfaceTextures(material, [tx.Material("Card", transmit=transmit, alpha_clip=clip)], {"uv:": uv})


def test_raycaster_passes_cut_outs_and_leaves_opaque_scenes_alone():
    # A unit card at z = 1 (2 triangles) whose left half has alpha 0, right half alpha 1.
    scene = quads_scene([rect_z(0, 1, 0, 1, 1.0)], [0.5], [0.0])
    alpha = tx.ImageTexture(halves((1, 1, 1, 0), (1, 1, 1, 1)), tx.Attribute("uv:"), "Closest", channel="alpha")
    transmit = tx.Mix(alpha, tx.Const([1.0, 1.0, 1.0]), tx.Const([0.0, 0.0, 0.0]))     # 1 - alpha
    tex = card_textures(scene.T, np.arange(2), transmit)
    rng = np.random.default_rng(1)
    o = np.c_[rng.random((2000, 2)), np.zeros(2000)]
    d = np.tile([0.0, 0.0, 1.0], (2000, 1))
    plain = RayCaster(scene.corners)
    see = RayCaster(scene.corners, transparency=tex)
    assert plain.transparency is None and see.transparency is not None
    expect = o[:, 0] > 0.5
    assert np.array_equal(plain.occluded(o, d, np.full(2000, 2.0)), np.ones(2000, bool))
    assert np.array_equal(see.occluded(o, d, np.full(2000, 2.0)), expect)
    assert np.array_equal(see.transmittance(o, d, np.full(2000, 2.0))[:, 0], (~expect).astype(float))
    assert np.array_equal(see.occluded_segments(o, d * 2.0, np.full(2000, 0.99)), expect)
    # The far limit still counts: nothing is hit before z = 0.5.
    assert not see.occluded(o, d, np.full(2000, 0.5)).any()
    # Nearest hits are unchanged (a see-through triangle is still there for intersect).
    assert np.array_equal(see.intersect(o, d)[0] >= 0, np.ones(2000, bool))
    # A material that is not see-through builds nothing extra.
    opaque = card_textures(scene.T, np.arange(2), None)
    assert RayCaster(scene.corners, transparency=opaque).transparency is None

    # Blended alpha 0.25: a shadow ray keeps 0.75; boolean rays are blocked a quarter of the time.
    blend = card_textures(scene.T, np.arange(2), tx.Const([0.75, 0.75, 0.75]))
    c = RayCaster(scene.corners, transparency=blend)
    assert np.allclose(c.transmittance(o, d, np.full(2000, 2.0)), 0.75)
    big = np.repeat(o, 10, axis=0)
    frac = c.occluded(big, np.repeat(d, 10, axis=0), np.full(len(big), 2.0)).mean()
    assert abs(frac - 0.25) < 0.015, frac
    # Alpha clip at 0.5: alpha 0.25 is under it, so the card is not there at all.
    clip = card_textures(scene.T, np.arange(2), tx.Const([0.75, 0.75, 0.75]), clip=0.5)
    assert not RayCaster(scene.corners, transparency=clip).occluded(o, d, np.full(2000, 2.0)).any()


def test_layers_multiply_and_are_bounded():
    # Four stacked cards of transmit 0.5: 1/16 through; with max_layers 3 the ray counts as blocked.
    scene = quads_scene([rect_z(0, 1, 0, 1, z) for z in (1, 2, 3, 4)], [0.5] * 4, [0.0] * 4)
    tex = card_textures(scene.T, np.arange(8), tx.Const([0.5, 0.5, 0.5]))
    o = np.array([[0.3, 0.6, 0.0]])
    d = np.array([[0.0, 0.0, 1.0]])
    assert np.allclose(RayCaster(scene.corners, transparency=tex).transmittance(o, d, [10.0]), 1 / 16)
    assert np.allclose(RayCaster(scene.corners, transparency=tex, max_layers=3).transmittance(o, d, [10.0]), 0)


def sun_floor_scene(card_transmit, card_z=1.0, floor_albedo=0.0, textures_extra=None):
    """A 4 x 4 m black floor, a 2 x 2 m card over its middle, a sun straight down with H = 1."""
    floor = rect_z(-2, 2, -2, 2, 0.0)
    card = rect_z(-1, 1, -1, 1, card_z)
    sc = quads_scene([floor, card], [floor_albedo, 0.0], [0.0, 0.0])
    tex = card_textures(sc.T, np.arange(2, 4), card_transmit)
    return core.Scene(sc.positions, sc.triangles, sc.reflectance, sc.emission, object_id=sc.object_id,
                      lights=[SUN], textures=tex)


def test_cut_out_card_shadow_on_the_floor():
    # Left half of the card is cut away: the floor under it gets the whole sun, under the right
    # half nothing (black card and floor: no bounce light).
    alpha = tx.ImageTexture(halves((1, 1, 1, 0), (1, 1, 1, 1)), tx.Attribute("uv:"), "Closest", channel="alpha")
    scene = sun_floor_scene(tx.Mix(alpha, tx.Const([1.0] * 3), tx.Const([0.0] * 3)))
    sol = core.solve(scene, core.Settings.from_quality("PREVIEW"))
    x = np.array([[-0.5, 0.0, 0.0], [0.5, 0.0, 0.0], [1.5, 0.0, 0.0]])
    H = core.incoming_at(sol, x, np.tile([0.0, 0, 1], (3, 1)), part="direct")
    assert np.allclose(H[:, 0], [1.0, 0.0, 1.0], atol=1e-9), H


def test_glass_pane_lets_the_sun_through_tinted_and_fresnel_weighted():
    tint = np.array([0.9, 0.8, 0.7])
    scene = sun_floor_scene(tx.Multiply(tx.Const(tint), tx.Fresnel(1.5)))
    sol = core.solve(scene, core.Settings.from_quality("PREVIEW"))
    H = core.incoming_at(sol, np.array([[0.2, 0.1, 0.0]]), np.array([[0.0, 0, 1]]), part="direct")
    assert np.allclose(H[0], tint * 0.96, rtol=1e-6), H


def test_combined_lightmap_takes_the_texture_per_texel():
    # A floor whose albedo is a 2 x 1 checker (0.2 | 0.7) over its UVs, the sun with H = 1 and
    # nothing to bounce off: every COMBINED texel is its texture value, the solve's mean 0.45.
    floor = rect_z(-2, 2, -2, 2, 0.0)
    sc = quads_scene([floor], [0.5], [0.0])
    img = tx.ImageTexture(halves((0.2, 0.2, 0.2, 1), (0.7, 0.7, 0.7, 1)), tx.Attribute("uv:"), "Closest")
    tex = tx.SurfaceTextures(np.zeros(2, np.int64), [tx.Material("Floor", albedo=img)], {"uv:": quad_uv(1)})
    refl, emit, trans = tex.triangle_means(sc)
    assert np.allclose(refl.mean(), 0.45, atol=0.02) and not trans.any()
    scene = core.Scene(sc.positions, sc.triangles, refl, emit, lights=[SUN], textures=tex)
    sol = core.solve(scene, core.Settings.from_quality("PREVIEW"))
    st = lm.LightmapSettings(texels_per_meter=4, bake_type="COMBINED")
    res = lm.bake_lightmaps(sol, scene, st, ["Floor"])
    m = res.lightmaps[0]
    cov = m.kind == lm.KIND_COVERED
    vals = m.image[cov][:, 0]
    assert np.all(np.isclose(vals, 0.2, atol=1e-3) | np.isclose(vals, 0.7, atol=1e-3) | ((vals > 0.2) & (vals < 0.7)))
    assert np.isclose(vals, 0.2, atol=1e-3).sum() > 0.3 * vals.size
    assert np.isclose(vals, 0.7, atol=1e-3).sum() > 0.3 * vals.size
    # Without the per-texel textures every texel is its triangle's mean (0.325 and 0.575 here).
    flat = lm.bake_lightmaps(sol, scene, lm.LightmapSettings(texels_per_meter=4, bake_type="COMBINED", textures=False),
                             ["Floor"]).lightmaps[0]
    fv = flat.image[cov][:, 0]
    assert np.all((fv >= refl[:, 0].min() - 1e-3) & (fv <= refl[:, 0].max() + 1e-3)), (fv.min(), fv.max(), refl[:, 0])


def test_textures_must_fit_the_scene():
    sc = quads_scene([rect_z(0, 1, 0, 1, 0)], [0.5], [0.0])
    tex = tx.SurfaceTextures(np.zeros(4, np.int64), [tx.Material("M")])
    with pytest.raises(core.InputError, match="SurfaceTextures for 2 triangles, got SurfaceTextures for 4"):
        core.Scene(sc.positions, sc.triangles, sc.reflectance, sc.emission, textures=tex)


def test_normal_map_tilts_the_direct_light_per_texel():
    # A floor whose normal map tilts every normal 30 degrees towards +x (tangent +x, UV u along
    # x), under a sun coming from 30 degrees off vertical on the +x side: the mapped normal
    # faces the sun, so H = 1 (the geometric normal would give cos 30 = 0.866); the other
    # half of the map tilts towards -x: cos 60 = 0.5.
    s30, c30 = np.sin(np.pi / 6), np.cos(np.pi / 6)
    left = (0.5 + 0.5 * s30, 0.5, 0.5 + 0.5 * c30, 1.0)
    right = (0.5 - 0.5 * s30, 0.5, 0.5 + 0.5 * c30, 1.0)
    sc = quads_scene([rect_z(-2, 2, -2, 2, 0.0)], [0.5], [0.0])
    uv = quad_uv(1)
    img = tx.ImageTexture(halves(left, right), tx.Attribute("uv:"), "Closest")
    normal = tx.NormalMap(img, 1.0, "uv:")
    coords = {"uv:": uv, "tangent:": np.tile([1.0, 0, 0, 1.0], (2, 3, 1)), "normal": np.tile([0, 0, 1.0], (2, 3, 1))}
    tex = tx.SurfaceTextures(np.zeros(2, np.int64), [tx.Material("Bumps", albedo=tx.Const([0.5] * 3), normal=normal)],
                             coords)
    sun = core.SunLight(direction=(-s30, 0, -c30), irradiance=(1, 1, 1))
    scene = core.Scene(sc.positions, sc.triangles, sc.reflectance, sc.emission, lights=[sun], textures=tex)
    bary = np.array([[0.8, 0.15, 0.05], [0.1, 0.8, 0.1]])     # u = 0.2 (left), u = 0.9 (right)
    n = tex.shading_normals(np.zeros(2, np.int64), bary, np.tile([0, 0, 1.0], (2, 1)))
    assert np.allclose(n, [[s30, 0, c30], [-s30, 0, c30]], atol=1e-6), n
    sol = core.solve(scene, core.Settings.from_quality("PREVIEW"))
    res = lm.bake_lightmaps(sol, scene, lm.LightmapSettings(texels_per_meter=4, bake_type="LIGHT"), ["Floor"])
    m = res.lightmaps[0]
    vals = m.image[m.kind == lm.KIND_COVERED][:, 0]
    assert np.isclose(vals, 1.0, atol=1e-3).sum() > 0.3 * vals.size
    assert np.isclose(vals, 0.5, atol=1e-3).sum() > 0.3 * vals.size
    flat = lm.bake_lightmaps(sol, scene, lm.LightmapSettings(texels_per_meter=4, bake_type="LIGHT", normal_maps=False),
                             ["Floor"]).lightmaps[0]
    assert np.allclose(flat.image[m.kind == lm.KIND_COVERED][:, 0], c30, atol=1e-3)


def test_texture_is_averaged_over_each_samples_cell():
    # One triangle filling the lower-left half of a 4 x 4 texel atlas, its UV = its lightmap
    # UV; texture: left half 0.2, right half 0.7 (Closest). A sample whose cell (footprint 0.5,
    # supersample 2: 0.25 texel wide) is centred on the edge u = 0.5 reads the mean, 0.45, with
    # 4 x 4 texture points; one point reads one side.
    from types import SimpleNamespace
    from core.lightmap import _texture_footprint
    sc = core.Scene([(0, 0, 0), (1, 0, 0), (0, 1, 0)], [(0, 1, 2)], [(0.5,) * 3], [(0.0,) * 3])
    uv = np.array([[(0, 0), (1, 0), (0, 1)]], float)
    img = tx.ImageTexture(halves((0.2, 0.2, 0.2, 1), (0.7, 0.7, 0.7, 1)), tx.Attribute("uv:"), "Closest")
    tex = tx.SurfaceTextures(np.zeros(1, np.int64), [tx.Material("M", albedo=img)], {"uv:": uv})
    scene = core.Scene(sc.positions, sc.triangles, sc.reflectance, sc.emission, textures=tex)
    layout = SimpleNamespace(atlases=[SimpleNamespace(width=4, height=4)], triangle_uv=uv)
    u = np.array([0.5, 0.5 + 0.125 / 4 + 1e-3])              # on the edge; just past it by half a cell
    bary = np.c_[1 - u - 0.25, u, np.full(2, 0.25)]
    smp = SimpleNamespace(triangle=np.zeros(2, np.int64), bary=bary, clamped=np.zeros(2, bool))
    for k, expect in ((4, [0.45, 0.7]), (1, [0.7, 0.7])):
        st = lm.LightmapSettings(texture_samples=k)
        albedo, _ = _texture_footprint(scene, layout, 0, smp, np.arange(2), st)
        assert np.allclose(albedo[:, 0], expect, atol=1e-9), (k, albedo[:, 0])
    with pytest.raises(core.InputError, match="texture_samples: expected 1..8 per side, got 0"):
        lm.LightmapSettings(texture_samples=0)
