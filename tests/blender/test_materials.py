"""Materials as Cycles sees them: linear texture means, per-texel textures, cut-outs, glass."""

from __future__ import annotations

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from test_export import export, make_mesh, new_scene, principled, QUAD  # noqa: E402

DARK, LIGHT = 0.15, 0.8        # the checker's two sRGB values


def srgb_to_linear(c):
    c = np.asarray(c, np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def checker_image(name="Checker8", size=64, cells=8, dark=DARK, light=LIGHT):
    """An 8-bit sRGB checker of ``cells`` x ``cells`` squares; returns (image, its byte values)."""
    img = bpy.data.images.new(name, size, size)            # byte buffer, colour space sRGB
    v = np.where(((np.indices((size, size)) // (size // cells)).sum(axis=0) % 2) == 0, dark, light)
    px = np.ones((size, size, 4), np.float32)
    px[:, :, :3] = v[:, :, None]
    img.pixels.foreach_set(px.ravel())
    stored = np.empty(size * size * 4, np.float32)
    img.pixels.foreach_get(stored)                          # what 8 bits kept of 0.15 / 0.8
    return img, stored.reshape(size, size, 4)


def textured_material(name, img, emission_strength=0.0):
    mat, bsdf = principled(name)
    nt = mat.node_tree
    tex = nt.nodes.new('ShaderNodeTexImage')
    tex.image = img
    nt.links.new(tex.outputs['Color'], bsdf.inputs['Base Color'])
    for key in ('Specular IOR Level', 'Roughness'):
        if key in bsdf.inputs:
            bsdf.inputs[key].default_value = 0.0 if key != 'Roughness' else 1.0
    return mat, bsdf, tex


def test_8bit_checker_mean_is_the_linear_mean_as_cycles_bakes_it(addon):
    """A 0.15 / 0.8 sRGB checker: the export's mean albedo is the mean of the linear pixels
    (0.311; the mean of the sRGB values converted is 0.19), and Cycles' Diffuse Color bake of
    the same plane averages to it too."""
    new_scene()
    img, stored = checker_image()
    mat, _, _ = textured_material("CheckerMat", img)
    ob = make_mesh("Plane", *QUAD, mat=mat)
    ob.data.uv_layers.new(name="UVMap")
    uv = np.array([(0, 0), (1, 0), (1, 1), (0, 1)], np.float32)
    ob.data.uv_layers["UVMap"].data.foreach_set("uv", uv.ravel())

    linear_mean = srgb_to_linear(stored[:, :, :3]).mean()
    wrong_mean = srgb_to_linear(stored[:, :, :3].mean())
    assert abs(linear_mean - 0.311) < 0.003 and abs(wrong_mean - 0.19) < 0.01   # the figures

    scene, info = export()
    # Each triangle's mean is a 256-point stratified estimate over it: within 1 % here.
    assert np.allclose(scene.reflectance, linear_mean, rtol=0.01), scene.reflectance[0]
    assert np.allclose(scene.reflectance.mean(), linear_mean, rtol=0.01)

    # Cycles' Diffuse bake with Color only: the albedo per texel, averaged.
    from bench.cycles_bake import bake_diffuse
    res = bake_diffuse([ob], uv_map="UVMap", resolution=32, samples=4, passes=(), with_color=True,
                       threads=2, filter_width=1.0)
    cycles_mean = res.images["Plane"][res.masks["Plane"]].mean()
    assert abs(cycles_mean - linear_mean) < 0.01 * linear_mean, (cycles_mean, linear_mean)


def uv_plane(name, mat, size=1.0):
    ob = make_mesh(name, [(0, 0, 0), (size, 0, 0), (size, size, 0), (0, size, 0)], [(0, 1, 2, 3)], mat=mat)
    ob.data.uv_layers.new(name="UVMap")
    uv = np.array([(0, 0), (1, 0), (1, 1), (0, 1)], np.float32)
    ob.data.uv_layers["UVMap"].data.foreach_set("uv", uv.ravel())
    return ob


def test_texture_through_mapping_and_mix_is_evaluated_per_point(addon):
    """Base Color = Mix(Multiply, 1, checker(Mapping x 2 of UV), RGB 0.5): per point the
    checker's linear value x 0.5, four cells per side; a Color Ramp in the path is reported by
    material and node name, and that material falls back to one value."""
    new_scene()
    img, stored = checker_image(size=8, cells=2)            # 2 x 2 cells, 4 pixels each
    mat, bsdf, tex = textured_material("Mapped", img)
    nt = mat.node_tree
    tex.interpolation = 'Closest'
    coord = nt.nodes.new('ShaderNodeTexCoord')
    mapping = nt.nodes.new('ShaderNodeMapping')
    mapping.inputs['Scale'].default_value = (2.0, 2.0, 1.0)
    nt.links.new(coord.outputs['UV'], mapping.inputs['Vector'])
    nt.links.new(mapping.outputs['Vector'], tex.inputs['Vector'])
    mix = nt.nodes.new('ShaderNodeMix')
    mix.data_type = 'RGBA'
    mix.blend_type = 'MULTIPLY'
    mix.inputs['Factor'].default_value = 1.0
    ins = {s.identifier: s for s in mix.inputs}
    ins['B_Color'].default_value = (0.5, 0.5, 0.5, 1.0)
    nt.links.new(tex.outputs['Color'], ins['A_Color'])
    nt.links.new(mix.outputs['Result'], bsdf.inputs['Base Color'])
    uv_plane("Floor", mat, size=2.0)

    ramped, rbsdf, rtex = textured_material("Ramped", img)
    ramp = ramped.node_tree.nodes.new('ShaderNodeValToRGB')
    ramp.name = "MyRamp"
    ramped.node_tree.links.new(rtex.outputs['Color'], ramp.inputs['Fac'])
    ramped.node_tree.links.new(ramp.outputs['Color'], rbsdf.inputs['Base Color'])
    uv_plane("Other", ramped).location.z = 1.0

    scene, info = export()
    rows = [o for o in info.objects if o.name == "Floor"][0]
    tri = np.arange(rows.tri_start, rows.tri_end)
    assert scene.textures is not None
    # Points of the first triangle (corners (0,0), (2,0), (2,2) in metres = UV (0,0), (1,0), (1,1)).
    uv = np.array([(0.1, 0.05), (0.35, 0.05), (0.6, 0.3), (0.9, 0.8)])
    bary = np.c_[1 - uv[:, 0], uv[:, 0] - uv[:, 1], uv[:, 1]]
    albedo, _ = scene.textures.surface(np.full(4, tri[0]), bary, scene.reflectance, scene.emission)
    lin = srgb_to_linear(stored[:, :, 0])
    # Mapping x 2: texture coordinate 2 uv, repeated; cell (i, j) of 4 px; Closest lookup.
    expect = [0.5 * lin[int((2 * v % 1) * 8), int((2 * u % 1) * 8)] for u, v in uv]
    assert np.allclose(albedo[:, 0], expect, atol=1e-6), (albedo[:, 0], expect)
    assert len(set(np.round(expect, 4))) == 2                  # the points see both colours
    # The solve's per-triangle value is the mean of the same evaluation: 0.5 x the linear mean.
    assert np.allclose(scene.reflectance[tri, 0], 0.5 * lin.mean(), atol=0.01)
    line = [n for n in info.notes if "Ramped" in n]
    assert len(line) == 1 and "MyRamp" in line[0] and "Color Ramp" in line[0], info.notes
    assert not any("Mapped" in n for n in info.notes), info.notes


def test_cut_out_and_glass_materials_let_rays_through(addon):
    """Principled Alpha from an image's alpha and a Glass BSDF export as see-through triangles
    (transmittance 1 - alpha; colour x (1 - Fresnel)); an opaque textured material does not."""
    new_scene()
    px = np.ones((2, 2, 4), np.float32)
    px[:, 0, 3] = 0.0                                        # left column transparent
    img = bpy.data.images.new("HalfAlpha", 2, 2, alpha=True)
    img.pixels.foreach_set(px.ravel())
    leaf, bsdf, tex = textured_material("Leaf", img)
    tex.interpolation = 'Closest'
    leaf.node_tree.links.new(tex.outputs['Alpha'], bsdf.inputs['Alpha'])
    uv_plane("Card", leaf)
    glass = bpy.data.materials.new("Glass")
    if bpy.app.version < (5, 0, 0):
        glass.use_nodes = True
    nt = glass.node_tree
    g = nt.nodes.new('ShaderNodeBsdfGlass')
    g.inputs['Color'].default_value = (0.9, 0.8, 0.7, 1.0)
    g.inputs['IOR'].default_value = 1.5
    nt.links.new(g.outputs['BSDF'], next(n for n in nt.nodes if n.type == 'OUTPUT_MATERIAL').inputs['Surface'])
    uv_plane("Pane", glass).location.z = 1.0
    opaque, _, _ = textured_material("Opaque", img)
    uv_plane("Wall", opaque).location.z = 2.0

    scene, info = export()
    see = scene.see_through
    by = {o.name: np.arange(o.tri_start, o.tri_end) for o in info.objects}
    assert see[by["Card"]].all() and see[by["Pane"]].all() and not see[by["Wall"]].any()
    # Triangle 0 of each quad covers UV (u >= v): points at u = 0.3 (alpha 0) and 0.8 (alpha 1).
    bary = np.array([[0.7, 0.2, 0.1], [0.2, 0.7, 0.1]])
    t = scene.textures.transmittance(np.full(2, by["Card"][0]), bary, np.ones(2))
    assert np.allclose(t, [[1, 1, 1], [0, 0, 0]]), t
    t = scene.textures.transmittance(np.full(2, by["Pane"][0]), bary, np.ones(2))
    assert np.allclose(t, np.array([0.9, 0.8, 0.7]) * 0.96), t


def test_cut_out_shadow_matches_cycles(addon):
    """A sun straight down on a floor under a 1 m leaf card whose left half is cut away: the
    floor's light under each half against a Cycles bake (transparent shadows), within 3 %
    (before cut-outs the whole card cast a solid shadow: 0 under the cut-away half)."""
    new_scene()
    px = np.ones((2, 2, 4), np.float32)
    px[:, 0, 3] = 0.0
    img = bpy.data.images.new("HalfAlpha", 2, 2, alpha=True)
    img.pixels.foreach_set(px.ravel())
    leaf, bsdf, tex = textured_material("Leaf", img)
    tex.interpolation = 'Closest'
    leaf.node_tree.links.new(tex.outputs['Alpha'], bsdf.inputs['Alpha'])
    bsdf.inputs['Base Color'].default_value = (0.0, 0.0, 0.0, 1.0)
    leaf.node_tree.links.remove(bsdf.inputs['Base Color'].links[0])
    card = uv_plane("Card", leaf)
    card.location = (-0.5, -0.5, 0.5)
    floor_mat, fb = principled("FloorMat", base=(0.5, 0.5, 0.5))       # (Cycles bakes no light on black)
    fb.inputs["Specular IOR Level"].default_value = 0.0
    floor = uv_plane("Floor", floor_mat, size=2.0)
    floor.location = (-1.0, -1.0, 0.0)
    sun = bpy.data.lights.new("Sun", 'SUN')
    sun.energy = 2.0
    sun.angle = 0.0
    sob = bpy.data.objects.new("Sun", sun)
    bpy.context.scene.collection.objects.link(sob)

    import core
    scene, info = export()
    sol = core.solve(scene, core.Settings.from_quality("PREVIEW"))
    # Texel centres of a 16 x 16 bake of the floor (2 m): rows / columns at (i + 0.5) / 8 m.
    c = (np.arange(16) + 0.5) / 8.0 - 1.0
    X, Y = np.meshgrid(c, c)
    pts = np.c_[X.ravel(), Y.ravel(), np.zeros(X.size)]
    ours = core.incoming_at(sol, pts, np.tile([0.0, 0.0, 1.0], (len(pts), 1)))[:, 0].reshape(16, 16)

    from bench.cycles_bake import bake_diffuse
    res = bake_diffuse([floor], uv_map="UVMap", resolution=16, samples=16, threads=2, filter_width=0.01)
    ref = res.images["Floor"][:, :, 0]
    cut = (X > -0.45) & (X < -0.05) & (np.abs(Y) < 0.45)     # under the cut-away half
    solid = (X > 0.05) & (X < 0.45) & (np.abs(Y) < 0.45)     # under the opaque half
    assert ref[cut].mean() > 0.5 and ref[solid].mean() < 0.01 * ref[cut].mean()
    assert abs(ours[cut].mean() / ref[cut].mean() - 1) < 0.03, (ours[cut].mean(), ref[cut].mean())
    assert ours[solid].max() < 1e-6


def test_tangent_normal_map_gives_shading_normals(addon):
    """A Normal Map node (tangent space) on Principled Normal: a plane whose UV u runs along +x,
    a map tilting every normal 30 degrees towards +u: shading normals tilt towards +x; a Bump node
    instead is reported by name."""
    new_scene()
    s30, c30 = np.sin(np.pi / 6), np.cos(np.pi / 6)
    img = bpy.data.images.new("Tilt", 4, 4, float_buffer=True)
    img.colorspace_settings.name = 'Non-Color'
    img.pixels.foreach_set(np.tile([0.5 + 0.5 * s30, 0.5, 0.5 + 0.5 * c30, 1.0], 16).astype(np.float32))
    mat, bsdf, tex = textured_material("Bumpy", img)
    nt = mat.node_tree
    nt.links.remove(bsdf.inputs['Base Color'].links[0])
    nmap = nt.nodes.new('ShaderNodeNormalMap')
    nt.links.new(tex.outputs['Color'], nmap.inputs['Color'])
    nt.links.new(nmap.outputs['Normal'], bsdf.inputs['Normal'])
    uv_plane("Plane", mat)
    other, obsdf = principled("Bumped")
    bump = other.node_tree.nodes.new('ShaderNodeBump')
    bump.name = "MyBump"
    other.node_tree.links.new(bump.outputs['Normal'], obsdf.inputs['Normal'])
    uv_plane("Other", other).location.z = 1.0

    scene, info = export()
    rows = [o for o in info.objects if o.name == "Plane"][0]
    tri = np.full(3, rows.tri_start)
    bary = np.array([[0.6, 0.2, 0.2], [0.2, 0.6, 0.2], [0.2, 0.2, 0.6]])
    n = scene.textures.shading_normals(tri, bary, scene.normals[tri])
    assert np.allclose(n, [s30, 0, c30], atol=1e-3), n
    assert any("Bumped" in line and "MyBump" in line and "not used" in line for line in info.notes), info.notes


def test_unfollowable_material_is_one_line_in_panel_report_and_batch_log(addon, tmp_path, capfd):
    """A material whose Base Color comes through a Color Ramp: one line naming it and the node
    in the Materials panel's list (Check Materials and after a bake) and in the batch log."""
    new_scene()
    img, _ = checker_image(size=8, cells=2)
    mat, bsdf, tex = textured_material("Ramped", img)
    ramp = mat.node_tree.nodes.new('ShaderNodeValToRGB')
    ramp.name = "MyRamp"
    mat.node_tree.links.new(tex.outputs['Color'], ramp.inputs['Fac'])
    mat.node_tree.links.new(ramp.outputs['Color'], bsdf.inputs['Base Color'])
    uv_plane("Floor", mat, size=2.0)
    lamp, _ = principled("Lamp", emission=(1, 1, 1), strength=5.0)
    uv_plane("Lamp", lamp).location.z = 1.0
    assert hasattr(bpy.types, "RADIOSITY_PT_bake_materials")

    from radiosity_addon import material_report
    assert bpy.ops.radiosity.check_materials() == {'FINISHED'}
    lines = material_report.material_lines(bpy.context.scene)
    assert len(lines) == 1 and "'Ramped'" in lines[0] and "MyRamp" in lines[0], lines

    src = tmp_path / "ramp.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(src))
    from radiosity_addon import cli
    code = cli.cli_command(["bake", str(src), "--output", str(tmp_path / "out.blend"), "--target", "VERTEX_COLORS",
                            "--quality", "PREVIEW"])
    assert code == 0
    log = [line for line in capfd.readouterr().err.splitlines() if "MyRamp" in line]
    assert len(log) == 1 and "Material 'Ramped'" in log[0], log
