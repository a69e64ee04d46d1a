"""Cornell box lightmap at 16 texels/m against the cached Cycles reference: error and seconds.

Error metric (the parity issue's, bench/metrics.py): per object, RMSE over its texels against the reference divided
by the reference's mean over them; the median and the area-weighted mean over objects. Texels
compared: those whose centre lies inside one of the object's triangles (not on an edge) and that
Cycles wrote itself (its margin is 0). The reference is two Cycles bakes with different seeds
(tools/make_cycles_lightmap_ref.py); half their difference estimates the reference's own noise,
which adds in quadrature to ours: ``corrected = sqrt(error^2 - noise^2)`` is also reported.

Usage::

    .venv/bin/python tools/lightmap_cornell_error.py [--supersample 2] [--direct-samples N]
        [--final-gather] [--quality MEDIUM]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
REF = ROOT / "tests" / "data" / "cycles_cornell_lightmap.npz"


def load_reference(path=REF):
    """(arrays, meta) of the cached Cycles reference."""
    return np.load(path), json.loads(Path(str(path).replace(".npz", ".json")).read_text())


def cornell_errors(result, names, ref, visible_only=False):
    """{object name: dict(mean_rel (3,), texel_error, noise, texels, area)} against ``ref``.

    visible_only : also leave out texels whose samples all lay inside geometry (under a box).
    """
    from core import lightmap as lm
    from bench.metrics import relative_rmse

    out = {}
    for lmap in result.lightmaps:
        name = names[lmap.objects[0]]
        cyc = ref[name]
        mask = ref[name + "__mask"] & lmap.centre_inside
        if visible_only:
            mask &= np.isin(lmap.kind, (lm.KIND_COVERED, lm.KIND_TOUCHED))
        ours, theirs = lmap.image[mask].astype(np.float64), cyc[mask].astype(np.float64)
        mean_ref = theirs.mean(axis=0)
        err = relative_rmse(ours, theirs)   # the project's one metric (bench/metrics.py)
        noise = float(np.sqrt(np.mean(ref[name + "__half"][mask].astype(np.float64) ** 2)) / mean_ref.mean())
        out[name] = dict(mean_rel=(ours.mean(axis=0) - mean_ref) / mean_ref, texel_error=err, noise=noise,
                         texels=int(mask.sum()))
    return out


def summary(errors, areas):
    names = list(errors)
    e = np.array([errors[n]["texel_error"] for n in names])
    z = np.array([errors[n]["noise"] for n in names])
    c = np.sqrt(np.maximum(e ** 2 - z ** 2, 0.0))
    w = np.array([areas[n] for n in names])
    return dict(median=float(np.median(e)), area_mean=float(np.sum(w * e) / w.sum()),
                median_corrected=float(np.median(c)), area_mean_corrected=float(np.sum(w * c) / w.sum()),
                noise_median=float(np.median(z)))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--supersample", type=int, default=2)
    ap.add_argument("--direct-samples", type=int, default=None)
    ap.add_argument("--final-gather", action="store_true")
    ap.add_argument("--ref", default=str(REF), help="reference .npz (default: the cached one)")
    ap.add_argument("--quality", default=None, help="core.Settings.from_quality preset (default: core.Settings())")
    ap.add_argument("--method", default=None, help="core.Settings method (default: the preset's)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a core.Settings field on top of the preset (repeatable), e.g. link_tolerance=3e-4")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    import core
    from core import lightmap as lm, samples

    ref, meta = load_reference(args.ref)
    scene, names = samples.cornell_box_scene()
    extra_s = {} if args.method is None else dict(method=args.method)
    for kv in args.set:
        key, _, value = kv.partition("=")
        if not hasattr(core.Settings(), key):
            raise SystemExit(f"--set {kv}: core.Settings has no field {key!r}")
        extra_s[key] = type(getattr(core.Settings(), key))(value)
    settings = core.Settings.from_quality(args.quality or "MEDIUM", **extra_s) if (args.quality or extra_s) else None
    t0 = time.perf_counter()
    sol = core.solve(scene, settings)
    t1 = time.perf_counter()
    extra = {} if args.direct_samples is None else dict(direct_samples=args.direct_samples)
    st = lm.LightmapSettings(texels_per_meter=meta["texels_per_meter"], supersample=args.supersample,
                             final_gather=args.final_gather, **extra)
    res = lm.bake_lightmaps(sol, scene, st, names)
    t2 = time.perf_counter()
    areas = {n: float(scene.areas[scene.object_id == i].sum()) for i, n in enumerate(names)}
    print(f"Cycles reference: {meta['samples']} spp, {meta['seconds']:.0f} s, Blender {meta['blender']}")
    print(f"ours: solve {t1 - t0:.1f} s + lightmaps {t2 - t1:.1f} s = {t2 - t0:.1f} s "
          f"(supersample {st.supersample}, direct_samples {st.direct_samples}, final_gather {st.final_gather})")
    for visible in (False, True):
        errors = cornell_errors(res, names, ref, visible_only=visible)
        print("\nall covered texels" if not visible else "\nvisible texels only (under-box texels left out)")
        for n, e in errors.items():
            print(f"  {n:10s} texels {e['texels']:5d}  mean {100 * np.mean(e['mean_rel']):+5.1f}%  "
                  f"texel error {100 * e['texel_error']:5.1f}%  (reference noise {100 * e['noise']:4.1f}%)")
        s = summary(errors, areas)
        print(f"  median {100 * s['median']:.1f}%  area-weighted {100 * s['area_mean']:.1f}%  | without the "
              f"reference's noise: median {100 * s['median_corrected']:.1f}%  area-weighted "
              f"{100 * s['area_mean_corrected']:.1f}%")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
