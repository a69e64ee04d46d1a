"""A furnished office of N x N desk clusters, for scale benchmarks (bench/bench_scale.py).

Run from the repository root with either bpy venv:

    .venv/bin/python sample_blends/make_office.py --n 2 --out sample_blends/office_2x2.blend
    .venv/bin/python sample_blends/make_office.py --n 8 --plant-triangles 15000 --out build/office_1m.blend
    .venv/bin/python sample_blends/make_office.py --n 1 --out /tmp/o.blend --render /tmp/o.png

Or from Python (bpy imported): ``build_office(n, path=None, plant_triangles=1280, ...)``.

The room (Blender axes: z up, metres): a floor, a ceiling and four walls, each a closed box 0.1 m
thick (not a plane); the south wall (y < 0) has one window (a hole through the wall) per cluster
column, a sun shines in through them from the south-south-east, 35 degrees up, and the world is a
blue sky colour. Each desk cluster (3 x 3 m) is five objects, each with its own mesh (no linked
duplicates):
    Desk.i.j     a top, four legs and a modesty panel (boxes)
    Chair.i.j    seat, back and legs, bevelled (a Bevel modifier applied into the mesh)
    Monitor.i.j  screen, neck and foot
    Plant.i.j    a tapered pot with soil and curved leaf blades, at least ``plant_triangles``
                 triangles in all (at least 1,000)
    Panel.i.j    an emissive ceiling panel (a quad) 2 cm under the ceiling, over the desk
Materials are pure diffuse (Specular IOR Level 0, make_samples.material), so Cycles comparisons
measure the same material. Everything random (chair turns, leaf shapes) comes from ``seed``: the
same arguments give the same file.

Triangle counts (plant_triangles=1280): N=1 1,966, 2: 7,528, 4: 29,704, 8: 118,264; N=8 with
plant_triangles=15000 is about 1M (the ~1M-triangle case of the scale bench: denser plants, not
more clusters, so the object count stays that of N=8).
"""

from __future__ import annotations

import argparse
import math
import os
import sys

import numpy as np

import bpy
import bmesh
from mathutils import Matrix

HERE = os.path.dirname(os.path.abspath(__file__))
if HERE not in sys.path:
    sys.path.insert(0, HERE)

from make_samples import camera, light, material, new_file, set_world  # noqa: E402

#: Cluster pitch (m), room height (m), wall/floor/ceiling thickness (m), margin round the clusters.
PITCH, HEIGHT, THICK, MARGIN = 3.0, 2.8, 0.1, 0.5
#: Window size and sill height (m), one per cluster column in the south wall.
WINDOW_W, WINDOW_H, SILL = 1.6, 1.4, 0.9
#: Gap between the emissive panels and the ceiling (m).
PANEL_GAP = 0.02
#: Triangles of a pot (sides, bottom, soil) at 16 segments; the rest of a plant is leaves.
POT_SEGMENTS = 16
LEAF_SEGMENTS, LEAF_ACROSS = 8, 2          # quads along and across a leaf blade


# --- Geometry helpers ------------------------------------------------------------------------

def _object(name, bm, mat, collection=None):
    """A mesh object of its own mesh from ``bm`` (freed), with ``mat``."""
    mesh = bpy.data.meshes.new(name)
    bm.to_mesh(mesh)
    bm.free()
    mesh.materials.append(mat)
    ob = bpy.data.objects.new(name, mesh)
    (collection or bpy.context.scene.collection).objects.link(ob)
    return ob


