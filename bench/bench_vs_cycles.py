"""Speed against error: our lightmap bake, Cycles' bake and Cycles + OIDN on the same layout (bpy module).

For each scene: open its .blend (the office's is written by sample_blends/make_office.py if missing),
export it to a core.Scene (radiosity_addon.export), unwrap it once with core.lightmap (one atlas
per object), write that layout into every object as the UV map "BenchLightmap", then
  * bake a Cycles reference (DIFFUSE, Direct + Indirect, clamping and adaptive sampling off,
    64 bounces, ``ref_spp`` samples, seed 0) and check its own error with a second, independent
    bake at ref_spp / 4 (seed 2): with independent noise, err(N/4 vs N)^2 = e_{N/4}^2 + e_N^2 =
    5 e_N^2, so the reference's own error is e_N = err / sqrt(5);
  * time Cycles' per-call set-up: a 1-spp bake of every object in one call (after one warm-up
    call, which also pays the process's one-time start), and the same as one call per object;
  * sweep Cycles' sample count (seed 1; same settings; every object in ONE bake call, as a user
    with all objects selected bakes), and each of those bakes denoised by Open Image Denoise's
    RTLightmap filter (bench/denoise.py: each image whole, uncovered texels filled outward first,
    masked back; the denoise time is added to the bake's);
  * our quality presets (core.solve + core.lightmap.bake_lightmaps on the same layout, LIGHT);
recording seconds and the errors of bench.metrics: per object relative RMSE (median and
area-weighted mean over objects), the per-texel relative error pooled over the scene (median and
95th percentile) and where the squared error sits (the objects holding most of it; the texels
holding half of each one's).
Seconds: Cycles' = the bake call only (bench.cycles_bake); ours = solve + lightmap bake (the
unwrap is shared, its time reported apart); points under 10 s are the median of 3 runs. Both on
the same 2-core machine, 2 threads. Headlines are against the better of raw and denoised Cycles.

References (not the sweep points, which are timed afresh) are cached in bench/cache/ (keyed by
scene, density, samples, seed, Blender version and a hash of the scene's source file).
Results go to bench/cache/results_<scene>.json; ``--report`` (or the end of a full run) writes
docs/benchmarks.md and docs/speed_vs_error.png from every results file present; ``--pictures``
writes docs/lightmap_crops.png (the same crop from ours, Cycles, Cycles + OIDN, the reference).

Usage:
    .venv/bin/python bench/bench_vs_cycles.py                       # every scene, full sweep
    .venv/bin/python bench/bench_vs_cycles.py cornell_box --quick   # fewer points
    .venv/bin/python bench/bench_vs_cycles.py cornell_box --reference-only
    .venv/bin/python bench/bench_vs_cycles.py cornell_box --resume   # run only missing points
    .venv/bin/python bench/bench_vs_cycles.py --report [--pictures]
"""

from __future__ import annotations

import argparse
import ast
import json
import math
import os
import platform
import re
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from bench.metrics import object_errors, robust_errors, squared_error_maps  # noqa: E402

CACHE = ROOT / "bench" / "cache"
DOCS = ROOT / "docs"
UV_NAME = "BenchLightmap"
BOUNCES = 64
# A point whose first run takes under REPEAT_BELOW seconds (either baker) is run REPEATS times and
# its median time reported: a one-second point moved by 40 % between runs on this shared machine.
REPEATS = 3
REPEAT_BELOW = 10.0

# Per scene: the .blend, the lightmap density (texels per metre), the reference's samples, the
# Cycles sample counts to sweep and our presets (name, core.Settings.from_quality args).
SCENES = {
    "cornell_box": dict(blend="sample_blends/cornell_box.blend", texels_per_meter=8.0,
                        ref_spp=32768, cycles_spp=[16, 64, 256, 1024, 4096, 8192],
                        ours=["PREVIEW", "MEDIUM", "HIGH", "PRODUCTION"]),
    "sun_room": dict(blend="sample_blends/sun_room.blend", texels_per_meter=4.0,
                     ref_spp=32768, cycles_spp=[16, 64, 256, 1024],
                     ours=["PREVIEW", "MEDIUM", "HIGH"]),
    "computer_room": dict(blend="sample_blends/computer_room.blend", texels_per_meter=4.0,
                          ref_spp=4096, cycles_spp=[16, 64, 256],
                          ours=["PREVIEW", "MEDIUM"]),
    # The furnished office at N = 2 (2 x 2 desk clusters; sample_blends/make_office.py writes it,
    # and writes it again here if it is missing).
    "office_2": dict(blend="sample_blends/office_2x2.blend", texels_per_meter=8.0,
                     generate=["sample_blends/make_office.py", "--n", "2", "--out"],
                     ref_spp=8192, cycles_spp=[16, 64, 256, 1024],
                     ours=["PREVIEW", "MEDIUM"]),
}

# The picture (--pictures): per row, a scene, an object and a crop of its lightmap (row and column
# ranges in texels, row 0 at the bottom; None = the whole image) showing a contact shadow and chart
# seams; ours at ``quality``, Cycles at the sweep point nearest to ours in time. The first set whose
# bakes are all in bench/cache is drawn.
PICTURES = [
    # The office floor's top face around a desk cluster (desk legs, chair, the chart's edge along the
    # west wall) and one desk's atlas (its top, legs and panel as separate charts).
    [dict(scene="office_2", object="Floor", crop=(0, 34, 58, 96), quality="PREVIEW"),
     dict(scene="office_2", object="Desk.0.0", crop=(0, 50, 0, 56), quality="PREVIEW")],
    # The Cornell floor (both boxes' contact shadows) and the tall box's atlas (five charts).
    [dict(scene="cornell_box", object="Floor", crop=None, quality="PREVIEW"),
     dict(scene="cornell_box", object="TallBox", crop=None, quality="PREVIEW")],
]


def log(msg):
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


# ---------------------------------------------------------------- the shared layout

class Prepared:
    """A scene opened, exported and unwrapped, with the layout written as UV map BenchLightmap.

    scene : core.Scene. info : export.ExportInfo. layout : core.lightmap.Unwrap.
    lm_settings : core.lightmap.LightmapSettings. objects : {object id: name} of the objects
    both bakers bake (writable meshes, not lamps). resolution : {name: (W, H)}. areas : {name: m^2}.
    unwrap_seconds : float.
    """


