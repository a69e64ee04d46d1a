"""The "proximity" hard cases of issue 6 against Cycles: surfaces that nearly touch (bpy module).

"An emitter 1 cm under a ceiling, two walls meeting at 1 degree, a small element touching a large
one: within 5 % of a Cycles reference, no spikes." Each scene is built in bpy by
tools/make_cycles_proximity_refs.py (the same code that baked the cached references in
tests/data/cycles_proximity_<case>.npz: Cycles DIFFUSE Direct + Indirect, clamping and adaptive
sampling off, two seeds), exported with ``radiosity_addon.export``, solved at MEDIUM, and our
LIGHT value is evaluated with ``core.incoming_at`` at exactly the points Cycles' bake samples for
every texel (``texel_points``: +-1/4 texel around the centre, inside the centre's triangle).

  wedge    two 1 x 1 m walls at 1 degree, a sun 0.5 degrees above the floor wall shining into
           the opening; both inner faces baked (32 x 32).
  cube     a 5 cm cube resting on a 4 x 4 m floor in an open box under an area light; the 0.4 m
           floor tile around it (64 x 64, 6.25 mm texels) and the cube's faces (8 x 8 each).
  ceiling  the Cornell box (the light 1 cm under the ceiling, open front): its ceiling against
           the cached Cornell lightmap reference (tests/data/cycles_cornell_lightmap.npz, 65536
           spp), on the layout that reference was baked on.

Per baked surface: the mean of ours / Cycles within 5 % (the issue's bound), the per-texel
relative RMSE (RMSE over the texels / Cycles' mean) within the bound measured here plus margin,
and no spikes: every texel's ratio ours / Cycles below 1.5, outside the texels excluded below.
Texels excluded, and why:
  * cube: the 8 x 8 floor texels under the cube and the cube's bottom face (they touch each
    other: no light, invisible; the cube's outline lies on texel boundaries, so no other texel's
    samples reach the contact line);
  * ceiling: texels whose sample box (+-1/4 texel) comes within 1 cm (the gap) of the light's
    outline projected on the ceiling (13 texels): there H drops from ~2.3 x the light's radiance
    to ~0.1 x across about a centimetre, so the texel's value depends on where its samples land
    (measured there: mean ratio 0.99, ratio 0.92..1.04); and the outer ring of texels, where the
    ceiling meets the walls at 90 degrees (63 texels; another edge than the one this case is
    about; measured there: mean ratio 1.09-1.12, ratio 1.00..1.28, brighter in the corner line;
    with LightmapSettings.corner_detail = 2, 1.008-1.010: its own test at the end).
    The ceiling over the light (inside its outline, hidden by it from below) is its own group,
    "footprint": lit ~20 x more than the rest by the gap's interreflection, its texels' errors,
    measured against the rest's mean, would swamp the rest's (2 % there read as 8.5 % of the
    whole ceiling's RMSE, the figure this case used to report);
  * wedge: none (the texels next to the shared edge are compared: ratio 0.97 there).

Measured (December 2026, MEDIUM, bpy 5.0.1; ratio = ours / Cycles), with coplanar merging,
near-field detail (near receivers see a patch's elements, not its mean), gap rims and corner
gather (points within 1.5 texels of a surface standing on theirs take final gather, as the
lightmap bake does):
  wedge    both faces: mean 1.004, texel RMSE 2.6 %, ratio 0.94..1.24 (was 1.8 %, 0.94..1.16
           with MEDIUM's old, finer elements: 1600 elements now, 4399 then; with rims cut in
           this dark gap too it measured 1.1-1.2 %, but rims are kept for gaps with an emitter
           in front, where they pay; Cycles 16384 spp, noise 0.24 %)
  cube     with contact refinement (Settings.contact_levels, 5 at MEDIUM: the cube's faces and
           the floor round it split towards the contact line, 3169 -> 4984 elements, solve 0.6
           -> 1.3 s): floor tile mean 0.998, RMSE 1.05 %, ratio 0.68..1.18 (was 0.59..3.16); cube
           sides mean 0.994, RMSE 2.0 %, ratio 0.84..1.32 (was 10.4 %, worst 5.0; at HIGH 5.3 %,
           worst 3.6, was 8.3 % and 5.0 before buried floor elements larger than the cube were
           split); top exact (Cycles 16384 spp, noise 0.05-0.19 %)
  ceiling  away from the light: mean 0.989, RMSE 2.7-3.3 % (Cycles' own noise there 2.3 %),
           ratio 0.92..1.07; footprint: mean 0.998, RMSE 1.7-2.0 %, ratio 0.97..1.04 (was 3 %
           low before emitters took part in near detail; 0.9 % with Settings.gap_elements, on
           at HIGH); on the light's outline ratio 0.92..1.04 (Cycles 65536 spp). Two earlier
           figures (ratio 0.47 beside the light, RMSE 9.4-10.5 % over both groups) came from
           texels on the ceiling quad's diagonal: this harness took their centre at (0.5, 0.5),
           Blender's bake at (0.501, 0.502), so they sampled the other triangle than Cycles did.
Shortfalls, if any, are listed in XFAIL with their numbers.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from tools import make_cycles_proximity_refs as refs  # noqa: E402

DATA = ROOT / "tests" / "data"
MEAN_TOL = 0.05          # the bound
SPIKE = 1.5              # no texel above 1.5 x Cycles

HOLE = 1 / 1.5           # nor below 1 / 1.5 x Cycles (a dark halo is a spike too)

# (case, baked object, texel group) -> per-texel relative RMSE bound: what was measured (December
# 2026, MEDIUM, bpy 5.0.1 and 4.5.15 alike) plus margin, never above the 5 %.
RMSE_BOUND = {
    ("wedge", "WedgeFloor", "face"): 0.035,       # measured 2.60 % (1.84 % before this session)
    ("wedge", "WedgeLid", "face"): 0.035,         # measured 2.63 % (1.83 %)
    ("cube", "FloorTile", "around"): 0.03,        # measured 1.05 % (1.76 % before contact refinement)
    ("cube", "Cube", "sides"): 0.035,             # measured 2.02 % (10.4 % before contact refinement)
    ("cube", "Cube", "top"): 0.01,                # measured 0.04 %
    ("ceiling", "Ceiling", "away"): 0.04,         # measured 2.72-3.31 % (Cycles' noise 2.27 %)
    ("ceiling", "Ceiling", "footprint"): 0.03,    # measured 1.68-1.97 % (9.4-10.5 % for both, xfail, before)
}

# Where we are outside the bounds: (case, object, group, metric) -> the measured numbers.
XFAIL = {}


def _core():
    import core
    return core


def _reference(case):
    if case == "ceiling":
        npz, meta = refs.CORNELL["npz"], refs.CORNELL["json"]
    else:
        npz, meta = DATA / f"cycles_proximity_{case}.npz", DATA / f"cycles_proximity_{case}.json"
    if not npz.exists():
        pytest.skip(f"no cached Cycles reference {npz.name}; run tools/make_cycles_proximity_refs.py")
    return np.load(npz), json.loads(Path(meta).read_text())


def _build_ceiling():
    """The Cornell box in bpy on the reference's lightmap layout; {"Ceiling": (W, H)}, layout check."""
    from core import lightmap, samples
    from tools import make_cycles_lightmap_ref as cornell_ref

    _, meta = _reference("ceiling")
    objects = samples.cornell_box()
    order = list(objects)
    scene_arrays, names = samples.scene_from_objects(objects)
    layout = lightmap.unwrap(scene_arrays, cornell_ref.layout_settings(), names)
    sizes = cornell_ref.build_cornell(bpy, objects, layout, order)
    name = refs.CORNELL["object"]
    assert list(sizes[name]) == meta["objects"][name]["size"], (
        "the Cornell reference was baked on another layout: re-run tools/make_cycles_lightmap_ref.py")
    return {name: sizes[name]}, "Lightmap"


