"""Generate the sample scenes in sample_blends/ (the .blend files are committed beside this script).

Run from the repository root with either bpy venv; files written by Blender 4.5 open in 4.5 and
5.0 alike, so the committed files come from the 4.5 venv:

    .venv45/bin/python sample_blends/make_samples.py            # all scenes
    .venv45/bin/python sample_blends/make_samples.py cornell_box  # just some

Scenes (Blender axes: z up, metres, radiance in Emission Color x Strength units):
    cornell_box      McGuire's "CornellBox-Original" from core.samples.cornell_box(); each wall,
                     block and the light its own object and material; walls gridded so that
                     vertex colours have vertices to land on.
    sun_room         a room lit by a sun through a window in one wall, a dim blue world.
    computer_room    many small objects (desks, monitors as collection instances, keyboards,
                     chairs) under emissive ceiling panels, after Nishita & Nakamae 1985.
    museum           three connected rooms with pedestals and exhibits under skylight panels,
                     after Cohen's museum (1988).
    engine_room      a tangle of pipes and tanks (curved surfaces, many small elements), one pipe
                     as a bevelled curve and a text sign, after Wallace 1989.
    white_room       a closed room with reflectance 0.9 everywhere and one small emitter; one
                     block is mirrored (negative scale) to exercise normal handling.
    point_spot_room  a room lit only by a point light and a spot light.
"""

from __future__ import annotations

import math
import os
import sys

import numpy as np

import bpy
import bmesh

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))

from core import samples  # noqa: E402  (needs the repository root on sys.path)

GREY = (0.8, 0.8, 0.8)


# --- Building blocks ---------------------------------------------------------------------------

