"""Bake the Cycles references of the "proximity" hard cases (issue 6) (bpy module).

Three surfaces that nearly touch, each a scene built here in bpy and baked by Cycles DIFFUSE with
Direct + Indirect (no Color: the LIGHT value H = irradiance / pi), clamping off, adaptive sampling
off, denoising off, 64 bounces, CPU. Every material is a Diffuse BSDF of reflectance
``REFLECTANCE`` (pure diffuse: the same material our core models); the world is black.

``wedge``  two 1 x 1 m zero-thickness walls meeting along the y axis at a 1-degree opening angle
           (the floor wall at z = 0, x in [0, 1]; the lid rising 1 degree from the shared edge at
           x = 0, so the opening at x = 1 is 17.5 mm high), lit by a sun 0.5 degrees above the
           horizon shining into the opening along -x. The sun lights both inner faces directly at
           the same grazing cosine sin(0.5 deg) (it passes under the lid everywhere), and near the
           edge the two faces see almost only each other: there H tends to direct / (1 - rho),
           2.5 x direct. Baked: the inner face of both walls, 32 x 32 texels of 31 mm each.
``cube``   a closed 5 cm cube (with its bottom) resting on a 4 x 4 m floor inside an open box
           (walls 1.5 m high), a 0.4 m square area light 0.6 m above the floor, off to the side
           so that the cube casts a short soft shadow. The floor is two coplanar objects that share
           their corners: a 0.4 x 0.4 m tile around the cube (baked, 64 x 64 texels of 6.25 mm,
           the cube's outline on texel boundaries: 8 x 8 texels under it) and the rest of the floor
           (a 3 x 3 grid of quads without its centre, not baked). The cube's six faces are baked
           too, each an 8 x 8 texel tile of a 30 x 20 image (one texel of padding around every
           tile; side faces have v = 0 on the floor).
``ceiling`` an emitter 1 cm under a ceiling inside an open box: the Cornell box reference already
           is that case (McGuire's CornellBox-Original: the light 1 cm under the ceiling, emitting
           from both sides, the front open). It is not baked again: the test uses
           tests/data/cycles_cornell_lightmap.npz (tools/make_cycles_lightmap_ref.py, 65536 spp,
           two seeds) on its "Ceiling" object (see ``CORNELL``).

Every case is baked twice with seeds 1 and 2 at half the samples each; the reference is their
mean, and half their difference estimates its own per-texel noise (as
tools/make_cycles_lightmap_ref.py does). Cycles jitters each bake sample uniformly within +-1/4
texel of the texel centre, retrying until the jittered point lies in the texel centre's triangle
(Cycles' bake_jitter_barycentric); ``texel_points`` reproduces exactly that footprint so that our
values are compared at the same points.

Writes
    tests/data/cycles_proximity_<case>.npz   <object>: (H, W, 3) float32 mean (row 0 = bottom),
                                             <object>__mask: texels the bake wrote,
                                             <object>__half: (A - B) / 2
    tests/data/cycles_proximity_<case>.json  samples (total), seeds, seconds, Blender version,
                                             Cycles settings, per-object mean and noise.

Usage (each case about 1-3 minutes on 2 cores):
    .venv/bin/python tools/make_cycles_proximity_refs.py [--samples N] [--threads 2] [case ...]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / "tests" / "data"
REFLECTANCE = 0.6
UV_MAP = "UVMap"

# Wedge: geometry and sun.
WEDGE_ANGLE = 1.0            # degrees between the two walls
SUN_ELEVATION = 0.5          # degrees above the floor wall's plane
SUN_IRRADIANCE = 20.0        # W/m^2 (Blender's sun Strength)
WEDGE_RES = 32

# Cube on a floor: geometry and light.
FLOOR = 4.0                  # floor side, m
WALL_HEIGHT = 1.5
TILE = 0.4                   # baked floor tile side, m, centred on the cube
TILE_RES = 64                # texels per tile side (6.25 mm)
CUBE = 0.05                  # cube side, m, centred at the origin, resting on z = 0
CUBE_TILE = 8                # texels per cube face side
CUBE_STRIDE = 10             # tile pitch in the cube's image (one texel of padding each side)
CUBE_IMAGE = (3 * CUBE_STRIDE, 2 * CUBE_STRIDE)   # (W, H)
AREA = dict(size=0.4, energy=60.0, location=(0.3, 0.2, 0.6))

# Samples per texel (total over the two seeds); chosen so that Cycles' own per-texel noise is a
# fraction of the 5 % target (measured values in the .json files).
CASES = {
    "wedge": dict(samples=16384, bake={"WedgeFloor": (WEDGE_RES, WEDGE_RES),
                                       "WedgeLid": (WEDGE_RES, WEDGE_RES)}),
    "cube": dict(samples=16384, bake={"FloorTile": (TILE_RES, TILE_RES), "Cube": CUBE_IMAGE}),
}

# Case (c), reused: the Cornell box lightmap reference and its ceiling.
CORNELL = dict(npz=DATA / "cycles_cornell_lightmap.npz", json=DATA / "cycles_cornell_lightmap.json",
               object="Ceiling", maker="tools/make_cycles_lightmap_ref.py")


# ------------------------------------------------------------------------------------ building

def _reset():
    """An empty file with a black world; returns the scene."""
    import bpy

    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    world = bpy.data.worlds.new("Black")
    if bpy.app.version < (5, 0, 0):
        world.use_nodes = True
    bg = world.node_tree.nodes["Background"]
    bg.inputs["Color"].default_value = (0, 0, 0, 1)
    bg.inputs["Strength"].default_value = 0.0
    world.color = (0, 0, 0)
    scene.world = world
    return scene


def _diffuse(name, rho=REFLECTANCE):
    """A pure Diffuse BSDF material of reflectance ``rho``."""
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    from bench.cycles_bake import diffuse_material
    return diffuse_material(name, (rho, rho, rho))


def _mesh_object(scene, name, verts, faces, loop_uvs=None, material=None):
    """A mesh object from vertices and polygons; ``loop_uvs`` (loops, 2) in from_pydata loop order."""
    import bpy

    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata([tuple(map(float, v)) for v in verts], [], [tuple(f) for f in faces])
    mesh.update()
    if loop_uvs is not None:
        uv = mesh.uv_layers.new(name=UV_MAP)
        uv.uv.foreach_set("vector", np.asarray(loop_uvs, np.float32).reshape(-1))
    mesh.materials.append(material or _diffuse(f"{name}_diffuse"))
    ob = bpy.data.objects.new(name, mesh)
    scene.collection.objects.link(ob)
    return ob


SQUARE_UV = [(0, 0), (1, 0), (1, 1), (0, 1)]


def build_wedge():
    """Two walls at WEDGE_ANGLE and the grazing sun; returns {baked object: (W, H)}."""
    import bpy

    scene = _reset()
    a = math.radians(WEDGE_ANGLE)
    c, s = math.cos(a), math.sin(a)
    # Floor wall, normal +z (into the wedge); u along x (u = 0 on the shared edge), v along y.
    _mesh_object(scene, "WedgeFloor", [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)], [(0, 1, 2, 3)],
                 SQUARE_UV)
    # Lid, normal (sin a, 0, -cos a) (into the wedge); u along its rising edge, v along y.
    _mesh_object(scene, "WedgeLid", [(0, 0, 0), (0, 1, 0), (c, 1, s), (c, 0, s)], [(0, 1, 2, 3)],
                 [(0, 0), (0, 1), (1, 1), (1, 0)])
    # The sun: its -Z is (-cos e, 0, -sin e), travelling into the opening at x = 1.
    sun = bpy.data.lights.new("Sun", "SUN")
    sun.energy = SUN_IRRADIANCE
    sun.angle = 0.0
    ob = bpy.data.objects.new("Sun", sun)
    scene.collection.objects.link(ob)
    ob.rotation_euler = (0.0, math.radians(90.0 - SUN_ELEVATION), 0.0)
    bpy.context.view_layer.update()
    return dict(CASES["wedge"]["bake"])


def cube_tile_uv(face):
    """(4, 2) UVs of cube face ``face`` (0..5) in the cube's image: its 8 x 8 texel tile."""
    W, H = CUBE_IMAGE
    col, row = face % 3, face // 3
    x0, y0 = col * CUBE_STRIDE + 1, row * CUBE_STRIDE + 1
    return [((x0 + CUBE_TILE * u) / W, (y0 + CUBE_TILE * v) / H) for u, v in SQUARE_UV]


