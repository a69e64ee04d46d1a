"""Blender lights converted by light_convert against Cycles' own bake of the same light (bpy module).

Each case (tools/make_cycles_light_refs.py, cached in tests/data/cycles_light_*.npz) is one light
over a white 4 x 4 m plane, baked by Cycles DIFFUSE Direct + Indirect into 32 x 32 texels. Here
the same light is rebuilt in bpy, converted, and its analytic H (unshadowed: nothing else is in
the scene) is compared texel by texel: the mean within 2% and the relative RMSE within 5%
(the issue's parity tolerances); in practice most cases agree to 0.1%. A second test runs the
same cases through the whole pipeline (radiosity_addon.export -> core.solve -> core.incoming_at)
with the same tolerances, plus four cases with shadows and interreflection that have no closed
form (a point and a sun light over a plane with a blocker, an area light and the world in an open
box); measured today: mean within 0.9%, relative RMSE 1.0-3.8%.

Two properties of Cycles' bake, both measured on these references, shape the comparison:
  * each bake sample lands uniformly within +-1/4 texel of the texel centre (a box half a texel
    wide; Cycles' pixel filter setting does not change it), so the prediction is averaged the
    same way: the hard spot edge fits with 2.2% RMSE this way against 49% point-sampled;
  * near a triangle edge of the receiver Cycles mirrors those jittered samples back into the
    triangle, which biases the texels on the plane's diagonal by about 1%; they are left out.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from tools import make_cycles_light_refs as refs  # noqa: E402

DATA = ROOT / "tests" / "data"
INDEX = json.loads((DATA / "cycles_light_refs.json").read_text())
MEAN_TOL = 0.02
RMSE_TOL = 0.05


def _light_convert():
    from radiosity_addon import light_convert
    return light_convert


def _core_lights():
    return _light_convert()._core_lights()


# ---------------------------------------------------------------- analytic H of converted lights

def _lambert_polygon(verts, x):
    """(N,) point-to-polygon form factor from points ``x`` (N, 3) facing +z to polygon ``verts``."""
    F = np.zeros(len(x))
    for i in range(len(verts)):
        a = verts[i] - x
        b = verts[(i + 1) % len(verts)] - x
        a /= np.linalg.norm(a, axis=1, keepdims=True)
        b /= np.linalg.norm(b, axis=1, keepdims=True)
        c = np.cross(a, b)
        gamma = np.arccos(np.clip(np.einsum("ij,ij->i", a, b), -1.0, 1.0))
        F += gamma * c[:, 2] / np.maximum(np.linalg.norm(c, axis=1), 1e-300)
    return np.abs(F) / (2.0 * np.pi)


def analytic_H(items, sky, x):
    """H (N, 3) on a white plane at points ``x`` (N, 3) with normal +z, nothing shadowing it."""
    L = _core_lights()
    n = np.array([0.0, 0.0, 1.0])
    H = np.zeros((len(x), 3))
    for item in items:
        if isinstance(item, L.SunLight):
            H += max(float(n @ -item.direction), 0.0) * item.irradiance
        elif isinstance(item, (L.PointLight, L.SpotLight)):
            v = item.position - x
            d2 = np.einsum("ij,ij->i", v, v)
            to_light = v / np.sqrt(d2)[:, None]
            cos = np.maximum(to_light @ n, 0.0)
            falloff = d2 + item.radius ** 2 if getattr(item, "soft_falloff", False) else d2
            value = (cos / falloff)[:, None] * item.intensity
            if isinstance(item, L.SpotLight):
                value *= item.cone_factor(-to_light)[:, None]
            H += value
        elif isinstance(item, dict):
            # Emissive triangles: H = L x form factor, for receivers on the emitting side.
            P, tris = item["positions"], item["triangles"]
            emission = np.broadcast_to(item["emission"], (len(tris), 3))
            for t, e in zip(tris, emission):
                tri = P[t]
                normal = np.cross(tri[1] - tri[0], tri[2] - tri[0])
                assert tri[:, 2].min() > 0, "the test's emitters must lie above the plane"
                front = (x - tri[0]) @ normal > 0
                H += (front * _lambert_polygon(tri, x))[:, None] * e
        else:
            raise TypeError(f"unexpected converted item {type(item).__name__}")
    if sky is not None:
        H += sky.radiance      # the plane sees the whole upper hemisphere
    return H


def predicted_texels(items, sky, sub=12):
    """(32*32, 3) analytic texels, each averaged over Cycles' +-1/4 texel jitter box."""
    centres = refs.texel_centres().reshape(-1, 3)
    texel = refs.PLANE_SIZE / refs.RESOLUTION
    offsets = ((np.arange(sub) + 0.5) / sub - 0.5) * 0.5 * texel
    acc = np.zeros((len(centres), 3))
    for du in offsets:
        for dv in offsets:
            acc += analytic_H(items, sky, centres + np.array([du, dv, 0.0]))
    return acc / sub ** 2


