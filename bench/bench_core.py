"""Core benchmark (not a test): seconds per stage, rays, form-factor rays/s against raw Embree.

For the built-in Cornell box at about 1k, 4k and 16k elements: seconds per stage, rays cast,
the form-factor stage's rays/s next to raw embreex occlusion rays/s measured in the same run on
the same scene, the energy balance, and hemicube against the receiver-sampled method (speed and
error against a high-ray reference on the same mesh). Prints a Markdown table; ``--out`` also
writes it to a file. Run: ``make bench`` (or ``.venv/bin/python bench/bench_core.py``).
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import core  # noqa: E402
from core.raycast import RayCaster  # noqa: E402
from core.samples import cornell_box_scene  # noqa: E402


def element_size_for(scene, target, **kw):
    """Element size (m) whose estimate is closest to ``target`` elements (bisection on log size)."""
    lo, hi = np.log(scene.diagonal / 400), np.log(scene.diagonal / 2)
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        n = core.estimate(scene, core.Settings(element_size=float(np.exp(mid)), adaptive=False, **kw))["elements"]
        lo, hi = (mid, hi) if n > target else (lo, mid)
    return float(np.exp(0.5 * (lo + hi)))


def raw_embree_rays_per_s(scene, n=4_000_000, repeats=3):
    """Median occlusion rays/s of plain embreex (2 threads) on ``scene``, random segments inside it."""
    lo, hi = scene.bounds
    caster = RayCaster(scene.corners[scene.valid], None, 0.5 * (lo + hi), scene.diagonal, threads=2)
    rng = np.random.default_rng(0)
    o = lo + (hi - lo) * rng.random((n, 3))
    t = lo + (hi - lo) * rng.random((n, 3))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        caster.occluded(o, t - o, np.linalg.norm(t - o, axis=1))
        times.append(time.perf_counter() - t0)
    return n / statistics.median(times)


def rel_rms(a, b, area, objects):
    """Median over objects of the area-weighted RMS of a - b over the object's mean of b (the
    parity metric, on elements; channels summed). Per object, so the 1 cm gap's hot spot on the
    ceiling does not drown every other surface."""
    a, b = a.sum(axis=1), b.sum(axis=1)
    errs = []
    for o in np.unique(objects):
        m = objects == o
        errs.append(np.sqrt(np.average((a[m] - b[m]) ** 2, weights=area[m])) / np.average(b[m], weights=area[m]))
    return float(np.median(errs))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1000,4000,16000")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    scene, _ = cornell_box_scene()
    lines = [f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
             f"Python {platform.python_version()}, numpy {np.__version__}", ""]
    raw = raw_embree_rays_per_s(scene)
    lines += [f"Raw embreex occlusion throughput (2 threads, same scene): {raw / 1e6:.1f} Mrays/s", "",
              "| elements | patches | method | total s | form factors s | solve s | rays (M) | "
              "FF Mrays/s | FF/raw | unshot | energy balance | closure |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for target in [int(x) for x in args.sizes.split(",") if x]:
        # The estimate counts both sides of every two-sided triangle; most backs are pruned.
        es = element_size_for(scene, 2.5 * target)
        for ff in ("raycast", "hemicube"):
            s = core.Settings(element_size=es, adaptive=False, form_factors=ff)
            t0 = time.perf_counter()
            sol = core.solve(scene, s)
            total = time.perf_counter() - t0
            st = sol.stats
            ff_s = st.seconds.get("form factors", 0.0)
            ff_rays = st.form_factor_rays
            lines.append(
                f"| {st.n_elements} | {st.n_patches} | {ff} | {total:.2f} | {ff_s:.2f} | "
                f"{st.seconds.get('solve', 0):.2f} | {ff_rays / 1e6:.1f} | {ff_rays / max(ff_s, 1e-9) / 1e6:.1f} | "
                f"{ff_rays / max(ff_s, 1e-9) / raw:.2f} | {st.residual:.1e} | {st.energy_balance:.1e} | {st.closure:.4f} |")
            print(lines[-1], flush=True)
    # Accuracy of both methods against a high-ray reference on the same 4k mesh.
    es = element_size_for(scene, 2.5 * 4000)
    ref = core.solve(scene, core.Settings(element_size=es, adaptive=False, rays_per_ff=64, emitter_rays=256, seed=7))
    lines += ["", "Error against a reference on the same ~4k-element mesh (64 rays per pair, 256 from the "
              "light): per object, area-weighted RMS of element H over the object's mean; median over objects.", "",
              "| method | setting | seconds | median relative RMS |", "|---|---|---|---|"]
    for label, s in [("raycast", dict(rays_per_ff=4, emitter_rays=64)),
                     ("raycast", dict(rays_per_ff=16, emitter_rays=128)),
                     ("hemicube", dict(form_factors="hemicube", hemicube_resolution=32)),
                     ("hemicube", dict(form_factors="hemicube", hemicube_resolution=64))]:
        t0 = time.perf_counter()
        sol = core.solve(scene, core.Settings(element_size=es, adaptive=False, seed=1, **s))
        dt = time.perf_counter() - t0
        assert sol.E == ref.E, "the mesh must not depend on the seed or the form-factor method"
        err = rel_rms(sol.element_incoming, ref.element_incoming, ref.element_area,
                      scene.object_id[ref.element_triangle])
        lines.append(f"| {label} | {s} | {dt:.2f} | {err:.3f} |")
        print(lines[-1], flush=True)
    text = "\n".join(lines)
    print(text)
    if args.out:
        with open(args.out, "w") as fh:
            fh.write(text + "\n")


if __name__ == "__main__":
    main()
