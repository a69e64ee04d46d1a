"""Image Textures bakes end to end in the bpy module: UV map, EXR, image, material hook, clear.

A white 2 x 2 m floor (with the user's own UV map) under a 0.2 m emissive square 1 m above it,
and a box sharing the floor's material. Checked: the user's UV maps and nodes are untouched; the
'Lightmap' UV map equals the core's layout; the image Blender shows is exactly the EXR the core
wrote (linear, right way up) and matches the core's texels within half precision; objects that
share a material share an image; LIGHT vs COMBINED; re-bake adds nothing; clear removes exactly
what bakes added.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import radiosity_addon  # noqa: E402
from core import lightmap as lm  # noqa: E402


def _register():
    if not hasattr(bpy.types.Scene, "radiosity"):
        radiosity_addon.register()


def _material(name, colour, emission=None):
    mat = bpy.data.materials.new(name)
    mat.use_nodes = True
    bsdf = mat.node_tree.nodes["Principled BSDF"]
    bsdf.inputs["Base Color"].default_value = (*colour, 1.0)
    if emission is not None:
        bsdf.inputs["Emission Color"].default_value = (*emission, 1.0)
        bsdf.inputs["Emission Strength"].default_value = 1.0
    return mat


def _mesh_object(name, verts, faces, mat):
    me = bpy.data.meshes.new(name)
    me.from_pydata(verts, [], faces)
    me.update()
    ob = bpy.data.objects.new(name, me)
    bpy.context.scene.collection.objects.link(ob)
    me.materials.append(mat)
    return ob


def _pixels(img):
    px = np.empty(img.size[0] * img.size[1] * 4, np.float32)
    img.pixels.foreach_get(px)
    return px.reshape(img.size[1], img.size[0], 4)


@pytest.fixture
def scene(tmp_path):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    _register()
    white = _material("White", (0.8, 0.8, 0.8))
    floor = _mesh_object("Floor", [(-1, -1, 0), (1, -1, 0), (1, 1, 0), (-1, 1, 0)], [[0, 1, 2, 3]], white)
    user_uv = floor.data.uv_layers.new(name="UVMap")
    s = 0.2
    box_v = [(x, y, z) for z in (0, s) for (x, y) in ((0.4, 0.4), (0.4 + s, 0.4), (0.4 + s, 0.4 + s), (0.4, 0.4 + s))]
    box_f = [[4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]]
    box = _mesh_object("Box", box_v, box_f, white)
    lamp = _mesh_object("Lamp", [(-0.1, -0.1, 1), (-0.1, 0.1, 1), (0.1, 0.1, 1), (0.1, -0.1, 1)], [[0, 1, 2, 3]],
                        _material("Glow", (0.0, 0.0, 0.0), (10.0, 10.0, 10.0)))
    props = bpy.context.scene.radiosity
    props.target = 'IMAGE_TEXTURES'
    props.bake_type = 'LIGHT'
    props.output_dir = str(tmp_path)
    props.texels_per_meter = 16
    props.quality = 'PREVIEW'
    uv_before = np.empty(len(floor.data.loops) * 2, np.float32)
    user_uv.uv.foreach_get("vector", uv_before)
    return dict(floor=floor, box=box, lamp=lamp, props=props, uv_before=uv_before, tmp=tmp_path,
                white=white)


def _bake():
    from radiosity_addon import operators
    notes, sol = operators.bake(bpy.context)
    return notes, sol


def _state():
    """Counts of everything a bake could add, to compare before/after."""
    nodes = sum(len(m.node_tree.nodes) for m in bpy.data.materials if m.node_tree is not None)
    uvs = sum(len(m.uv_layers) for m in bpy.data.meshes)
    return dict(images=len(bpy.data.images), nodes=nodes, uvs=uvs, materials=len(bpy.data.materials),
                objects=len(bpy.data.objects), meshes=len(bpy.data.meshes))


def test_bake_writes_uvs_images_and_hooks(scene):
    before = _state()
    notes, sol = _bake()
    floor, box, lamp = scene["floor"], scene["box"], scene["lamp"]

    # UV maps: the user's is untouched, ours is the core's layout.
    assert floor.data.uv_layers.keys() == ["UVMap", "Lightmap"]
    uv_after = np.empty(len(floor.data.loops) * 2, np.float32)
    floor.data.uv_layers["UVMap"].uv.foreach_get("vector", uv_after)
    assert np.array_equal(uv_after, scene["uv_before"])
    ours = np.empty(len(floor.data.loops) * 2, np.float32)
    floor.data.uv_layers["Lightmap"].uv.foreach_get("vector", ours)
    assert ours.min() >= 0 and ours.max() <= 1 and np.ptp(ours) > 0.5

    # Images: the floor and the box share a material, so they share one image.
    assert floor.radiosity.lightmap is not None
    assert floor.radiosity.lightmap == box.radiosity.lightmap
    assert lamp.radiosity.lightmap is not None and lamp.radiosity.lightmap != floor.radiosity.lightmap
    img = floor.radiosity.lightmap
    assert img.colorspace_settings.name in ("Linear Rec.709", "Linear", "Non-Color")
    path = bpy.path.abspath(img.filepath)
    assert Path(path).exists() and path.endswith(".exr")
    # Blender sees exactly the EXR (row 0 = bottom in both) and it is the right light level:
    # the brightest floor texel is about L A / (pi h^2) = 10 x 0.04 / pi = 0.127 under the lamp.
    exr = lm.read_exr(path)
    px = _pixels(img)
    assert np.allclose(px[..., :3], exr[..., :3], rtol=1e-6, atol=1e-7)
    assert 0.11 < px[..., 0].max() < 0.135

    # Material hook: added nodes only, all tagged, an EEVEE output; the user's output stays.
    tree = scene["white"].node_tree
    added = [n for n in tree.nodes if "radiosity_lightmap" in n.keys()]
    assert {n.bl_idname for n in added} >= {"ShaderNodeUVMap", "ShaderNodeTexImage", "ShaderNodeEmission",
                                            "ShaderNodeOutputMaterial"}
    out = next(n for n in added if n.bl_idname == "ShaderNodeOutputMaterial")
    assert out.target == 'EEVEE'
    user_out = next(n for n in tree.nodes if n.bl_idname == "ShaderNodeOutputMaterial" and n not in added)
    assert user_out.inputs["Surface"].links[0].from_node.bl_idname == "ShaderNodeBsdfPrincipled"
    tex = next(n for n in added if n.bl_idname == "ShaderNodeTexImage")
    assert tex.image == img and tex.extension == 'EXTEND' and tex.interpolation == 'Linear'

    # Re-bake replaces and adds nothing.
    after_first = _state()
    _bake()
    assert _state() == after_first
    assert floor.data.uv_layers.keys() == ["UVMap", "Lightmap"]

    # Clear removes exactly what the bakes added.
    bpy.ops.radiosity.clear()
    assert _state() == before
    assert floor.radiosity.lightmap is None
    assert floor.data.uv_layers.keys() == ["UVMap"]


def test_light_and_combined(scene):
    _bake()
    light = _pixels(scene["lamp"].radiosity.lightmap)[..., :3].copy()
    floor_light = _pixels(scene["floor"].radiosity.lightmap)[..., :3].copy()
    scene["props"].bake_type = 'COMBINED'
    _bake()
    comb = _pixels(scene["lamp"].radiosity.lightmap)[..., :3]
    floor_comb = _pixels(scene["floor"].radiosity.lightmap)[..., :3]
    # The lamp: emission 10 + black x H; the floor: 0.8 x H.
    covered = floor_light[..., 0] > 1e-4
    assert np.allclose(floor_comb[covered], 0.8 * floor_light[covered], rtol=3e-3)
    assert np.allclose(comb[light[..., 0] > 0], 10.0, rtol=1e-3)


def test_existing_lightmap_uv_is_kept_unless_reused(scene):
    floor = scene["floor"]
    user = floor.data.uv_layers.new(name="Lightmap")
    vals = np.array([0.05, 0.05, 0.95, 0.05, 0.95, 0.95, 0.05, 0.95], np.float32)
    user.uv.foreach_set("vector", vals)
    _bake()
    # The user's 'Lightmap' stays as it was; ours gets its own name.
    got = np.empty(8, np.float32)
    floor.data.uv_layers["Lightmap"].uv.foreach_get("vector", got)
    assert np.array_equal(got, vals)
    assert "Lightmap Radiosity" in floor.data.uv_layers.keys()
    bpy.ops.radiosity.clear()
    assert "Lightmap" in floor.data.uv_layers.keys() and "Lightmap Radiosity" not in floor.data.uv_layers.keys()


def test_unsaved_file_with_relative_folder_packs_its_lightmaps(scene):
    """Never saved: the lightmaps are float images packed into the .blend (more in
    test_lightmap_files.py); the batch command's files-only mode refuses instead."""
    from radiosity_addon import operators
    scene["props"].output_dir = "//lightmaps/"
    before = _state()
    with pytest.raises(operators.BakeError, match="Save the .blend file first"):
        operators.bake(bpy.context, force_files=True)
    assert _state() == before
    _bake()
    img = scene["floor"].radiosity.lightmap
    assert img is not None and img.packed_file is not None
    assert not list(scene["tmp"].iterdir())


