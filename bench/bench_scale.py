"""How a bake's cost grows with the scene: furnished offices of 2k to 1M triangles, baked end to end.

For each size: generate the office (sample_blends/make_office.py, in a child process) into
build/scale/, then bake it as a user would, in a child process, with the batch command line

    .venv/bin/python tools/radiosity_cli.py bake <blend> --output <dir>/ --target IMAGE_TEXTURES
        --quality PREVIEW --texels-per-meter 8 [--set key=value ...]

and measure from outside that process: wall seconds, peak RSS (the child's own ru_maxrss from
os.wait4, checked against /proc/<pid>/status VmHWM polled while it runs). From the bake's own
``RADIOSITY_STATS {json}`` line (radiosity_addon/cli.py): seconds per stage (export, the core's
stages as core.Stats.seconds names them, lightmaps, write, save), every count core.Stats has
(elements, patches, links if a solver reports them ...), texels, and what core.estimate predicted
before allocating. A refusal (or a failure, or the time limit) is a result: its message is kept.

Sizes (N x N desk clusters; plants of 1,280 triangles unless said):
    1, 2, 4, 8   N = 1, 2, 4, 8: 1,966, 7,528, 29,704, 118,264 triangles
    1m           N = 8 with 15,000-triangle plants: about 1.0M triangles (denser plants, not a
                 larger N: the object count stays 327)

Results go to build/scale/results_<tag>.json (tag: quality and overrides); docs/scale.md and
docs/scale.png (log-log time and memory against triangles, with fitted exponents) are written
from them at the end, or alone with ``--report``.

Usage:
    .venv/bin/python bench/bench_scale.py                                # all sizes, PREVIEW
    .venv/bin/python bench/bench_scale.py --sizes 1,2 --quality MEDIUM
    .venv/bin/python bench/bench_scale.py --set method=hierarchical --md docs/scale_hier.md --png docs/scale_hier.png
    .venv/bin/python bench/bench_scale.py --report                       # docs from the last results
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BUILD = ROOT / "build" / "scale"
DOCS = ROOT / "docs"
PYTHON = ROOT / ".venv" / "bin" / "python"

#: name -> (clusters per side, triangles per plant)
SIZES = {"1": (1, 1280), "2": (2, 1280), "4": (4, 1280), "8": (8, 1280), "1m": (8, 15000)}
TEXELS_PER_METER = 8.0
#: Seconds each bake may take before it is stopped (so the bench always finishes).
TIME_LIMIT = 900.0
#: Preferred order of stage columns; stages not listed follow in the order they appear.
STAGE_ORDER = ["export", "estimate", "meshing", "refinement", "direct lights", "form factors", "solve", "near detail",
               "lightmaps", "write", "save"]


def log(msg):
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


def tag_of(quality, overrides):
    text = quality + "".join(f"_{o}" for o in overrides)
    return re.sub(r"[^A-Za-z0-9_.=-]+", "_", text).replace("=", "-")


# ---------------------------------------------------------------- running one size

def generate(name, python, reuse=False):
    """The office .blend of size ``name`` in build/scale/; returns (path, triangles, objects, seconds)."""
    n, plant = SIZES[name]
    path = BUILD / f"office_{name}.blend"
    meta = path.with_suffix(".json")
    if reuse and path.exists() and meta.exists():
        m = json.loads(meta.read_text())
        if m.get("n") == n and m.get("plant_triangles") == plant:
            return path, m["triangles"], m["objects"], m["seconds"]
    BUILD.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    proc = subprocess.run([str(python), str(ROOT / "sample_blends" / "make_office.py"), "--n", str(n),
                           "--plant-triangles", str(plant), "--out", str(path)],
                          cwd=ROOT, capture_output=True, text=True)
    seconds = time.perf_counter() - t0
    found = re.search(r"wrote .*: ([\d,]+) triangles, (\d+) objects", proc.stderr)
    if proc.returncode != 0 or not found:
        raise RuntimeError(f"make_office.py --n {n} failed ({proc.returncode}):\n{proc.stderr[-2000:]}")
    tris, objects = int(found.group(1).replace(",", "")), int(found.group(2))
    meta.write_text(json.dumps(dict(n=n, plant_triangles=plant, triangles=tris, objects=objects, seconds=seconds)))
    return path, tris, objects, seconds


def _vm_kb(pid):
    """(VmRSS, VmHWM) of process ``pid`` in kB from /proc (None where unreadable)."""
    got = {}
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith(("VmRSS:", "VmHWM:")):
                    got[line[:5]] = int(line.split()[1])
    except OSError:
        pass
    return got.get("VmRSS"), got.get("VmHWM")


def _stage_of(line):
    """The stage a progress line of the CLI names ("radiosity [f]:  60.0%  lightmaps: ..." -> "lightmaps")."""
    m = re.match(r"radiosity \[.*?\]:\s+[\d.]+%\s+(.*)", line)
    if not m:
        return None
    text = m.group(1)
    return (text.split(":")[0] if ":" in text else text)[:40]


def bake(blend, outdir, python, quality, overrides, time_limit):
    """Bake ``blend`` with the command line in a child process; returns a dict of what was measured."""
    outdir.mkdir(parents=True, exist_ok=True)
    cmd = [str(python), str(ROOT / "tools" / "radiosity_cli.py"), "bake", str(blend), "--output", str(outdir) + os.sep,
           "--target", "IMAGE_TEXTURES", "--quality", quality, "--texels-per-meter", str(TEXELS_PER_METER)]
    for o in overrides:
        cmd += ["--set", o]
    out_path, err_path = outdir / "stdout.txt", outdir / "stderr.txt"
    load = os.getloadavg()
    t0 = time.perf_counter()
    with open(out_path, "w") as out, open(err_path, "w") as err:
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=out, stderr=err)
        hwm, timed_out, status, usage = None, False, 0, None
        # Poll: the child's RSS and its peak (VmHWM) while it runs, with the stage its progress
        # lines (stderr) were in when the RSS peaked; os.wait4 gives its ru_maxrss at the end.
        peak_rss, peak_stage, stage, err_tail = 0, None, "start", ""
        reader = open(err_path, errors="replace")
        while True:
            pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
            if pid == proc.pid:
                break
            err_tail += reader.read()
            *done, err_tail = err_tail.split("\n")
            for line in done:
                stage = _stage_of(line) or stage
            rss, high = _vm_kb(proc.pid)
            hwm = high or hwm
            if rss and rss > peak_rss:
                peak_rss, peak_stage = rss, stage
            if time.perf_counter() - t0 > time_limit:
                timed_out = True
                proc.send_signal(signal.SIGKILL)
                _, status, usage = os.wait4(proc.pid, 0)
                break
            time.sleep(0.25)
        proc.returncode = os.waitstatus_to_exitcode(status)
        reader.close()
    wall = time.perf_counter() - t0
    stats = None
    for line in out_path.read_text(errors="replace").splitlines():
        if line.startswith("RADIOSITY_STATS "):
            stats = json.loads(line[len("RADIOSITY_STATS "):])
    rec = dict(command=" ".join(cmd[1:]), returncode=proc.returncode, wall=wall, timed_out=timed_out,
               rss_bytes=usage.ru_maxrss * 1024 if usage else None,
               cpu_seconds=usage.ru_utime + usage.ru_stime if usage else None,
               vmhwm_bytes=hwm * 1024 if hwm else None, peak_stage=peak_stage, load_before=list(load),
               report=stats)
    if timed_out:
        rec["message"] = f"stopped at the time limit ({time_limit:.0f} s)"
    elif stats is None:
        rec["message"] = f"no RADIOSITY_STATS line (exit {proc.returncode}): " + \
            err_path.read_text(errors="replace")[-500:]
    else:
        rec["message"] = stats.get("message", "")
    rec["ok"] = bool(stats and stats.get("ok")) and not timed_out
    return rec


# ---------------------------------------------------------------- the report

def _fit(xs, ys):
    """Exponent and factor of y = a x^k by least squares in log-log (None with fewer than 2 points)."""
    pts = [(math.log(x), math.log(y)) for x, y in zip(xs, ys) if x and y and x > 0 and y > 0]
    if len(pts) < 2 or len({p[0] for p in pts}) < 2:
        return None
    mx = sum(p[0] for p in pts) / len(pts)
    my = sum(p[1] for p in pts) / len(pts)
    k = sum((p[0] - mx) * (p[1] - my) for p in pts) / sum((p[0] - mx) ** 2 for p in pts)
    return k, math.exp(my - k * mx)


def _stage_columns(rows):
    seen = []
    for r in rows:
        for k in ((r.get("report") or {}).get("seconds") or {}):
            if k not in seen and k not in ("total", "core"):
                seen.append(k)
    return [k for k in STAGE_ORDER if k in seen] + [k for k in seen if k not in STAGE_ORDER]


def _count_fields(rows):
    """Integer counts core.Stats reported (n_elements, n_patches, links ...), in a stable order."""
    seen = []
    for r in rows:
        for k, v in ((r.get("report") or {}).get("stats") or {}).items():
            if isinstance(v, int) and not isinstance(v, bool) and k not in seen:
                seen.append(k)
            elif isinstance(v, (dict, list)) and "link" in k and k not in seen:
                seen.append(k)
    return seen


def _gb(b):
    return f"{b / 2 ** 30:.2f}" if b else "-"


def _result_word(r):
    if r["ok"]:
        return "baked"
    if r.get("timed_out"):
        return "time limit"
    msg = r.get("message", "")
    return "refused" if msg.startswith("Too many") or "limit" in msg else "failed"


def write_report(data, md_path, png_path):
    rows = data["rows"]
    stages = _stage_columns(rows)
    counts = _count_fields(rows)
    ok = [r for r in rows if r["ok"]]
    fit_t = _fit([r["triangles"] for r in ok], [r["wall"] for r in ok])
    fit_m = _fit([r["triangles"] for r in ok], [r["rss_bytes"] for r in ok])
    fit_c = _fit([r["triangles"] for r in ok], [r.get("cpu_seconds") for r in ok])
    lines = [
        "# Scale: bake cost against scene size",
        "",
        f"Written by `bench/bench_scale.py` ({data['date']}, code {data['commit']}, {data['machine']}). "
        f"Furnished offices from `sample_blends/make_office.py` (N x N desk clusters: desk, bevelled chair, "
        f"monitor, plant, emissive ceiling panel 2 cm under the ceiling; 0.1 m box walls, windows with "
        f"sun and sky), each baked end to end in a child process:",
        "",
        f"    {data['command_example']}",
        "",
        f"Quality {data['quality']}, {TEXELS_PER_METER:g} texels/m, overrides: "
        f"{', '.join(data['overrides']) or 'none'}; time limit {data['time_limit']:.0f} s per size. "
        "Wall seconds, CPU seconds (user + system) and peak RSS are measured from outside the process (the "
        "child's rusage from os.wait4). The machine has 2 cores shared with other work (load average before "
        "each bake in the last column): wall time on a loaded machine runs above CPU time, which moves less "
        "with the load (2 threads: CPU time can exceed wall time on an idle machine). "
        "Stage seconds, counts, texels and the estimate are the bake's own `RADIOSITY_STATS` line. The core's "
        "stages are as `core.Stats.seconds` names them ('solve' is the iteration; form factors computed "
        "during it are booked under 'form factors').",
        "",
    ]
    head = ["size", "triangles", "objects", "result", "solver", "wall s", "CPU s"] + [f"{s} s" for s in stages] + \
        ["peak RSS GB", "RSS peaked in", "elements", "patches", "texels", "estimate: elements x patches (or links), GB",
         "load"]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        rep = r.get("report") or {}
        sec = rep.get("seconds") or {}
        st = rep.get("stats") or {}
        est = rep.get("estimate") or {}
        lm = rep.get("lightmaps") or {}
        cells = [f"{r['size']} (N={r['n']}, plants {r['plant_triangles']:,})", f"{r['triangles']:,}", str(r["objects"]),
                 _result_word(r), (rep.get("settings") or {}).get("method") or "-", f"{r['wall']:.1f}",
                 f"{r['cpu_seconds']:.1f}" if r.get("cpu_seconds") is not None else "-"]
        cells += [f"{sec[s]:.1f}" if s in sec else "-" for s in stages]
        cells += [_gb(r.get("rss_bytes")), r.get("peak_stage") or "-",
                  f"{st['n_elements']:,}" if "n_elements" in st else "-",
                  f"{st['n_patches']:,}" if "n_patches" in st else "-",
                  f"{lm['texels']:,}" if "texels" in lm else "-",
                  (f"{est['elements']:,} x {est['patches']:,}, {est['bytes'] / 2 ** 30:.1f}" if est.get("patches")
                   else f"{est.get('links', 0):,} links, {est['bytes'] / 2 ** 30:.1f}" if est else "-"),
                  f"{r['load_before'][0]:.1f}"]
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    if fit_t:
        lines.append(f"**Fitted exponents** (least squares in log-log over the {len(ok)} sizes that baked, "
                     f"{ok[0]['triangles']:,} to {ok[-1]['triangles']:,} triangles): wall time ~ triangles^"
                     f"{fit_t[0]:.2f}" + (f", CPU time ~ triangles^{fit_c[0]:.2f}" if fit_c else "")
                     + f", peak RSS ~ triangles^{fit_m[0]:.2f}."
                     + (" Two points only: a slope through them, not a fit that could show curvature."
                        if len(ok) == 2 else ""))
    else:
        lines.append("**Fitted exponents**: fewer than two sizes baked, no fit.")
    lines.append("")
    for r in ok:
        rep = r.get("report") or {}
        sec = {k: v for k, v in (rep.get("seconds") or {}).items() if k in stages}
        st, est = rep.get("stats") or {}, rep.get("estimate") or {}
        if not sec:
            continue
        top = sorted(sec.items(), key=lambda kv: -kv[1])[:2]
        text = ", ".join(f"{k} {v:.1f} s ({100 * v / r['wall']:.0f} %)" for k, v in top)
        if est.get("elements") and st.get("n_elements"):
            text += (f"; elements {st['n_elements']:,} against {est['elements']:,} estimated, patches "
                     f"{st.get('n_patches', 0):,} against {est.get('patches', 0):,}")
        if est.get("bytes") and r.get("rss_bytes"):
            text += (f"; peak RSS {_gb(r['rss_bytes'])} GB (in {r.get('peak_stage') or '?'}) against the estimate's "
                     f"{_gb(est['bytes'])} GB for the solver's arrays")
        lines.append(f"- size {r['size']}: largest stages {text}.")
    lines.append("")
    not_ok = [r for r in rows if not r["ok"]]
    if not_ok:
        lines += ["**Refusals and failures** (messages as the bake printed them):", ""]
        for r in not_ok:
            lines.append(f"- size {r['size']} ({r['triangles']:,} triangles, {_result_word(r)} after "
                         f"{r['wall']:.1f} s, peak RSS {_gb(r.get('rss_bytes'))} GB): {r.get('message', '')}")
        lines.append("")
    if counts:
        lines += ["Every count `core.Stats` reported, per size that reached the solve:", "",
                  "| size | " + " | ".join(counts) + " |", "|---|" + "---|" * len(counts)]
        for r in rows:
            st = (r.get("report") or {}).get("stats")
            if not st:
                continue
            lines.append(f"| {r['size']} | " + " | ".join(
                (f"{st[c]:,}" if isinstance(st.get(c), int) else json.dumps(st.get(c))) if c in st else "-"
                for c in counts) + " |")
        lines.append("")
    lines += [f"![time and memory against triangles]({png_path.name})", "",
              "Regenerate: `make bench-scale` (all sizes, PREVIEW), or `.venv/bin/python bench/bench_scale.py "
              "--sizes 1,2 --quality MEDIUM --set key=value ...`; `--report` rewrites this page from "
              "build/scale/results_<tag>.json.", ""]
    md_path.write_text("\n".join(lines))
    _plot(rows, fit_t, fit_m, png_path, data)
    log(f"wrote {md_path} and {png_path} ({png_path.stat().st_size / 1024:.0f} kB)")


def _plot(rows, fit_t, fit_m, png_path, data):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, (ax_t, ax_m) = plt.subplots(1, 2, figsize=(10, 4.2), dpi=90)
    ok = [r for r in rows if r["ok"]]
    bad = [r for r in rows if not r["ok"]]
    for ax, key, fit, label in ((ax_t, "wall", fit_t, "wall seconds"), (ax_m, "rss_bytes", fit_m, "peak RSS (GB)")):
        scale = 1.0 if key == "wall" else 2.0 ** -30
        ax.loglog([r["triangles"] for r in ok], [r[key] * scale for r in ok], "o-", color="C0", label="baked")
        if key == "wall" and any(r.get("cpu_seconds") for r in ok):
            ax.loglog([r["triangles"] for r in ok], [r.get("cpu_seconds") for r in ok], "^-", color="C2",
                      alpha=0.7, label="baked: CPU seconds (user + system)")
        if bad:
            ax.loglog([r["triangles"] for r in bad], [max(r[key] or 0, 1e-3) * scale for r in bad], "x", color="C3",
                      markersize=9, mew=2, label="refused / failed (its time or RSS until then)")
            for r in bad:
                ax.annotate(_result_word(r), (r["triangles"], max(r[key] or 0, 1e-3) * scale),
                            textcoords="offset points", xytext=(4, 6), fontsize=8, color="C3")
        if fit:
            xs = [min(r["triangles"] for r in ok), max(r["triangles"] for r in ok)]     # no extrapolation
            ax.loglog(xs, [fit[1] * x ** fit[0] * scale for x in xs], "--", color="C0", alpha=0.5,
                      label=f"fit over baked: exponent {fit[0]:.2f}")
        if key == "rss_bytes":
            est = [(r["triangles"], (r.get("report") or {}).get("estimate", {}).get("bytes")) for r in rows]
            est = [(t, b) for t, b in est if b]
            if est:
                ax.loglog([t for t, _ in est], [b * scale for _, b in est], "s:", color="C1", markersize=4,
                          label="core.estimate (solver bytes, before allocating)")
            budgets = [((r.get("report") or {}).get("settings") or {}).get("memory_budget") for r in rows]
            budget = next((b for b in budgets if b), None)
            if budget:
                ax.axhline(budget * scale, color="grey", lw=0.8, ls="-.", label="memory budget")
        ax.set_xlabel("triangles")
        ax.set_ylabel(label)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7, loc="best")
    fig.suptitle(f"Office scale bench: {data['quality']}, {TEXELS_PER_METER:g} texels/m"
                 + (f", {', '.join(data['overrides'])}" if data["overrides"] else ""), fontsize=10)
    fig.tight_layout()
    fig.savefig(png_path)
    plt.close(fig)


# ---------------------------------------------------------------- main

def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sizes", default=",".join(SIZES), help=f"comma-separated, of {', '.join(SIZES)}")
    parser.add_argument("--quality", default="PREVIEW", choices=["PREVIEW", "MEDIUM", "HIGH", "PRODUCTION"])
    parser.add_argument("--set", action="append", default=[], dest="overrides", metavar="KEY=VALUE",
                        help="core.Settings override passed to the command line (repeatable)")
    parser.add_argument("--time-limit", type=float, default=TIME_LIMIT, help="seconds per bake (default 900)")
    parser.add_argument("--python", default=str(PYTHON), help="the bpy venv's python (default .venv)")
    parser.add_argument("--reuse", action="store_true", help="reuse generated .blend files of the same size")
    parser.add_argument("--report", action="store_true", help="only write the docs from the saved results")
    parser.add_argument("--md", default=str(DOCS / "scale.md"))
    parser.add_argument("--png", default=str(DOCS / "scale.png"))
    args = parser.parse_args(argv)
    sizes = [s.strip() for s in args.sizes.split(",") if s.strip()]
    unknown = [s for s in sizes if s not in SIZES]
    if unknown:
        parser.error(f"unknown size(s) {unknown}; choose from {', '.join(SIZES)}")
    tag = tag_of(args.quality, args.overrides)
    results_path = BUILD / f"results_{tag}.json"
    if args.report:
        data = json.loads(results_path.read_text())
        write_report(data, Path(args.md), Path(args.png))
        return 0
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                            text=True).stdout.strip() or "?"
    dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT, capture_output=True,
                           text=True).stdout.strip()
    data = dict(date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), commit=commit + ("+changes" if dirty else ""),
                machine=f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}",
                quality=args.quality, overrides=args.overrides, time_limit=args.time_limit, rows=[],
                command_example=(f".venv/bin/python tools/radiosity_cli.py bake build/scale/office_<size>.blend "
                                 f"--output build/scale/out_<size>/ --target IMAGE_TEXTURES --quality {args.quality} "
                                 f"--texels-per-meter {TEXELS_PER_METER:g}"
                                 + "".join(f" --set {o}" for o in args.overrides)))
    for name in sizes:
        n, plant = SIZES[name]
        log(f"size {name}: generating N={n}, plants of {plant:,} triangles")
        blend, tris, objects, gen_seconds = generate(name, args.python, args.reuse)
        log(f"size {name}: {tris:,} triangles, {objects} objects ({gen_seconds:.0f} s); baking")
        rec = bake(blend, BUILD / f"out_{name}_{tag}", args.python, args.quality, args.overrides, args.time_limit)
        rec.update(size=name, n=n, plant_triangles=plant, triangles=tris, objects=objects, generate_seconds=gen_seconds)
        data["rows"].append(rec)
        log(f"size {name}: {_result_word(rec)} in {rec['wall']:.1f} s, peak RSS {_gb(rec['rss_bytes'])} GB"
            + ("" if rec["ok"] else f": {rec['message'][:200]}"))
        results_path.write_text(json.dumps(data, indent=1))
    write_report(data, Path(args.md), Path(args.png))
    return 0


if __name__ == "__main__":
    sys.exit(main())