def _add_box(bm, lo, hi):
    """Add a closed axis-aligned box from ``lo`` to ``hi`` (m) to ``bm``, normals out."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    centre, size = (lo + hi) / 2, hi - lo
    m = Matrix.Translation(centre.tolist()) @ Matrix.Diagonal((*size.tolist(), 1.0))
    bmesh.ops.create_cube(bm, size=1.0, matrix=m)


def _holed_slab(bm, origin, u_axis, v_axis, w_axis, u_breaks, v_breaks, holes):
    """Add a closed slab with rectangular holes to ``bm``.

    The slab spans ``u_breaks[0]..u_breaks[-1]`` along ``u_axis`` and ``v_breaks[0]..[-1]``
    along ``v_axis`` (unit vectors), and 0..|w_axis| along ``w_axis`` (its thickness vector),
    from ``origin`` (m). The breaks cut it into a grid of cells; ``holes`` is a set of (i, j)
    cells left out. Faces: both sides of every filled cell and a side face wherever a filled cell
    meets an empty one or the outline, so the solid is closed with no T-junctions.
    """
    ub, vb = np.asarray(u_breaks, float), np.asarray(v_breaks, float)
    nu, nv = len(ub) - 1, len(vb) - 1
    o, u, v, w = (np.asarray(a, float) for a in (origin, u_axis, v_axis, w_axis))
    filled = np.ones((nu + 2, nv + 2), bool)            # padded by an empty ring
    filled[[0, -1], :] = filled[:, [0, -1]] = False
    for i, j in holes:
        filled[i + 1, j + 1] = False
    verts = {}

    def vert(i, j, k):
        key = (i, j, k)
        if key not in verts:
            verts[key] = bm.verts.new((o + ub[i] * u + vb[j] * v + k * w).tolist())
        return verts[key]

    faces = []
    for i in range(nu):
        for j in range(nv):
            if not filled[i + 1, j + 1]:
                continue
            for k in (0, 1):
                faces.append(bm.faces.new([vert(i, j, k), vert(i + 1, j, k), vert(i + 1, j + 1, k), vert(i, j + 1, k)]))
    # Side faces along grid lines where filled meets empty.
    for i in range(nu + 1):
        for j in range(nv):
            if filled[i, j + 1] != filled[i + 1, j + 1]:
                faces.append(bm.faces.new([vert(i, j, 0), vert(i, j + 1, 0), vert(i, j + 1, 1), vert(i, j, 1)]))
    for j in range(nv + 1):
        for i in range(nu):
            if filled[i + 1, j] != filled[i + 1, j + 1]:
                faces.append(bm.faces.new([vert(i, j, 0), vert(i + 1, j, 0), vert(i + 1, j, 1), vert(i, j, 1)]))
    bmesh.ops.recalc_face_normals(bm, faces=faces)


def _apply_modifiers(ob):
    """Replace ``ob``'s mesh with its evaluated mesh (modifiers applied) and drop the modifiers."""
    depsgraph = bpy.context.evaluated_depsgraph_get()
    old = ob.data
    ob.data = bpy.data.meshes.new_from_object(ob.evaluated_get(depsgraph))
    ob.data.name = old.name
    ob.modifiers.clear()
    bpy.data.meshes.remove(old)


def _turned(ob, centre, angle):
    ob.location = centre
    ob.rotation_euler = (0.0, 0.0, angle)
    return ob


# --- Furniture ---------------------------------------------------------------------------------

def desk(name, centre, angle, mat):
    """A 1.4 x 0.7 m desk, 0.74 m high: top, four legs, a modesty panel at the back."""
    bm = bmesh.new()
    w, d, h, t, leg = 1.4, 0.7, 0.74, 0.04, 0.05
    _add_box(bm, (-w / 2, -d / 2, h - t), (w / 2, d / 2, h))
    for sx in (-1, 1):
        for sy in (-1, 1):
            x, y = sx * (w / 2 - leg), sy * (d / 2 - leg)
            _add_box(bm, (x - leg / 2, y - leg / 2, 0.0), (x + leg / 2, y + leg / 2, h - t))
    _add_box(bm, (-w / 2 + leg, d / 2 - leg / 2 - 0.02, 0.25), (w / 2 - leg, d / 2 - leg / 2, h - t))
    return _turned(_object(name, bm, mat), centre, angle)


