"""Issue 17's test scene: materials as Cycles sees them, measured against Cycles (bpy module).

A 4 x 4 x 2.5 m room lit by a sun (15 degree disk, 35 degrees up, from the south) through two
openings in its south wall: an open one and one glazed with a 6 mm pane (Glass BSDF, tint
0.9/0.95/0.9, IOR 1.5). Inside:
  * Floor: an 8-bit sRGB checker (0.15 / 0.8, 1 m cells) on its UV map.
  * Plant: a pot and three crossed leaf cards whose Principled Alpha is an image's alpha
    (leaf-shaped blobs, about half the card), standing in the open window's sun.
  * EastWall: brick colour texture + a brick normal map (Normal Map node on Principled Normal),
    under a point light that grazes it.
  * Screen: an emissive image (colour bars, strength 2) on the west wall.
Every Principled BSDF has Specular IOR Level 0 (pure diffuse, as the sample scenes).

Run: ``.venv/bin/python tools/material_room.py [--quality MEDIUM] [--tpm 8] [--spp 2048]
[--save out.blend] [--no-cycles]``. It exports the scene, unwraps it once (core.lightmap, one
atlas per object), writes that layout as the UV map "MatLightmap", bakes ours (COMBINED, textures
per texel) and Cycles' (Diffuse Direct + Indirect + Color, plus an Emit bake for the screen,
64 bounces, clamping, adaptive sampling and Filter Glossy off, 2 threads) on it and prints:
  * per-object COMBINED texel error (bench.metrics: relative RMSE over the object's texels) and
    mean ratio, median and area-weighted;
  * the plant's shadow on the floor: mean over the floor texels whose ray to the sun meets a
    leaf card (cut-outs or not), ours / Cycles;
  * the sun patch behind the glazed window: mean over the floor texels whose ray to the sun
    passes the pane, ours / Cycles; and the same for the open window's patch.
The figures are Cycles' own noise plus ours; the reference's noise is estimated from a second
Cycles bake with another seed (``--spp`` each).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

UV_NAME = "MatLightmap"
SUN_ELEVATION = math.radians(35.0)
SUN_AZIMUTH = math.radians(10.0)           # from the south (-y), towards +x
SUN_ANGLE = math.radians(15.0)
SUN_STRENGTH = 3.0
OPEN_WINDOW = (0.4, 1.6, 0.8, 1.8)         # x0, x1, z0, z1 in the south wall (y = 0)
GLAZED_WINDOW = (2.4, 3.6, 0.8, 1.8)
PANE = 0.006


def sun_direction():
    """Where the sunlight travels (unit): into the room (+y) and down."""
    ce, se = math.cos(SUN_ELEVATION), math.sin(SUN_ELEVATION)
    return np.array([-math.sin(SUN_AZIMUTH) * ce, math.cos(SUN_AZIMUTH) * ce, -se])


def _srgb_to_linear(c):
    c = np.asarray(c, np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


# --------------------------------------------------------------------------------- the scene

def _mesh(name, verts, faces, mat=None, uvs=None):
    import bpy
    me = bpy.data.meshes.new(name)
    me.from_pydata([tuple(map(float, v)) for v in verts], [], faces)
    me.update()
    if uvs is not None:
        layer = me.uv_layers.new(name="UVMap")
        loops = np.concatenate([np.asarray(f) for f in faces])
        layer.data.foreach_set("uv", np.asarray(uvs, np.float32)[loops].ravel())
    if mat is not None:
        me.materials.append(mat)
    ob = bpy.data.objects.new(name, me)
    bpy.context.scene.collection.objects.link(ob)
    return ob


def _quads_mesh(name, quads, mat=None, uv_box=None):
    """One object of quads (each 4 corners); UVs = the corners' (a, b) coordinates scaled to
    uv_box (axis indices, lo, hi) when given."""
    verts, faces = [], []
    for q in quads:
        faces.append(tuple(range(len(verts), len(verts) + 4)))
        verts.extend(q)
    uvs = None
    if uv_box is not None:
        (ia, ib), lo, hi = uv_box
        v = np.asarray(verts, float)
        uvs = np.c_[(v[:, ia] - lo[0]) / (hi[0] - lo[0]), (v[:, ib] - lo[1]) / (hi[1] - lo[1])]
    return _mesh(name, verts, faces, mat, uvs)


def _principled(name, base=(0.8, 0.8, 0.8)):
    import bpy
    mat = bpy.data.materials.new(name)
    if bpy.app.version < (5, 0, 0):
        mat.use_nodes = True
    bsdf = next(n for n in mat.node_tree.nodes if n.type == 'BSDF_PRINCIPLED')
    bsdf.inputs['Base Color'].default_value = (*base, 1.0)
    bsdf.inputs['Specular IOR Level'].default_value = 0.0
    bsdf.inputs['Roughness'].default_value = 1.0
    return mat, bsdf


def _image(name, rgba, colorspace="sRGB"):
    """An 8-bit image from (H, W, 4) values in [0, 1] (row 0 at the bottom)."""
    import bpy
    h, w = rgba.shape[:2]
    img = bpy.data.images.new(name, w, h, alpha=True)
    img.colorspace_settings.name = colorspace
    img.pixels.foreach_set(np.ascontiguousarray(rgba, np.float32).ravel())
    img.pack()
    return img


def _tex_node(mat, img, interpolation='Linear'):
    node = mat.node_tree.nodes.new('ShaderNodeTexImage')
    node.image = img
    node.interpolation = interpolation
    return node


def _wall_with_openings(x0, x1, z0, z1, openings):
    """Quads of the south wall plane y = 0 (normal +y, into the room) around window openings."""
    quads = []
    xs = sorted({x0, x1, *[o[0] for o in openings], *[o[1] for o in openings]})
    zs = sorted({z0, z1, *[o[2] for o in openings], *[o[3] for o in openings]})
    for a, b in zip(xs[:-1], xs[1:]):
        for c, d in zip(zs[:-1], zs[1:]):
            inside = any(o[0] <= a and b <= o[1] and o[2] <= c and d <= o[3] for o in openings)
            if not inside:
                quads.append([(a, 0, c), (a, 0, d), (b, 0, d), (b, 0, c)])   # faces +y
    return quads


def build_scene():
    """Make the scene in the current (emptied) file; returns {role: object name}."""
    import bpy
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    W, D, Hh = 4.0, 4.0, 2.5

    # Floor: 0.15 / 0.8 sRGB checker, 1 m cells over its 4 m (UV 0..1 = 4 x 4 cells).
    n = 256
    cell = (np.indices((n, n)) // (n // 4)).sum(axis=0) % 2
    px = np.ones((n, n, 4))
    px[:, :, :3] = np.where(cell[:, :, None] == 0, 0.15, 0.8)
    floor_img = _image("FloorChecker", px)
    mat, bsdf = _principled("FloorMat")
    mat.node_tree.links.new(_tex_node(mat, floor_img).outputs['Color'], bsdf.inputs['Base Color'])
    _quads_mesh("Floor", [[(0, 0, 0), (W, 0, 0), (W, D, 0), (0, D, 0)]], mat, ((0, 1), (0, 0), (W, D)))

    white, _ = _principled("WhiteMat", (0.7, 0.7, 0.7))
    _quads_mesh("Ceiling", [[(0, 0, Hh), (0, D, Hh), (W, D, Hh), (W, 0, Hh)]], white)
    _quads_mesh("NorthWall", [[(0, D, 0), (0, D, Hh), (W, D, Hh), (W, D, 0)]][::1], white)
    _quads_mesh("SouthWall", _wall_with_openings(0, W, 0, Hh, [OPEN_WINDOW, GLAZED_WINDOW]), white)
    grey, _ = _principled("WestMat", (0.5, 0.55, 0.6))
    _quads_mesh("WestWall", [[(0, 0, 0), (0, 0, Hh), (0, D, Hh), (0, D, 0)][::-1]], grey)

    # East wall: brick colour + brick normal map (bricks 0.5 x 0.25 m of the 4 x 2.5 m wall).
    bw, bh = 512, 320
    y, x = np.mgrid[0:bh, 0:bw]
    row = y // 32
    xx = (x + (row % 2) * 32) % 64
    yy = y % 32
    mortar = (xx < 4) | (yy < 4)
    brick = np.ones((bh, bw, 4))
    brick[:, :, :3] = np.where(mortar[:, :, None], [0.75, 0.75, 0.72], [0.55, 0.25, 0.18])
    brick_img = _image("BrickColour", brick)
    # Tangent-space normals: bevelled brick edges tilt towards the mortar over 6 pixels.
    def bevel(lo, hi):
        # Towards -1 within 6 px of the low edge, +1 within 6 px of the high edge, else 0.
        return -np.clip(1 - lo / 6.0, 0, 1) + np.clip(1 - hi / 6.0, 0, 1)
    tx_ = np.where(mortar, 0.0, 0.6 * bevel(xx - 4.0, 63.0 - xx))
    ty_ = np.where(mortar, 0.0, 0.6 * bevel(yy - 4.0, 31.0 - yy))
    nz = np.sqrt(np.maximum(1 - tx_ ** 2 - ty_ ** 2, 0.0))
    nrm = np.ones((bh, bw, 4))
    nrm[:, :, 0], nrm[:, :, 1], nrm[:, :, 2] = 0.5 + 0.5 * tx_, 0.5 + 0.5 * ty_, 0.5 + 0.5 * nz
    normal_img = _image("BrickNormal", nrm, "Non-Color")
    mat, bsdf = _principled("BrickMat")
    nt = mat.node_tree
    nt.links.new(_tex_node(mat, brick_img).outputs['Color'], bsdf.inputs['Base Color'])
    nmap = nt.nodes.new('ShaderNodeNormalMap')
    nmap.uv_map = "UVMap"
    nt.links.new(_tex_node(mat, normal_img).outputs['Color'], nmap.inputs['Color'])
    nt.links.new(nmap.outputs['Normal'], bsdf.inputs['Normal'])
    _quads_mesh("EastWall", [[(W, 0, 0), (W, 0, Hh), (W, D, Hh), (W, D, 0)]][::1], mat,
                ((1, 2), (0, 0), (D, Hh)))

    # Screen: emissive colour bars on the west wall, 1.2 x 0.7 m.
    bars = np.ones((64, 128, 4))
    cols = np.array([[1, 1, 1], [1, 1, 0], [0, 1, 1], [0, 1, 0], [1, 0, 1], [1, 0, 0], [0, 0, 1], [0.1, 0.1, 0.1]])
    bars[:, :, :3] = cols[(np.arange(128) // 16)][None, :, :] * 0.9
    screen_img = _image("ScreenBars", bars)
    mat = bpy.data.materials.new("ScreenMat")
    if bpy.app.version < (5, 0, 0):
        mat.use_nodes = True
    nt = mat.node_tree
    for node in list(nt.nodes):
        if node.type == 'BSDF_PRINCIPLED':
            nt.nodes.remove(node)
    emit = nt.nodes.new('ShaderNodeEmission')
    emit.inputs['Strength'].default_value = 2.0
    nt.links.new(_tex_node(mat, screen_img).outputs['Color'], emit.inputs['Color'])
    out = next(nd for nd in nt.nodes if nd.type == 'OUTPUT_MATERIAL')
    nt.links.new(emit.outputs['Emission'], out.inputs['Surface'])
    # On a 4 cm dark body 1 cm off the wall (an emitter 1 cm from a wall would light it through
    # the gap, a different hard case: README's "emitter 1 cm under a ceiling").
    _quads_mesh("Screen", [[(0.051, 2.6, 1.0), (0.051, 2.6, 1.7), (0.051, 1.4, 1.7), (0.051, 1.4, 1.0)]], mat,
                ((1, 2), (2.6, 1.0), (1.4, 1.7)))
    # The body is open at the front, where the screen closes it (no gap behind the screen).
    body, _ = _principled("BodyMat", (0.05, 0.05, 0.05))
    x0, x1, y0, y1, z0, z1 = 0.011, 0.051, 1.4, 2.6, 1.0, 1.7
    _quads_mesh("ScreenBody", [
        [(x0, y0, z0), (x0, y0, z1), (x0, y1, z1), (x0, y1, z0)],          # back (faces -x, the wall)
        [(x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1)],          # top
        [(x0, y0, z0), (x0, y1, z0), (x1, y1, z0), (x1, y0, z0)],          # bottom
        [(x0, y0, z0), (x1, y0, z0), (x1, y0, z1), (x0, y0, z1)],          # sides
        [(x0, y1, z0), (x0, y1, z1), (x1, y1, z1), (x1, y1, z0)]], body)

    # Glazed window: a 6 mm pane of Glass BSDF filling the second opening.
    glass = bpy.data.materials.new("GlassMat")
    if bpy.app.version < (5, 0, 0):
        glass.use_nodes = True
    nt = glass.node_tree
    for node in list(nt.nodes):
        if node.type == 'BSDF_PRINCIPLED':
            nt.nodes.remove(node)
    g = nt.nodes.new('ShaderNodeBsdfGlass')
    g.inputs['Color'].default_value = (0.9, 0.95, 0.9, 1.0)
    g.inputs['Roughness'].default_value = 0.0
    g.inputs['IOR'].default_value = 1.5
    out = next(nd for nd in nt.nodes if nd.type == 'OUTPUT_MATERIAL')
    nt.links.new(g.outputs['BSDF'], out.inputs['Surface'])
    x0, x1, z0, z1 = GLAZED_WINDOW
    bpy.ops.mesh.primitive_cube_add(size=1.0, location=((x0 + x1) / 2, -PANE / 2 - 0.002, (z0 + z1) / 2))
    pane = bpy.context.active_object
    pane.name = "Pane"
    pane.scale = (x1 - x0, PANE, z1 - z0)
    bpy.ops.object.transform_apply(scale=True)
    pane.data.materials.append(glass)

    # Plant: a pot and three crossed leaf cards with an alpha texture, in the open window's sun.
    pot, _ = _principled("PotMat", (0.45, 0.3, 0.2))
    px0, py0 = 1.0, 1.3
    bpy.ops.mesh.primitive_cube_add(size=1.0, location=(px0, py0, 0.15))
    pot_ob = bpy.context.active_object
    pot_ob.name = "Pot"
    pot_ob.scale = (0.3, 0.3, 0.3)
    bpy.ops.object.transform_apply(scale=True)
    pot_ob.data.materials.append(pot)
    s = 128
    yy, xx = (np.mgrid[0:s, 0:s] + 0.5) / s
    rng = np.random.default_rng(3)
    alpha = np.zeros((s, s))
    for cx, cy, r in zip(rng.uniform(0.15, 0.85, 9), rng.uniform(0.15, 0.85, 9), rng.uniform(0.08, 0.16, 9)):
        alpha = np.maximum(alpha, (((xx - cx) / r) ** 2 + ((yy - cy) / (0.6 * r)) ** 2 < 1).astype(float))
    leaf = np.ones((s, s, 4))
    leaf[:, :, :3] = [0.15, 0.5, 0.1]
    leaf[:, :, 3] = alpha
    leaf_img = _image("LeafAlpha", leaf)
    mat, bsdf = _principled("LeafMat", (0.15, 0.5, 0.1))
    node = _tex_node(mat, leaf_img)
    mat.node_tree.links.new(node.outputs['Color'], bsdf.inputs['Base Color'])
    mat.node_tree.links.new(node.outputs['Alpha'], bsdf.inputs['Alpha'])
    cards = []
    for k in range(3):
        a = math.pi * k / 3
        c, sn = math.cos(a) * 0.4, math.sin(a) * 0.4
        cards.append([(px0 - c, py0 - sn, 0.35), (px0 + c, py0 + sn, 0.35),
                      (px0 + c, py0 + sn, 1.15), (px0 - c, py0 - sn, 1.15)])
    verts, faces = [], []
    for q in cards:
        faces.append(tuple(range(len(verts), len(verts) + 4)))
        verts.extend(q)
    uvs = np.tile(np.array([(0, 0), (1, 0), (1, 1), (0, 1)], float), (3, 1))
    _mesh("Plant", verts, faces, mat, uvs)

    # Lights: the sun and a point light grazing the brick wall; a dark world.
    sun = bpy.data.lights.new("Sun", 'SUN')
    sun.energy = SUN_STRENGTH
    sun.angle = SUN_ANGLE
    sun_ob = bpy.data.objects.new("Sun", sun)
    scene.collection.objects.link(sun_ob)
    d = sun_direction()
    import mathutils
    sun_ob.rotation_euler = mathutils.Vector((0, 0, -1)).rotation_difference(mathutils.Vector(d)).to_euler()
    lamp = bpy.data.lights.new("Grazer", 'POINT')
    lamp.energy = 150.0
    lamp.shadow_soft_size = 0.05
    lamp_ob = bpy.data.objects.new("Grazer", lamp)
    lamp_ob.location = (3.75, 2.0, 2.3)
    scene.collection.objects.link(lamp_ob)
    if scene.world is None:
        scene.world = bpy.data.worlds.new("World")
    world = scene.world
    if bpy.app.version < (5, 0, 0):
        world.use_nodes = True
    bg = next((nd for nd in world.node_tree.nodes if nd.type == 'BACKGROUND'), None)
    if bg is not None:
        bg.inputs['Color'].default_value = (0.0, 0.0, 0.0, 1.0)
    return dict(floor="Floor", plant="Plant", pane="Pane", brick="EastWall", screen="Screen")


# --------------------------------------------------------------------------------- measuring

def prepare(tpm):
    """Export, unwrap (one atlas per object) and write the layout as UV map ``UV_NAME``."""
    import bpy
    from core import lightmap as lm
    from radiosity_addon import export
    scene, info = export.export_scene(bpy.context)
    names = [o.name for o in info.objects]
    settings = lm.LightmapSettings(texels_per_meter=tpm, shared_atlas=False, bake_type="COMBINED")
    layout = lm.unwrap(scene, settings, names=names)
    objects, resolution, areas = {}, {}, {}
    for oid, o in enumerate(info.objects):
        if not o.writable or o.is_light or oid not in layout.object_atlas:
            continue
        mesh = bpy.data.objects[o.name].data
        uv = np.zeros((len(mesh.loops), 2))
        rows = np.arange(o.tri_start, o.tri_end)
        loops = np.asarray(o.loop_indices).reshape(-1)
        corner_uv = layout.triangle_uv[rows].reshape(-1, 2)
        uv[loops] = corner_uv
        if np.abs(uv[loops] - corner_uv).max() > 1e-6:
            continue
        layer = mesh.uv_layers.get(UV_NAME) or mesh.uv_layers.new(name=UV_NAME)
        layer.uv.foreach_set("vector", uv.astype(np.float32).reshape(-1))
        atlas = layout.atlases[layout.object_atlas[oid]]
        objects[oid] = o.name
        resolution[o.name] = (atlas.width, atlas.height)
        areas[o.name] = float(scene.areas[(scene.object_id == oid) & scene.valid].sum())
    # Render UV stays the material's own map.
    for ob in bpy.data.objects:
        if ob.type == 'MESH' and "UVMap" in ob.data.uv_layers:
            ob.data.uv_layers["UVMap"].active_render = True
    return scene, info, settings, layout, objects, resolution, areas


def ours(scene, settings, layout, objects, quality, textures=True, normal_maps=True, sol=None):
    """Our COMBINED bake: ({name: image}, {name: mask}, timings, solution); ``sol`` reuses a solve."""
    import dataclasses

    import core
    from core import lightmap as lm
    t0 = time.perf_counter()
    sol = sol or core.solve(scene, core.Settings.from_quality(quality, diagonal=scene.diagonal))
    t1 = time.perf_counter()
    res = lm.bake_lightmaps(sol, scene, dataclasses.replace(settings, textures=textures, normal_maps=normal_maps),
                            layout=layout)
    t2 = time.perf_counter()
    images, masks = {}, {}
    for oid, name in objects.items():
        m = res.lightmaps[layout.object_atlas[oid]]
        images[name] = m.image
        masks[name] = np.isin(m.kind, (lm.KIND_COVERED, lm.KIND_TOUCHED))
    return images, masks, dict(solve=t1 - t0, lightmaps=t2 - t1, elements=sol.stats.n_elements), sol


def cycles(objects, resolution, spp, seed):
    """Cycles' COMBINED: Diffuse (Direct + Indirect + Color) + Emit, per object."""
    import bpy
    from bench.cycles_bake import bake_diffuse, configure_cycles
    names = list(objects.values())
    # Filter Glossy (on by default) roughens the pane for paths after a diffuse bounce, which is
    # all the light through it: 0.47 instead of 0.81 of the sun through this pane. Off for a
    # reference, as clamping is.
    bpy.context.scene.cycles.blur_glossy = 0.0
    res = bake_diffuse(names, uv_map=UV_NAME, resolution=resolution, samples=spp, seed=seed, with_color=True,
                       max_bounces=64, diffuse_bounces=64, threads=2, filter_width=1.0)
    images, masks, seconds = dict(res.images), dict(res.masks), res.seconds
    # Emission: one Emit bake of the emitting objects (cheap: no light transport).
    emitters = [n for n in names if n == "Screen"]
    for name in emitters:
        ob = bpy.data.objects[name]
        W, H = resolution[name]
        img = bpy.data.images.new(f"__emit_{name}", W, H, alpha=True, float_buffer=True)
        mat = ob.material_slots[0].material
        node = mat.node_tree.nodes.new("ShaderNodeTexImage")
        node.image = img
        mat.node_tree.nodes.active = node
        configure_cycles(bpy.context.scene, samples=16, threads=2, filter_width=1.0)
        for other in bpy.context.view_layer.objects:
            other.select_set(False)
        ob.select_set(True)
        bpy.context.view_layer.objects.active = ob
        ob.data.uv_layers.active = ob.data.uv_layers[UV_NAME]
        bpy.ops.object.bake(type="EMIT", margin=0, use_clear=True, target="IMAGE_TEXTURES", uv_layer=UV_NAME)
        px = np.empty(W * H * 4, np.float32)
        img.pixels.foreach_get(px)
        images[name] = images[name] + px.reshape(H, W, 4)[:, :, :3] * masks[name][:, :, None]
        mat.node_tree.nodes.remove(node)
        bpy.data.images.remove(img)
    return images, masks, seconds


