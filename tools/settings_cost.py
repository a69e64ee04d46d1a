"""What the panel's settings cost: seconds and sizes of the core's Cornell box bake per setting.

Solves ``core.samples.cornell_box_scene()`` (the built-in Cornell box, no Blender) at each quality
preset, then bakes its lightmaps (LIGHT) with the panel's lightmap settings changed one at a time
from the defaults (MEDIUM, 16 texels/m, supersampling 2). Prints a markdown table: docs/user-guide.md
quotes it. Times are wall-clock seconds on whatever machine runs it (the load average is printed
with them); compare rows with each other, not with another machine.

Usage::

    .venv/bin/python tools/settings_cost.py
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import core  # noqa: E402
from core import lightmap as lm, samples  # noqa: E402


def main():
    scene, names = samples.cornell_box_scene()
    print(f"Load average at start: {os.getloadavg()[0]:.1f} ({os.cpu_count()} cores)\n")
    print("| setting | elements | patches | solve s | lightmap s | texels |")
    print("|---|---:|---:|---:|---:|---:|")
    medium = None
    for quality in ("PREVIEW", "MEDIUM", "HIGH", "PRODUCTION"):
        t0 = time.perf_counter()
        sol = core.solve(scene, core.Settings.from_quality(quality))
        t1 = time.perf_counter()
        res = lm.bake_lightmaps(sol, scene, lm.LightmapSettings(texels_per_meter=16), names)
        t2 = time.perf_counter()
        print(f"| Quality {quality.title()} | {sol.stats.n_elements} | {sol.stats.n_patches} | {t1 - t0:.1f} | "
              f"{t2 - t1:.1f} | {res.stats.get('texels', 0):,} |", flush=True)
        if quality == "MEDIUM":
            medium = sol
    variants = [
        ("Texels per Meter 8", dict(texels_per_meter=8)),
        ("Texels per Meter 32", dict(texels_per_meter=32)),
        ("Supersampling 1", dict(supersample=1)),
        ("Supersampling 4", dict(supersample=4)),
        ("Final Gather on", dict(final_gather=True)),
        ("Corner Detail 2", dict(corner_detail=2)),
        ("Shared Atlas on", dict(shared_atlas=True)),
    ]
    for label, kw in variants:
        settings = lm.LightmapSettings(**{"texels_per_meter": 16, **kw})
        t0 = time.perf_counter()
        res = lm.bake_lightmaps(medium, scene, settings, names)
        t1 = time.perf_counter()
        print(f"| Medium, {label} | | | | {t1 - t0:.1f} | {res.stats.get('texels', 0):,} |", flush=True)
    print(f"\nLoad average at the end: {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