def new_file():
    """An empty file with one scene, a black world and Cycles as the engine."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.render.engine = 'CYCLES'
    world = bpy.data.worlds.new("World")
    scene.world = world
    set_world(world, (0.0, 0.0, 0.0), 1.0)
    return scene


def set_world(world, colour, strength):
    """A uniform background of ``colour`` x ``strength`` (radiance)."""
    world.color = colour
    if bpy.app.version < (5, 0, 0):
        world.use_nodes = True
    bg = next(n for n in world.node_tree.nodes if n.type == 'BACKGROUND')
    bg.inputs['Color'].default_value = (*colour, 1.0)
    bg.inputs['Strength'].default_value = strength


def material(name, base_color, emission=(0.0, 0.0, 0.0)):
    """A pure-diffuse Principled BSDF material; ``emission`` is radiance (colour x strength).

    Specular IOR Level is 0: radiosity models diffuse reflection only, and with Principled's
    default specular layer Cycles would put part of the light into a glossy lobe, so a Cycles
    reference of the samples would measure a different material (3-7 % on the Cornell walls).
    """
    mat = bpy.data.materials.get(name)
    if mat is not None:
        return mat
    mat = bpy.data.materials.new(name)
    if bpy.app.version < (5, 0, 0):
        mat.use_nodes = True
    mat.diffuse_color = (*base_color, 1.0)
    bsdf = next(n for n in mat.node_tree.nodes if n.type == 'BSDF_PRINCIPLED')
    bsdf.inputs['Base Color'].default_value = (*base_color, 1.0)
    if 'Specular IOR Level' in bsdf.inputs:
        bsdf.inputs['Specular IOR Level'].default_value = 0.0
    strength = float(max(emission))
    if strength > 0:
        bsdf.inputs['Emission Color'].default_value = (*(np.asarray(emission) / strength), 1.0)
        bsdf.inputs['Emission Strength'].default_value = strength
    return mat


def mesh_object(name, positions, faces, mat, uvs=None, collection=None):
    """A mesh object from (V, 3) ``positions`` and polygon ``faces``; ``uvs`` (V, 2) per vertex."""
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata([tuple(map(float, p)) for p in positions], [], [tuple(map(int, f)) for f in faces])
    if uvs is not None:
        layer = mesh.uv_layers.new(name="UVMap")
        loop_vert = np.zeros(len(mesh.loops), np.int32)
        mesh.loops.foreach_get("vertex_index", loop_vert)
        layer.data.foreach_set("uv", np.asarray(uvs, np.float32)[loop_vert].ravel())
    mesh.update()
    if mat is not None:
        mesh.materials.append(mat)
    ob = bpy.data.objects.new(name, mesh)
    (collection or bpy.context.scene.collection).objects.link(ob)
    return ob


def bmesh_object(name, build, mat, location=(0, 0, 0), rotation=(0, 0, 0), scale=(1, 1, 1),
                 collection=None):
    """A mesh object built by ``build(bm)`` (bmesh.ops primitives with UVs)."""
    mesh = bpy.data.meshes.new(name)
    bm = bmesh.new()
    build(bm)
    bm.to_mesh(mesh)
    bm.free()
    if mat is not None:
        mesh.materials.append(mat)
    ob = bpy.data.objects.new(name, mesh)
    ob.location, ob.rotation_euler, ob.scale = location, rotation, scale
    (collection or bpy.context.scene.collection).objects.link(ob)
    return ob


def grid_quads(quads, cell, holes=()):
    """Subdivide quads (Q, 4, 3) into a grid of cells about ``cell`` metres wide.

    Corners are counter-clockwise seen from the lit side; the grid keeps that winding. ``holes``
    lists (q, u0, u1, v0, v1): cells of quad q whose centre lies in that (u, v) box are left out.
    Returns positions (V, 3), faces (F, 4) and per-vertex UVs (V, 2) laid out as a strip, one
    0..1 square per quad scaled into [q/Q, (q+1)/Q] along u.
    """
    quads = np.asarray(quads, float)
    pos, faces, uvs = [], [], []
    offset = 0
    for q, (c0, c1, c2, c3) in enumerate(quads):
        nu = max(1, int(math.ceil(np.linalg.norm(c1 - c0) / cell - 1e-9)))
        nv = max(1, int(math.ceil(np.linalg.norm(c3 - c0) / cell - 1e-9)))
        u, v = np.meshgrid(np.linspace(0, 1, nu + 1), np.linspace(0, 1, nv + 1), indexing="ij")
        u, v = u.ravel()[:, None], v.ravel()[:, None]
        p = (1 - u) * (1 - v) * c0 + u * (1 - v) * c1 + u * v * c2 + (1 - u) * v * c3
        idx = np.arange((nu + 1) * (nv + 1)).reshape(nu + 1, nv + 1)
        for i in range(nu):
            for j in range(nv):
                uc, vc = (i + 0.5) / nu, (j + 0.5) / nv
                if any(h[0] == q and h[1] < uc < h[2] and h[3] < vc < h[4] for h in holes):
                    continue
                faces.append(offset + np.array([idx[i, j], idx[i + 1, j], idx[i + 1, j + 1], idx[i, j + 1]]))
        pos.append(p)
        uvs.append(np.concatenate([(q + u * 0.98 + 0.01) / len(quads), v * 0.98 + 0.01], axis=1))
        offset += len(p)
    # Drop vertices no face uses (window holes).
    pos, uvs, faces = np.concatenate(pos), np.concatenate(uvs), np.asarray(faces)
    used = np.unique(faces)
    remap = np.full(len(pos), -1)
    remap[used] = np.arange(len(used))
    return pos[used], remap[faces], uvs[used]


def quads_of(obj):
    """The quads of a core.samples object (triangle pairs (a, b, c) + (a, c, d))."""
    tris = np.asarray(obj["triangles"])
    n = len(tris) // 2
    return obj["positions"][np.column_stack([tris[:n], tris[n:, 2]])]


def room(prefix, lo, hi, mats, cell=0.5, holes=None, skip=()):
    """Floor, ceiling and four walls of a box room from ``lo`` to ``hi``, normals pointing in.

    ``mats`` maps 'floor'/'ceiling'/'walls' to materials; ``holes`` maps a wall name to hole boxes
    (u0, u1, v0, v1) in that wall's (u along the wall, v up) coordinates.
    """
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    surfaces = {
        "Floor": ([(x0, y0, z0), (x1, y0, z0), (x1, y1, z0), (x0, y1, z0)], 'floor'),
        "Ceiling": ([(x0, y0, z1), (x0, y1, z1), (x1, y1, z1), (x1, y0, z1)], 'ceiling'),
        "WallNorth": ([(x0, y1, z0), (x1, y1, z0), (x1, y1, z1), (x0, y1, z1)], 'walls'),
        "WallSouth": ([(x1, y0, z0), (x0, y0, z0), (x0, y0, z1), (x1, y0, z1)], 'walls'),
        "WallWest": ([(x0, y0, z0), (x0, y1, z0), (x0, y1, z1), (x0, y0, z1)], 'walls'),
        "WallEast": ([(x1, y1, z0), (x1, y0, z0), (x1, y0, z1), (x1, y1, z1)], 'walls'),
    }
    obs = {}
    for name, (corners, key) in surfaces.items():
        if name in skip:
            continue
        hole_list = [(0, *h) for h in (holes or {}).get(name, ())]
        p, f, uv = grid_quads([corners], cell, hole_list)
        obs[name] = mesh_object(f"{prefix}{name}", p, f, mats[key], uv)
    return obs


def box_object(name, centre, size, mat, angle_deg=0.0, cell=0.25, bottom=False, collection=None):
    """A gridded box standing on ``centre`` (its bottom face centre), turned about z."""
    obj = samples.box(centre, size, angle_deg, (0.5, 0.5, 0.5), bottom=bottom)
    p, f, uv = grid_quads(quads_of(obj), cell)
    return mesh_object(name, p, f, mat, uv, collection)


def cylinder(name, radius, depth, mat, segments=16, cell=0.5, **kw):
    """A capped cylinder along local z, cut into rings about ``cell`` metres apart so that its
    side faces are not long slivers (which would make many thin elements)."""
    rings = max(1, int(math.ceil(depth / cell)))

    def build(bm):
        a = 2.0 * math.pi * np.arange(segments) / segments
        verts = [[bm.verts.new((radius * math.cos(t), radius * math.sin(t), z)) for t in a]
                 for z in np.linspace(-0.5 * depth, 0.5 * depth, rings + 1)]
        for r in range(rings):
            for i in range(segments):
                j = (i + 1) % segments
                bm.faces.new((verts[r][i], verts[r][j], verts[r + 1][j], verts[r + 1][i]))
        bm.faces.new(list(reversed(verts[0])))
        bm.faces.new(verts[-1])
        uv = bm.loops.layers.uv.new("UVMap")
        for face in bm.faces:
            for loop in face.loops:
                co = loop.vert.co
                loop[uv].uv = (0.5 + 0.5 * math.atan2(co.y, co.x) / math.pi, 0.5 + co.z / max(depth, 1e-9))
    return bmesh_object(name, build, mat, **kw)


def sphere(name, radius, mat, segments=16, rings=8, **kw):
    def build(bm):
        bmesh.ops.create_uvsphere(bm, u_segments=segments, v_segments=rings, radius=radius, calc_uvs=True)
    return bmesh_object(name, build, mat, **kw)


def light(name, kind, location, energy, colour=(1, 1, 1), rotation=(0, 0, 0), **settings):
    data = bpy.data.lights.new(name, kind)
    data.energy = energy
    data.color = colour
    for key, value in settings.items():
        setattr(data, key, value)
    ob = bpy.data.objects.new(name, data)
    ob.location, ob.rotation_euler = location, rotation
    bpy.context.scene.collection.objects.link(ob)
    return ob


def camera(location, look_at, lens=35.0):
    from mathutils import Vector
    data = bpy.data.cameras.new("Camera")
    data.lens = lens
    ob = bpy.data.objects.new("Camera", data)
    ob.location = location
    direction = Vector(look_at) - Vector(location)
    ob.rotation_euler = direction.to_track_quat('-Z', 'Y').to_euler()
    bpy.context.scene.collection.objects.link(ob)
    bpy.context.scene.camera = ob
    return ob


def save(name):
    path = os.path.join(HERE, f"{name}.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path, compress=True, check_existing=False)
    print(f"wrote {path} ({os.path.getsize(path) / 1024:.0f} KB)", file=sys.stderr)


# --- The scenes --------------------------------------------------------------------------------

def cornell_box():
    """core.samples.cornell_box(): each object its own object and material, walls gridded."""
    new_file()
    for name, obj in samples.cornell_box().items():
        mat = material(name, tuple(obj["reflectance"]), tuple(obj["emission"]))
        cell = 10.0 if name == "Light" else 0.25
        p, f, uv = grid_quads(quads_of(obj), cell)
        mesh_object(name, p, f, mat, uv)
    camera((0.0, -3.9, 1.0), (0.0, 0.0, 1.0), lens=38.0)
    save("cornell_box")


def sun_room():
    scene = new_file()
    set_world(scene.world, (0.05, 0.08, 0.12), 1.0)
    walls = material("Plaster", (0.75, 0.73, 0.70))
    floor = material("Wood floor", (0.45, 0.32, 0.22))
    mats = {'floor': floor, 'ceiling': walls, 'walls': walls}
    # The window: a 1.6 x 1.2 m hole in the south wall (4 m wide, 2.8 m high).
    room("", (-2, -2, 0), (2, 2, 2.8), mats, cell=0.4,
         holes={"WallSouth": [(0.3, 0.7, 0.3, 0.75)]})
    box_object("Table", (0.4, 0.3, 0.0), (1.2, 0.8, 0.75), material("Table", (0.6, 0.45, 0.3)), 10.0)
    box_object("Cabinet", (-1.6, 1.4, 0.0), (0.6, 1.0, 1.6), material("Cabinet", (0.2, 0.35, 0.6)))
    # Sun from the south, 35 degrees above the horizon, shining in through the window.
    light("Sun", 'SUN', (0, -6, 5), 4.0, (1.0, 0.95, 0.85),
          rotation=(math.radians(55), 0, 0), angle=math.radians(0.53))
    camera((1.8, 1.8, 1.7), (-0.5, -1.0, 0.8), lens=20.0)
    save("sun_room")


def computer_room():
    new_file()
    mats = {'floor': material("Carpet", (0.3, 0.3, 0.35)), 'ceiling': material("Ceiling", (0.8, 0.8, 0.8)),
            'walls': material("Walls", (0.7, 0.68, 0.6))}
    room("", (-4, -3, 0), (4, 3, 2.7), mats, cell=1.0)
    panel = material("Light panel", (0.8, 0.8, 0.8), (6.0, 6.0, 5.6))
    for i, x in enumerate((-2.5, 0.0, 2.5)):
        for j, y in enumerate((-1.5, 1.5)):
            p, f, uv = grid_quads([[(x - 0.6, y - 0.3, 2.69), (x - 0.6, y + 0.3, 2.69),
                                    (x + 0.6, y + 0.3, 2.69), (x + 0.6, y - 0.3, 2.69)]], 10.0)
            mesh_object(f"Panel.{i}{j}", p, f, panel, uv)
    # One monitor as a collection (not in the scene) that the desks instance.
    monitor_coll = bpy.data.collections.new("Monitor")
    screen = material("Screen", (0.05, 0.05, 0.06))
    case = material("Monitor case", (0.75, 0.74, 0.7))
    box_object("MonitorCase", (0, 0.05, 0.0), (0.4, 0.35, 0.35), case, cell=0.2, bottom=True,
               collection=monitor_coll)
    box_object("MonitorScreen", (0, -0.13, 0.03), (0.34, 0.01, 0.28), screen, cell=0.4, bottom=True,
               collection=monitor_coll)
    desk = material("Desk", (0.55, 0.42, 0.3))
    keys = material("Keyboard", (0.15, 0.15, 0.15))
    chair = material("Chair", (0.2, 0.25, 0.5))
    for i, x in enumerate((-2.8, -1.0, 0.8, 2.6)):
        for j, y in enumerate((-1.6, 0.0, 1.6)):
            tag = f"{i}{j}"
            box_object(f"Desk.{tag}", (x, y, 0.0), (1.2, 0.7, 0.72), desk, cell=0.6)
            box_object(f"Keyboard.{tag}", (x, y - 0.15, 0.72), (0.45, 0.15, 0.03), keys, cell=0.5)
            box_object(f"Chair.{tag}", (x, y - 0.6, 0.0), (0.45, 0.45, 0.45), chair, cell=0.5)
            inst = bpy.data.objects.new(f"Monitor.{tag}", None)
            inst.instance_type = 'COLLECTION'
            inst.instance_collection = monitor_coll
            inst.location = (x, y + 0.1, 0.72)
            bpy.context.scene.collection.objects.link(inst)
    camera((3.8, -2.8, 2.2), (-1.0, 0.5, 0.6), lens=18.0)
    save("computer_room")


def museum():
    new_file()
    wall = material("Gallery wall", (0.78, 0.76, 0.72))
    mats = {'floor': material("Stone floor", (0.5, 0.48, 0.45)), 'ceiling': wall, 'walls': wall}
    # Three rooms of 4 x 4 x 3.5 m in a row along x, joined by 1.2 x 2.2 m doorways.
    door = (0.35, 0.65, 0.0, 0.63)
    holes = {0: {"WallEast": [door]}, 1: {"WallWest": [door], "WallEast": [door]}, 2: {"WallWest": [door]}}
    sky = material("Skylight", (0.8, 0.8, 0.8), (4.0, 4.2, 4.6))
    marble = material("Marble", (0.85, 0.84, 0.8))
    bronze = material("Bronze", (0.45, 0.3, 0.12))
    for r in range(3):
        x0 = -6.0 + 4.0 * r
        room(f"Room{r}.", (x0, -2, 0), (x0 + 4.0, 2, 3.5), mats, cell=0.8, holes=holes[r])
        cx = x0 + 2.0
        p, f, uv = grid_quads([[(cx - 0.8, -0.8, 3.49), (cx - 0.8, 0.8, 3.49),
                                (cx + 0.8, 0.8, 3.49), (cx + 0.8, -0.8, 3.49)]], 10.0)
        mesh_object(f"Skylight.{r}", p, f, sky, uv)
        for k, (dx, dy) in enumerate(((-1.0, -1.0), (1.0, 1.0))):
            box_object(f"Pedestal.{r}{k}", (cx + dx, dy, 0.0), (0.5, 0.5, 1.0), marble, cell=0.5)
            if (r + k) % 2:
                sphere(f"Exhibit.{r}{k}", 0.22, bronze, location=(cx + dx, dy, 1.22))
            else:
                cylinder(f"Exhibit.{r}{k}", 0.15, 0.5, bronze, location=(cx + dx, dy, 1.25))
    camera((5.6, -1.6, 1.7), (-5.0, 1.0, 1.2), lens=20.0)
    save("museum")


def engine_room():
    new_file()
    mats = {'floor': material("Steel floor", (0.35, 0.35, 0.33)), 'ceiling': material("Ceiling", (0.6, 0.6, 0.6)),
            'walls': material("Painted wall", (0.55, 0.6, 0.55))}
    room("", (-3, -3, 0), (3, 3, 3.2), mats, cell=1.0)
    pipe = material("Pipe", (0.7, 0.45, 0.2))
    tank = material("Tank", (0.6, 0.62, 0.65))
    lamp = material("Strip light", (0.8, 0.8, 0.8), (8.0, 7.6, 6.8))
    for k, x in enumerate((-1.5, 1.5)):
        p, f, uv = grid_quads([[(x - 0.1, -2.0, 3.19), (x - 0.1, 2.0, 3.19),
                                (x + 0.1, 2.0, 3.19), (x + 0.1, -2.0, 3.19)]], 10.0)
        mesh_object(f"StripLight.{k}", p, f, lamp, uv)
    for k, (x, y) in enumerate(((-1.8, 1.6), (0.2, 1.8), (1.9, -1.5))):
        cylinder(f"Tank.{k}", 0.55, 2.0, tank, segments=16, cell=1.0, location=(x, y, 1.0))
    rng = np.random.default_rng(1989)
    for k in range(10):
        axis = k % 3
        length = 5.6 if axis < 2 else 3.1
        pos = [rng.uniform(-2.4, 2.4), rng.uniform(-2.4, 2.4), rng.uniform(0.4, 2.8)]
        pos[axis] = 0.0 if axis < 2 else 1.58
        rot = [(0, math.pi / 2, 0), (math.pi / 2, 0, 0), (0, 0, 0)][axis]
        cylinder(f"Pipe.{k}", rng.uniform(0.05, 0.15), length, pipe, segments=8, cell=1.0,
                 location=tuple(pos), rotation=rot)
    # A pipe bend as a bevelled curve and a sign as text: both export through their evaluated mesh.
    curve = bpy.data.curves.new("PipeBend", 'CURVE')
    curve.dimensions = '3D'
    curve.bevel_depth = 0.08
    curve.bevel_resolution = 2
    curve.resolution_u = 4
    spline = curve.splines.new('BEZIER')
    spline.bezier_points.add(2)
    for bp, co in zip(spline.bezier_points, ((-2.9, -2.0, 2.5), (-1.0, -2.0, 2.5), (-1.0, -0.5, 0.8))):
        bp.co = co
        bp.handle_left_type = bp.handle_right_type = 'AUTO'
    curve.materials.append(pipe)
    ob = bpy.data.objects.new("PipeBend", curve)
    bpy.context.scene.collection.objects.link(ob)
    text = bpy.data.curves.new("Sign", 'FONT')
    text.body = "ENGINE"
    text.size = 0.4
    text.extrude = 0.02
    text.resolution_u = 1
    text.materials.append(material("Sign", (0.8, 0.1, 0.05)))
    ob = bpy.data.objects.new("Sign", text)
    ob.location, ob.rotation_euler = (-1.0, 2.95, 2.2), (math.pi / 2, 0, math.pi)
    bpy.context.scene.collection.objects.link(ob)
    light("WorkLamp", 'POINT', (0.5, -0.5, 2.4), 150.0, (1.0, 0.9, 0.75), shadow_soft_size=0.1)
    camera((2.8, -2.8, 2.0), (-1.0, 1.0, 1.0), lens=18.0)
    save("engine_room")


def white_room():
    new_file()
    white = material("White 0.9", (0.9, 0.9, 0.9))
    room("", (-1.5, -1.5, 0), (1.5, 1.5, 3.0), {'floor': white, 'ceiling': white, 'walls': white}, cell=0.5)
    p, f, uv = grid_quads([[(-0.25, -0.25, 2.99), (-0.25, 0.25, 2.99), (0.25, 0.25, 2.99), (0.25, -0.25, 2.99)]], 10.0)
    mesh_object("Emitter", p, f, material("Emitter", (0.9, 0.9, 0.9), (10.0, 10.0, 10.0)), uv)
    box_object("Block", (0.6, 0.4, 0.0), (0.6, 0.6, 0.9), white)
    mirrored = box_object("MirroredBlock", (0.0, 0.0, 0.0), (0.5, 0.8, 0.6), white, angle_deg=20.0)
    mirrored.location = (-0.6, -0.4, 0.0)
    mirrored.scale = (-1.0, 1.0, 1.0)  # negative scale: export must flip the winding
    camera((1.3, -1.4, 2.2), (-0.4, 0.3, 0.6), lens=16.0)
    save("white_room")


def point_spot_room():
    new_file()
    mats = {'floor': material("Floor", (0.6, 0.6, 0.6)), 'ceiling': material("Ceiling", (0.8, 0.8, 0.8)),
            'walls': material("Walls", (0.7, 0.7, 0.7))}
    room("", (-2.5, -2, 0), (2.5, 2, 2.6), mats, cell=0.4)
    box_object("Crate", (-1.0, 0.5, 0.0), (0.7, 0.7, 0.7), material("Crate", (0.6, 0.4, 0.2)), 25.0)
    sphere("Ball", 0.35, material("Ball", (0.2, 0.5, 0.8)), location=(1.0, -0.3, 0.35))
    light("Point", 'POINT', (-1.2, -0.8, 2.0), 200.0, (1.0, 0.85, 0.7), shadow_soft_size=0.05)
    light("Spot", 'SPOT', (1.8, -1.6, 2.4), 400.0, (0.8, 0.9, 1.0),
          rotation=(math.radians(40), 0, math.radians(35)), spot_size=math.radians(50),
          spot_blend=0.2, shadow_soft_size=0.05)
    camera((2.3, 1.8, 1.8), (-0.5, -0.5, 0.6), lens=18.0)
    save("point_spot_room")


SCENES = {f.__name__: f for f in (cornell_box, sun_room, computer_room, museum, engine_room,
                                  white_room, point_spot_room)}


def main(argv):
    names = argv or list(SCENES)
    unknown = [n for n in names if n not in SCENES]
    if unknown:
        print(f"unknown scene(s) {unknown}; choose from {sorted(SCENES)}", file=sys.stderr)
        return 2
    for name in names:
        SCENES[name]()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