CUBE_FACES = ("-Y", "+X", "+Y", "-X", "Top", "Bottom")


def build_cube():
    """The cube on the floor in the open box, the area light; returns {baked object: (W, H)}."""
    import bpy

    scene = _reset()
    mat = _diffuse("Diffuse")
    h, t = 0.5 * FLOOR, 0.5 * TILE
    # Floor tile under and around the cube, normal +z, u along x, v along y.
    _mesh_object(scene, "FloorTile", [(-t, -t, 0), (t, -t, 0), (t, t, 0), (-t, t, 0)], [(0, 1, 2, 3)],
                 SQUARE_UV, mat)
    # The rest of the floor: a 3 x 3 grid of quads without its centre (corners shared with the tile).
    g = [-h, -t, t, h]
    verts = [(x, y, 0.0) for y in g for x in g]
    faces = [(4 * j + i, 4 * j + i + 1, 4 * (j + 1) + i + 1, 4 * (j + 1) + i)
             for j in range(3) for i in range(3) if (i, j) != (1, 1)]
    _mesh_object(scene, "Floor", verts, faces, None, mat)
    # Open box walls, facing inwards.
    z = WALL_HEIGHT
    quads = [[(-h, -h, 0), (h, -h, 0), (h, -h, z), (-h, -h, z)],
             [(h, -h, 0), (h, h, 0), (h, h, z), (h, -h, z)],
             [(h, h, 0), (-h, h, 0), (-h, h, z), (h, h, z)],
             [(-h, h, 0), (-h, -h, 0), (-h, -h, z), (-h, h, z)]]
    _mesh_object(scene, "Walls", [v for q in quads for v in q],
                 [tuple(range(4 * i, 4 * i + 4)) for i in range(4)], None, mat)
    # The cube: 8 shared corners, 6 outward quads, each with its own UV tile.
    c = 0.5 * CUBE
    x0, x1, y0, y1, z1 = -c, c, -c, c, CUBE
    P = [(x0, y0, 0), (x1, y0, 0), (x1, y1, 0), (x0, y1, 0),
         (x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1)]
    faces = [(0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7),   # -Y, +X, +Y, -X (v up)
             (4, 5, 6, 7), (0, 3, 2, 1)]                                # top, bottom
    uvs = [uv for f in range(6) for uv in cube_tile_uv(f)]
    _mesh_object(scene, "Cube", P, faces, uvs, mat)
    # The area light, facing down (its -Z).
    light = bpy.data.lights.new("Area", "AREA")
    light.shape, light.size, light.energy = "SQUARE", AREA["size"], AREA["energy"]
    ob = bpy.data.objects.new("Area", light)
    scene.collection.objects.link(ob)
    ob.location = AREA["location"]
    bpy.context.view_layer.update()
    return dict(CASES["cube"]["bake"])


