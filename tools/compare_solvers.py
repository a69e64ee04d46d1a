"""The two-level and the hierarchical solver on one .blend: time, counts, light per object.

Exports the file's scene as a bake would (radiosity_addon.export), solves it with each method at
one quality preset and prints, per method, seconds per stage, elements, patches or links, and
then each object's area-weighted direct and indirect H of the second method against the first's.

    .venv/bin/python tools/compare_solvers.py sample_blends/office_2x2.blend --quality PREVIEW
    .venv/bin/python tools/compare_solvers.py office.blend --methods hierarchical   # one method only
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

LUMA = np.array([0.2126, 0.7152, 0.0722])


def object_means(sol, scene, quantity):
    """(O,) area-weighted luminance of ``quantity`` per object id (nan where it has no element)."""
    H = sol.values(quantity) @ LUMA
    oid = scene.object_id[sol.element_triangle]
    n = int(scene.object_id.max()) + 1
    area = np.bincount(oid, sol.element_area, minlength=n)
    return np.where(area > 0, np.bincount(oid, sol.element_area * H, minlength=n) / np.maximum(area, 1e-300), np.nan)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("blend")
    parser.add_argument("--quality", default="PREVIEW", choices=["PREVIEW", "MEDIUM", "HIGH", "PRODUCTION"])
    parser.add_argument("--methods", default="shooting,hierarchical", help="comma-separated core.Settings methods")
    args = parser.parse_args(argv)

    import bpy
    import core
    from radiosity_addon import export

    bpy.ops.wm.open_mainfile(filepath=str(Path(args.blend).resolve()))
    scene, info = export.export_scene(bpy.context)
    names = {}
    for ob in info.objects:
        names.setdefault(int(scene.object_id[ob.tri_start]) if ob.tri_end > ob.tri_start else -1, ob.name)
    print(f"{args.blend}: {scene.T:,} triangles, {len(info.objects)} objects, quality {args.quality}")
    means = {}
    for method in args.methods.split(","):
        t0 = time.perf_counter()
        sol = core.solve(scene, core.Settings.from_quality(args.quality, method=method))
        st = sol.stats
        counts = (f"{st.n_elements:,} elements, {st.n_links:,} links" if method == "hierarchical"
                  else f"{st.n_elements:,} elements, {st.n_patches:,} patches")
        print(f"{method}: {time.perf_counter() - t0:.1f} s, {counts}; "
              + ", ".join(f"{k} {v:.1f} s" for k, v in st.seconds.items()))
        means[method] = {q: object_means(sol, scene, q) for q in ("direct", "indirect")}
    if len(means) == 2:
        first, second = list(means)
        for q in ("direct", "indirect"):
            with np.errstate(invalid="ignore", divide="ignore"):
                ratio = means[second][q] / means[first][q] - 1
            ok = np.isfinite(ratio)
            print(f"{q}: {second} against {first}, median |difference| {100 * np.median(np.abs(ratio[ok])):.1f} %")
            for o in np.flatnonzero(ok):
                print(f"    {names.get(int(o), o)}: {100 * ratio[o]:+.1f} %")


if __name__ == "__main__":
    main()
