"""Per-object bias of our light against Cycles' Direct and Indirect passes baked apart (bpy module).

For a bench scene (bench/bench_vs_cycles.py's SCENES): export, unwrap and write the layout as
there, bake Cycles' DIFFUSE Direct pass and Indirect pass separately (clamping and adaptive
sampling off, 64 bounces, ``--spp`` samples, seed 5), solve at ``quality`` and bake our lightmaps
of the same two parts (core.incoming_at part='direct' / 'indirect'). Prints, per object, the
mean of ours / Cycles over the texels both cover, and Cycles' mean. At a few thousand samples
the means are good to a few tenths of a per cent in seconds: the quickest way to tell a bias in
the direct light (lights, conversion, visibility) from one in the interreflection.

Usage::

    .venv/bin/python tools/split_passes.py sun_room MEDIUM [--spp 4096]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def _part(part):
    """An evaluator for core.lightmap.bake_lightmaps that returns only ``part`` of the light."""
    import core

    def incoming(sol, points, normals, part_all="all", final_gather=False, direct_samples=None,
                 triangles=None, uv=None, **_):
        return core.incoming_at(sol, points, normals, part=part, final_gather=final_gather,
                                direct_samples=direct_samples, triangles=triangles, uv=uv)
    return incoming


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("scene")
    ap.add_argument("quality", nargs="?", default="MEDIUM")
    ap.add_argument("--spp", type=int, default=4096)
    args = ap.parse_args(argv)

    import core
    from bench import bench_vs_cycles as bench
    from bench.cycles_bake import bake_diffuse
    from core import lightmap as lm

    p = bench.prepare(args.scene)
    names = list(p.objects.values())
    sol = core.solve(p.scene, core.Settings.from_quality(args.quality, diagonal=p.scene.diagonal))
    for part in ("DIRECT", "INDIRECT"):
        cyc = bake_diffuse(names, uv_map=bench.UV_NAME, resolution=p.resolution, samples=args.spp, seed=5,
                           max_bounces=bench.BOUNCES, diffuse_bounces=bench.BOUNCES, threads=2, passes=(part,))
        res = lm.bake_lightmaps(sol, p.scene, p.lm_settings, layout=p.layout, incoming=_part(part.lower()))
        cells = []
        for oid, name in p.objects.items():
            m = res.lightmaps[p.layout.object_atlas[oid]]
            mask = np.isin(m.kind, (lm.KIND_COVERED, lm.KIND_TOUCHED)) & cyc.masks[name]
            ours, theirs = float(m.image[mask].mean()), float(cyc.images[name][mask].mean())
            cells.append(f"{name} {ours / theirs:.3f} ({theirs:.4f})" if theirs > 0 else f"{name} -")
        print(f"{part:8s} ours/Cycles (Cycles' mean): " + "  ".join(cells), flush=True)


if __name__ == "__main__":
    main()
