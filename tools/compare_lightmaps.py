"""Old vs new lightmaps from one solution: the same solve baked by the core of a git revision
(the base) and by the working tree's, in one process, with the seconds of each.

    .venv/bin/python tools/compare_lightmaps.py sample_blends/office_2x2.blend --base main --noise
    .venv/bin/python tools/compare_lightmaps.py build/scale/office_4.blend --base main --method hierarchical \
        --png build/compare --png-objects Floor Ceiling

The base's ``core`` (``git archive REV core``) is imported as the package ``core_base``; its
light classes are the working tree's (the scene holds those), everything else is the revision's
own code, so the base bake is what that revision would bake from this solution. ``--only new``
skips the base (a speed run of the new code alone); ``--noise`` bakes each side again with
another seed of its light evaluation (the texel RMS between them is that side's noise). Seconds
are wall clock and the process's CPU time (both threads; less sensitive to other jobs on a
shared machine).

Per object (over the texels both bakes evaluated, kinds covered and touched), per channel then
averaged: the mean change (new - base) / base mean, and the texel RMS difference over the base
mean. Prints each object's figures, the worst over objects and the texel-weighted means.
"""

from __future__ import annotations

import argparse
import importlib.util
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def load_base(rev, folder):
    """The package ``core_base``: ``core`` as of git revision ``rev``, unpacked into ``folder``."""
    tar = subprocess.run(["git", "-C", str(ROOT), "archive", rev, "core"], check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(folder)], input=tar, check=True)
    pkg = Path(folder) / "core_base"
    (Path(folder) / "core").rename(pkg)
    spec = importlib.util.spec_from_file_location("core_base", pkg / "__init__.py", submodule_search_locations=[str(pkg)])
    mod = importlib.util.module_from_spec(spec)
    sys.modules["core_base"] = mod
    spec.loader.exec_module(mod)
    import core.lights
    import core_base.lights as base_lights
    # The scene's lights are the working tree's classes: the base's isinstance tests must see them.
    for name in ("Light", "PointLight", "SpotLight", "SunLight", "Sky"):
        setattr(base_lights, name, getattr(core.lights, name))
    import core_base.lightmap  # noqa: F401 - the package does not import it itself
    return mod


def reseeded(gather, seed):
    """``gather.incoming_at`` with its random stream seeded by ``seed`` (the signature
    ``bake_lightmaps`` inspects for the triangles and corner detail it can pass)."""
    def incoming(sol, points, normals, part="all", final_gather=False, direct_samples=None, triangles=None,
                 uv=None, corner_detail=0):
        return gather.incoming_at(sol, points, normals, part=part, final_gather=final_gather,
                                  direct_samples=direct_samples, triangles=triangles, uv=uv, seed=seed,
                                  corner_detail=corner_detail)
    return incoming


def summarise(rows, title):
    """Print the worst object and the texel-weighted figures of ``compare``'s rows."""
    n = np.array([r[1] for r in rows], float)
    dm = np.array([np.abs(r[2]).max() for r in rows])
    rms = np.array([r[3] for r in rows])
    print(f"{title}: worst object: mean change {dm.max() * 100:.2f} % ({rows[int(dm.argmax())][0]}), "
          f"texel RMS {rms.max() * 100:.2f} % ({rows[int(rms.argmax())][0]}); "
          f"texel-weighted: |mean change| {np.sum(n * dm) / n.sum() * 100:.2f} %, "
          f"texel RMS {np.sqrt(np.sum(n * rms ** 2) / n.sum()) * 100:.2f} %")


