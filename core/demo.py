"""``python -m core.demo``: solve the built-in Cornell box and print its figures (no Blender)."""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from . import Settings, solve
from .samples import cornell_box_scene


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quality", default="MEDIUM", help="PREVIEW | MEDIUM | HIGH | PRODUCTION")
    ap.add_argument("--method", default="shooting", help="shooting | gauss_seidel | jacobi | direct")
    args = ap.parse_args(argv)
    scene, names = cornell_box_scene()
    t = time.perf_counter()
    shown = [-1]

    def progress(fraction, message):
        # One line per 10 %: readable in a terminal and in a CI log alike.
        step = int(fraction * 10)
        if step > shown[0]:
            shown[0] = step
            print(f"{100 * fraction:5.1f}% {message}", file=sys.stderr)

    sol = solve(scene, Settings.from_quality(args.quality, method=args.method), progress=progress)
    print(f"Cornell box, {args.quality}, {args.method}: {time.perf_counter() - t:.2f} s")
    print(sol.stats.summary())
    print(f"{'object':10s} {'LIGHT (H = E/pi) RGB':>28s} {'COMBINED (radiance) RGB':>28s}")
    for i, name in enumerate(names):
        sel = scene.object_id[sol.element_triangle] == i
        a = sol.element_area[sel, None]
        H = (sol.element_incoming[sel] * a).sum(0) / a.sum()
        L = (sol.element_radiance[sel] * a).sum(0) / a.sum()
        print(f"{name:10s} {np.array2string(H, precision=4):>28s} {np.array2string(L, precision=4):>28s}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