def build_case(name):
    """Reset to an empty file and build case ``name``; return {baked object name: (W, H)}."""
    return {"wedge": build_wedge, "cube": build_cube}[name]()


# -------------------------------------------------------------------------- texels -> surface

def bake_triangles(ob, uv_map=UV_MAP):
    """World-space triangles of a mesh object with their bake UVs, in loop-triangle order.

    Returns dict(positions (n, 3, 3), uv (n, 3, 2), normal (n, 3) unit). The order is the one
    ``radiosity_addon.export`` gives the object's rows (tri_start + index).
    """
    mesh = ob.data
    mesh.calc_loop_triangles()
    n = len(mesh.loop_triangles)
    tv = np.empty(3 * n, np.int64)
    tl = np.empty(3 * n, np.int64)
    mesh.loop_triangles.foreach_get("vertices", tv)
    mesh.loop_triangles.foreach_get("loops", tl)
    co = np.empty(3 * len(mesh.vertices))
    mesh.vertices.foreach_get("co", co)
    M = np.array(ob.matrix_world)
    P = co.reshape(-1, 3) @ M[:3, :3].T + M[:3, 3]
    uv = np.empty(2 * len(mesh.loops))
    mesh.uv_layers[uv_map].uv.foreach_get("vector", uv)
    pos = P[tv.reshape(n, 3)]
    nrm = np.cross(pos[:, 1] - pos[:, 0], pos[:, 2] - pos[:, 0])
    return dict(positions=pos, uv=uv.reshape(-1, 2)[tl.reshape(n, 3)],
                normal=nrm / np.linalg.norm(nrm, axis=1, keepdims=True))