def _evaluate(case, corner_detail=0):
    """Build, export, solve at MEDIUM and evaluate every baked texel: dict with images and timings.
    corner_detail : as ``LightmapSettings.corner_detail`` (0, the default, or levels)."""
    from radiosity_addon import export
    core = _core()
    from core import lightmap as lm

    if case == "ceiling":
        sizes, uv_map = _build_ceiling()
    else:
        sizes, uv_map = refs.build_case(case), refs.UV_MAP
    t0 = time.perf_counter()
    scene, info = export.export_scene(bpy.context)
    t1 = time.perf_counter()
    sol = core.solve(scene, core.Settings.from_quality("MEDIUM"))
    t2 = time.perf_counter()
    images, geometry = {}, {}
    for name, (W, H) in sizes.items():
        ob = bpy.data.objects[name]
        tris = refs.bake_triangles(ob, uv_map)
        (exp,) = [o for o in info.objects if o.name == name]
        rows = exp.tri_start + np.arange(len(tris["positions"]))
        assert exp.tri_end - exp.tri_start == len(rows)
        assert np.allclose(scene.corners[rows], tris["positions"], atol=1e-6)
        tp = refs.texel_points(tris, W, H, sub=4)
        # The triangle under each point is known: pass it (a short probe ray could find the
        # other wall of the wedge first, 0.3 mm away at the first texel).
        value = core.incoming_at(sol, tp["points"], tp["normals"], triangles=rows[tp["tri"]], uv=tp["bary"])
        # As core.lightmap.bake_lightmaps does (gap_gather, corner_gather): final gather next to
        # a gap, and within 1.5 texels (at most an element) of a surface standing on this one.
        near = lm.near_gap(sol, tp["points"], tp["normals"], 2.0 * sol.settings.element_size)
        P, UV = tris["positions"], tris["uv"] * np.array([W, H])
        a3 = 0.5 * np.linalg.norm(np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]), axis=1)
        e1, e2 = UV[:, 1] - UV[:, 0], UV[:, 2] - UV[:, 0]
        a2 = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
        texel_m = np.sqrt(a3 / np.maximum(a2, 1e-300))[tp["tri"]]          # metres per texel
        reach = np.minimum(1.5 * texel_m, sol.settings.element_size)
        near |= lm.near_corner(scene, tp["points"], tp["normals"], reach)
        if near.any():
            value[near] = core.incoming_at(sol, tp["points"][near], tp["normals"][near], final_gather=True,
                                           triangles=rows[tp["tri"][near]], uv=tp["bary"][near],
                                           corner_detail=corner_detail)
        per_texel = np.stack([np.bincount(tp["owner"], tp["weight"] * value[:, c], len(tp["texel"]))
                              for c in range(3)], axis=1)
        img = np.zeros((H * W, 3))
        img[tp["texel"]] = per_texel
        have = np.zeros(H * W, bool)
        have[tp["texel"]] = True
        images[name] = (img.reshape(H, W, 3), have.reshape(H, W))
        # Texel centre positions (weighted sample centroid) for the exclusion masks.
        centroid = np.stack([np.bincount(tp["owner"], tp["weight"] * tp["points"][:, k], len(tp["texel"]))
                             for k in range(3)], axis=1)
        pos = np.full((H * W, 3), np.nan)
        pos[tp["texel"]] = centroid
        geometry[name] = pos.reshape(H, W, 3)
    t3 = time.perf_counter()
    return dict(images=images, geometry=geometry, sizes=sizes, scene=scene, sol=sol,
                seconds=dict(export=t1 - t0, solve=t2 - t1, texels=t3 - t2),
                elements=len(sol.element_area))


