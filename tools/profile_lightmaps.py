"""Where a lightmap bake's time goes: the core's solve, then ``core.lightmap.bake_lightmaps``
under cProfile, on a .blend exported as a bake would (radiosity_addon.export).

    .venv/bin/python tools/profile_lightmaps.py build/scale/office_4.blend --method hierarchical
    .venv/bin/python tools/profile_lightmaps.py sample_blends/office_2x2.blend --quality MEDIUM --top 40

Prints the solve's seconds per stage, the lightmap stage's own seconds and counts, and the
functions with the most cumulative time.
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def open_and_solve(blend, quality, method=None):
    """(core.Scene, object names by id, Solution, the solve's seconds): ``blend`` opened and
    exported as a bake would (radiosity_addon.export), then solved at preset ``quality``
    (``method``: a core.Settings method, None for the preset's)."""
    import bpy
    import core
    from radiosity_addon import export

    bpy.ops.wm.open_mainfile(filepath=str(Path(blend).resolve()))
    scene, info = export.export_scene(bpy.context)
    names = [ob.name for ob in info.objects]
    extra = {} if method is None else dict(method=method)
    t0 = time.perf_counter()
    sol = core.solve(scene, core.Settings.from_quality(quality, **extra))
    return scene, names, sol, time.perf_counter() - t0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("blend")
    ap.add_argument("--quality", default="PREVIEW", choices=["PREVIEW", "MEDIUM", "HIGH", "PRODUCTION"])
    ap.add_argument("--method", default=None, help="core.Settings method (default: the preset's)")
    ap.add_argument("--texels-per-meter", type=float, default=8.0)
    ap.add_argument("--top", type=int, default=30, help="functions listed")
    args = ap.parse_args(argv)

    from core import lightmap as lm

    scene, names, sol, seconds = open_and_solve(args.blend, args.quality, args.method)
    t1 = time.perf_counter()
    print(f"solve {seconds:.1f} s: " + ", ".join(f"{k} {v:.1f} s" for k, v in sol.stats.seconds.items()))
    profile = cProfile.Profile()
    profile.enable()
    res = lm.bake_lightmaps(sol, scene, lm.LightmapSettings(texels_per_meter=args.texels_per_meter), names)
    profile.disable()
    print(f"lightmaps {time.perf_counter() - t1:.1f} s, {res.stats['texels']:,} texels: "
          + ", ".join(f"{k} {v:.1f} s" for k, v in res.stats["seconds"].items()))
    pstats.Stats(profile).sort_stats("cumulative").print_stats(args.top)
    return 0


if __name__ == "__main__":
    sys.exit(main())