def chair(name, centre, angle, mat, segments=3):
    """A chair (seat 0.46 m square at 0.45 m, a back, four legs). Seat and back are bevelled:
    a Bevel modifier (1.5 cm, ``segments``) applied into the mesh; the legs are plain boxes."""
    bm = bmesh.new()
    s, z, t, leg = 0.46, 0.45, 0.06, 0.04
    _add_box(bm, (-s / 2, -s / 2, z - t), (s / 2, s / 2, z))
    _add_box(bm, (-s / 2, -s / 2 - 0.05, z), (s / 2, -s / 2, z + 0.45))       # the back, behind the seat
    ob = _turned(_object(name, bm, mat), centre, angle)
    mod = ob.modifiers.new("Bevel", 'BEVEL')
    mod.width, mod.segments, mod.limit_method = 0.015, segments, 'NONE'
    _apply_modifiers(ob)
    # The legs, added to the bevelled mesh.
    bm = bmesh.new()
    bm.from_mesh(ob.data)
    for sx in (-1, 1):
        for sy in (-1, 1):
            x, y = sx * (s / 2 - leg), sy * (s / 2 - leg)
            _add_box(bm, (x - leg / 2, y - leg / 2, 0.0), (x + leg / 2, y + leg / 2, z - t))
    bm.to_mesh(ob.data)
    bm.free()
    return ob


def monitor(name, centre, angle, mat):
    """A monitor on the desk (0.74 m): a 0.55 x 0.34 m screen, a neck and a foot."""
    bm = bmesh.new()
    top = 0.74
    _add_box(bm, (-0.11, -0.08, top), (0.11, 0.08, top + 0.012))
    _add_box(bm, (-0.02, -0.02, top + 0.012), (0.02, 0.02, top + 0.14))
    _add_box(bm, (-0.275, -0.045, top + 0.10), (0.275, -0.02, top + 0.44))
    return _turned(_object(name, bm, mat), centre, angle)


def plant(name, centre, rng, pot_mat, leaf_mat, triangles=1280):
    """A potted plant of at least ``triangles`` triangles (at least 1,000): a tapered pot with a
    soil disc and curved leaf blades (LEAF_SEGMENTS x LEAF_ACROSS quads each) fanning out of it.
    ``rng`` (numpy Generator) shapes the leaves. Two materials: pot (slot 0), leaves (slot 1)."""
    triangles = max(1000, int(triangles))
    bm = bmesh.new()
    r_top, r_bottom, depth = 0.14, 0.10, 0.30
    bmesh.ops.create_cone(bm, cap_ends=True, cap_tris=False, segments=POT_SEGMENTS, radius1=r_bottom,
                          radius2=r_top, depth=depth, matrix=Matrix.Translation((0, 0, depth / 2)))
    # Soil: a disc 3 cm under the rim (the cone's own top cap is the rim's lid).
    soil = bmesh.ops.create_circle(bm, cap_ends=True, cap_tris=False, segments=POT_SEGMENTS,
                                   radius=r_top - 0.012, matrix=Matrix.Translation((0, 0, depth - 0.03)))
    # The cone's top cap would hide the soil: delete it (the pot is open at the top).
    top_faces = [f for f in bm.faces if len(f.verts) == POT_SEGMENTS and f.calc_center_median().z > depth - 1e-6]
    bmesh.ops.delete(bm, geom=top_faces, context='FACES_ONLY')
    bm.faces.ensure_lookup_table()
    pot_tris = sum(len(f.verts) - 2 for f in bm.faces)
    per_leaf = 2 * LEAF_SEGMENTS * LEAF_ACROSS
    n_leaves = max(1, math.ceil((triangles - pot_tris) / per_leaf))
    leaf_faces = []
    for k in range(n_leaves):
        # Each blade: a rising, arching centre line from near the pot's centre, tapered width.
        azimuth = 2 * math.pi * (k * 0.618034 % 1.0) + rng.uniform(-0.2, 0.2)
        length = rng.uniform(0.35, 0.65)
        rise = rng.uniform(0.8, 1.3)                  # initial steepness
        width = rng.uniform(0.035, 0.06)
        base = np.array([0.03 * math.cos(azimuth), 0.03 * math.sin(azimuth), depth - 0.03])
        out = np.array([math.cos(azimuth), math.sin(azimuth), 0.0])
        side = np.array([-math.sin(azimuth), math.cos(azimuth), 0.0])
        rows = []
        for a in range(LEAF_SEGMENTS + 1):
            s = a / LEAF_SEGMENTS
            centre_pt = base + out * length * s + np.array([0, 0, length * (rise * s - 0.9 * s * s)])
            half = width * math.sin(math.pi * min(1.0, 0.15 + 0.85 * s)) + 0.004
            cup = 0.3 * half                             # blades cupped a little along their midrib
            row = []
            for b in range(LEAF_ACROSS + 1):
                c = 2.0 * b / LEAF_ACROSS - 1.0
                p = centre_pt + side * half * c + np.array([0, 0, cup * c * c])
                row.append(bm.verts.new(p.tolist()))
            rows.append(row)
        for a in range(LEAF_SEGMENTS):
            for b in range(LEAF_ACROSS):
                f = bm.faces.new([rows[a][b], rows[a][b + 1], rows[a + 1][b + 1], rows[a + 1][b]])
                f.material_index = 1
                leaf_faces.append(f)
    mesh = bpy.data.meshes.new(name)
    bm.to_mesh(mesh)
    bm.free()
    mesh.materials.append(pot_mat)
    mesh.materials.append(leaf_mat)
    ob = bpy.data.objects.new(name, mesh)
    bpy.context.scene.collection.objects.link(ob)
    ob.location = centre
    return ob