def _groups(case, name, H, W, pos):
    """{group: (H, W) bool} of the texels compared, with the exclusions of the module docstring."""
    every = np.ones((H, W), bool)
    if case == "wedge":
        return {"face": every}
    if case == "cube" and name == "FloorTile":
        c = 0.5 * refs.CUBE
        under = (np.abs(pos[..., 0]) < c) & (np.abs(pos[..., 1]) < c)
        return {"around": every & ~under}
    if case == "cube" and name == "Cube":
        face = np.full((H, W), -1)
        for f in range(6):
            col, row = f % 3, f // 3
            x0, y0 = col * refs.CUBE_STRIDE + 1, row * refs.CUBE_STRIDE + 1
            face[y0:y0 + refs.CUBE_TILE, x0:x0 + refs.CUBE_TILE] = f
        return {"sides": (face >= 0) & (face < 4), "top": face == 4}
    if case == "ceiling":
        from core import samples
        light = np.asarray(samples.cornell_box()["Light"]["positions"], float)
        (x0, y0), (x1, y1) = light[:, :2].min(axis=0), light[:, :2].max(axis=0)
        texel = 1.0 / json.loads(Path(refs.CORNELL["json"]).read_text())["texels_per_meter"]
        reach = 0.25 * texel + 0.01                      # the sample box + the gap
        x, y = pos[..., 0], pos[..., 1]
        inside_x, inside_y = (x > x0 - reach) & (x < x1 + reach), (y > y0 - reach) & (y < y1 + reach)
        near = ((np.abs(x - x0) < reach) | (np.abs(x - x1) < reach)) & inside_y
        near |= ((np.abs(y - y0) < reach) | (np.abs(y - y1) < reach)) & inside_x
        # The outer ring of texels (centres within 3/4 texel of the ceiling's boundary), where the
        # ceiling meets the walls at 90 degrees.
        wall = np.max(np.abs(pos[..., :2]), axis=-1) > 1.0 - 0.75 * texel
        # Inside the outline: the ceiling over the light, hidden by it from below, lit ~20 x more
        # than the rest (the 1 cm gap's interreflection): its own group, so that its texels'
        # error is measured against its own level and does not swamp the rest's.
        footprint = inside_x & inside_y & ~near & ~wall
        return {"away": every & ~near & ~wall & ~footprint, "footprint": footprint, "on_outline": near,
                "wall_edge": wall & ~near}
    raise KeyError((case, name))