def off_diagonal_mask():
    """(32*32,) bool: texels more than one texel away from the plane's triangle diagonal u = v."""
    c = refs.texel_centres().reshape(-1, 3)
    return np.abs(c[:, 0] - c[:, 1]) > 1.5 * refs.PLANE_SIZE / refs.RESOLUTION


def convert_case(name):
    """Rebuild case ``name`` in bpy and convert it: (items, sky, warnings)."""
    lc = _light_convert()
    _plane, light = refs.build_case(name)
    depsgraph = bpy.context.evaluated_depsgraph_get()
    warnings = []
    items = lc.convert_light(light, depsgraph, warnings=warnings) if light is not None else []
    sky = lc.world_sky(bpy.context.scene, warnings=warnings)
    return items, sky, warnings


LIT_CASES = [n for n in refs.CASES if n != "point_no_diffuse"]
ANALYTIC_CASES = [n for n in LIT_CASES if "geometry" not in refs.CASES[n]]   # the plane alone


@pytest.mark.parametrize("name", ANALYTIC_CASES)
def test_converted_light_matches_cycles_bake(name):
    if name not in INDEX:
        pytest.skip(f"no cached Cycles reference for {name}; run tools/make_cycles_light_refs.py")
    items, sky, _ = convert_case(name)
    L = _core_lights()
    if name == "point_radius_soft" and "soft_falloff" not in getattr(L.PointLight, "__dataclass_fields__", {}):
        pytest.xfail("Cycles' Soft Falloff (Blender's default) gives H = I cos / (d^2 + R^2); "
                     "core.PointLight has no soft_falloff field to express it")
    baked = np.load(DATA / f"cycles_light_{name}.npz")["texels"].reshape(-1, 3).astype(np.float64)
    keep = off_diagonal_mask()
    sub = 2 if refs.CASES[name]["type"] in ("AREA", "WORLD") else 12    # fine only for hard edges
    pred = predicted_texels(items, sky, sub=sub)[keep]
    baked = baked[keep]

    # Mean over the plane within 2%, per channel.
    mean_ratio = baked.mean(axis=0) / pred.mean(axis=0)
    assert np.all(np.abs(mean_ratio - 1.0) < MEAN_TOL), f"{name}: Cycles / ours mean = {mean_ratio}"
    # Per-texel relative RMSE within 5%: RMSE over the texels / their mean, per channel.
    rel_rmse = np.sqrt(np.mean((baked - pred) ** 2, axis=0)) / pred.mean(axis=0)
    assert np.all(rel_rmse < RMSE_TOL), f"{name}: relative RMSE {rel_rmse}"


def test_light_invisible_to_diffuse_rays_gives_nothing():
    # Cycles' bake of a light with visible_diffuse off is exactly zero, and so is the conversion.
    baked = np.load(DATA / "cycles_light_point_no_diffuse.npz")["texels"]
    assert baked.max() == 0.0
    items, sky, _ = convert_case("point_no_diffuse")
    assert items == [] and sky is None


# ---------------------------------------------------------------- conversion details (no bake)

def _area_light(shape, size, size_y=None, location=(0, 0, 1), rotation=(0, 0, 0), **attrs):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    data = bpy.data.lights.new("Area", "AREA")
    data.shape, data.size, data.energy = shape, size, 10.0
    if size_y is not None:
        data.size_y = size_y
    for key, value in attrs.items():
        setattr(data, key, value)
    ob = bpy.data.objects.new("Area", data)
    bpy.context.scene.collection.objects.link(ob)
    ob.location = location
    ob.rotation_euler = [math.radians(a) for a in rotation]
    bpy.context.view_layer.update()
    return ob


@pytest.mark.parametrize("shape,size,size_y,area", [
    ("SQUARE", 0.5, None, 0.25), ("RECTANGLE", 0.8, 0.3, 0.24),
    ("DISK", 0.6, None, math.pi * 0.09), ("ELLIPSE", 0.8, 0.4, math.pi * 0.08)])