def prepare(name):
    """Open scene ``name``'s .blend, export, unwrap and write the layout as a UV map."""
    import bpy
    from core import lightmap as lm
    from radiosity_addon import export

    cfg = SCENES[name]
    blend = ROOT / cfg["blend"]
    if not blend.exists() and cfg.get("generate"):
        # A generated scene: run its generator in its own process (it builds a fresh file).
        import subprocess
        blend.parent.mkdir(parents=True, exist_ok=True)
        cmd = [sys.executable, str(ROOT / cfg["generate"][0]), *cfg["generate"][1:], str(blend)]
        log(f"{name}: generating {blend.name}: {' '.join(cmd[1:])}")
        subprocess.run(cmd, check=True, cwd=str(ROOT))
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    p = Prepared()
    p.name = name
    p.source_hash = source_hash(name)
    p.scene, p.info = export.export_scene(bpy.context)
    names = [o.name for o in p.info.objects]
    p.lm_settings = lm.LightmapSettings(texels_per_meter=cfg["texels_per_meter"], shared_atlas=False,
                                        bake_type="LIGHT")
    t0 = time.perf_counter()
    p.layout = lm.unwrap(p.scene, p.lm_settings, names=names)
    p.unwrap_seconds = time.perf_counter() - t0

    # Write each triangle corner's UV into its mesh loop; keep objects whose loops agree.
    p.objects, p.resolution, p.areas, p.skipped = {}, {}, {}, {}
    for oid, o in enumerate(p.info.objects):
        if not o.writable or o.is_light or oid not in p.layout.object_atlas:
            p.skipped[o.name] = o.why_not_writable or "lamp or not unwrapped"
            continue
        ob = bpy.data.objects[o.name]
        mesh = ob.data
        uv = np.full((len(mesh.loops), 2), np.nan)
        rows = np.arange(o.tri_start, o.tri_end)
        loops = np.asarray(o.loop_indices).reshape(-1)
        corner_uv = p.layout.triangle_uv[rows].reshape(-1, 2)
        uv[loops] = corner_uv
        if np.abs(uv[loops] - corner_uv).max() > 1e-6:
            p.skipped[o.name] = "xatlas split a polygon across charts (loop UVs disagree)"
            continue
        uv = np.nan_to_num(uv)
        layer = mesh.uv_layers.get(UV_NAME) or mesh.uv_layers.new(name=UV_NAME)
        layer.uv.foreach_set("vector", uv.astype(np.float32).reshape(-1))
        atlas = p.layout.atlases[p.layout.object_atlas[oid]]
        p.objects[oid] = o.name
        p.resolution[o.name] = (atlas.width, atlas.height)
        mask = (p.scene.object_id == oid) & p.scene.valid
        p.areas[o.name] = float(p.scene.areas[mask].sum())
    p.texel_position = texel_positions(p)
    finite = {n: np.all(np.isfinite(v), axis=2) for n, v in p.texel_position.items()}
    p.all_positions = np.concatenate([v[finite[n]] for n, v in p.texel_position.items()])
    p.all_position_name = np.concatenate([np.full(int(finite[n].sum()), n, dtype=object)
                                          for n in p.texel_position])
    log(f"{name}: {p.scene.T} triangles, {len(p.objects)} objects baked "
        f"({sum(w * h for w, h in p.resolution.values())} texels), skipped {p.skipped or 'none'}, "
        f"unwrap {p.unwrap_seconds:.2f} s")
    return p


def source_hash(name):
    """First 10 hex digits of the SHA-1 of the file a scene comes from (its .blend, or for a
    generated scene its generator script): part of every cache key, so an edited scene is re-baked."""
    import hashlib
    cfg = SCENES[name]
    return hashlib.sha1((ROOT / cfg.get("source", cfg["blend"])).read_bytes()).hexdigest()[:10]


def texel_positions(p):
    """{object name: (H, W, 3) float} world position of each texel (mean of its bake samples,
    core.lightmap.rasterize as our bake samples it); NaN where the object's charts do not reach."""
    from core import lightmap as lm

    out = {}
    for oid, name in p.objects.items():
        ai = p.layout.object_atlas[oid]
        W, H = p.resolution[name]
        with warnings.catch_warnings():          # rasterize's nanmin over slivers with no sample
            warnings.simplefilter("ignore", RuntimeWarning)
            smp = lm.rasterize(p.scene, p.layout, ai, supersample=2, footprint=0.5, centre_triangle=True)
        n = np.bincount(smp.texel, minlength=W * H).astype(float)
        pos = np.stack([np.bincount(smp.texel, smp.position[:, k], minlength=W * H) for k in range(3)], axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            pos = pos / n[:, None]
        pos[n == 0] = np.nan
        out[name] = pos.reshape(H, W, 3)
    return out


# ---------------------------------------------------------------- Cycles

def cycles_bake(p, spp, seed, cache=True, together=True):
    """Cycles' bake of the prepared scene: (images, masks, seconds), cached on disk if ``cache``.

    together : every object in one bake call (False: one call per object, for the set-up figure).
    """
    import bpy
    from bench.cycles_bake import bake_diffuse

    cfg = SCENES[p.name]
    key = (f"{p.name}_tpm{cfg['texels_per_meter']:g}_spp{spp}_seed{seed}_"
           f"b{BOUNCES}_{bpy.app.version_string.replace(' ', '')}_{p.source_hash}")
    path = CACHE / f"cycles_{key}.npz"
    if cache and path.exists():
        d = np.load(path, allow_pickle=False)
        names = [str(n) for n in d["names"]]
        return ({n: d[f"img_{i}"] for i, n in enumerate(names)},
                {n: d[f"mask_{i}"] for i, n in enumerate(names)}, float(d["seconds"]))
    names = list(p.objects.values())
    res = bake_diffuse(names, uv_map=UV_NAME, resolution=p.resolution, samples=spp, seed=seed,
                       max_bounces=BOUNCES, diffuse_bounces=BOUNCES, threads=2, together=together)
    if not cache:
        return res.images, res.masks, res.seconds
    CACHE.mkdir(parents=True, exist_ok=True)
    arrays = {f"img_{i}": res.images[n] for i, n in enumerate(names)}
    arrays.update({f"mask_{i}": res.masks[n] for i, n in enumerate(names)})
    np.savez_compressed(path, names=np.array(names), seconds=res.seconds, **arrays)
    return res.images, res.masks, res.seconds


# ---------------------------------------------------------------- ours

def split_point(point):
    """(quality, method or None) of one of our points, written 'PRESET', 'PRESET:method' or
    'PRESET:method:key=value;key=value' (core.Settings overrides, ``point_overrides``)."""
    quality, _, rest = point.partition(":")
    method = rest.partition(":")[0]
    return quality, (method or None)


def point_tag(point):
    """A file-name part for one of our points: 'MEDIUM:hierarchical:a=1;b=2' -> 'MEDIUM_hierarchical_a1_b2'."""
    return re.sub(r"_+", "_", re.sub(r"[^A-Za-z0-9.+-]", "_", point.replace("=", ""))).strip("_")


def point_overrides(point):
    """{setting: value} of a point written 'PRESET:method:key=value;key=value' (values as Python
    literals, else strings; {} without them)."""
    out = {}
    for item in filter(None, point.split(":", 2)[2].split(";") if point.count(":") >= 2 else []):
        key, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"--ours point {point!r}: expected key=value after the method, got {item!r}")
        try:
            out[key.strip()] = ast.literal_eval(value.strip())
        except (ValueError, SyntaxError):
            out[key.strip()] = value.strip()
    return out


def ours_bake(p, point):
    """Our solve + lightmap bake at ``point`` ('PRESET', with the add-on's default Solver:
    Automatic, or 'PRESET:method', e.g. 'PREVIEW:hierarchical'): ({name: image}, {name: covered mask}, seconds, stats dict)."""
    import core
    from core import lightmap as lm

    quality, method = split_point(point)
    # A plain preset runs what the add-on runs by default: the automatic choice of solver.
    extra = dict(method=method or "auto", **point_overrides(point))
    settings = core.Settings.from_quality(quality, diagonal=p.scene.diagonal, **extra)
    t0 = time.perf_counter()
    sol = core.solve(p.scene, settings)
    t1 = time.perf_counter()
    result = lm.bake_lightmaps(sol, p.scene, p.lm_settings, layout=p.layout)
    t2 = time.perf_counter()
    images, masks = {}, {}
    for oid, name in p.objects.items():
        m = result.lightmaps[p.layout.object_atlas[oid]]
        images[name] = m.image
        masks[name] = np.isin(m.kind, (lm.KIND_COVERED, lm.KIND_TOUCHED))
    stats = dict(solve_seconds=t1 - t0, lightmap_seconds=t2 - t1,
                 method=sol.stats.method, elements=int(sol.stats.n_elements), patches=int(sol.stats.n_patches),
                 iterations=int(sol.stats.iterations), rays=int(sol.stats.rays_cast))
    return images, masks, t2 - t0, stats


