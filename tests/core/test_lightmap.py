"""core.lightmap: unwrap, raster, leaks, dilation, seams, EXR, budget, and light per texel.

Analytic references: a point under a polygon emitter of radiance L gets H = L x F with Lambert's
point-to-polygon form factor F = (1/2pi) sum_i gamma_i n.(R_i x R_i+1)/|R_i x R_i+1| (FACTS.md).
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np
import pytest

import core
from core import lightmap as lm
from core import samples

from scenes import tray_on_table

DATA = os.path.join(os.path.dirname(os.path.dirname(__file__)), "data")
OUT = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(__file__))), "test_output")


def lambert_F(points, normals, polygon):
    """Point-to-polygon form factor (N,) of points (N, 3) with normals (N, 3) to a polygon (K, 3)."""
    F = np.zeros(len(points))
    K = len(polygon)
    for i in range(K):
        a = polygon[i] - points
        b = polygon[(i + 1) % K] - points
        a /= np.linalg.norm(a, axis=1, keepdims=True)
        b /= np.linalg.norm(b, axis=1, keepdims=True)
        gamma = np.arccos(np.clip((a * b).sum(1), -1, 1))
        c = np.cross(a, b)
        c /= np.maximum(np.linalg.norm(c, axis=1, keepdims=True), 1e-300)
        F += gamma * (c * normals).sum(1)
    return np.abs(F) / (2 * np.pi)


def two_objects(floor, other):
    return samples.scene_from_objects({"Floor": floor, "Other": other})


def texel_footprint_average(fn, layout, scene, a, n=8, footprint=1.0, centre_triangle=False):
    """(H, W) average of fn(points (N,3)) over each texel's footprint (its central ``footprint``
    fraction) inside the atlas' triangles (the centre's triangle only if ``centre_triangle``),
    with n x n points."""
    W, H = layout.atlases[a].width, layout.atlases[a].height
    smp = lm.rasterize(scene, layout, a, supersample=n, footprint=footprint, centre_triangle=centre_triangle)
    inside = ~smp.clamped
    vals = fn(smp.position[inside])
    acc = np.bincount(smp.texel[inside], vals, minlength=W * H)
    cnt = np.bincount(smp.texel[inside], minlength=W * H)
    with np.errstate(invalid="ignore"):
        return (acc / cnt).reshape(H, W), (cnt > 0).reshape(H, W)


# --------------------------------------------------------------------------------------------
# Light per texel against exact answers
# --------------------------------------------------------------------------------------------

def test_plane_under_small_area_emitter_matches_lambert():
    # A black 2 x 2 m floor under a 0.2 m square emitter (L = 1, facing down) 0.5 m above: no
    # indirect light, so every texel is the footprint average of H = L x F (Lambert).
    floor = samples.quad([(-1, -1, 0), (1, -1, 0), (1, 1, 0), (-1, 1, 0)], (0, 0, 0))
    lamp_corners = np.array([(-0.1, -0.1, 0.5), (-0.1, 0.1, 0.5), (0.1, 0.1, 0.5), (0.1, -0.1, 0.5)])
    lamp = samples.quad(lamp_corners, (0, 0, 0), (1.0, 1.0, 1.0))
    scene, names = two_objects(floor, lamp)
    sol = core.solve(scene, core.Settings.from_quality("PREVIEW"))
    st = lm.LightmapSettings(texels_per_meter=16, objects=(0,))
    res = lm.bake_lightmaps(sol, scene, st, names)
    (floor_map,) = res.lightmaps
    img = floor_map.image[..., 0]
    exact, covered = texel_footprint_average(
        lambda p: lambert_F(p, np.tile([0, 0, 1.0], (len(p), 1)), lamp_corners), res.unwrap, scene, 0,
        footprint=st.footprint, centre_triangle=st.centre_triangle)
    check = floor_map.kind == lm.KIND_COVERED
    assert check.sum() >= 32 * 32
    rel = np.abs(img[check] - exact[check]) / exact[check]
    assert rel.max() < 0.02, f"worst texel {rel.max():.2%} off Lambert"
    # The three channels agree for a white emitter.
    assert np.allclose(floor_map.image[..., 1][check], img[check], rtol=1e-6)


def test_combined_is_emission_plus_reflectance_times_light():
    # COMBINED = emission + rho x H per texel, LIGHT = H (same samples, same seed).
    floor = samples.quad([(-1, -1, 0), (1, -1, 0), (1, 1, 0), (-1, 1, 0)], (0.5, 0.25, 0.1))
    lamp = samples.quad([(-0.2, -0.2, 0.8), (-0.2, 0.2, 0.8), (0.2, 0.2, 0.8), (0.2, -0.2, 0.8)],
                        (0.3, 0.3, 0.3), (2.0, 1.0, 0.5))
    scene, names = two_objects(floor, lamp)
    sol = core.solve(scene, core.Settings.from_quality("PREVIEW"))
    light = lm.bake_lightmaps(sol, scene, lm.LightmapSettings(texels_per_meter=8), names)
    comb = lm.bake_lightmaps(sol, scene, lm.LightmapSettings(texels_per_meter=8, bake_type="COMBINED"), names)
    for oid, (a, b) in enumerate(zip(light.lightmaps, comb.lightmaps)):
        m = a.kind == lm.KIND_COVERED
        expect = scene.emission[scene.object_id == oid][0] + scene.reflectance[scene.object_id == oid][0] * a.image[m]
        assert np.allclose(b.image[m], expect, rtol=2e-3, atol=1e-6)


# --------------------------------------------------------------------------------------------
# Leaks
# --------------------------------------------------------------------------------------------

def box_on_floor_bake(tpm=16.0, angle=0.0):
    # A black 4 x 4 m floor, a black 1 m box (no bottom) standing on it, a sun straight down with
    # H = 1: the floor is exactly 1 outside the box's footprint and 0 under it.
    floor = samples.quad([(-2, -2, 0), (2, -2, 0), (2, 2, 0), (-2, 2, 0)], (0, 0, 0))
    box = samples.box((0.0, 0.0, 0.0), (1.0, 1.0, 1.0), angle, (0, 0, 0))
    scene, names = samples.scene_from_objects(
        {"Floor": floor, "Box": box}, lights=[core.SunLight(direction=(0, 0, -1), irradiance=(1, 1, 1))])
    sol = core.solve(scene, core.Settings.from_quality("PREVIEW"))
    res = lm.bake_lightmaps(sol, scene, lm.LightmapSettings(texels_per_meter=tpm, objects=(0,)), names)
    return scene, res


def _inside_box_distance(points, angle):
    """Signed distance (N,) in metres of floor points (N, 2) to the edge of a 1 m square turned by
    ``angle`` degrees: > 0 inside."""
    a = np.radians(angle)
    c, s = np.cos(a), np.sin(a)
    local = np.stack([c * points[:, 0] + s * points[:, 1], -s * points[:, 0] + c * points[:, 1]], 1)
    return 0.5 - np.abs(local).max(axis=1)


@pytest.mark.parametrize("angle", [0.0, 17.0])
def test_box_on_floor_no_light_under_it_no_dark_halo(angle):
    scene, res = box_on_floor_bake(angle=angle)
    (floor_map,) = res.lightmaps
    layout = res.unwrap
    W, H = layout.atlases[0].width, layout.atlases[0].height
    texel_m = 1.0 / 16.0
    rng = np.random.default_rng(1)

    # Random points on the floor, mapped to UV through the floor's two triangles.
    rows = np.flatnonzero(layout.triangle_atlas == 0)
    n = 20000
    tri = rng.integers(0, len(rows), n)
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    bary = np.stack([1 - s, s * (1 - r2), s * r2], 1)
    pts = np.einsum("nk,nkd->nd", bary, scene.corners[rows[tri]])
    uv = np.einsum("nk,nkd->nd", bary, layout.triangle_uv[rows[tri]])
    value = lm.bilinear_lookup(floor_map.image, uv)[:, 0]
    d = _inside_box_distance(pts[:, :2], angle)

    # No dark halo: every visible point reads the full sun through bilinear filtering.
    visible = d < -1e-3
    assert value[visible].min() > 0.98, f"darkest visible point {value[visible].min():.3f}"
    # No light under the box: lookups read black deeper than 3 texels inside (a lookup reads
    # texels up to one texel away on each axis, and those carry light only where a lookup at a
    # visible point needs them: centres at most 1.25 texels from a visible point on each axis).
    deep = d > 3.0 * texel_m
    assert deep.sum() > 100
    assert value[deep].max() < 1e-3, f"light under the box: {value[deep].max():.3f}"
    # And texel by texel: texels whose centre lies 1.5 texels inside are black.
    cx = (np.arange(W) + 0.5) / W
    cy = (np.arange(H) + 0.5) / H
    U, V = np.meshgrid(cx, cy)
    # The floor's chart is one square: map texel centres back to the floor linearly.
    uvs = layout.triangle_uv[rows].reshape(-1, 2)
    xyz = scene.corners[rows].reshape(-1, 3)
    A = np.c_[uvs, np.ones(len(uvs))]
    coef, *_ = np.linalg.lstsq(A, xyz[:, :2], rcond=None)
    centre_xy = np.c_[U.ravel(), V.ravel(), np.ones(U.size)] @ coef
    dc = _inside_box_distance(centre_xy, angle).reshape(H, W)
    under = (dc > 1.5 * texel_m * np.sqrt(2)) & floor_map.centre_inside
    assert under.sum() > 10
    assert floor_map.image[under].max() < 1e-3


def test_a_sliver_of_a_texel_is_sampled_along_its_length():
    # A triangle 0.1 texel wide and a texel tall inside texel (3, 3): none or one of the regular
    # 2 x 2 points (+-1/8 texel) lands on it; the sliver sampler puts 4 points on it, spread over
    # the part of it inside the footprint (+-1/4 texel: y from 3.25 to 3.75).
    uv = np.array([[[3.5, 2.9], [3.6, 2.9], [3.6, 4.1]]])
    texel, tri, bary = lm._sample_partial_texels(np.array([3 * 8 + 3]), np.array([0]), 8, uv, 2, 0.5)
    assert len(texel) >= 4 and np.all(texel == 27) and np.all(tri == 0)
    assert np.all(bary >= -1e-9)
    xy = np.einsum("nk,kd->nd", bary, uv[0])
    assert np.all((xy >= 3.25 - 1e-9) & (xy <= 3.75 + 1e-9))
    assert xy[:, 1].max() - xy[:, 1].min() > 0.25


def _turned_box_texels(fx, fy):
    """The 17-degree box's floor bake: (its Lightmap, (H W, 2) floor xy of each texel's point
    (fx, fy) into it, (H, W) that point's depth inside the box's outline in texels; negative
    outside)."""
    scene, res = box_on_floor_bake(angle=17.0)
    (floor_map,) = res.lightmaps
    layout = res.unwrap
    W, H = layout.atlases[0].width, layout.atlases[0].height
    rows = np.flatnonzero(layout.triangle_atlas == 0)
    uvs, xyz = layout.triangle_uv[rows].reshape(-1, 2), scene.corners[rows].reshape(-1, 3)
    coef, *_ = np.linalg.lstsq(np.c_[uvs, np.ones(len(uvs))], xyz[:, :2], rcond=None)
    U, V = np.meshgrid((np.arange(W) + fx) / W, (np.arange(H) + fy) / H)
    centre_xy = np.c_[U.ravel(), V.ravel(), np.ones(U.size)] @ coef
    return floor_map, centre_xy, (_inside_box_distance(centre_xy, 17.0) * 16.0).reshape(H, W)


def test_texel_mostly_under_a_box_goes_to_the_fill():
    # The 17-degree box: a texel whose centre lies just inside the box's outline has most of its
    # footprint (+-1/4 texel) under the box; it is left to the fill (LightmapSettings.valid_fraction)
    # instead of being set by its few visible samples. One whose centre lies just outside keeps
    # its samples. Texels within half a texel of a box corner are left out (the outline bends).
    floor_map, centre_xy, d = _turned_box_texels(0.501, 0.502)
    texel_m = 1.0 / 16.0
    a = np.radians(17.0)
    corners = np.array([[np.cos(a) * x - np.sin(a) * y, np.sin(a) * x + np.cos(a) * y]
                        for x in (-0.5, 0.5) for y in (-0.5, 0.5)])
    far = (np.linalg.norm(centre_xy[:, None, :] - corners[None], axis=2).min(axis=1) > 0.5 * texel_m).reshape(d.shape)
    just_in = far & (d > 0.08) & (d < 0.25) & floor_map.centre_inside
    just_out = far & (d < -0.08) & (d > -0.25) & floor_map.centre_inside
    assert just_in.sum() >= 5 and just_out.sum() >= 5
    assert not np.any(floor_map.kind[just_in] == lm.KIND_COVERED)
    assert np.all(floor_map.kind[just_out] == lm.KIND_COVERED)


def test_each_texel_says_how_much_of_it_lies_inside_geometry():
    # Lightmap.valid: the share of a texel's subsamples that passed the leak tests. 1 on the open
    # floor, 0 deep under the 17-degree box, in between only along its outline (the footprint
    # reaches +-1/4 texel round a texel's centre).
    floor_map, _, d = _turned_box_texels(0.5, 0.5)
    valid = floor_map.valid
    assert valid.shape == d.shape and valid.min() >= 0.0 and valid.max() <= 1.0
    on = floor_map.centre_inside & np.isin(floor_map.kind, (lm.KIND_COVERED, lm.KIND_TOUCHED))
    assert np.all(valid[on & (d < -0.5)] == 1.0)
    assert np.all(valid[floor_map.centre_inside & (d > 0.5)] == 0.0)
    partly = (valid > 0) & (valid < 1)
    assert partly.sum() >= 10 and np.all(np.abs(d[partly]) < 0.5)


# --------------------------------------------------------------------------------------------
# Dilation and seams (with a smooth made-up light field: no solve needed)
# --------------------------------------------------------------------------------------------

def smooth_field(_sol, points, normals, **_kw):
    """A smooth, positive 'light' field over space: what bilinear lookups should reproduce."""
    v = 1.5 + 0.5 * np.sin(2.0 * points[:, 0]) + 0.3 * points[:, 1] + 0.2 * points[:, 2]
    return np.repeat(v[:, None], 3, axis=1)


def cylinder(segments=24, radius=0.5, height=1.0, rings=4):
    """An open tube (no caps) of quads split in triangles, outward normals, shared vertices."""
    ang = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    zs = np.linspace(0, height, rings + 1)
    pos = np.array([(radius * np.cos(a), radius * np.sin(a), z) for z in zs for a in ang])
    tris = []
    for r in range(rings):
        for i in range(segments):
            a, b = r * segments + i, r * segments + (i + 1) % segments
            c, d = a + segments, b + segments
            tris += [[a, b, d], [a, d, c]]
    return {"positions": pos, "triangles": np.array(tris), "reflectance": np.full(3, 0.5),
            "emission": np.zeros(3)}


def shapes_scene():
    objects = {"Tube": cylinder(), "Box": samples.box((1.5, 0, 0), (0.7, 0.5, 0.4), 30.0, (0.5, 0.5, 0.5), bottom=True),
               "Floor": samples.quad([(-1, -1, -0.5), (3, -1, -0.5), (3, 1, -0.5), (-1, 1, -0.5)], (0.5, 0.5, 0.5))}
    return samples.scene_from_objects(objects)


@pytest.mark.parametrize("shared", [False, True])
def test_dilation_covers_every_texel_bilinear_lookups_touch(shared):
    scene, names = shapes_scene()
    st = lm.LightmapSettings(texels_per_meter=20, shared_atlas=shared)
    res = lm.bake_lightmaps(None, scene, st, names, incoming=smooth_field)
    assert len(res.lightmaps) == (1 if shared else 3)
    for a, lmap in enumerate(res.lightmaps):
        support = lm.bilinear_support(res.unwrap, a, points_per_texel=16)
        empty = support & (lmap.kind == lm.KIND_EMPTY)
        assert not empty.any(), f"image {a}: {empty.sum()} texels read by bilinear lookups are empty"
        # Dilated padding too: one ring beyond the support is filled.
        grown = support.copy()
        grown[1:] |= support[:-1]; grown[:-1] |= support[1:]
        grown[:, 1:] |= grown[:, :-1].copy(); grown[:, :-1] |= grown[:, 1:].copy()
        assert not (grown & (lmap.kind == lm.KIND_EMPTY)).any()
        assert np.all(np.isfinite(lmap.image)) and lmap.image.min() >= 0


def _seam_mismatch(res, scene, a):
    ua, ub = lm.seam_edges(scene, res.unwrap, a)
    W, H = res.unwrap.atlases[a].width, res.unwrap.atlases[a].height
    t = np.linspace(0.05, 0.95, 7)
    pa = (ua[:, None, 0] + t[None, :, None] * (ua[:, None, 1] - ua[:, None, 0])).reshape(-1, 2)
    pb = (ub[:, None, 0] + t[None, :, None] * (ub[:, None, 1] - ub[:, None, 0])).reshape(-1, 2)
    img = res.lightmaps[a].image
    va = lm.bilinear_lookup(img, pa / [W, H])[:, 0]
    vb = lm.bilinear_lookup(img, pb / [W, H])[:, 0]
    return len(ua), np.abs(va - vb).max() / img[..., 0][res.lightmaps[a].kind == lm.KIND_COVERED].mean()


def test_both_sides_of_a_seam_agree():
    # The tube is cut open along one line of edges: after stitching, bilinear lookups on both sides
    # of the cut read the same value; without stitching they do not.
    scene, names = samples.scene_from_objects({"Tube": cylinder(segments=24, rings=3)})
    off = lm.bake_lightmaps(None, scene, lm.LightmapSettings(texels_per_meter=12, seam_fix=False, leak_fix=False),
                            names, incoming=smooth_field)
    on = lm.bake_lightmaps(None, scene, lm.LightmapSettings(texels_per_meter=12, leak_fix=False),
                           names, incoming=smooth_field)
    n_seams, before = _seam_mismatch(off, scene, 0)
    _, after = _seam_mismatch(on, scene, 0)
    assert n_seams >= 3
    assert after < 0.005, f"seam mismatch {after:.2%} of the mean after stitching"
    assert after < 0.25 * before
    # Stitching moves texels only a little: the field away from the seams is unchanged.
    covered = on.lightmaps[0].kind == lm.KIND_COVERED
    change = np.abs(on.lightmaps[0].image - off.lightmaps[0].image)[covered].mean() / off.lightmaps[0].image[covered].mean()
    assert change < 0.01


def test_texels_reproduce_a_smooth_field_under_bilinear_lookup():
    # Lookups anywhere on the surfaces, including chart borders, read the field within 3%.
    scene, names = shapes_scene()
    res = lm.bake_lightmaps(None, scene, lm.LightmapSettings(texels_per_meter=20, shared_atlas=True),
                            names, incoming=smooth_field)
    rng = np.random.default_rng(3)
    rows = np.flatnonzero(res.unwrap.triangle_atlas == 0)
    tri = rng.choice(rows, 20000, p=scene.areas[rows] / scene.areas[rows].sum())
    r1, r2 = rng.random(len(tri)), rng.random(len(tri))
    s = np.sqrt(r1)
    bary = np.stack([1 - s, s * (1 - r2), s * r2], 1)
    p = np.einsum("nk,nkd->nd", bary, scene.corners[tri])
    uv = np.einsum("nk,nkd->nd", bary, res.unwrap.triangle_uv[tri])
    got = lm.bilinear_lookup(res.lightmaps[0].image, uv)[:, 0]
    want = smooth_field(None, p, None)[:, 0]
    rel = np.abs(got - want) / want
    assert np.percentile(rel, 99.9) < 0.03 and np.median(rel) < 0.005


# --------------------------------------------------------------------------------------------
# Unwrap
# --------------------------------------------------------------------------------------------

def test_unwrap_density_padding_overrides_and_maximum():
    plane = samples.quad([(0, 0, 0), (2, 0, 0), (2, 1, 0), (0, 1, 0)], (0.5, 0.5, 0.5))
    plane2 = samples.quad([(0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1)], (0.5, 0.5, 0.5))
    scene, names = samples.scene_from_objects({"A": plane, "B": plane2})
    st = lm.LightmapSettings(texels_per_meter=16, padding=3, object_texels_per_meter={1: 32})
    lay = lm.unwrap(scene, st, names)
    assert len(lay.atlases) == 2
    for oid, tpm in [(0, 16), (1, 32)]:
        a = lay.object_atlas[oid]
        W, H = lay.atlases[a].width, lay.atlases[a].height
        rows = np.flatnonzero(scene.object_id == oid)
        uv = lay.triangle_uv[rows] * [W, H]
        uv_area = 0.5 * np.abs(np.cross(uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0])).sum()
        assert np.sqrt(uv_area / scene.areas[rows].sum()) == pytest.approx(tpm, rel=0.05)
        # The border: no UV within `padding` texels of the image edge.
        assert uv.min() >= 3 - 1e-6 and (uv[..., 0].max() <= W - 3 + 1e-6) and (uv[..., 1].max() <= H - 3 + 1e-6)
    # Max resolution: a 2 m plane at 1000 texels/m does not fit in 256 px; density is lowered.
    lay = lm.unwrap(scene, lm.LightmapSettings(texels_per_meter=1000, max_resolution=256, objects=(0,)), names)
    assert max(lay.atlases[0].width, lay.atlases[0].height) <= 256
    assert lay.texels_per_meter[0] < 1000 and "exceed" in lay.warnings[0]


def test_shared_atlas_packs_objects_without_overlap():
    scene, names = shapes_scene()
    lay = lm.unwrap(scene, lm.LightmapSettings(texels_per_meter=20, shared_atlas=True), names)
    assert len(lay.atlases) == 1 and sorted(lay.atlases[0].objects) == [0, 1, 2]
    assert lay.triangle_uv.min() >= 0 and lay.triangle_uv.max() <= 1
    smp = lm.rasterize(scene, lay, 0, supersample=4)
    inside = ~smp.clamped
    charts = lay.triangle_chart[smp.triangle[inside]]
    per_texel = {}
    for t, c in zip(smp.texel[inside], charts):
        per_texel.setdefault(int(t), set()).add(int(c))
    assert max(len(v) for v in per_texel.values()) == 1, "two charts share a texel"
    # Bilinear footprints of different charts do not overlap either (xatlas' bilinear option).
    assert not np.any((smp.texel_chart >= 0) & ~smp.touched)


def test_unwrap_from_user_uvs():
    plane = samples.quad([(0, 0, 0), (2, 0, 0), (2, 2, 0), (0, 2, 0)], (0.5, 0.5, 0.5))
    scene, names = samples.scene_from_objects({"A": plane})
    uv = scene.positions[scene.triangles][..., :2] / 2.0 * 0.9 + 0.05
    lay = lm.unwrap_from_uvs(scene, lm.LightmapSettings(texels_per_meter=16), {0: uv}, names)
    assert lay.atlases[0].width == int(np.ceil(16 * 2 / 0.9))
    assert np.allclose(lay.triangle_uv, uv)
    res = lm.bake_lightmaps(None, scene, lm.LightmapSettings(texels_per_meter=16), names, layout=lay,
                            incoming=smooth_field)
    assert np.count_nonzero(res.lightmaps[0].kind == lm.KIND_COVERED) >= 28 * 28


def test_texel_samples_only_its_centres_triangle_as_cycles_does():
    # A unit quad split along its diagonal, UVs = xy, 16 x 16 texels: the diagonal runs through
    # the centres of the texels (i, i). Blender's bake rasteriser puts a texel's centre at
    # (0.501, 0.502) into the texel, so those centres lie on the upper triangle (y > x), and
    # Cycles' jitter retries until every sample lands on the centre's triangle.
    plane = samples.quad([(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)], (0.5, 0.5, 0.5))
    scene, names = samples.scene_from_objects({"A": plane})
    uv = scene.positions[scene.triangles][..., :2]
    lay = lm.unwrap_from_uvs(scene, lm.LightmapSettings(texels_per_meter=16), {0: uv}, names)
    assert lay.atlases[0].width == 16
    upper = int(np.flatnonzero((scene.triangles == 3).any(axis=1))[0])   # the triangle holding (0, 1)
    diagonal = np.arange(16) * 16 + np.arange(16)
    for centre_triangle in (True, False):
        smp = lm.rasterize(scene, lay, 0, supersample=4, footprint=0.5, centre_triangle=centre_triangle)
        inside = ~smp.clamped
        tris_per_texel = {}
        for t, tri in zip(smp.texel[inside], smp.triangle[inside]):
            tris_per_texel.setdefault(int(t), set()).add(int(tri))
        on_diagonal = [tris_per_texel[int(t)] for t in diagonal]
        if centre_triangle:
            assert max(len(v) for v in tris_per_texel.values()) == 1
            assert all(v == {upper} for v in on_diagonal)
            # The half of the footprint the centre's triangle covers keeps the regular points on
            # it: their centroid lies near that half's, 1/6 of the footprint up and left.
            counts = np.bincount(smp.texel[inside], minlength=256)
            assert counts.min() >= 6
            for t in diagonal[1:-1]:
                mine = inside & (smp.texel == t)
                offset = smp.xy[mine].mean(axis=0) - (np.array([t % 16, t // 16]) + 0.5)
                assert np.allclose(offset, [-0.5 / 6, 0.5 / 6], atol=0.03), offset
        else:
            assert all(len(v) == 2 for v in on_diagonal)


# --------------------------------------------------------------------------------------------
# Budget, files
# --------------------------------------------------------------------------------------------

def test_budget_refuses_with_how_much_and_which_objects():
    scene, names = samples.cornell_box_scene()
    st = lm.LightmapSettings(texels_per_meter=256, memory_budget=64 * 2 ** 20)
    est = lm.estimate_lightmaps(scene, st, names)
    assert est["bytes"] > st.memory_budget
    with pytest.raises(core.InputError) as err:
        lm.check_budget(scene, st, names)
    msg = str(err.value)
    assert "over by" in msg and "x the budget" in msg
    assert any(w in msg for w in ("Floor", "Ceiling", "BackWall"))
    assert "texels/m" in msg
    # Under budget it returns the estimate; the estimate is within 2x of the real texel count.
    st = lm.LightmapSettings(texels_per_meter=16)
    est = lm.check_budget(scene, st, names)
    lay = lm.unwrap(scene, st, names)
    real = sum(a.width * a.height for a in lay.atlases)
    assert 0.5 < est["texels"] / real < 2.0


def test_exr_round_trip_within_half_precision(tmp_path):
    rng = np.random.default_rng(0)
    img = (10.0 ** rng.uniform(-3, 4, size=(37, 53, 3))).astype(np.float32)
    img[0, 0] = 0.0
    path = tmp_path / "lm.exr"
    lm.write_exr(str(path), img)
    back = lm.read_exr(str(path))
    assert back.shape == img.shape
    rel = np.abs(back - img) / np.maximum(img, 1e-30)
    assert rel[img > 6.1e-5].max() <= 2.0 ** -11 * 1.01   # half: 11 significant bits
    assert back[0, 0, 0] == 0.0
    # Row 0 is v = 0 on both sides (the file itself is top-first).
    assert np.allclose(back[0], img[0], rtol=1e-3)
    assert [p.name for p in tmp_path.iterdir()] == ["lm.exr"]   # no temporary left


def test_failed_exr_write_leaves_previous_file(tmp_path):
    path = tmp_path / "lm.exr"
    lm.write_exr(str(path), np.ones((4, 4, 3), np.float32))
    before = path.read_bytes()
    bad = np.ones((4, 4, 3), np.float32)
    bad[1, 1, 1] = np.nan
    with pytest.raises(ValueError):
        lm.write_exr(str(path), bad)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["lm.exr"]


def test_png_preview(tmp_path):
    img = np.linspace(0, 5, 16 * 8 * 3, dtype=np.float32).reshape(16, 8, 3)
    path = lm.write_png(str(tmp_path / "p.png"), img, scale=2)
    back = lm.read_exr(path)   # any OIIO-readable file
    assert back.shape == (32, 16, 3)
    assert back[-1].mean() > back[0].mean()   # row 0 (v = 0) is dark, at the bottom of the file


# --------------------------------------------------------------------------------------------
# The Cornell box against Cycles (cached reference: tools/make_cycles_lightmap_ref.py)
# --------------------------------------------------------------------------------------------

REF = os.path.join(DATA, "cycles_cornell_lightmap.npz")


def _cornell_bake():
    """Our Cornell box bake on the reference's layout, and its errors against the reference."""
    from tools.lightmap_cornell_error import cornell_errors, load_reference

    ref, meta = load_reference(REF)
    scene, names = samples.cornell_box_scene()
    st = lm.LightmapSettings(texels_per_meter=meta["texels_per_meter"])
    layout = lm.unwrap(scene, st, names)
    for i, name in enumerate(names):
        a = layout.atlases[layout.object_atlas[i]]
        assert [a.width, a.height] == meta["objects"][name]["size"], (
            f"{name}: the reference was baked on another layout (the sample scene or the unwrap "
            f"changed): re-run tools/make_cycles_lightmap_ref.py")
    sol = core.solve(scene, core.Settings.from_quality("MEDIUM"))
    res = lm.bake_lightmaps(sol, scene, st, names, layout=layout)
    # Texels a viewer can see (under-box texels, black in Cycles, are carried for no dark halo).
    errors = cornell_errors(res, names, ref, visible_only=True)
    lines = [f"{n:10s} mean {100 * np.abs(e['mean_rel']).max():5.1f}%  texel {100 * e['texel_error']:5.1f}% "
             f"(Cycles noise {100 * e['noise']:4.1f}%)" for n, e in errors.items()]
    print("\n".join(lines))
    # Previews to look at: the lightmaps side by side and a viewport-style render.
    from tools.lightmap_preview import atlas_sheet, render_view
    lm.write_png(os.path.join(OUT, "cornell_lightmaps.png"), atlas_sheet(res))
    lm.write_png(os.path.join(OUT, "cornell_view.png"),
                 render_view(scene, res, eye=(0, -3.9, 1.0), target=(0, 0, 1.0), fov_deg=39.0), exposure=1.6)
    return errors, lines