def _bary(p, a, b, c):
    """Barycentrics (w0, w1, w2) of 2-D points p (N, 2) in triangles (a, b, c) (N, 2) each."""
    v0, v1, v2 = b - a, c - a, p - a
    d00 = np.einsum("ij,ij->i", v0, v0)
    d01 = np.einsum("ij,ij->i", v0, v1)
    d11 = np.einsum("ij,ij->i", v1, v1)
    d20 = np.einsum("ij,ij->i", v2, v0)
    d21 = np.einsum("ij,ij->i", v2, v1)
    den = d00 * d11 - d01 * d01
    w1 = (d11 * d20 - d01 * d21) / den
    w2 = (d00 * d21 - d01 * d20) / den
    return np.stack([1.0 - w1 - w2, w1, w2], axis=1)


def texel_points(tris, W, H, sub=4, half=0.25, tries=10):
    """The points Cycles' bake samples for every texel whose centre lies in a triangle.

    tris : ``bake_triangles`` dict. Cycles assigns a texel to the triangle under its centre and
    jitters each sample uniformly within +-``half`` texel, retrying (``tries`` times) until the
    point lies in that triangle, else the centre. Here: a ``sub`` x ``sub`` grid over the box,
    the points inside the triangle, and the centre with the weight of ``tries`` failures.

    Returns dict(texel (K,) flat texel index row * W + col (row 0 = v bottom), tri (M,) triangle,
    bary (M, 2) (w1, w2) barycentrics, points (M, 3), normals (M, 3), owner (M,) index into
    ``texel``, weight (M,) summing to 1 per texel).
    """
    uv = tris["uv"] * np.array([W, H], float)          # texel units
    T = len(uv)
    cols, rows = np.meshgrid(np.arange(W), np.arange(H))
    # Blender's bake rasteriser takes the point (0.501, 0.502) into the texel as its centre
    # (bake.cc offsets the UVs "so that a centre is never on two triangles"; core.lightmap does
    # the same): on a quad's diagonal through texel centres that decides the triangle.
    centre = np.stack([cols.ravel() + 0.501, rows.ravel() + 0.502], 1)
    # The triangle under each texel centre (the first one, should a centre still lie on an edge).
    owner_tri = np.full(len(centre), -1)
    for t in range(T):
        lo, hi = uv[t].min(axis=0), uv[t].max(axis=0)
        cand = np.flatnonzero((owner_tri < 0) & np.all(centre >= lo - 1e-9, 1) & np.all(centre <= hi + 1e-9, 1))
        if cand.size == 0:
            continue
        w = _bary(centre[cand], *(np.broadcast_to(uv[t, k], (cand.size, 2)) for k in range(3)))
        owner_tri[cand[np.all(w >= -1e-9, axis=1)]] = t
    texel = np.flatnonzero(owner_tri >= 0)
    off = ((np.arange(sub) + 0.5) / sub - 0.5) * 2.0 * half
    du, dv = np.meshgrid(off, off)
    grid = np.concatenate([np.zeros((1, 2)), np.stack([du.ravel(), dv.ravel()], 1)])   # centre first
    K, S = len(texel), len(grid)
    t_of = np.repeat(owner_tri[texel], S)
    p = (centre[texel][:, None, :] + grid[None]).reshape(-1, 2)
    w = _bary(p, uv[t_of, 0], uv[t_of, 1], uv[t_of, 2])
    inside = np.all(w > 0, axis=1).reshape(K, S)
    inside[:, 0] = True                                   # the centre (fallback)
    n_in = inside[:, 1:].sum(axis=1)
    frac = n_in / (S - 1)
    fallback = (1.0 - frac) ** tries                     # all tries missed: Cycles uses the centre
    weight = np.zeros((K, S))
    weight[:, 1:] = np.where(inside[:, 1:], ((1.0 - fallback) / np.maximum(n_in, 1))[:, None], 0.0)
    weight[:, 0] = np.where(n_in > 0, fallback, 1.0)
    keep = (weight > 0).ravel()
    w, t_of = w[keep], t_of[keep]
    points = np.einsum("nk,nkd->nd", w, tris["positions"][t_of])
    return dict(texel=texel, tri=t_of, bary=w[:, 1:], points=points, normals=tris["normal"][t_of],
                owner=np.repeat(np.arange(K), S)[keep], weight=weight.ravel()[keep])