def test_area_emitter_has_true_area_power_and_faces_minus_z(shape, size, size_y, area):
    lc = _light_convert()
    ob = _area_light(shape, size, size_y, rotation=(30, 0, 10))
    (item,) = lc.convert_light(ob, bpy.context.evaluated_depsgraph_get())
    P, tris = item["positions"], item["triangles"]
    cross = np.cross(P[tris[:, 1]] - P[tris[:, 0]], P[tris[:, 2]] - P[tris[:, 0]])
    assert np.isclose(0.5 * np.linalg.norm(cross, axis=1).sum(), area, rtol=1e-6)
    # Every triangle's normal is the light's -Z; emitted power pi L A equals the light's power.
    down = np.array(ob.matrix_world.to_3x3()) @ np.array([0, 0, -1.0])
    normals = cross / np.linalg.norm(cross, axis=1, keepdims=True)
    assert np.allclose(normals, down, atol=1e-6)
    assert np.isclose(np.pi * item["emission"][0, 0] * area, 10.0, rtol=1e-6)
    assert item["reflectance"].max() == 0
    assert not item["two_sided"] and not item["casts_shadows"] and not item["receives_light"]


def test_unsupported_spread_is_reported():
    lc = _light_convert()
    ob = _area_light("SQUARE", 0.5, spread=math.radians(60))
    warnings = []
    (item,) = lc.convert_light(ob, bpy.context.evaluated_depsgraph_get(), warnings=warnings)
    assert any("Spread" in w for w in warnings)
    assert item["emission"].max() > 0


def test_world_without_background_texture_support_is_reported():
    lc = _light_convert()
    refs.build_case("world")
    world = bpy.context.scene.world
    tex = world.node_tree.nodes.new("ShaderNodeTexEnvironment")
    world.node_tree.links.new(tex.outputs["Color"], world.node_tree.nodes["Background"].inputs["Color"])
    warnings = []
    assert lc.world_sky(bpy.context.scene, warnings=warnings) is None
    assert any("texture" in w for w in warnings)


def test_black_world_and_no_world_give_no_sky():
    lc = _light_convert()
    refs.build_case("point")               # its world is black
    assert lc.world_sky(bpy.context.scene) is None
    bpy.context.scene.world = None
    assert lc.world_sky(bpy.context.scene) is None


# ---------------------------------------------------------------- through the whole pipeline

@pytest.mark.parametrize("name", LIT_CASES)
def test_exported_and_solved_light_matches_cycles_bake(name):
    # The same cases through export_scene -> core.solve -> core.incoming_at (the LIGHT value the
    # lightmap bake averages), sampled like Cycles' bake: +-1/4 texel around each centre.
    from radiosity_addon import export
    import core

    if name not in INDEX:
        pytest.skip(f"no cached Cycles reference for {name}")
    if name == "point_radius_soft" and "soft_falloff" not in getattr(core.PointLight, "__dataclass_fields__", {}):
        pytest.xfail("core.PointLight has no soft_falloff (Cycles: H = I cos / (d^2 + R^2))")
    refs.build_case(name)
    scene, _info = export.export_scene(bpy.context)
    sol = core.solve(scene, core.Settings.from_quality("PREVIEW", seed=1))
    # Fine sub-sampling only where it matters (the hard spot edge); area and sky light is smooth.
    sub = 2 if refs.CASES[name]["type"] in ("AREA", "WORLD") else 8
    centres = refs.texel_centres().reshape(-1, 3)
    offsets = ((np.arange(sub) + 0.5) / sub - 0.5) * 0.5 * refs.PLANE_SIZE / refs.RESOLUTION
    du, dv = np.meshgrid(offsets, offsets)
    points = (centres[:, None, :] + np.stack([du.ravel(), dv.ravel(), 0 * du.ravel()], 1)[None]).reshape(-1, 3)
    H = core.incoming_at(sol, points, np.tile([0.0, 0.0, 1.0], (len(points), 1)), direct_samples=16)
    ours = H.reshape(len(centres), sub * sub, 3).mean(axis=1)

    keep = off_diagonal_mask()
    baked = np.load(DATA / f"cycles_light_{name}.npz")["texels"].reshape(-1, 3).astype(np.float64)[keep]
    ours = ours[keep]
    mean_ratio = ours.mean(axis=0) / baked.mean(axis=0)
    assert np.all(np.abs(mean_ratio - 1.0) < MEAN_TOL), f"{name}: ours / Cycles mean = {mean_ratio}"
    rel_rmse = np.sqrt(np.mean((ours - baked) ** 2, axis=0)) / baked.mean(axis=0)
    assert np.all(rel_rmse < RMSE_TOL), f"{name}: relative RMSE {rel_rmse}"