def panel(name, centre, mat, size=(1.2, 0.6)):
    """An emissive quad ``PANEL_GAP`` under the ceiling, facing down (emits both sides in Cycles)."""
    bm = bmesh.new()
    w, d = size
    z = HEIGHT - PANEL_GAP
    vs = [bm.verts.new((x, y, z)) for x, y in ((-w / 2, -d / 2), (-w / 2, d / 2), (w / 2, d / 2), (w / 2, -d / 2))]
    bm.faces.new(vs)                                   # clockwise seen from above: normal down
    ob = _object(name, bm, mat)
    ob.location = (centre[0], centre[1], 0.0)
    return ob


# --- The office --------------------------------------------------------------------------------

def _room(n, mats):
    """Floor, ceiling and four walls as closed 0.1 m boxes round a (3n + 1) m square room; the
    south wall has a window per cluster column. Returns the objects."""
    W = D = PITCH * n + 2 * MARGIN
    T = THICK
    obs = []
    for name, lo, hi, key in (("Floor", (-T, -T, -T), (W + T, D + T, 0.0), 'floor'),
                              ("Ceiling", (-T, -T, HEIGHT), (W + T, D + T, HEIGHT + T), 'ceiling'),
                              ("WallNorth", (-T, D, 0.0), (W + T, D + T, HEIGHT), 'walls'),
                              ("WallWest", (-T, 0.0, 0.0), (0.0, D, HEIGHT), 'walls'),
                              ("WallEast", (W, 0.0, 0.0), (W + T, D, HEIGHT), 'walls')):
        bm = bmesh.new()
        _add_box(bm, lo, hi)
        obs.append(_object(name, bm, mats[key]))
    # The south wall: x from -T to W + T, z from 0 to HEIGHT, y from -T to 0, windows cut out.
    centres = [MARGIN + PITCH * (i + 0.5) for i in range(n)]
    ub = [-T]
    for c in centres:
        ub += [c - WINDOW_W / 2, c + WINDOW_W / 2]
    ub.append(W + T)
    vb = [0.0, SILL, SILL + WINDOW_H, HEIGHT]
    holes = {(2 * i + 1, 1) for i in range(n)}
    bm = bmesh.new()
    _holed_slab(bm, (0.0, -T, 0.0), (1, 0, 0), (0, 0, 1), (0, T, 0), ub, vb, holes)
    obs.append(_object("WallSouth", bm, mats['walls']))
    return obs


