"""Speed against error: our lightmap bake and Cycles' bake on the same lightmap layout (bpy module).

For each sample scene: open its .blend, export it to a core.Scene (radiosity_addon.export),
unwrap it once with core.lightmap (one atlas per object), write that layout into every object as
the UV map "BenchLightmap", then
  * bake a Cycles reference (DIFFUSE, Direct + Indirect, clamping and adaptive sampling off,
    64 bounces, ``ref_spp`` samples, seed 0) and check its own error with a second, independent
    bake at ref_spp / 4 (seed 2): with independent noise, err(N/4 vs N)^2 = e_{N/4}^2 + e_N^2 =
    5 e_N^2, so the reference's own error is e_N = err / sqrt(5);
  * sweep Cycles' sample count (seed 1; same settings) and our quality presets (core.solve +
    core.lightmap.bake_lightmaps on the same layout, LIGHT values), recording seconds and the
    error of bench.metrics (per object relative RMSE, median and area-weighted mean).
Seconds: Cycles' = the bake calls only (bench.cycles_bake); ours = solve + lightmap bake (the
unwrap is shared, its time reported apart); points under 10 s are the median of 3 runs. Both on
the same 2-core machine, 2 threads.

References (not the sweep points, which are timed afresh) are cached in bench/cache/ (keyed by scene, density, samples, seed, Blender version).
Results go to bench/cache/results_<scene>.json; ``--report`` (or the end of a full run) writes
docs/benchmarks.md and docs/speed_vs_error.png from every results file present.

Usage:
    .venv/bin/python bench/bench_vs_cycles.py                       # every scene, full sweep
    .venv/bin/python bench/bench_vs_cycles.py cornell_box --quick   # fewer points
    .venv/bin/python bench/bench_vs_cycles.py cornell_box --reference-only
    .venv/bin/python bench/bench_vs_cycles.py cornell_box --resume   # run only missing points
    .venv/bin/python bench/bench_vs_cycles.py --report
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from bench.metrics import object_errors, relative_rmse  # noqa: E402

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
}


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
    bpy.ops.wm.open_mainfile(filepath=str(ROOT / cfg["blend"]))
    p = Prepared()
    p.name = name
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
    log(f"{name}: {p.scene.T} triangles, {len(p.objects)} objects baked "
        f"({sum(w * h for w, h in p.resolution.values())} texels), skipped {p.skipped or 'none'}, "
        f"unwrap {p.unwrap_seconds:.2f} s")
    return p


# ---------------------------------------------------------------- Cycles

def cycles_bake(p, spp, seed, cache=True):
    """Cycles' bake of the prepared scene: (images, masks, seconds), cached on disk if ``cache``."""
    import bpy
    from bench.cycles_bake import bake_diffuse

    cfg = SCENES[p.name]
    key = (f"{p.name}_tpm{cfg['texels_per_meter']:g}_spp{spp}_seed{seed}_"
           f"b{BOUNCES}_{bpy.app.version_string.replace(' ', '')}")
    path = CACHE / f"cycles_{key}.npz"
    if cache and path.exists():
        d = np.load(path, allow_pickle=False)
        names = [str(n) for n in d["names"]]
        return ({n: d[f"img_{i}"] for i, n in enumerate(names)},
                {n: d[f"mask_{i}"] for i, n in enumerate(names)}, float(d["seconds"]))
    names = list(p.objects.values())
    res = bake_diffuse(names, uv_map=UV_NAME, resolution=p.resolution, samples=spp, seed=seed,
                       max_bounces=BOUNCES, diffuse_bounces=BOUNCES, threads=2)
    if not cache:
        return res.images, res.masks, res.seconds
    CACHE.mkdir(parents=True, exist_ok=True)
    arrays = {f"img_{i}": res.images[n] for i, n in enumerate(names)}
    arrays.update({f"mask_{i}": res.masks[n] for i, n in enumerate(names)})
    np.savez_compressed(path, names=np.array(names), seconds=res.seconds, **arrays)
    return res.images, res.masks, res.seconds


# ---------------------------------------------------------------- ours

def ours_bake(p, quality):
    """Our solve + lightmap bake: ({name: image}, {name: covered mask}, seconds, stats dict)."""
    import core
    from core import lightmap as lm

    settings = core.Settings.from_quality(quality, diagonal=p.scene.diagonal)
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
                 elements=int(sol.stats.n_elements), patches=int(sol.stats.n_patches),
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


# ---------------------------------------------------------------- the run