def sun_regions(scene, info, layout, objects, tpm):
    """Floor texel masks: (leaf shadow, glazed patch, open patch), by rays from texel centres
    towards the sun against the plant's cards / the pane / the open window's rectangle."""
    from core import lightmap as lm
    from core.raycast import RayCaster
    oid = next(k for k, n in objects.items() if n == "Floor")
    smp = lm.rasterize(scene, layout, layout.object_atlas[oid], 1, 0.5, True)
    H, W = smp.height, smp.width
    to_sun = -sun_direction()

    def hit_rows(name):
        rows = np.concatenate([np.arange(o.tri_start, o.tri_end) for o in info.objects if o.name == name])
        caster = RayCaster(scene.corners[rows])
        hit, _ = caster.intersect(smp.position + 1e-4 * smp.normal, np.tile(to_sun, (len(smp.position), 1)))
        m = np.zeros(H * W, bool)
        m[smp.texel[hit >= 0]] = True
        return m

    leaf = hit_rows("Plant")
    pane = hit_rows("Pane")
    # Through the open window: the ray reaches y = 0 inside the opening's rectangle.
    p = smp.position
    t = -p[:, 1] / to_sun[1]
    q = p + t[:, None] * to_sun
    x0, x1, z0, z1 = OPEN_WINDOW
    inside = (q[:, 0] > x0 + 0.1) & (q[:, 0] < x1 - 0.1) & (q[:, 2] > z0 + 0.1) & (q[:, 2] < z1 - 0.1)
    open_patch = np.zeros(H * W, bool)
    open_patch[smp.texel[inside]] = True
    # The pane's patch away from its outline (the penumbra of a 15 degree sun is wide).
    gx0, gx1, gz0, gz1 = GLAZED_WINDOW
    inner = (q[:, 0] > gx0 + 0.15) & (q[:, 0] < gx1 - 0.15) & (q[:, 2] > gz0 + 0.15) & (q[:, 2] < gz1 - 0.15)
    glazed = np.zeros(H * W, bool)
    glazed[smp.texel[inner]] = True
    return (leaf & open_patch).reshape(H, W), (glazed & pane).reshape(H, W), (open_patch & ~leaf).reshape(H, W)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quality", default="MEDIUM")
    ap.add_argument("--tpm", type=float, default=8.0)
    ap.add_argument("--spp", type=int, default=2048)
    ap.add_argument("--save", default=None)
    ap.add_argument("--no-cycles", action="store_true")
    ap.add_argument("--cache", default=str(ROOT / "bench" / "cache"))
    args = ap.parse_args(argv)

    import bpy
    import radiosity_addon
    if not hasattr(bpy.types.Scene, "radiosity"):
        radiosity_addon.register()
    from bench.metrics import object_errors

    build_scene()
    if args.save:
        bpy.ops.wm.save_as_mainfile(filepath=str(Path(args.save).resolve()))
    scene, info, settings, layout, objects, resolution, areas = prepare(args.tpm)
    print("export notes:")
    for n in info.notes:
        print("  ", n)
    print(f"{scene.T} triangles, objects {list(objects.values())}, "
          f"{sum(w * h for w, h in resolution.values())} texels at {args.tpm:g} texels/m")
    img, msk, t, sol = ours(scene, settings, layout, objects, args.quality)
    print(f"ours {args.quality}: solve {t['solve']:.1f} s, lightmaps {t['lightmaps']:.1f} s, {t['elements']} elements")
    flat, _, _, _ = ours(scene, settings, layout, objects, args.quality, textures=False, sol=sol)
    unmapped, _, _, _ = ours(scene, settings, layout, objects, args.quality, normal_maps=False, sol=sol)
    if args.no_cycles:
        return 0
    cache = Path(args.cache)
    cache.mkdir(parents=True, exist_ok=True)
    key = f"material_room_tpm{args.tpm:g}_spp{args.spp}_{bpy.app.version_string.replace(' ', '')}"
    path = cache / f"cycles_{key}.npz"
    refs = []
    if path.exists():
        d = np.load(path)
        names = [str(n) for n in d["names"]]
        for s in (1, 2):
            refs.append(({n: d[f"s{s}_img_{i}"] for i, n in enumerate(names)},
                         {n: d[f"s{s}_mask_{i}"] for i, n in enumerate(names)}))
        print(f"Cycles {args.spp} spp x 2 seeds: cached {path.name}")
    else:
        arrays = {}
        for s in (1, 2):
            ri, rm, sec = cycles(objects, resolution, args.spp, s)
            print(f"Cycles {args.spp} spp seed {s}: {sec:.1f} s")
            refs.append((ri, rm))
            for i, n in enumerate(objects.values()):
                arrays[f"s{s}_img_{i}"] = ri[n]
                arrays[f"s{s}_mask_{i}"] = rm[n]
        np.savez_compressed(path, names=np.array(list(objects.values())), **arrays)
    ref = {n: 0.5 * (refs[0][0][n] + refs[1][0][n]) for n in objects.values()}
    masks = {n: refs[0][1][n] & refs[1][1][n] & msk[n] for n in objects.values()}
    rep = object_errors(img, ref, masks, areas)
    rep_flat = object_errors(flat, ref, masks, areas)
    rep_unmapped = object_errors(unmapped, ref, masks, areas)
    noise = object_errors({n: refs[0][0][n] for n in ref}, {n: refs[1][0][n] for n in ref}, masks, areas)
    print(f"\nCOMBINED per-object texel error against Cycles ({args.spp} spp x 2), {args.quality}, {args.tpm:g} texels/m:")
    print("  (flat: textures as each triangle's mean colour; no nmap: normal maps not used)")
    print(f"  {'object':<10} {'ours':>7} {'ratio':>6}   {'flat':>7} {'ratio':>6}   {'no nmap':>7}   {'Cycles noise':>12}")
    for n in ref:
        print(f"  {n:<10} {100 * rep.per_object[n]:6.2f}% {rep.mean_ratio[n]:6.3f}   "
              f"{100 * rep_flat.per_object[n]:6.2f}% {rep_flat.mean_ratio[n]:6.3f}   "
              f"{100 * rep_unmapped.per_object[n]:6.2f}%   {100 * noise.per_object[n] / 2:11.2f}%")
    print(f"  median {100 * rep.median:.2f}% (textures as triangle means: {100 * rep_flat.median:.2f}%), "
          f"area-weighted {100 * rep.area_weighted:.2f}% ({100 * rep_flat.area_weighted:.2f}%)")
    leaf, glazed, open_patch = sun_regions(scene, info, layout, objects, args.tpm)
    f_ours, f_ref = img["Floor"], ref["Floor"]
    fm = masks["Floor"]
    for label, region in (("plant's shadow on the floor", leaf), ("sun patch behind the glazed window", glazed),
                          ("sun patch of the open window", open_patch)):
        r = region & fm
        a, b = f_ours[r].mean(), f_ref[r].mean()
        half = 0.5 * np.abs(refs[0][0]["Floor"][r] - refs[1][0]["Floor"][r]).mean() / np.sqrt(r.sum())
        print(f"  {label}: {r.sum()} texels, ours {a:.4f}, Cycles {b:.4f} (+-{half:.4f}): ratio {a / b:.3f}")
    # The floor's error away from the checker's cell edges (texels whose centre is more than a
    # texel from an edge): the lighting alone, without the two bakers' different texel sampling
    # of an edge that crosses a texel.
    from bench.metrics import relative_rmse
    from core import lightmap as lm
    oid = next(k for k, n in objects.items() if n == "Floor")
    smp = lm.rasterize(scene, layout, layout.object_atlas[oid], 1, 0.5, True)
    d = np.minimum(np.abs(smp.position[:, 0] - np.round(smp.position[:, 0])),
                   np.abs(smp.position[:, 1] - np.round(smp.position[:, 1])))
    away = np.zeros(smp.height * smp.width, bool)
    away[smp.texel[d > 1.0 / args.tpm]] = True
    away = away.reshape(smp.height, smp.width) & fm
    print(f"  floor away from cell edges ({away.sum()} of {fm.sum()} texels): ours {100 * relative_rmse(f_ours, f_ref, away):.2f}%, "
          f"Cycles noise {100 * relative_rmse(refs[0][0]['Floor'], refs[1][0]['Floor'], away) / 2:.2f}%")
    rest = [n for n in ref if n not in ("Floor", "EastWall", "Plant", "Screen") and np.isfinite(rep.per_object[n])]
    tex = [n for n in ("Floor", "EastWall", "Plant", "Screen") if n in rep.per_object]
    print(f"  textured objects ({', '.join(tex)}): median {100 * np.median([rep.per_object[n] for n in tex]):.2f}%")
    print(f"  untextured objects ({', '.join(rest)}): median {100 * np.median([rep.per_object[n] for n in rest]):.2f}%")
    return 0


if __name__ == "__main__":
    sys.exit(main())