def build_office(n, path=None, plant_triangles=1280, seed=0, chair_segments=3, sun_strength=4.0,
                 sky=(0.12, 0.18, 0.30), panel_radiance=(6.0, 6.0, 5.6)):
    """Build an office of ``n`` x ``n`` desk clusters in a new (emptied) file; save it to ``path``
    if given (compressed). Returns dict(triangles=int, objects=int, meshes=int, path=path).

    plant_triangles : triangles per plant (>= 1000; 1280 typical, 15000 for the ~1M case at n=8).
    seed : seeds chair turns and leaf shapes. chair_segments : the chairs' bevel segments.
    sun_strength : W/m^2 (Blender's sun Strength). sky : world colour (radiance).
    panel_radiance : the ceiling panels' emission (colour x strength).
    """
    if n < 1:
        raise ValueError(f"n: expected at least 1 desk cluster per side, got {n}")
    rng = np.random.default_rng(seed)
    scene = new_file()
    set_world(scene.world, sky, 1.0)
    mats = {'floor': material("Carpet", (0.32, 0.30, 0.28)), 'ceiling': material("Ceiling", (0.80, 0.80, 0.78)),
            'walls': material("Plaster", (0.72, 0.70, 0.66))}
    _room(n, mats)
    desk_mat = material("Desk", (0.55, 0.42, 0.30))
    chair_mat = material("Chair fabric", (0.18, 0.22, 0.45))
    monitor_mat = material("Monitor", (0.06, 0.06, 0.07))
    pot_mat = material("Pot", (0.55, 0.28, 0.18))
    leaf_mat = material("Leaves", (0.10, 0.35, 0.08))
    panel_mat = material("Light panel", (0.8, 0.8, 0.8), panel_radiance)
    for i in range(n):
        for j in range(n):
            tag = f"{i}.{j}"
            cx, cy = MARGIN + PITCH * (i + 0.5), MARGIN + PITCH * (j + 0.5)
            desk(f"Desk.{tag}", (cx, cy, 0.0), 0.0, desk_mat)
            chair(f"Chair.{tag}", (cx + rng.uniform(-0.2, 0.2), cy - 0.65, 0.0), rng.uniform(-0.4, 0.4),
                  chair_mat, chair_segments)
            monitor(f"Monitor.{tag}", (cx + rng.uniform(-0.15, 0.15), cy + 0.12, 0.0), 0.0, monitor_mat)
            plant(f"Plant.{tag}", (cx + 1.0, cy + 0.55, 0.0), rng, pot_mat, leaf_mat, plant_triangles)
            panel(f"Panel.{tag}", (cx, cy), panel_mat)
    # A sun from the south-south-east, 35 degrees above the horizon, in through the windows.
    light("Sun", 'SUN', (0.0, -5.0, 6.0), sun_strength, (1.0, 0.95, 0.85),
          rotation=(math.radians(55), 0.0, math.radians(20)), angle=math.radians(0.53))
    W = PITCH * n + 2 * MARGIN
    camera((W - 0.3, W - 0.3, 2.2), (W * 0.35, W * 0.3, 0.6), lens=16.0)
    meshes = [ob.data for ob in scene.objects if ob.type == 'MESH']
    for m in meshes:
        m.calc_loop_triangles()
    info = dict(triangles=sum(len(m.loop_triangles) for m in meshes), objects=len(meshes),
                meshes=len({m.name for m in meshes}), path=path)
    if path:
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        bpy.ops.wm.save_as_mainfile(filepath=os.path.abspath(path), compress=True, check_existing=False)
    return info


def render(png, samples=32, resolution=(640, 400)):
    """Render the current file's camera with Cycles (CPU, denoising off) to ``png``."""
    scene = bpy.context.scene
    scene.render.engine = 'CYCLES'
    scene.cycles.samples = samples
    scene.cycles.use_denoising = False
    scene.render.resolution_x, scene.render.resolution_y = resolution
    scene.render.resolution_percentage = 100
    scene.render.image_settings.file_format = 'PNG'
    scene.render.filepath = os.path.abspath(png)
    bpy.ops.render.render(write_still=True)


def main(argv):
    parser = argparse.ArgumentParser(description="Generate a furnished office of N x N desk clusters.")
    parser.add_argument("--n", type=int, default=2, help="desk clusters per side (1, 2, 4, 8 ...)")
    parser.add_argument("--out", required=True, help="the .blend to write")
    parser.add_argument("--plant-triangles", type=int, default=1280, help="triangles per plant (>= 1000)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--render", metavar="PNG", help="also render the camera view with Cycles")
    args = parser.parse_args(argv)
    info = build_office(args.n, args.out, plant_triangles=args.plant_triangles, seed=args.seed)
    print(f"wrote {args.out}: {info['triangles']:,} triangles, {info['objects']} objects "
          f"({os.path.getsize(args.out) / 1024:.0f} KB)", file=sys.stderr)
    if args.render:
        render(args.render)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