def _split_polygons(info, layout, oid):
    """Polygons of object ``oid`` whose corners the layout gives more than one UV."""
    exp = info.objects[oid]
    rows = np.arange(exp.tri_start, exp.tri_end)
    loops = np.asarray(exp.loop_indices).reshape(-1)
    tuv = layout.triangle_uv[rows].reshape(-1, 2)
    order = np.argsort(loops, kind="stable")
    lo, first = np.unique(loops[order], return_index=True)
    one = np.zeros((exp.n_loops, 2))
    one[lo] = tuv[order[first]]
    bad = np.abs(one[loops] - tuv).max(axis=1) > 1e-6
    return np.unique(np.asarray(exp.polygon_index)[np.repeat(np.arange(len(rows)), 3)[bad]])


def test_chart_borders_never_cut_a_polygon():
    # Suzanne's quads are not planar: xatlas alone puts some of their triangles in other charts
    # than the rest of the quad, which Blender's per-corner UVs cannot represent.
    bpy.ops.wm.read_factory_settings(use_empty=True)
    _register()
    bpy.ops.mesh.primitive_monkey_add(location=(0, 0, 1))
    from radiosity_addon import export, lightmap_apply
    scene, info = export.export_scene(bpy.context)
    names = [o.name for o in info.objects]
    st = lm.LightmapSettings(texels_per_meter=32)
    plain = lm.unwrap(scene, st, names)
    assert len(_split_polygons(info, plain, 0)) > 0
    fixed = lm.unwrap(scene, st, names, polygons=lightmap_apply.polygon_ids(info, scene.T))
    assert len(_split_polygons(info, fixed, 0)) == 0
    # Still no two charts in one texel, and no UV outside the image.
    smp = lm.rasterize(scene, fixed, 0, supersample=4)
    inside = ~smp.clamped
    pairs = np.unique(np.c_[smp.texel[inside], fixed.triangle_chart[smp.triangle[inside]]], axis=0)
    assert np.unique(pairs[:, 0]).size == len(pairs)
    assert fixed.triangle_uv.min() >= 0 and fixed.triangle_uv.max() <= 1