def _repeated(first, again):
    """(median seconds, runs): ``first`` and, if it was under REPEAT_BELOW, REPEATS - 1 more
    runs of ``again()`` (seconds each)."""
    runs = [first] + [again() for _ in range(REPEATS - 1 if first < REPEAT_BELOW else 0)]
    return float(np.median(runs)), runs


def errors(p, images, masks, ref_images, ref_masks):
    """bench.metrics over the prepared objects, on texels both bakes cover."""
    both = {n: ref_masks[n] & masks[n] for n in ref_images}
    return object_errors(images, ref_images, both, areas=p.areas)


def measure(p, images, masks, ref_images, ref_masks):
    """Every figure of one bake against the reference, as a dict for the results file:
    error_median, error_area, per_object, mean_ratio (bench.metrics.object_errors), texel_median,
    texel_p95 (bench.metrics.robust_errors) and regions (``regions``)."""
    both = {n: ref_masks[n] & masks[n] for n in ref_images}
    e = object_errors(images, ref_images, both, areas=p.areas)
    rob = robust_errors(images, ref_images, both)
    return dict(error_median=e.median, error_area=e.area_weighted, per_object=e.per_object,
                mean_ratio=e.mean_ratio, texel_median=rob["texel_median"], texel_p95=rob["texel_p95"],
                regions=regions(p, images, both, ref_images))


def regions(p, images, masks, ref_images, max_objects=3, cover=0.8):
    """Where the squared error sits: the objects holding most of the scene's squared relative error
    (each texel's (test - ref)^2 over its object's reference mean^2, summed over texels: so an
    object's total is its relative RMSE^2 x its texels), until ``cover`` of it or ``max_objects``;
    for each, the fewest texels holding half of its own squared error, their centre and extent in
    metres and the nearest other object there.

    Returns [dict(object, share, half_fraction, half_texels, texels, centre (3,), extent (3,),
    near, near_distance)], largest share first.
    """
    maps = squared_error_maps(images, ref_images, masks)
    totals = {n: float(maps[n].sum() * masks[n].sum()) for n in maps}
    scene_total = sum(totals.values())
    if not scene_total > 0:
        return []
    out, covered = [], 0.0
    for name in sorted(totals, key=lambda n: -totals[n]):
        if len(out) >= max_objects or covered >= cover:
            break
        m = masks[name]
        flat = maps[name][m]
        order = np.argsort(-flat)
        csum = np.cumsum(flat[order])
        n_half = int(np.searchsorted(csum, 0.5 * csum[-1]) + 1)
        pos = p.texel_position[name][m][order[:n_half]]
        pos = pos[np.all(np.isfinite(pos), axis=1)]
        entry = dict(object=name, share=totals[name] / scene_total, half_texels=n_half,
                     texels=int(m.sum()), half_fraction=n_half / max(int(m.sum()), 1))
        if len(pos):
            centre = pos.mean(axis=0)
            near, dist = nearest_other(p, name, pos[:64])
            entry.update(centre=centre.tolist(), extent=(pos.max(axis=0) - pos.min(axis=0)).tolist(),
                         near=near, near_distance=dist)
        out.append(entry)
        covered += entry["share"]
    return out


def nearest_other(p, name, points):
    """(name, metres): the other baked object whose texels come nearest to any of ``points``
    (P, 3); (None, nan) if there is none."""
    others = p.all_position_name != name
    if not others.any() or not len(points):
        return None, float("nan")
    pos, names = p.all_positions[others], p.all_position_name[others]
    best, best_d = None, float("inf")
    for lo in range(0, len(pos), 20000):
        d = np.linalg.norm(pos[None, lo:lo + 20000] - points[:, None], axis=2).min(axis=0)
        k = int(np.argmin(d))
        if d[k] < best_d:
            best, best_d = str(names[lo + k]), float(d[k])
    return best, best_d


def cycles_setup(p):
    """Cycles' per-call set-up, estimated as the time of a 1-spp bake (the path tracing of one
    sample per texel is a small part of it): one warm-up call first (the process's first bake also
    loads the kernels), then the median of REPEATS 1-spp bakes of every object in one call, and
    of REPEATS 1-spp bakes as one call per object (what the per-object timing used to pay)."""
    cold = cycles_bake(p, 1, seed=1, cache=False)[2]
    one = [cycles_bake(p, 1, seed=1, cache=False)[2] for _ in range(REPEATS)]
    per = [cycles_bake(p, 1, seed=1, cache=False, together=False)[2] for _ in range(REPEATS)]
    return dict(first_call=cold, one_call=float(np.median(one)), one_call_runs=one,
                per_object_calls=float(np.median(per)), per_object_runs=per, calls=len(p.objects),
                load=os.getloadavg()[0])


# ---------------------------------------------------------------- the run

def _save_images(path, images, masks):
    np.savez_compressed(path, names=np.array(list(images)),
                        **{f"img_{i}": images[n] for i, n in enumerate(images)},
                        **{f"mask_{i}": masks[n] for i, n in enumerate(images)})


def _images_of(path):
    d = _load_images(path)
    return {n: v[0] for n, v in d.items()}, {n: v[1] for n, v in d.items()}


