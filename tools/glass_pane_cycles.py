"""How much sun a glass pane lets through: Cycles against ours (bpy module, about 1-2 min).

A 2 x 2 m floor (albedo 0.5) under a 3 x 3 m pane 6 mm thick (Glass BSDF, colour 0.9 / 0.95 /
0.9, roughness 0) 1 m above it, a sun of strength 3 and 15 degree angle from 30 degrees off
vertical, a black world. Prints the floor's light (LIGHT: H, the mean of the central 1 x 1 m)
without and with the pane, and their ratio, for Cycles (1024 spp, 64 bounces, Filter Glossy at
Blender's default 1.0 and at 0) and ours (PREVIEW).

Run: ``.venv/bin/python tools/glass_pane_cycles.py [--ior 1.5] [--spp 1024]``.

Measured (December 2026, bpy 5.0.1): IOR 1.5, transmission through the pane (R, G): Cycles with
Filter Glossy 1.0 0.474 / 0.530, with Filter Glossy 0 0.811 / 0.905 (= colour^2: its Fresnel
loss, 8 %, is made up by the light the pane reflects back down from the lit floor), ours 0.743 /
0.828 (colour^2 x (1 - F)^2, the pane reflecting nothing); IOR 3: Cycles (Filter Glossy 0)
0.531 / 0.596.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def build(with_pane, ior, angle_deg=15.0, thickness=0.006):
    import bpy
    from tools import material_room as mr
    bpy.ops.wm.read_homefile(use_empty=True)
    mat, _ = mr._principled("FloorMat", (0.5, 0.5, 0.5))
    mr._quads_mesh("Floor", [[(-1, -1, 0), (1, -1, 0), (1, 1, 0), (-1, 1, 0)]], mat, ((0, 1), (-1, -1), (1, 1)))
    if with_pane:
        glass = bpy.data.materials.new("Glass")
        if bpy.app.version < (5, 0, 0):
            glass.use_nodes = True
        nt = glass.node_tree
        for n in list(nt.nodes):
            if n.type == 'BSDF_PRINCIPLED':
                nt.nodes.remove(n)
        g = nt.nodes.new('ShaderNodeBsdfGlass')
        g.inputs['Color'].default_value = (0.9, 0.95, 0.9, 1)
        g.inputs['Roughness'].default_value = 0.0
        g.inputs['IOR'].default_value = ior
        nt.links.new(g.outputs['BSDF'], next(n for n in nt.nodes if n.type == 'OUTPUT_MATERIAL').inputs['Surface'])
        bpy.ops.mesh.primitive_cube_add(size=1.0, location=(0, 0, 1.0))
        pane = bpy.context.active_object
        pane.name = "Pane"
        pane.scale = (3, 3, thickness)
        bpy.ops.object.transform_apply(scale=True)
        pane.data.materials.append(glass)
    sun = bpy.data.lights.new("Sun", 'SUN')
    sun.energy = 3.0
    sun.angle = math.radians(angle_deg)
    ob = bpy.data.objects.new("Sun", sun)
    bpy.context.scene.collection.objects.link(ob)
    ob.rotation_euler = (math.radians(30), 0, 0)
    world = bpy.data.worlds.new("World")
    bpy.context.scene.world = world
    if bpy.app.version < (5, 0, 0):
        world.use_nodes = True
    bg = next(n for n in world.node_tree.nodes if n.type == 'BACKGROUND')
    bg.inputs['Color'].default_value = (0, 0, 0, 1)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ior", type=float, default=1.5)
    ap.add_argument("--spp", type=int, default=1024)
    args = ap.parse_args(argv)
    import bpy

    import core
    import radiosity_addon
    from bench.cycles_bake import bake_diffuse
    from radiosity_addon import export
    if not hasattr(bpy.types.Scene, "radiosity"):
        radiosity_addon.register()
    c = (np.arange(8) + 0.5) / 8.0 - 0.5
    X, Y = np.meshgrid(c, c)
    pts = np.c_[X.ravel(), Y.ravel(), np.zeros(X.size)]
    rows = {}
    for blur in (1.0, 0.0, None):
        vals = []
        for with_pane in (False, True):
            build(with_pane, args.ior)
            if blur is None:
                scene, _ = export.export_scene(bpy.context)
                sol = core.solve(scene, core.Settings.from_quality("PREVIEW"))
                vals.append(core.incoming_at(sol, pts, np.tile([0, 0, 1.0], (len(pts), 1))).mean(axis=0))
            else:
                bpy.context.scene.cycles.blur_glossy = blur
                res = bake_diffuse(["Floor"], uv_map="UVMap", resolution=16, samples=args.spp, threads=2,
                                   max_bounces=64, diffuse_bounces=64, filter_width=1.0)
                vals.append(res.images["Floor"][4:12, 4:12].reshape(-1, 3).mean(axis=0))
        label = "ours (PREVIEW)" if blur is None else f"Cycles {args.spp} spp, Filter Glossy {blur:g}"
        rows[label] = vals
        print(f"{label}: open {np.round(vals[0], 4)}, under the pane {np.round(vals[1], 4)}, "
              f"through the pane {np.round(vals[1] / vals[0], 3)}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