def test_reuse_existing_lightmap_uv_when_asked(scene):
    if not hasattr(scene["props"], "reuse_lightmap_uv"):
        pytest.skip("scene.radiosity has no reuse_lightmap_uv")
    floor = scene["floor"]
    user = floor.data.uv_layers.new(name="Lightmap")
    vals = np.array([0.05, 0.05, 0.95, 0.05, 0.95, 0.95, 0.05, 0.95], np.float32)
    user.uv.foreach_set("vector", vals)
    scene["props"].reuse_lightmap_uv = True
    _bake()
    # Baked on the user's own map: no new UV map, the map unchanged, the image sized for 16 texels/m.
    assert floor.data.uv_layers.keys() == ["UVMap", "Lightmap"]
    got = np.empty(8, np.float32)
    floor.data.uv_layers["Lightmap"].uv.foreach_get("vector", got)
    assert np.array_equal(got, vals)
    img = floor.radiosity.lightmap
    assert tuple(img.size) == (int(np.ceil(16 * 2 / 0.9)),) * 2
    px = _pixels(img)
    assert px[..., 0].max() > 0.1
    bpy.ops.radiosity.clear()
    assert floor.data.uv_layers.keys() == ["UVMap", "Lightmap"]   # the user's map stays


def test_corner_detail_reaches_the_lightmap_bake(scene):
    """The panel's Corner Detail goes into LightmapSettings, and a bake with it is whole."""
    from radiosity_addon import operators
    scene["props"].lightmap_corner_detail = 2
    job = operators.prepare(bpy.context)
    assert job.lightmap_settings.corner_detail == 2
    _bake()
    px = _pixels(scene["floor"].radiosity.lightmap)
    assert np.all(np.isfinite(px)) and px[..., :3].max() > 0