# ------------------------------------------------------------------------------------- baking

def bake_case(name, samples, threads=2, out=DATA):
    """Bake case ``name`` twice (seeds 1, 2, samples / 2 each); write its .npz and .json."""
    import bpy

    sys.path.insert(0, str(ROOT))
    from bench.cycles_bake import bake_two_seeds

    sizes = build_case(name)
    bpy.context.scene.cycles.pixel_filter_type = "BOX"
    arrays, record, results, seconds = bake_two_seeds(
        list(sizes), uv_map=UV_MAP, resolution=sizes, samples=samples, threads=threads,
        log=lambda msg: print(f"{name} {msg}", file=sys.stderr, flush=True))
    half = max(1, samples // 2)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    stem = f"cycles_proximity_{name}"
    np.savez_compressed(out / f"{stem}.npz", **arrays)
    meta = dict(case=name, samples=2 * half, seeds=[1, 2], seconds=round(seconds, 2), threads=threads,
                blender=bpy.app.version_string, settings=results[0].settings, reflectance=REFLECTANCE,
                objects=record)
    (out / f"{stem}.json").write_text(json.dumps(meta, indent=1) + "\n")
    print(json.dumps({k: (v["mean"][0], round(v["texel_noise"], 4), round(v["texel_noise_rel_p95"], 4))
                      for k, v in record.items()}, indent=1))
    print(f"wrote {out / stem}.npz/.json: {2 * half} spp, {seconds:.0f} s")
    return meta


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("cases", nargs="*", default=list(CASES))
    ap.add_argument("--samples", type=int, default=None, help="total samples (default: per case)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default=str(DATA))
    args = ap.parse_args(argv)
    unknown = [c for c in args.cases if c not in CASES]
    if unknown:
        print(f"unknown case(s) {unknown}; known: {list(CASES)} (the ceiling case reuses "
              f"{CORNELL['npz'].name}, made by {CORNELL['maker']})", file=sys.stderr)
        return 2
    for name in args.cases:
        bake_case(name, args.samples or CASES[name]["samples"], args.threads, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