def compare(base, new, names):
    """[(object name, texels, mean change (3,), texel RMS difference)] over the texels both
    bakes evaluated, relative to the base's mean; base, new : LightmapResult."""
    from core import lightmap as lm

    rows = []
    for a, b in zip(base.lightmaps, new.lightmaps):
        if a.image.shape != b.image.shape:
            raise SystemExit(f"image sizes differ: {a.image.shape} and {b.image.shape} (different layouts)")
        kinds = (lm.KIND_COVERED, lm.KIND_TOUCHED)
        m = np.isin(a.kind, kinds) & np.isin(b.kind, kinds)
        if not m.any():
            continue
        x, y = a.image[m].astype(np.float64), b.image[m].astype(np.float64)
        mean = np.maximum(x.mean(axis=0), 1e-12)
        name = ", ".join(names[o] for o in a.objects[:2]) + ("..." if len(a.objects) > 2 else "")
        rows.append((name, int(m.sum()), (y.mean(axis=0) - x.mean(axis=0)) / mean,
                     float(np.sqrt(np.mean(((y - x) / mean) ** 2)))))
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("blend")
    ap.add_argument("--base", default="main", help="git revision whose core bakes the base lightmaps")
    ap.add_argument("--only", choices=["both", "new", "base"], default="both")
    ap.add_argument("--quality", default="PREVIEW", choices=["PREVIEW", "MEDIUM", "HIGH", "PRODUCTION"])
    ap.add_argument("--method", default=None, help="core.Settings method (default: the preset's)")
    ap.add_argument("--texels-per-meter", type=float, default=8.0)
    ap.add_argument("--png", default=None, help="folder for PNGs of both bakes")
    ap.add_argument("--png-objects", nargs="*", default=[], help="name prefixes of the objects written")
    ap.add_argument("--png-scale", type=int, default=2)
    ap.add_argument("--noise", action="store_true",
                    help="also bake each side with another seed of its light evaluation: the texel RMS "
                         "between a bake and its reseeded self is that side's noise")
    args = ap.parse_args(argv)

    from core import lightmap as lm
    from profile_lightmaps import open_and_solve

    scene, names, sol, seconds = open_and_solve(args.blend, args.quality, args.method)
    print(f"solve {seconds:.1f} s", flush=True)
    settings = lm.LightmapSettings(texels_per_meter=args.texels_per_meter)
    layout = lm.unwrap(scene, settings, names)
    results, noise = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        mods = {"new": lm}
        if args.only != "new":
            mods["base"] = load_base(args.base, tmp).lightmap
        for label in ("base", "new"):
            if label not in mods or args.only not in ("both", label):
                continue
            mod = mods[label]
            t0, c0 = time.perf_counter(), time.process_time()
            res = mod.bake_lightmaps(sol, scene, mod.LightmapSettings(texels_per_meter=args.texels_per_meter),
                                     names, layout=layout)
            sec, cpu = time.perf_counter() - t0, time.process_time() - c0
            results[label] = res
            print(f"{label}: lightmaps {sec:.1f} s ({cpu:.1f} s of CPU), {res.stats['texels']:,} texels, "
                  f"{res.stats['samples']:,} samples: "
                  + ", ".join(f"{k} {v:.1f} s" for k, v in res.stats["seconds"].items()), flush=True)
            if args.noise:
                gather = sys.modules[mod.__name__.rsplit(".", 1)[0] + ".gather"]
                again = mod.bake_lightmaps(sol, scene, mod.LightmapSettings(texels_per_meter=args.texels_per_meter),
                                           names, layout=layout, incoming=reseeded(gather, 12345))
                noise[label] = compare(res, again, names)
    if args.png:
        out = Path(args.png)
        out.mkdir(parents=True, exist_ok=True)
        for label, res in results.items():
            for lmap in res.lightmaps:
                name = names[lmap.objects[0]]
                if any(name.startswith(p) for p in args.png_objects):
                    lm.write_png(out / f"{name}_{label}.png", lmap.image, scale=args.png_scale)
    if len(results) < 2:
        for label, nrows in noise.items():
            summarise(nrows, f"{label} vs {label} reseeded (noise)")
        return 0
    rows = compare(results["base"], results["new"], names)
    print(f"{'object':40s} {'texels':>8s} {'mean change %':>22s} {'texel RMS %':>11s}")
    for name, n, dm, rms in rows:
        print(f"{name[:40]:40s} {n:8d} {' '.join(f'{v * 100:+6.2f}' for v in dm):>22s} {rms * 100:11.2f}")
    summarise(rows, "new vs base")
    for label, nrows in noise.items():
        print(f"{label} reseeded, per object: " + ", ".join(f"{r[0]} {r[3] * 100:.2f}" for r in nrows))
        summarise(nrows, f"{label} vs {label} reseeded (noise)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
