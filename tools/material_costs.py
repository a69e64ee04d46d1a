"""What issue 17's material features cost: the see-through re-cast and per-triangle texture means.

Run: ``.venv/bin/python tools/material_costs.py [--quality PREVIEW]`` (bpy module for the room;
the second part is core only).

1. Re-cast past cut-outs and glass (core.raycast): tools/material_room.py's scene solved and
   baked (COMBINED, 8 texels/m) twice: with its materials' see-through triangles (leaf cards,
   the pane) and with the same scene made opaque (``Scene.textures`` = None). Prints seconds per
   stage, rays cast and the see-through hits the re-cast traced. A scene without see-through
   triangles builds no second Embree scene and runs the old code: its cost is zero by
   construction (RayCaster.transparency is None).
2. Per-triangle means for the indirect light: a 4 x 4 m floor whose albedo is a two-colour
   texture (x < 0: 0.05, x > 0: 0.9) lights a ceiling 2.5 m above it by reflecting a sun; the
   ceiling's light with the floor as two triangles carrying their texture means (what the
   export does: the triangles run diagonally, so each mean mixes both colours) against the
   same floor cut into two quads along x = 0 with the exact colours (the texture resolved by
   the mesh). The difference on the ceiling is what per-triangle means cost there.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def recast_cost(quality):
    import bpy

    import core
    import radiosity_addon
    from core import lightmap as lm
    from tools import material_room as mr
    if not hasattr(bpy.types.Scene, "radiosity"):
        radiosity_addon.register()
    mr.build_scene()
    scene, info, settings, layout, objects, resolution, areas = mr.prepare(8.0)
    opaque = core.Scene(scene.positions, scene.triangles, scene.reflectance, scene.emission,
                        object_id=scene.object_id, two_sided=scene.two_sided, casts_shadows=scene.casts_shadows,
                        receives_light=scene.receives_light, lights=scene.lights, sky=scene.sky)
    print(f"material room: {scene.T} triangles, {int(scene.see_through.sum())} see-through "
          f"(leaf cards and pane), {quality}")
    for label, sc in (("see-through", scene), ("opaque", opaque)):
        runs = []
        for _ in range(2):
            t0 = time.perf_counter()
            sol = core.solve(sc, core.Settings.from_quality(quality, diagonal=sc.diagonal))
            t1 = time.perf_counter()
            rays0 = sol._caster.rays_cast
            lm.bake_lightmaps(sol, sc, settings, layout=layout)
            t2 = time.perf_counter()
            runs.append((t1 - t0, t2 - t1, sol.stats.rays_cast, sol._caster.rays_cast - rays0,
                         getattr(sol._caster, "layer_hits", 0)))
        s, l, r, rl, h = np.median(np.array(runs, float), axis=0)
        print(f"  {label:<12} solve {s:6.2f} s  lightmaps {l:6.2f} s  solve rays {r / 1e6:6.2f} M  "
              f"lightmap shadow rays {rl / 1e6:6.2f} M  see-through hits traced {h / 1e6:6.3f} M")


def means_cost():
    import core
    from core import textures as tx
    sun = core.SunLight(direction=(0.0, 0.3, -1.0), irradiance=(1.0, 1.0, 1.0))

    def scene_of(floor_quads, floor_refl, textures=None, shade=True):
        quads = floor_quads + [[(-2, -2, 2.5), (-2, 2, 2.5), (2, 2, 2.5), (2, -2, 2.5)]]     # ceiling, faces down
        refl = list(floor_refl) + [0.8]
        pos = np.asarray(quads, float).reshape(-1, 3)
        tris = np.concatenate([np.array([[0, 1, 2], [0, 2, 3]]) + 4 * q for q in range(len(quads))])
        R = np.repeat(np.asarray(refl, float)[:, None] * np.ones(3), 2, axis=0)
        oid = np.repeat(np.arange(len(quads)), 2)
        # shade False: the ceiling casts no shadow, so the whole floor is in the sun.
        cast = np.r_[np.ones(2 * len(floor_quads), bool), np.full(2, shade)]
        if textures is not None:
            tex = tx.SurfaceTextures(np.r_[np.zeros(2, np.int64), -np.ones(2, np.int64)], [textures[0]],
                                     {"uv:": np.concatenate([textures[1], np.zeros((2, 3, 2))])})
            sc = core.Scene(pos, tris, R, np.zeros_like(R), object_id=oid, lights=[sun], textures=tex)
            refl_t, _, _ = tex.triangle_means(sc)
            return core.Scene(pos, tris, refl_t, np.zeros_like(R), object_id=oid, lights=[sun], textures=tex,
                              casts_shadows=cast)
        return core.Scene(pos, tris, R, np.zeros_like(R), object_id=oid, lights=[sun], casts_shadows=cast)

    img = tx.ImageTexture(np.array([[(0.05, 0.05, 0.05, 1), (0.9, 0.9, 0.9, 1)]], np.float32), tx.Attribute("uv:"),
                          "Closest")
    corner = np.array([(0, 0), (1, 0), (1, 1), (0, 1)], float)
    uv = np.stack([corner[[0, 1, 2]], corner[[0, 2, 3]]])
    halves = [[(-2, -2, 0), (0, -2, 0), (0, 2, 0), (-2, 2, 0)], [(0, -2, 0), (2, -2, 0), (2, 2, 0), (0, 2, 0)]]
    quad = [[(-2, -2, 0), (2, -2, 0), (2, 2, 0), (-2, 2, 0)]]
    st = core.Settings.from_quality("MEDIUM")
    c = np.linspace(-1.8, 1.8, 10)
    X, Y = np.meshgrid(c, c)
    pts = np.c_[X.ravel(), Y.ravel(), np.full(X.size, 2.5)]
    down = np.tile([0, 0, -1.0], (len(pts), 1))
    print("per-triangle texture means for the indirect light (floor 0.05 | 0.9 by halves, ceiling 2.5 m above):")
    for shade, what in ((False, "whole floor in the sun"), (True, "sun on a 0.75 m strip along one edge")):
        # Exact: the floor cut along x = 0 into a dark and a light quad. Means: one quad (two
        # triangles along its diagonal) with the two-colour texture on its UVs.
        exact = scene_of(halves, [0.05, 0.9], shade=shade)
        textured = scene_of(quad, [0.5], (tx.Material("Floor", albedo=img), uv), shade=shade)
        H = {}
        for label, sc in (("exact", exact), ("means", textured)):
            sol = core.solve(sc, st)
            H[label] = core.incoming_at(sol, pts, down, part="indirect", final_gather=True)[:, 0]
        rel = H["means"] / H["exact"] - 1
        print(f"  {what}: floor triangles' means {textured.reflectance[:2, 0].round(3)}; ceiling's indirect light, "
              f"means / exact: mean {H['means'].mean() / H['exact'].mean():.3f}, per point {rel.min():+.1%} .. "
              f"{rel.max():+.1%}, RMS {np.sqrt(np.mean(rel ** 2)):.1%}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quality", default="PREVIEW")
    ap.add_argument("--skip-room", action="store_true")
    args = ap.parse_args(argv)
    means_cost()
    if not args.skip_room:
        recast_cost(args.quality)
    return 0


if __name__ == "__main__":
    sys.exit(main())