def run_scene(name, quick=False, reference_only=False, resume=False):
    """Run one scene's reference, Cycles sweep and our presets; save results after every point.

    resume : keep the points of an earlier (partial) results file of this scene and run only the
    missing ones (the machine is shared and some points take minutes).
    """
    cfg = SCENES[name]
    path = CACHE / f"results_{name}.json"
    earlier = json.loads(path.read_text()) if (resume and path.exists()) else {}
    p = prepare(name)
    out = dict(scene=name, blend=cfg["blend"], texels_per_meter=cfg["texels_per_meter"],
               objects=list(p.objects.values()), skipped=p.skipped, areas=p.areas,
               texels=int(sum(w * h for w, h in p.resolution.values())),
               triangles=int(p.scene.T), unwrap_seconds=p.unwrap_seconds, machine=machine())

    # The reference and its own error, from an independent bake at a quarter of its samples.
    N = cfg["ref_spp"]
    log(f"{name}: Cycles reference {N} spp")
    ref_img, ref_mask, ref_s = cycles_bake(p, N, seed=0)
    log(f"{name}: reference check {N // 4} spp")
    chk_img, chk_mask, chk_s = cycles_bake(p, N // 4, seed=2)
    chk = errors(p, chk_img, chk_mask, ref_img, ref_mask)
    out["reference"] = dict(spp=N, seconds=ref_s, check_spp=N // 4, check_seconds=chk_s,
                            check_error_median=chk.median, check_error_area=chk.area_weighted,
                            own_error_median=chk.median / math.sqrt(5),
                            own_error_area=chk.area_weighted / math.sqrt(5))
    log(f"{name}: reference {ref_s:.1f} s; its own error ~{100 * chk.median / math.sqrt(5):.2f}% (median)")
    if reference_only:
        return out

    def save(partial=True):
        CACHE.mkdir(parents=True, exist_ok=True)
        out["partial"] = partial
        path.write_text(json.dumps(out, indent=1) + "\n")

    # Cycles' sample-count sweep (seed 1: independent of the reference's noise).
    out["cycles"] = []
    done = {r["spp"]: r for r in earlier.get("cycles", [])}
    for spp in (cfg["cycles_spp"][:3] if quick else cfg["cycles_spp"]):
        if spp in done:
            out["cycles"].append(done[spp])
            continue
        img, mask, secs = cycles_bake(p, spp, seed=1, cache=False)    # timed afresh every run
        secs, runs = _repeated(secs, lambda: cycles_bake(p, spp, seed=1, cache=False)[2])
        e = errors(p, img, mask, ref_img, ref_mask)
        out["cycles"].append(dict(spp=spp, seconds=secs, runs=runs, error_median=e.median,
                                  error_area=e.area_weighted, per_object=e.per_object,
                                  mean_ratio=e.mean_ratio, load=os.getloadavg()[0]))
        log(f"{name}: Cycles {spp:6d} spp {secs:8.2f} s  error median {100 * e.median:6.2f}%  "
            f"area {100 * e.area_weighted:6.2f}%")
        save()

    # Our presets on the same layout.
    out["ours"] = []
    done = {r["quality"]: r for r in earlier.get("ours", [])}
    for quality in (cfg["ours"][:2] if quick else cfg["ours"]):
        if quality in done:
            out["ours"].append(done[quality])
            continue
        img, mask, secs, stats = ours_bake(p, quality)
        secs, runs = _repeated(secs, lambda: ours_bake(p, quality)[2])
        e = errors(p, img, mask, ref_img, ref_mask)
        # Keep our images beside the reference's for diagnosis (bench/cache, not committed).
        np.savez_compressed(CACHE / f"ours_{name}_{quality}.npz", names=np.array(list(img)),
                            **{f"img_{i}": img[n] for i, n in enumerate(img)},
                            **{f"mask_{i}": mask[n] for i, n in enumerate(img)})
        out["ours"].append(dict(quality=quality, seconds=secs, runs=runs, error_median=e.median,
                                error_area=e.area_weighted, per_object=e.per_object,
                                mean_ratio=e.mean_ratio, load=os.getloadavg()[0], **stats))
        log(f"{name}: ours {quality:10s} {secs:8.2f} s  error median {100 * e.median:6.2f}%  "
            f"area {100 * e.area_weighted:6.2f}%  ({stats['elements']} elements)")
        save()
    save(partial=False)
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

def _interp_log(xs, ys, x):
    """log-log interpolation of y at x along a curve (xs increasing); None outside its range."""
    xs, ys = np.log(np.asarray(xs, float)), np.log(np.asarray(ys, float))
    lx = math.log(x)
    if lx < xs.min() or lx > xs.max():
        return None
    order = np.argsort(xs)
    return float(math.exp(np.interp(lx, xs[order], ys[order])))


def headline(res, target=0.05):
    """Speed-up at equal error and error ratio at equal time, against a fit of Cycles' sweep.

    Cycles' error falls like a power of its seconds (1/sqrt(spp) for Monte Carlo); the fit uses
    its sweep points whose error is at least 3x the reference's own (closer ones measure the
    reference). For each of our points: Cycles' seconds to reach our error / our seconds, and
    Cycles' error at our seconds / our error. ``target``: the same at a fixed error (5%), using
    our fastest point at or below it.
    """
    cyc = sorted(res.get("cycles", []), key=lambda r: r["seconds"])
    ours = sorted(res.get("ours", []), key=lambda r: r["seconds"])
    floor = 3.0 * res.get("reference", {}).get("own_error_median", 0.0)
    fit_pts = [r for r in cyc if r["error_median"] >= floor and r["seconds"] > 0]
    if len(fit_pts) < 2 or not ours:
        return {}
    cs = np.log([r["seconds"] for r in fit_pts])
    ce = np.log([r["error_median"] for r in fit_pts])
    slope, icpt = np.polyfit(cs, ce, 1)

    def cycles_seconds(err):
        return math.exp((math.log(err) - icpt) / slope)

    def cycles_error(sec):
        return math.exp(icpt + slope * math.log(sec))

    out = dict(cycles_fit_slope=float(slope), cycles_fit_points=len(fit_pts))
    s_lo, s_hi = math.exp(cs.min()), math.exp(cs.max())
    e_lo, e_hi = math.exp(ce.min()), math.exp(ce.max())
    ok = [r for r in ours if r["error_median"] <= target]
    if ok:
        best = min(ok, key=lambda r: r["seconds"])
        out.update(target=target, ours_quality_at_target=best["quality"],
                   ours_seconds_at_target=best["seconds"], cycles_seconds_at_target=cycles_seconds(target),
                   speedup_at_target=cycles_seconds(target) / best["seconds"])
    out["points"] = [
        dict(quality=r["quality"], seconds=r["seconds"], ours=r["error_median"],
             cycles_seconds_same_error=cycles_seconds(r["error_median"]),
             speedup=cycles_seconds(r["error_median"]) / r["seconds"],
             cycles_error_same_time=cycles_error(r["seconds"]),
             error_ratio=cycles_error(r["seconds"]) / r["error_median"],
             extrapolated_seconds=not (e_lo <= r["error_median"] <= e_hi),
             extrapolated_error=not (s_lo <= r["seconds"] <= s_hi),
             below_reference=cycles_error(r["seconds"]) < floor)
        for r in ours if r["error_median"] > 0]
    return out


def write_report(results):
    """docs/benchmarks.md and docs/speed_vs_error.png from the results dicts."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    DOCS.mkdir(exist_ok=True)
    fig, ax = plt.subplots(figsize=(7, 5), dpi=120)
    colours = dict(cornell_box="C0", sun_room="C1", computer_room="C2")
    for res in results:
        c = colours.get(res["scene"], None)
        if res.get("cycles"):
            cyc = sorted(res["cycles"], key=lambda r: r["seconds"])
            ax.loglog([r["seconds"] for r in cyc], [100 * r["error_median"] for r in cyc], "s--",
                      color=c, label=f"Cycles, {res['scene']}")
        if res.get("ours"):
            ours = sorted(res["ours"], key=lambda r: r["seconds"])
            ax.loglog([r["seconds"] for r in ours], [100 * r["error_median"] for r in ours], "o-",
                      color=c, label=f"ours, {res['scene']}")
            for r in ours:
                ax.annotate(r["quality"].lower(), (r["seconds"], 100 * r["error_median"]),
                            fontsize=7, xytext=(3, 3), textcoords="offset points")
        ref = res.get("reference", {})
        if ref:
            ax.axhline(100 * ref["own_error_median"], color=c, lw=0.6, ls=":")
    ax.axhline(5.0, color="grey", lw=0.8)
    from matplotlib.ticker import FuncFormatter
    ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    ax.yaxis.set_minor_formatter(FuncFormatter(lambda v, _: f"{v:g}" if f"{v:g}"[0] in "1235" else ""))
    ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    ax.set_xlabel("seconds (2 cores)")
    ax.set_ylabel("error: median over objects of RMSE / mean (%)")
    ax.set_title("Lightmap error against time, ours and Cycles' bake, same layout")
    ax.grid(True, which="both", lw=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(DOCS / "speed_vs_error.png")
    plt.close(fig)
    diagnostics = {}
    for res in results:
        if res.get("ours"):
            q = res["ours"][-1]["quality"]
            path = write_diagnostic(res["scene"], q)
            if path is not None:
                diagnostics[res["scene"]] = path.name

    lines = ["# Benchmarks: our lightmap bake against Cycles' bake", "",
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
        f"2 threads, clamping off, adaptive sampling off, {BOUNCES} bounces, seconds = the bake "
        "calls only. Ours: `core.solve` with `Settings.from_quality(...)` + "
        "`core.lightmap.bake_lightmaps` (LIGHT), 2 threads (core.Settings' default), seconds = "
        "solve + lightmap bake (the shared unwrap is listed apart). A point whose first run takes "
        f"under {REPEAT_BELOW:g} s is run {REPEATS} times and its median time listed (either baker). "
        "Error (bench/metrics.py): per object, RMSE over the texels both bakes "
        "cover divided by the reference's mean there; median and area-weighted mean over objects.",
        "",
        "Reference check: the reference is baked at N samples (seed 0) and again at N/4 (seed 2). "
        "Their noise is independent, so err(N/4 vs N)^2 = 5 e_N^2 and the reference's own error is "
        "e_N = err / sqrt(5); it is listed per scene and drawn as a dotted line. Errors near it are "
        "limited by the reference, not by the method.", ""]
    lines += ["![speed vs error](speed_vs_error.png)", ""]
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
                  f"{100 * ref['own_error_area']:.2f}%).", "",
                  "| baker | setting | seconds | error median | error area-weighted |",
                  "|---|---|---:|---:|---:|"]
        for r in res.get("cycles", []):
            lines.append(f"| Cycles | {r['spp']} spp | {r['seconds']:.2f} | {100 * r['error_median']:.2f}% "
                         f"| {100 * r['error_area']:.2f}% |")
        for r in res.get("ours", []):
            lines.append(f"| ours | {r['quality']} ({r['elements']} elements) | {r['seconds']:.2f} "
                         f"| {100 * r['error_median']:.2f}% | {100 * r['error_area']:.2f}% |")
        h = headline(res)
        lines.append("")
        if h.get("speedup_at_target"):
            lines.append(f"At {100 * h['target']:.0f}% error: ours ({h['ours_quality_at_target']}) "
                         f"{h['ours_seconds_at_target']:.2f} s, Cycles about {h['cycles_seconds_at_target']:.1f} s "
                         f"(power-law fit of {h['cycles_fit_points']} sweep points, slope "
                         f"{h['cycles_fit_slope']:.2f}): **{h['speedup_at_target']:.0f}x faster**.")
        elif h:
            lines.append(f"None of our presets reached {100 * 0.05:.0f}% error on this scene.")
        for q in h.get("points", []):
            xs = " (extrapolated)" if q["extrapolated_seconds"] else ""
            xe = " (extrapolated" + (", below 3x the reference's own error: not measurable here)"
                                     if q["below_reference"] else ")") if q["extrapolated_error"] else ""
            lines.append(f"- {q['quality']}: {100 * q['ours']:.2f}% in {q['seconds']:.2f} s. Cycles needs about "
                         f"{q['cycles_seconds_same_error']:.1f} s{xs} for that error: ours is {q['speedup']:.2f}x "
                         f"as fast. In the same time Cycles has about {100 * q['cycles_error_same_time']:.1f}%{xe}: "
                         f"{q['error_ratio']:.2f}x our error.")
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
    ours_path = CACHE / f"ours_{name}_{quality}.npz"
    if not (res_path.exists() and ours_path.exists()):
        return None
    res = json.loads(res_path.read_text())
    refs = sorted(CACHE.glob(f"cycles_{name}_tpm{res['texels_per_meter']:g}_spp{res['reference']['spp']}_seed0_*.npz"))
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
    path = DOCS / f"bench_{name}_{quality.lower()}.png"
    fig.savefig(path)
    plt.close(fig)
    return path


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("scenes", nargs="*", help=f"scenes to run (default: all of {list(SCENES)})")
    ap.add_argument("--quick", action="store_true", help="fewer sweep points")
    ap.add_argument("--reference-only", action="store_true", help="only bake (cache) the references")
    ap.add_argument("--report", action="store_true", help="only write the report from cached results")
    ap.add_argument("--resume", action="store_true", help="keep points of earlier results, run the rest")
    args = ap.parse_args(argv)
    names = args.scenes or [n for n in SCENES if (ROOT / SCENES[n]["blend"]).exists()]
    unknown = [n for n in names if n not in SCENES]
    if unknown:
        print(f"unknown scene(s) {unknown}; known: {list(SCENES)}", file=sys.stderr)
        return 2
    if not args.report:
        for name in names:
            run_scene(name, quick=args.quick, reference_only=args.reference_only, resume=args.resume)
    if args.reference_only:
        return 0
    results = [json.loads((CACHE / f"results_{n}.json").read_text())
               for n in SCENES if (CACHE / f"results_{n}.json").exists()]
    write_report(results)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