def _figures(ours, cyc, half):
    """Mean ratio (3,), relative RMSE (3,), worst / lowest ratio (channel sum), Cycles' noise."""
    mean_ratio = ours.mean(axis=0) / cyc.mean(axis=0)
    rmse = np.sqrt(np.mean((ours - cyc) ** 2, axis=0)) / cyc.mean(axis=0)
    ratio = ours.sum(axis=1) / np.maximum(cyc.sum(axis=1), 1e-12)
    noise = float(np.sqrt(np.mean(half ** 2)) / cyc.mean())
    return dict(mean_ratio=mean_ratio, rmse=rmse, worst=float(ratio.max()), lowest=float(ratio.min()),
                noise=noise, texels=len(ours), ratio=ratio)


_CACHE = {}


def case_figures(case, corner_detail=0):
    """{(object, group): figures} for ``case``, computed once per session."""
    key = (case, corner_detail)
    if key in _CACHE:
        return _CACHE[key]
    ref, meta = _reference(case)
    ev = _evaluate(case, corner_detail)
    out = {}
    for name, (W, H) in ev["sizes"].items():
        img, have = ev["images"][name]
        mask = ref[name + "__mask"] & have
        for group, sel in _groups(case, name, H, W, ev["geometry"][name]).items():
            m = mask & sel
            out[(name, group)] = _figures(img[m], ref[name][m].astype(np.float64),
                                          ref[name + "__half"][m].astype(np.float64))
    lines = [f"{case}: {meta['samples']} spp Cycles ({meta.get('seconds', 0):.0f} s, Blender "
             f"{meta['blender']}); ours MEDIUM {ev['elements']} elements, export "
             f"{ev['seconds']['export']:.1f} s, solve {ev['seconds']['solve']:.1f} s, texels "
             f"{ev['seconds']['texels']:.1f} s"]
    for (name, group), f in out.items():
        lines.append(f"  {name:10s} {group:18s} {f['texels']:5d} texels  mean ratio "
                     f"{np.round(f['mean_ratio'], 4)}  texel RMSE {np.round(100 * f['rmse'], 2)} %  "
                     f"ratio {f['lowest']:.3f}..{f['worst']:.3f}  (Cycles noise {100 * f['noise']:.2f} %)")
    print("\n".join(lines))
    _CACHE[key] = (out, "\n".join(lines), ev)
    return _CACHE[key]