def reference_cached(p):
    """True if both the reference and its check bake are in bench/cache."""
    import bpy
    cfg = SCENES[p.name]
    ver = bpy.app.version_string.replace(" ", "")
    return all((CACHE / f"cycles_{p.name}_tpm{cfg['texels_per_meter']:g}_spp{spp}_seed{seed}_b{BOUNCES}_"
                        f"{ver}_{p.source_hash}.npz").exists()
               for spp, seed in ((cfg["ref_spp"], 0), (cfg["ref_spp"] // 4, 2)))


def run_scene(name, quick=False, reference_only=False, resume=False, sweep_first=False, score_only=False,
              ours=None):
    """Run one scene's reference, Cycles sweep (raw and denoised) and our presets; save results
    after every point.

    resume : keep the points of an earlier (partial) results file of this scene and run only the
    missing ones (the machine is shared and some points take minutes); kept points that were
    timed before their reference existed are scored now from their saved images.
    sweep_first : time the sweep and our presets now and save their images, without the
    reference (it may be baking in another process); a later run with ``resume`` scores them.
    score_only : with ``resume``, score the points already timed and run no new ones (another
    process may still be timing them).
    ours : our points to run instead of the scene's presets ('PRESET' or 'PRESET:method'); with
    ``resume`` the earlier results' other points are kept.
    """
    from bench.denoise import denoise_all

    cfg = SCENES[name]
    path = CACHE / f"results_{name}.json"
    earlier = json.loads(path.read_text()) if (resume and path.exists()) else {}
    p = prepare(name)
    out = dict(scene=name, blend=cfg["blend"], texels_per_meter=cfg["texels_per_meter"],
               objects=list(p.objects.values()), skipped=p.skipped, areas=p.areas,
               texels=int(sum(w * h for w, h in p.resolution.values())),
               triangles=int(p.scene.T), unwrap_seconds=p.unwrap_seconds,
               machine=earlier.get("machine") or machine(), source_hash=p.source_hash)
    if earlier.get("source_hash") not in (None, p.source_hash):
        log(f"{name}: the scene changed since the earlier results; running every point again")
        earlier = {}
    if "sweep_started" in earlier:
        out["sweep_started"] = earlier["sweep_started"]

    def save(partial=True):
        CACHE.mkdir(parents=True, exist_ok=True)
        out["partial"] = partial
        path.write_text(json.dumps(out, indent=1) + "\n")

    # The reference and its own error, from an independent bake at a quarter of its samples.
    ref_img = ref_mask = None
    if not (sweep_first and not reference_cached(p)):
        N = cfg["ref_spp"]
        log(f"{name}: Cycles reference {N} spp")
        ref_img, ref_mask, ref_s = cycles_bake(p, N, seed=0)
        log(f"{name}: reference check {N // 4} spp")
        chk_img, chk_mask, chk_s = cycles_bake(p, N // 4, seed=2)
        chk = measure(p, chk_img, chk_mask, ref_img, ref_mask)
        s5 = math.sqrt(5)
        out["reference"] = dict(spp=N, seconds=ref_s, check_spp=N // 4, check_seconds=chk_s,
                                check_error_median=chk["error_median"], check_error_area=chk["error_area"],
                                own_error_median=chk["error_median"] / s5,
                                own_error_area=chk["error_area"] / s5,
                                own_texel_median=chk["texel_median"] / s5, own_texel_p95=chk["texel_p95"] / s5,
                                check_per_object=chk["per_object"])
        log(f"{name}: reference {ref_s:.1f} s; its own error ~{100 * chk['error_median'] / s5:.2f}% (median)")
        if reference_only:
            return out
    else:
        log(f"{name}: reference not cached yet: timing the sweep now, scoring later (--resume)")

    def scored(entry, images_file):
        """``entry`` with the figures against the reference, when there is one."""
        if ref_img is not None and "error_median" not in entry:
            img, mask = _images_of(CACHE / images_file)
            entry.update(measure(p, img, mask, ref_img, ref_mask))
        return entry

    def say(label, r):
        if "error_median" in r:
            log(f"{name}: {label} {r['seconds']:8.2f} s  error median {100 * r['error_median']:6.2f}%  "
                f"area {100 * r['error_area']:6.2f}%  texel median/p95 {100 * r['texel_median']:.1f}/"
                f"{100 * r['texel_p95']:.1f}%")
        else:
            log(f"{name}: {label} {r['seconds']:8.2f} s (not scored yet)")

    if "sweep_started" not in out:
        out["sweep_started"] = dict(time=time.strftime("%H:%M"), load=os.getloadavg()[0],
                                    commit=machine()["commit"])
    # Cycles' per-call set-up (also warms the process up before the timed sweep).
    if "cycles_setup" in earlier:
        out["cycles_setup"] = earlier["cycles_setup"]
    elif not score_only:
        out["cycles_setup"] = cycles_setup(p)
        log(f"{name}: Cycles set-up (1-spp bake): one call {out['cycles_setup']['one_call']:.2f} s, "
            f"{len(p.objects)} calls {out['cycles_setup']['per_object_calls']:.2f} s")
        save()

    # Cycles' sample-count sweep (seed 1: independent of the reference's noise), each bake also
    # denoised by OIDN's RTLightmap filter.
    out["cycles"], out["cycles_oidn"] = [], []
    done = {r["spp"]: r for r in earlier.get("cycles", [])}
    done_dn = {r["spp"]: r for r in earlier.get("cycles_oidn", [])}
    for spp in (cfg["cycles_spp"][:3] if quick else cfg["cycles_spp"]):
        raw_file = f"sweep_{name}_spp{spp}_{p.source_hash}.npz"
        dn_file = f"sweep_{name}_spp{spp}_oidn_{p.source_hash}.npz"
        if spp in done and spp in done_dn and (CACHE / raw_file).exists() and (CACHE / dn_file).exists():
            out["cycles"].append(scored(done[spp], raw_file))
            out["cycles_oidn"].append(scored(done_dn[spp], dn_file))
            save()
            continue
        if score_only:
            continue
        img, mask, secs = cycles_bake(p, spp, seed=1, cache=False)    # timed afresh every run
        secs, runs = _repeated(secs, lambda: cycles_bake(p, spp, seed=1, cache=False)[2])
        _save_images(CACHE / raw_file, img, mask)
        r = scored(dict(spp=spp, seconds=secs, runs=runs, load=os.getloadavg()[0]), raw_file)
        out["cycles"].append(r)
        say(f"Cycles {spp:6d} spp", r)
        dn, dn_s = denoise_all(img, mask)
        dn_runs = [dn_s] + [denoise_all(img, mask)[1] for _ in range(REPEATS - 1)]
        dn_s = float(np.median(dn_runs))
        _save_images(CACHE / dn_file, dn, mask)
        r = scored(dict(spp=spp, seconds=secs + dn_s, bake_seconds=secs, denoise_seconds=dn_s,
                        denoise_runs=dn_runs, load=os.getloadavg()[0]), dn_file)
        out["cycles_oidn"].append(r)
        say(f"Cycles {spp:6d} spp + OIDN (denoise {dn_s:.2f} s)", r)
        save()

    # Our presets on the same layout.
    out["ours"] = []
    done = {r["quality"]: r for r in earlier.get("ours", [])}
    points = list(ours) if ours else (cfg["ours"][:2] if quick else cfg["ours"])
    for quality in points:
        ours_file = f"ours_{name}_{point_tag(quality)}.npz"
        if quality in done and (CACHE / ours_file).exists():
            out["ours"].append(scored(done[quality], ours_file))
            save()
            continue
        if score_only:
            continue
        img, mask, secs, stats = ours_bake(p, quality)
        secs, runs = _repeated(secs, lambda: ours_bake(p, quality)[2])
        # Kept for scoring, diagnosis and --pictures (bench/cache, not committed).
        _save_images(CACHE / ours_file, img, mask)
        r = scored(dict(quality=quality, seconds=secs, runs=runs, load=os.getloadavg()[0], **stats), ours_file)
        out["ours"].append(r)
        say(f"ours {quality:10s} ({stats['elements']} elements)", r)
        save()
    for quality, r in done.items():
        ours_file = f"ours_{name}_{point_tag(quality)}.npz"
        if quality not in points and (CACHE / ours_file).exists():
            out["ours"].append(scored(r, ours_file))
    save(partial=ref_img is None)
    return out


def machine():
    import subprocess
    import bpy
    try:
        commit = subprocess.run(["git", "-C", str(ROOT), "describe", "--always", "--dirty"],
                                capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        commit = "unknown"
    return dict(cpu=_cpu_name(), cores=os.cpu_count(), python=platform.python_version(),
                blender=bpy.app.version_string, system=platform.platform(), commit=commit,
                load=os.getloadavg()[0])


def _cpu_name():
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


# ---------------------------------------------------------------- the report

class Curve:
    """One Cycles baker's error against seconds (raw or + OIDN), from its sweep points.

    The curve is the lower envelope (a user takes fewer samples when they are as good), read
    by log-log interpolation between measured points; beyond them, a power-law fit: towards
    lower error through the last (up to) 3 envelope points whose error is at least 3x the
    reference's own, towards less time through all such points. A fit flatter than error ~
    seconds^-0.05 does not extrapolate (the error is taken as not reachable). Each reading
    returns (value, how): how is False (measured), True (extrapolated) or "bound" (beyond the
    sweep where the fit would promise better than its last point, or where that point is itself
    within 3x the reference's own error: that point, a bound).
    """

    def __init__(self, rows, floor):
        rows = sorted((r for r in rows if r["seconds"] > 0 and r["error_median"] > 0), key=lambda r: r["seconds"])
        self.s = np.array([r["seconds"] for r in rows])
        self.e = np.minimum.accumulate(np.array([r["error_median"] for r in rows])) if rows else np.zeros(0)
        ok = self.e >= floor
        # Beyond a last point that is itself within 3x the reference's own error, the curve is
        # not extrapolated: that point is a bound.
        self.last_in_fit = bool(len(ok) and ok[-1])
        self.tail = self._fit(self.s[ok][-3:], self.e[ok][-3:])
        self.head = self._fit(self.s[ok], self.e[ok])

    @staticmethod
    def _fit(s, e):
        if len(s) < 2:
            return None
        slope, icpt = np.polyfit(np.log(s), np.log(e), 1)
        return (float(slope), float(icpt)) if slope < -0.05 else None

    def seconds_for(self, err):
        """(seconds to reach ``err``, extrapolated?); (inf, True) when not reachable."""
        s, e = self.s, self.e
        if not len(s):
            return float("inf"), True
        if err >= e[0]:
            if self.head is None or err == e[0]:
                return float(s[0]), err != e[0]
            slope, icpt = self.head
            return min(float(s[0]), math.exp((math.log(err) - icpt) / slope)), True
        if err >= e[-1]:
            i = int(np.argmax(e <= err))
            x0, x1, y0, y1 = np.log(s[i - 1]), np.log(s[i]), np.log(e[i - 1]), np.log(e[i])
            f = 0.0 if y1 == y0 else (math.log(err) - y0) / (y1 - y0)
            return float(math.exp(x0 + f * (x1 - x0))), False
        if not self.last_in_fit:
            return float(s[-1]), "bound"
        if self.tail is None:
            return float("inf"), True
        slope, icpt = self.tail
        fit = math.exp((math.log(err) - icpt) / slope)
        # The fit can run under the last measured point (it leaves out the points near the
        # reference's own error): then the last point's seconds is a lower bound, marked "bound".
        return (fit, True) if fit > s[-1] else (float(s[-1]), "bound")

    def error_at(self, sec):
        """(error in ``sec`` seconds, extrapolated?)."""
        s, e = self.s, self.e
        if not len(s):
            return float("inf"), True
        if sec < s[0]:
            if self.head is None:
                return float(e[0]), True
            slope, icpt = self.head
            return max(float(e[0]), math.exp(icpt + slope * math.log(sec))), True
        if sec <= s[-1]:
            return float(math.exp(np.interp(math.log(sec), np.log(s), np.log(e)))), False
        if self.tail is None or not self.last_in_fit:
            return float(e[-1]), "bound"
        slope, icpt = self.tail
        fit = math.exp(icpt + slope * math.log(sec))
        return (fit, True) if fit < e[-1] else (float(e[-1]), "bound")


def headline(res, target=0.05):
    """Speed-up at equal error and error ratio at equal time, against the better of raw Cycles
    and Cycles + OIDN (each a ``Curve``) at each of our points.

    For each of our points: the seconds each Cycles curve needs for our error (the smaller is the
    comparison) and each curve's error in our seconds (the smaller is the comparison).
    ``target``: the same at a fixed error (5%), for our fastest point at or below it.
    """
    ours = sorted(res.get("ours", []), key=lambda r: r["seconds"])
    floor = 3.0 * res.get("reference", {}).get("own_error_median", 0.0)
    curves = {"Cycles": Curve(res.get("cycles", []), floor),
              "Cycles + OIDN": Curve(res.get("cycles_oidn", []), floor)}
    curves = {k: c for k, c in curves.items() if len(c.s)}
    if not curves or not ours:
        return {}

    def best_seconds(err):
        got = {k: c.seconds_for(err) for k, c in curves.items()}
        k = min(got, key=lambda k: got[k][0])
        return k, got[k][0], got[k][1], {n: v[0] for n, v in got.items()}

    def best_error(sec):
        got = {k: c.error_at(sec) for k, c in curves.items()}
        k = min(got, key=lambda k: got[k][0])
        return k, got[k][0], got[k][1], {n: v[0] for n, v in got.items()}

    out = {}
    ok = [r for r in ours if r["error_median"] <= target]
    if ok:
        best = min(ok, key=lambda r: r["seconds"])
        k, cs, xs, each = best_seconds(target)
        out.update(target=target, ours_quality_at_target=best["quality"], ours_seconds_at_target=best["seconds"],
                   cycles_at_target=k, cycles_seconds_at_target=cs, extrapolated_at_target=xs,
                   each_at_target=each, speedup_at_target=cs / best["seconds"])
    out["points"] = []
    for r in ours:
        if not r["error_median"] > 0:
            continue
        ks, cs, xs, each_s = best_seconds(r["error_median"])
        ke, ce, xe, each_e = best_error(r["seconds"])
        out["points"].append(dict(
            quality=r["quality"], seconds=r["seconds"], ours=r["error_median"],
            cycles_same_error=ks, cycles_seconds_same_error=cs, extrapolated_seconds=xs, each_seconds=each_s,
            speedup=cs / r["seconds"],
            cycles_same_time=ke, cycles_error_same_time=ce, extrapolated_error=xe, each_error=each_e,
            error_ratio=ce / r["error_median"], below_reference=ce < floor))
    return out


SCENE_COLOURS = dict(cornell_box="C0", sun_room="C1", computer_room="C2", office_2="C3")


def _plot(results, path):
    """docs/speed_vs_error.png: one panel per scene, ours and both Cycles curves, log-log."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter

    n = max(len(results), 1)
    cols = 2 if n > 1 else 1
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, 3.9 * rows), dpi=100, squeeze=False)
    for ax, res in zip(axes.flat, results):
        c = SCENE_COLOURS.get(res["scene"], "C4")
        for key, style, label in (("cycles", "s--", "Cycles"), ("cycles_oidn", "^-.", "Cycles + OIDN")):
            pts = sorted(res.get(key, []), key=lambda r: r["seconds"])
            if pts:
                ax.loglog([r["seconds"] for r in pts], [100 * r["error_median"] for r in pts], style,
                          color="0.35" if key == "cycles" else "C1", label=label, ms=4)
                for r in pts:
                    ax.annotate(str(r["spp"]), (r["seconds"], 100 * r["error_median"]), fontsize=6,
                                xytext=(2, -8), textcoords="offset points", color="0.4")
        by_method = {}
        for r in res.get("ours", []):
            by_method.setdefault(split_point(r["quality"])[1], []).append(r)
        for m, (method, ours) in enumerate(sorted(by_method.items(), key=lambda kv: kv[0] or "")):
            ours = sorted(ours, key=lambda r: r["seconds"])
            ax.loglog([r["seconds"] for r in ours], [100 * r["error_median"] for r in ours], "o-" if m == 0 else "D-",
                      color=(c if c != "C1" else "C0") if m == 0 else "C5",
                      label="ours" if method is None else f"ours ({method})", lw=2)
            for r in ours:
                ax.annotate(split_point(r["quality"])[0].lower(), (r["seconds"], 100 * r["error_median"]),
                            fontsize=7, xytext=(3, 3), textcoords="offset points")
        ref = res.get("reference", {})
        if ref:
            ax.axhline(100 * ref["own_error_median"], color="k", lw=0.6, ls=":",
                       label="reference's own error")
        ax.axhline(5.0, color="grey", lw=0.6)
        if ref:
            lo, hi = ax.get_ylim()
            ax.set_ylim(min(lo, 80 * ref["own_error_median"]), hi)
        ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
        ax.yaxis.set_minor_formatter(FuncFormatter(lambda v, _: f"{v:g}" if f"{v:g}"[0] in "1235" else ""))
        ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
        ax.xaxis.set_minor_formatter(FuncFormatter(lambda v, _: f"{v:g}" if f"{v:g}"[0] in "25" else ""))
        ax.tick_params(labelsize=7, which="both")
        ax.set_title(res["scene"], fontsize=9)
        ax.set_xlabel("seconds (2 cores)", fontsize=8)
        ax.set_ylabel("median over objects of RMSE / mean (%)", fontsize=7)
        ax.grid(True, which="both", lw=0.3)
        ax.legend(fontsize=6)
    for ax in list(axes.flat)[len(results):]:
        ax.set_visible(False)
    fig.suptitle("Lightmap error against time, same layout: ours, Cycles, Cycles + OIDN", fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _how_seconds(how):
    return {False: "", True: " (extrapolated)",
            "bound": " (at least: its last sweep point, which has more error)"}[how]


def _poss(name):
    return "'" if name.endswith("s") else "'s"


def _secs(v):
    return f"{v:.1f} s" if math.isfinite(v) else "not reached"


def _regions_text(regions):
    """One line's worth of ``regions`` output."""
    parts = []
    for g in regions:
        where = ""
        if "centre" in g:
            c = ", ".join(f"{v:.2f}" for v in g["centre"])
            ext = max(g["extent"])
            where = (f", at ({c}) m" if g["half_texels"] == 1 else f", around ({c}) m, spread over {ext:.2f} m")
            if g.get("near"):
                where += f", {g['near_distance']:.2f} m from {g['near']}"
        parts.append(f"{g['object']} {100 * g['share']:.0f}% (half of it in {100 * g['half_fraction']:.1f}% "
                     f"of its {g['texels']} texels{where})")
    return "; ".join(parts)


def write_report(results):
    """docs/benchmarks.md and docs/speed_vs_error.png from the results dicts."""
    DOCS.mkdir(exist_ok=True)
    _plot(results, DOCS / "speed_vs_error.png")
    diagnostics = {}
    for res in results:
        if res.get("ours"):
            default = [r for r in res["ours"] if split_point(r["quality"])[1] is None] or res["ours"]
            q = default[-1]["quality"]
            path = write_diagnostic(res["scene"], q)
            if path is not None:
                diagnostics[res["scene"]] = path.name

    lines = ["# Benchmarks: our lightmap bake against Cycles' bake and Cycles + OIDN", "",
             "Generated by `bench/bench_vs_cycles.py` (run it with the bpy venv; see its docstring). "
             "Do not edit by hand.", ""]
    if results:
        m = results[0]["machine"]
        lines += [f"Machine: {m['cpu']}, {m['cores']} cores, Python {m['python']}, Blender {m['blender']} "
                  f"(bpy module), {m['system']}.", ""]
    lines += [
        "Method. Each scene is exported (radiosity_addon.export) and unwrapped once by core.lightmap "
        "(one atlas per object); that layout is written into the objects as a UV map, so both bakers "
        "fill the same texels. Cycles: DIFFUSE bake, Direct + Indirect (light only, no Color), CPU, "
        f"2 threads, clamping off, adaptive sampling off, {BOUNCES} bounces, every object in one "
        "`bpy.ops.object.bake` call (as a user with every object selected bakes; a material several "
        "objects share is copied per object for the bake so each writes its own image), seconds = "
        "that call. Cycles + OIDN: the same bake, then each object's image denoised whole by Open "
        "Image Denoise 2 (pyoidn, `RTLightmap` filter, quality high, HDR) after filling every "
        "uncovered texel outward from the covered ones (as a bake margin / Bakery's dilation), masked "
        "back; seconds = bake + fill + denoise. Ours: `core.solve` with `Settings.from_quality(...)` "
        "(the solver as *Solver: Automatic* picks it, unless a point names one) + "
        "`core.lightmap.bake_lightmaps` (LIGHT), 2 threads (core.Settings' default), seconds = "
        "solve + lightmap bake (the shared unwrap is listed apart). A point whose first run takes "
        f"under {REPEAT_BELOW:g} s is run {REPEATS} times and its median time listed (either baker; "
        "the denoise is timed 3 times). Error (bench/metrics.py): per object, RMSE over the texels "
        "both bakes cover divided by the reference's mean there; median and area-weighted mean over "
        "objects. Robust figure: the per-texel relative error |ours - ref| / ref of the RGB mean "
        "(denominator at least 1% of the object's mean), pooled over every compared texel of the "
        "scene: its median and 95th percentile. Where the squared error sits: each texel's "
        "(ours - ref)^2 over its object's reference mean^2 summed over the scene; the objects holding "
        "most of it, and for each the fewest texels holding half of its own.",
        "",
        "Headlines (speed at equal error, error at equal time) are against the better of raw Cycles "
        "and Cycles + OIDN at each of our points, each read off its measured curve (lower envelope, "
        "log-log interpolation between sweep points) and beyond the sweep from a power-law fit of "
        "its last 3 points whose error is at least 3x the reference's own (marked extrapolated).",
        "",
        "Reference check: the reference is baked at N samples (seed 0) and again at N/4 (seed 2). "
        "Their noise is independent, so err(N/4 vs N)^2 = 5 e_N^2 and the reference's own error is "
        "e_N = err / sqrt(5); it is listed per scene and drawn as a dotted line. Errors near it are "
        "limited by the reference, not by the method.", ""]
    lines += ["![speed vs error](speed_vs_error.png)", ""]
    if (DOCS / "lightmap_crops.png").exists():
        lines += ["The same lightmap crops from each baker (`--pictures`; tonemapped alike, nearest-"
                  "neighbour texels):", "", "![lightmap crops](lightmap_crops.png)", ""]
    for res in results:
        ref = res["reference"]
        lines += [f"## {res['scene']}", "",
                  f"Code: `{res['machine'].get('commit', 'not recorded')}`; load average at start "
                  f"{res['machine'].get('load', float('nan')):.1f} on the shared 2-core machine (each "
                  "point's load is in bench/cache/results_*.json).", "",
                  f"`{res['blend']}`: {res['triangles']} triangles, {len(res['objects'])} objects, "
                  f"{res['texels']} texels at {res['texels_per_meter']:g} texels/m; unwrap "
                  f"{res['unwrap_seconds']:.2f} s. Left out: {res['skipped'] or 'none'}.", "",
                  f"Reference: {ref['spp']} spp, {ref['seconds']:.0f} s. Check bake {ref['check_spp']} spp: "
                  f"{100 * ref['check_error_median']:.2f}% from the reference, so the reference's own "
                  f"error is about {100 * ref['own_error_median']:.2f}% (median; area-weighted "
                  f"{100 * ref['own_error_area']:.2f}%; per texel about {100 * ref.get('own_texel_median', float('nan')):.1f}% "
                  f"median, {100 * ref.get('own_texel_p95', float('nan')):.1f}% at the 95th percentile).", ""]
        su = res.get("cycles_setup")
        if su:
            lines += [f"Cycles' set-up per bake call, estimated as a 1-spp bake of every object: "
                      f"{su['one_call']:.2f} s in one call (median of {len(su['one_call_runs'])}, after a "
                      f"warm-up call of {su['first_call']:.2f} s, the process's first bake); as one call "
                      f"per object ({su['calls']} calls) {su['per_object_calls']:.2f} s. Every Cycles "
                      "time below includes one call's set-up.", ""]
        lines += ["| baker | setting | seconds | error median | error area-weighted | texel median | texel p95 |",
                  "|---|---|---:|---:|---:|---:|---:|"]

        def row(baker, setting, r):
            return (f"| {baker} | {setting} | {r['seconds']:.2f} | {100 * r['error_median']:.2f}% "
                    f"| {100 * r['error_area']:.2f}% | {100 * r.get('texel_median', float('nan')):.1f}% "
                    f"| {100 * r.get('texel_p95', float('nan')):.1f}% |")
        for r in res.get("cycles", []):
            lines.append(row("Cycles", f"{r['spp']} spp", r))
        for r in res.get("cycles_oidn", []):
            lines.append(row("Cycles + OIDN", f"{r['spp']} spp (denoise {r['denoise_seconds']:.2f} s)", r))
        for r in res.get("ours", []):
            lines.append(row("ours", f"{r['quality']} ({r['elements']} elements)", r))
        h = headline(res)
        lines.append("")
        if h.get("speedup_at_target"):
            xs = _how_seconds(h["extrapolated_at_target"])
            lines.append(f"At {100 * h['target']:.0f}% error: ours ({h['ours_quality_at_target']}) "
                         f"{h['ours_seconds_at_target']:.2f} s; the better Cycles there is {h['cycles_at_target']}, "
                         f"about {h['cycles_seconds_at_target']:.1f} s{xs}: **{h['speedup_at_target']:.1f}x faster**.")
        elif h:
            lines.append(f"None of our presets reached {100 * 0.05:.0f}% error on this scene.")
        for q in h.get("points", []):
            xs = _how_seconds(q["extrapolated_seconds"])
            xe = {False: "", True: " (extrapolated)", "bound": " (at most: its last sweep point)"}[q["extrapolated_error"]]
            if q["below_reference"]:
                xe += " (below 3x the reference's own error: not measurable here)"
            each_s = ", ".join(f"{k} {_secs(v)}" for k, v in q["each_seconds"].items())
            each_e = ", ".join(f"{k} {100 * v:.1f}%" for k, v in q["each_error"].items())
            if math.isfinite(q["speedup"]):
                verdict = "faster" if q["speedup"] >= 1 else "slower"
                speed = (f"{q['cycles_same_error']} (the better) needs about {q['cycles_seconds_same_error']:.1f} s{xs} "
                         f"({each_s}): ours is **{q['speedup']:.2f}x** as fast ({verdict})")
            else:
                speed = "neither Cycles curve reaches it (their sweeps level off above it, near the reference's own error)"
            lines.append(f"- {q['quality']}: {100 * q['ours']:.2f}% in {q['seconds']:.2f} s. For that error "
                         f"{speed}. In the same time "
                         f"{q['cycles_same_time']} has about {100 * q['cycles_error_same_time']:.1f}%{xe} ({each_e}): "
                         f"**{q['error_ratio']:.2f}x** our error.")
        for r in res.get("ours", []):
            if r.get("regions"):
                lines.append(f"- Where ours' squared error sits ({r['quality']}): {_regions_text(r['regions'])}.")
        if h.get("points"):
            q0 = h["points"][0]
            for key, label in (("cycles", "Cycles"), ("cycles_oidn", "Cycles + OIDN")):
                pts = res.get(key, [])
                if pts:
                    near = min(pts, key=lambda r: abs(math.log(r["seconds"] / q0["seconds"])))
                    if near.get("regions"):
                        lines.append(f"- Where {label + _poss(label)} squared error sits ({near['spp']} spp, the point "
                                     f"nearest in time to {q0['quality']}): {_regions_text(near['regions'])}.")
        worst = sorted((res.get("ours") or [{}])[-1].get("per_object", {}).items(), key=lambda kv: -kv[1])[:3]
        if worst:
            lines.append("- Worst objects for our best preset: "
                         + ", ".join(f"{n} {100 * e:.1f}%" for n, e in worst) + ".")
        if res["scene"] in diagnostics:
            lines += ["", f"![{res['scene']} per object]({diagnostics[res['scene']]})", ""]
        ratios = (res.get("ours") or [{}])[-1].get("mean_ratio", {})
        if ratios:
            lines.append("- Mean of ours / reference per object (best preset; 1 = no bias): "
                         + ", ".join(f"{n} {r:.3f}" for n, r in ratios.items()) + ".")
        lines.append("")
    (DOCS / "benchmarks.md").write_text("\n".join(lines) + "\n")
    log(f"wrote {DOCS / 'benchmarks.md'} and {DOCS / 'speed_vs_error.png'}")


def write_diagnostic(name, quality):
    """docs/bench_<scene>_<quality>.png: per object, the reference, ours and ours/reference - 1.

    Reads the cached reference and our cached images; returns the path, or None if missing.
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    res_path = CACHE / f"results_{name}.json"
    ours_path = CACHE / f"ours_{name}_{point_tag(quality)}.npz"
    if not (res_path.exists() and ours_path.exists()):
        return None
    res = json.loads(res_path.read_text())
    refs = _reference_files(res)
    if not refs:
        return None
    r, o = np.load(refs[-1]), np.load(ours_path)
    ref = {str(n): (r[f"img_{i}"], r[f"mask_{i}"]) for i, n in enumerate(r["names"])}
    ours = {str(n): (o[f"img_{i}"], o[f"mask_{i}"]) for i, n in enumerate(o["names"])}
    names = [n for n in res["objects"] if n in ref and n in ours]
    fig, axes = plt.subplots(3, len(names), figsize=(1.6 * len(names), 5), dpi=110, squeeze=False)
    for k, n in enumerate(names):
        (ri, rm), (oi, om) = ref[n], ours[n]
        m = rm & om
        lum_r, lum_o = ri.mean(axis=2), oi.mean(axis=2)
        vmax = float(np.percentile(lum_r[m], 99)) if m.any() else 1.0
        rel = np.where(m, lum_o / np.maximum(lum_r, 1e-12) - 1.0, np.nan)
        for row, (img, kw) in enumerate([(np.where(m, lum_r, np.nan), dict(vmin=0, vmax=vmax, cmap="magma")),
                                         (np.where(m, lum_o, np.nan), dict(vmin=0, vmax=vmax, cmap="magma")),
                                         (rel, dict(vmin=-0.5, vmax=0.5, cmap="coolwarm"))]):
            ax = axes[row, k]
            ax.imshow(img, origin="lower", interpolation="nearest", **kw)
            ax.set_xticks([])
            ax.set_yticks([])
        err = res_err = next((p["per_object"].get(n) for p in res.get("ours", []) if p["quality"] == quality), None)
        axes[0, k].set_title(f"{n}\n{100 * err:.0f}%" if err is not None else n, fontsize=7)
    for row, label in enumerate(["Cycles ref.", f"ours {quality.lower()}", "ours/ref - 1\n(+-50%)"]):
        axes[row, 0].set_ylabel(label, fontsize=7)
    fig.suptitle(f"{name}: H per object (mean of RGB), texels both bakes cover", fontsize=9)
    fig.tight_layout()
    path = DOCS / f"bench_{name}_{quality.lower().replace(':', '_')}.png"
    fig.savefig(path)
    plt.close(fig)
    return path


def _reference_files(res):
    """The cached reference bake(s) of a results dict (the newest last)."""
    return sorted(CACHE.glob(f"cycles_{res['scene']}_tpm{res['texels_per_meter']:g}_spp{res['reference']['spp']}"
                             f"_seed0_*{res.get('source_hash', '')}.npz"))


def _load_images(path):
    """{name: (image, mask)} from a bench .npz (names, img_i, mask_i)."""
    d = np.load(path)
    return {str(n): (d[f"img_{i}"], d[f"mask_{i}"]) for i, n in enumerate(d["names"])}


def write_pictures(path=None):
    """docs/lightmap_crops.png: per PICTURE row, the same crop of one object's lightmap from ours,
    Cycles raw, Cycles + OIDN and the reference, tonemapped alike (core.lightmap.tonemap with the
    reference crop's exposure), texels shown as squares. Cycles is the sweep point nearest to
    ours in time. Reads bench/cache only; returns the path, or None if something is missing."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from core.lightmap import tonemap

    path = path or DOCS / "lightmap_crops.png"
    path.parent.mkdir(parents=True, exist_ok=True)
    for specs in PICTURES:
        rows = _picture_rows(specs)
        if rows:
            break
    else:
        return None
    fig, axes = plt.subplots(len(rows), 4, figsize=(10, 2.6 * len(rows)), dpi=80, squeeze=False)
    for k, (spec, panels, (r0, r1, c0, c1), exposure) in enumerate(rows):
        ref_mask = panels[-1][2]
        for j, (title, img, mask) in enumerate(panels):
            rgb = tonemap(img[r0:r1, c0:c1], exposure=exposure)
            rgb[~(mask & ref_mask)[r0:r1, c0:c1]] = (40, 40, 48)
            ax = axes[k, j]
            ax.imshow(rgb, origin="lower", interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(title, fontsize=7)
        axes[k, 0].set_ylabel(f"{spec['scene']}\n{spec['object']}", fontsize=8)
    fig.suptitle("The same lightmap texels from each baker (LIGHT, tonemapped alike; grey: texels that baker or the reference does not cover)",
                 fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    log(f"wrote {path} ({path.stat().st_size // 1024} kB)")
    return path


def _picture_rows(specs):
    """The panels of one PICTURES set, or None if any bake it needs is not cached."""
    rows = []
    for spec in specs:
        rp = CACHE / f"results_{spec['scene']}.json"
        if not rp.exists():
            log(f"pictures: no results for {spec['scene']}")
            return None
        res = json.loads(rp.read_text())
        if "reference" not in res:
            log(f"pictures: {spec['scene']} has no reference yet")
            return None
        ours_r = next((r for r in res.get("ours", []) if r["quality"] == spec["quality"]), None)
        refs = _reference_files(res)
        ours_path = CACHE / f"ours_{spec['scene']}_{spec['quality']}.npz"
        scored = [r for r in res.get("cycles", []) if "per_object" in r]
        if ours_r is None or "per_object" not in ours_r or not refs or not ours_path.exists() or not scored:
            log(f"pictures: {spec['scene']} {spec['quality']} or its reference is missing")
            return None
        cyc = min(scored, key=lambda r: abs(math.log(r["seconds"] / ours_r["seconds"])))
        dn = next(r for r in res["cycles_oidn"] if r["spp"] == cyc["spp"])
        sweep = CACHE / f"sweep_{spec['scene']}_spp{cyc['spp']}_{res.get('source_hash', '')}.npz"
        if not sweep.exists():
            log(f"pictures: {sweep.name} missing")
            return None
        name = spec["object"]
        ref_i, ref_m = _load_images(refs[-1])[name]
        our_i, our_m = _load_images(ours_path)[name]
        cyc_i, cyc_m = _load_images(sweep)[name]
        dn_i, _ = _load_images(CACHE / f"sweep_{spec['scene']}_spp{cyc['spp']}_oidn_{res['source_hash']}.npz")[name]
        panels = [(f"ours {spec['quality'].lower()}, {ours_r['seconds']:.1f} s\n"
                   f"object error {100 * ours_r['per_object'][name]:.1f}%", our_i, our_m),
                  (f"Cycles {cyc['spp']} spp, {cyc['seconds']:.1f} s\n"
                   f"object error {100 * cyc['per_object'][name]:.1f}%", cyc_i, cyc_m),
                  (f"Cycles {cyc['spp']} spp + OIDN, {dn['seconds']:.1f} s\n"
                   f"object error {100 * dn['per_object'][name]:.1f}%", dn_i, cyc_m),
                  (f"reference {res['reference']['spp']} spp", ref_i, ref_m)]
        r0, r1, c0, c1 = spec["crop"] or (0, ref_i.shape[0], 0, ref_i.shape[1])
        lum = ref_i[r0:r1, c0:c1].mean(axis=2)[ref_m[r0:r1, c0:c1]]
        exposure = 0.8 * 4.0 / max(float(np.percentile(lum, 99)) if lum.size else 1.0, 1e-12)
        rows.append((spec, panels, (r0, r1, c0, c1), exposure))
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("scenes", nargs="*", help=f"scenes to run (default: all of {list(SCENES)})")
    ap.add_argument("--quick", action="store_true", help="fewer sweep points")
    ap.add_argument("--reference-only", action="store_true", help="only bake (cache) the references")
    ap.add_argument("--report", action="store_true", help="only write the report from cached results")
    ap.add_argument("--resume", action="store_true", help="keep points of earlier results, run the rest")
    ap.add_argument("--pictures", action="store_true",
                    help="also write docs/lightmap_crops.png (ours, Cycles, Cycles + OIDN, reference)")
    ap.add_argument("--no-report", action="store_true", help="run the scenes, do not write docs/")
    ap.add_argument("--score-only", action="store_true",
                    help="with --resume: score the points already timed, time no new ones")
    ap.add_argument("--ours", default=None,
                    help="comma-separated points of ours instead of the presets, e.g. PREVIEW:hierarchical or "
                         "MEDIUM:hierarchical:link_tolerance=3e-4;relink_rounds=1 (core.Settings overrides)")
    ap.add_argument("--sweep-first", action="store_true",
                    help="if the reference is not cached yet, time the sweep now and score it later (--resume)")
    args = ap.parse_args(argv)
    names = args.scenes or [n for n in SCENES if (ROOT / SCENES[n]["blend"]).exists()]
    unknown = [n for n in names if n not in SCENES]
    if unknown:
        print(f"unknown scene(s) {unknown}; known: {list(SCENES)}", file=sys.stderr)
        return 2
    if not args.report:
        for name in names:
            run_scene(name, quick=args.quick, reference_only=args.reference_only, resume=args.resume,
                      sweep_first=args.sweep_first, score_only=args.score_only,
                      ours=args.ours.split(",") if args.ours else None)
    if args.reference_only or args.no_report:
        return 0
    if args.pictures:
        write_pictures()
    results = [json.loads((CACHE / f"results_{n}.json").read_text())
               for n in SCENES if (CACHE / f"results_{n}.json").exists()]
    results = [r for r in results if "reference" in r]
    for r in results:        # points timed before their reference existed and not scored yet
        for key in ("cycles", "cycles_oidn", "ours"):
            r[key] = [e for e in r.get(key, []) if "error_median" in e]
    write_report(results)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