WALLS = ["Floor", "Ceiling", "BackWall", "LeftWall", "RightWall", "ShortBox", "TallBox"]


@pytest.fixture(scope="module")
def cornell():
    return _cornell_bake()


@pytest.mark.skipif(not os.path.exists(REF), reason="run tools/make_cycles_lightmap_ref.py first")
def test_cornell_box_lightmap_matches_cycles(cornell):
    # The target: every wall's mean within 5% of Cycles, median texel error within 5%
    # (measured December 2026 at MEDIUM: means within 3 %, median 3.8-4.1 %; the ceiling's hot
    # spot over the light is the hard texel case, FACTS.md).
    errors, lines = cornell
    for n in WALLS:
        assert np.abs(errors[n]["mean_rel"]).max() < 0.05, f"{n}: mean off Cycles\n" + "\n".join(lines)
    assert np.median([e["texel_error"] for e in errors.values()]) < 0.05, "\n".join(lines)


def test_thin_wall_on_a_floor_keeps_its_sides_apart():
    # A zero-thickness black wall at x = 0.06 stands on a black floor; a point light on its +x side.
    # The texel the wall crosses mixes nothing from the lit side into the dark side: lookups more
    # than 1.5 texels on the dark side read black, texels wholly on the lit side read the light.
    floor = samples.quad([(-1, -1, 0), (1, -1, 0), (1, 1, 0), (-1, 1, 0)], (0, 0, 0))
    wall = samples.quad([(0.06, -3, 0), (0.06, 3, 0), (0.06, 3, 3), (0.06, -3, 3)], (0, 0, 0))
    light = core.PointLight(position=(0.5, 0.0, 0.4), intensity=(1.0, 1.0, 1.0))
    scene, names = samples.scene_from_objects({"Floor": floor, "Wall": wall}, lights=[light])
    sol = core.solve(scene, core.Settings.from_quality("PREVIEW"))
    res = lm.bake_lightmaps(sol, scene, lm.LightmapSettings(texels_per_meter=16, objects=(0,)), names)
    lay, img = res.unwrap, res.lightmaps[0].image
    rows = np.flatnonzero(lay.triangle_atlas == 0)
    rng = np.random.default_rng(2)
    tri = rng.integers(0, len(rows), 20000)
    r1, r2 = rng.random(len(tri)), rng.random(len(tri))
    s = np.sqrt(r1)
    bary = np.stack([1 - s, s * (1 - r2), s * r2], 1)
    p = np.einsum("nk,nkd->nd", bary, scene.corners[rows[tri]])
    uv = np.einsum("nk,nkd->nd", bary, lay.triangle_uv[rows[tri]])
    value = lm.bilinear_lookup(img, uv)[:, 0]
    texel = 1.0 / 16
    dark = p[:, 0] < 0.06 - 1.5 * texel
    assert value[dark].max() < 1e-4, f"light through the wall: {value[dark].max():.4f}"
    lit = p[:, 0] > 0.06 + 1.5 * texel
    d = light.position - p[lit]
    r = np.linalg.norm(d, axis=1)
    expect = d[:, 2] / r / r ** 2   # H = I cos / r^2
    assert np.percentile(np.abs(value[lit] - expect) / expect, 99) < 0.05
    # The texels the wall cuts hold one side's light, not a mix of both (a mix is a leak).
    st = lm.LightmapSettings()
    smp = lm.rasterize(scene, lay, 0, st.supersample, st.footprint, st.centre_triangle)   # as the bake
    inside = ~smp.clamped
    side = smp.position[:, 0] > 0.06
    W = lay.atlases[0].width
    cut = np.intersect1d(smp.texel[inside & side], smp.texel[inside & ~side])
    assert len(cut) >= 20
    for t in cut:
        on_lit = inside & side & (smp.texel == t)
        d = light.position - smp.position[on_lit]
        r = np.linalg.norm(d, axis=1)
        lit_value = np.mean(d[:, 2] / r ** 3)
        v = img[t // W, t % W, 0]
        assert v < 0.05 * lit_value or abs(v - lit_value) < 0.1 * lit_value, (v, lit_value)


def test_closed_objects_are_found_by_their_edges():
    # The parity test of fix_leaks counts crossings of closed objects only: a box with its bottom
    # is closed, one without is not, a lone quad is not; nor is a box whose faces are separate
    # objects (each alone is open).
    objs = {"Closed": samples.box((0, 0, 0), (1, 1, 1), 10.0, (0.5, 0.5, 0.5), bottom=True),
            "Open": samples.box((3, 0, 0), (1, 1, 1), 0.0, (0.5, 0.5, 0.5)),
            "Quad": samples.quad([(0, 0, 5), (1, 0, 5), (1, 1, 5), (0, 1, 5)], (0.5, 0.5, 0.5))}
    scene, names = samples.scene_from_objects(objs)
    rows = lm._closed_rows(scene, np.arange(scene.T))
    assert sorted(set(scene.object_id[rows].tolist())) == [names.index("Closed")]


def test_small_objects_gather_their_texels_light_and_nothing_else_does():
    # Boxes of 8 cm (under 3 MEDIUM element sizes) take their indirect light by final gather,
    # as a bake with final_gather everywhere gives it; the table (not small) keeps interpolating.
    scene, names = tray_on_table()
    sol = core.solve(scene, core.Settings.from_quality("MEDIUM"))
    boxes = tuple(i for i, n in enumerate(names) if n.startswith("Box"))
    small = scene.object_sizes < 3.0 * sol.settings.element_size
    assert small[list(boxes)].all() and not small[names.index("Table")]
    # The gathers with 4x the preset's rays: a sample's rays depend on the samples gathered with
    # it, and at the preset's the two bakes' texels differ by 2-3 % (p90) from that alone.
    sol.settings = dataclasses.replace(sol.settings, rays_per_ff=16)

    def bake(objects, **kw):
        res = lm.bake_lightmaps(sol, scene, lm.LightmapSettings(texels_per_meter=32, objects=objects, **kw), names)
        return res, np.concatenate([m.image[m.kind == lm.KIND_COVERED] for m in res.lightmaps])

    on, img_on = bake(boxes)
    off, img_off = bake(boxes, small_gather=False)
    fg, img_fg = bake(boxes, final_gather=True)
    assert on.stats["small_object"] > 0.5 * on.stats["samples"]
    # Texels on live elements are the gathered ones, up to the gather's noise (a sample's rays
    # depend on the samples gathered with it); interpolated, a tenth are 20-25 % off.
    luma = np.array([0.2126, 0.7152, 0.0722])
    r_on = (img_on @ luma) / np.maximum(img_fg @ luma, 1e-9)
    r_off = (img_off @ luma) / np.maximum(img_fg @ luma, 1e-9)
    assert np.percentile(np.abs(r_on - 1), 90) < 0.03, np.percentile(r_on, [5, 50, 95])
    assert np.percentile(np.abs(r_off - 1), 90) > 0.1, np.percentile(r_off, [5, 50, 95])
    table = (names.index("Table"),)
    t_on, img_t_on = bake(table)
    t_off, img_t_off = bake(table, small_gather=False)
    assert t_on.stats.get("small_object", 0) == 0 and np.array_equal(img_t_on, img_t_off)