PARAMS = [pytest.param(c, o, g, id=f"{c}-{o}-{g}") for (c, o, g) in RMSE_BOUND]


def _check(ok, case, name, group, metric, text):
    """Assert ``ok``; a known shortfall (XFAIL) xfails with its measured numbers, strictly: once it
    passes, the entry must go."""
    reason = XFAIL.get((case, name, group, metric))
    if reason is None:
        assert ok, text
    elif ok:
        pytest.fail(f"{case}/{name}/{group} {metric} is now within bound: remove its XFAIL entry\n{text}")
    else:
        pytest.xfail(reason)


@pytest.mark.parametrize("case,name,group", PARAMS)
def test_mean_within_five_percent_of_cycles(case, name, group):
    figures, text, _ = case_figures(case)
    f = figures[(name, group)]
    _check(bool(np.all(np.abs(f["mean_ratio"] - 1.0) < MEAN_TOL)), case, name, group, "mean", text)


@pytest.mark.parametrize("case,name,group", PARAMS)
def test_texel_rmse_within_measured_bound(case, name, group):
    figures, text, _ = case_figures(case)
    f = figures[(name, group)]
    _check(bool(np.all(f["rmse"] < RMSE_BOUND[(case, name, group)])), case, name, group, "rmse", text)


@pytest.mark.parametrize("case,name,group", PARAMS)
def test_no_spikes(case, name, group):
    figures, text, _ = case_figures(case)
    f = figures[(name, group)]
    _check(f["worst"] < SPIKE, case, name, group, "spike", text)


@pytest.mark.parametrize("case,name,group", PARAMS)
def test_no_dark_holes(case, name, group):
    figures, text, _ = case_figures(case)
    f = figures[(name, group)]
    _check(f["lowest"] > HOLE, case, name, group, "hole", text)


def test_corner_detail_puts_the_ceiling_edge_within_five_percent():
    """LightmapSettings.corner_detail = 2 on the Cornell ceiling (16 texels/m, MEDIUM): the outer
    ring of texels, where the ceiling meets the walls, was 9-12 % above Cycles with the elements
    as they are (the wall's top element at its mean); with sub-triangles that gather their own
    light it is within the issue's 5 % (measured mean 1.008-1.010, RMSE 2.7-3.2 %), and nothing
    else on the ceiling moves by more than the noise."""
    base, _, _ = case_figures("ceiling")
    figures, text, _ = case_figures("ceiling", corner_detail=2)
    edge, edge0 = figures[("Ceiling", "wall_edge")], base[("Ceiling", "wall_edge")]
    assert np.all(np.abs(edge["mean_ratio"] - 1.0) < MEAN_TOL), text
    assert np.all(edge["rmse"] < 0.045) and np.all(edge["rmse"] < 0.5 * edge0["rmse"]), text
    assert edge["worst"] < SPIKE and edge["lowest"] > HOLE, text
    for group in ("away", "footprint"):
        assert np.all(figures[("Ceiling", group)]["rmse"] < RMSE_BOUND[("ceiling", "Ceiling", group)]), text
