"""``solve``: the stages of a solve in order, one progress callback and one cancel flag for all."""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from .. import hierarchy
from .. import mesh as meshm
from .. import sampling
from ..hierarchy.solution import HierarchicalSolution
from ..lights import direct_from_lights
from ..raycast import single_threaded_blas
from ..reconstruct import corner_values, weld_corners
from ..scene import InputError, Scene
from ..solution import Solution
from .contacts import _refine_contacts
from .gaps import _gap_cuts, _gap_patches, _probe_gaps, _refine_gaps
from .prepare import prepare
from .settings import Cancelled, LUMA, Settings, Stats, estimate
from .sides import _occlusion_possible
from .twolevel import _FormFactors, _NearDetail, _display_H, _run_method


class _Progress:
    """One progress callback and one cancel flag for every stage."""

    def __init__(self, progress, cancel):
        self._progress, self._cancel = progress, cancel
        self.stages = {}
        self._t = time.perf_counter()
        self.ff_clock = None
        self._ff = 0.0

    def check(self):
        if self._cancel is not None and self._cancel():
            raise Cancelled("the solve was cancelled")

    def report(self, fraction, message):
        self.check()
        if self._progress is not None:
            self._progress(float(np.clip(fraction, 0, 1)), message)

    def stage(self, name):
        """Book the time since the last call to ``name``, except form-factor time spent inside it
        (``self.ff_clock()`` seconds, measured where columns are computed), booked apart."""
        now = time.perf_counter()
        ff = self.ff_clock() if self.ff_clock else 0.0
        inner = ff - self._ff
        self.stages[name] = self.stages.get(name, 0.0) + now - self._t - inner
        if inner > 0:
            self.stages["form factors"] = self.stages.get("form factors", 0.0) + inner
        self._t, self._ff = now, ff


@single_threaded_blas()
def solve(scene: Scene, settings: Settings | None = None, progress=None, cancel=None, observer=None) -> "Solution":
    """Solve the radiosity of ``scene``; see the module docstring and ``Settings``.

    progress : callable(fraction in [0, 1], message) or None. cancel : callable() -> bool or None;
    when it returns True the solve raises ``Cancelled`` at the next check. observer :
    callable(seconds since the solve began, element_triangle (E,), element_area (E,), H (E, 3)
    as it would be displayed now) or None, called as the solution improves (for benchmarks of
    progressive refinement). Raises ``InputError`` when the scene has no light or the estimate
    exceeds ``settings.memory_budget``.
    """
    if not isinstance(scene, Scene):
        raise InputError(f"scene: expected core.Scene, got {type(scene).__name__}")
    s = (settings or Settings()).validated(scene)
    pg = _Progress(progress, cancel)
    t_start = time.perf_counter()
    stats = Stats(method=s.method, n_degenerate=scene.n_degenerate)
    if scene.n_degenerate:
        stats.warnings.append(f"{scene.n_degenerate} degenerate (zero-area) triangles were skipped")
    if not scene.has_light:
        raise InputError("no light in the scene: no emissive triangle, light or sky with non-zero strength")
    est = estimate(scene, s)
    if est["bytes"] > s.memory_budget and s.method == "hierarchical" and est.get("bound"):
        raise InputError(
            f"the hierarchical solve would need at least {est['bytes'] / 2**30:.1f} GiB (its tree alone: "
            f"{est['nodes']:,} nodes over the {est['elements']:,} front sides) but the budget is "
            f"{s.memory_budget / 2**30:.1f} GiB: raise memory_budget or reduce the triangles that receive or "
            f"emit light")
    if est["bytes"] > s.memory_budget and s.method == "hierarchical":
        raise InputError(
            f"the hierarchical solve would need about {est['bytes'] / 2**30:.1f} GiB (about {est['nodes']:,} "
            f"nodes and {est['links']:,} links) but the budget is {s.memory_budget / 2**30:.1f} GiB: raise "
            f"memory_budget or link_tolerance (now {s.link_tolerance:g})")
    if est["bytes"] > s.memory_budget:
        raise InputError(
            f"the solve would need about {est['bytes'] / 2**30:.1f} GiB ({est['elements']} elements x "
            f"{est['patches']} patches) but the budget is {s.memory_budget / 2**30:.1f} GiB: raise the "
            f"element size (now {s.element_size:.3g} m) or the patch size (now {s.patch_size:.3g} m)")
    rng = np.random.default_rng(s.seed)
    # The mesh scene (coplanar triangles merged), its ray scenes and active sides: the estimate's
    # where it made them (``prepare``). The mesh's probes draw from their own fixed stream: the
    # same scene gets the same mesh whatever the seed, so solutions with different seeds compare
    # element by element.
    prep = prepare(scene, s, pg)
    input_scene, scene, cmap = scene, prep.scene, prep.cmap
    caster, caster_all, mesh_rng = prep.caster, prep.caster_all, prep.mesh_rng
    tris, signs, skipped = prep.tris, prep.signs, prep.skipped
    stats.n_back_sides_skipped = skipped
    if s.method == "hierarchical":
        return _solve_hierarchical(input_scene, prep, s, rng, pg, stats)
    # Gaps (a light 1 cm under a ceiling): cut the sides behind them along the outline of what
    # lies in front, or, where that outline is too intricate, give their tiles fine patches.
    _, tile_side, tile_uv = meshm.tile_grid(scene, tris, s.patch_size)
    gap, pairs = _probe_gaps(scene, caster_all, s, tris, signs, tile_side, tile_uv, mesh_rng)
    cuts, inside, gap_heights = _gap_cuts(scene, s, tris, signs, pairs) if s.gap_cuts else ({}, {}, {})
    fine = (gap | np.isin(tile_side, pairs[:, 0])) if not s.gap_cuts else gap
    mesh = meshm.build_two_level(scene, tris, signs, s.element_size, s.patch_size, fine=fine, cuts=cuts)
    in_gap = _gap_patches(scene, caster_all, s, mesh, np.union1d(tile_side[gap], pairs[:, 0]), mesh_rng)
    # Every piece inside a cut outline is in the gap, its rim bands too (their probes near the
    # slit see out of it, so the probe test alone would miss them).
    lit_gap = np.zeros(len(in_gap), bool)
    for side, flags in inside.items():
        for t in mesh.tile_start[side] + np.flatnonzero(flags):
            p0 = mesh.tile_patch_start[t]
            lit_gap[p0:p0 + int(mesh.tile_q[t]) ** 2] = True
    in_gap |= lit_gap
    mesh.patch_gap = in_gap
    stats.n_buried = meshm.bury(mesh, caster_all, mesh_rng, 2e-5 * scene.diagonal, scene=scene)
    stats.n_gap_split = _refine_gaps(scene, mesh, lit_gap, gap_heights, s.gap_elements, warnings=stats.warnings)
    n_before = len(mesh.elements)
    stats.n_contact_split = _refine_contacts(scene, mesh, caster_all, s.contact_levels, 2e-5 * scene.diagonal,
                                             mesh_rng, s.element_size, warnings=stats.warnings)
    # The children of split elements are buried or not on their own (a buried parent's may
    # reach out from under the box).
    new_leaves = mesh.leaves[mesh.leaves >= n_before]
    if new_leaves.size:
        meshm.bury(mesh, caster_all, mesh_rng, 2e-5 * scene.diagonal, leaves=new_leaves, scene=scene)
        stats.n_buried = int(np.count_nonzero(~mesh.element_live[mesh.leaves]))

    pg.stage("meshing")
    pg.report(0.05, f"{len(mesh.elements)} elements, {len(mesh.patches)} patches")

    occl = _occlusion_possible(scene)
    ffs = _FormFactors(scene, mesh, s, caster, caster_all, rng, occl, pg, in_gap, lit_gap)
    pg.ff_clock = lambda: ffs.seconds
    patches = mesh.patches
    el = mesh.elements
    P = len(patches)
    E_p = scene.side_emission(patches.tri, patches.side)
    emitted = float(np.pi * np.sum(E_p.sum(axis=1) * patches.area))

    def lights_at(idx):
        """H (len(idx), 3) of the singular lights and the sky, averaged over each element."""
        k = max(1, int(s.direct_points))
        if k == 1 or not scene.lights:
            return direct_from_lights(scene, caster, el.centroid[idx], el.normal[idx], ffs.offset, rng,
                                      s.light_samples, s.sky_samples)
        uv = sampling.stratified_uv(k, len(idx), rng)
        pts = meshm.bary_to_points(mesh.elements.vertices[idx], uv).reshape(-1, 3)
        Hk = direct_from_lights(scene, caster, pts, np.repeat(mesh.elements.normal[idx], k, axis=0), ffs.offset,
                                rng, max(1, -(-s.light_samples // k)), max(1, -(-s.sky_samples // k)))
        return Hk.reshape(len(idx), k, 3).mean(axis=1)

    # First bounce of the singular lights and the sky at every element centre.
    H_lights = np.zeros((len(el), 3))
    leaves = mesh.leaves
    H_lights[leaves] = lights_at(leaves)
    pg.stage("direct lights")

    def aggregate(values, idx):
        """Area-weighted patch means (P, 3) of per-element ``values`` (len(idx), 3) over ``idx``."""
        out = np.zeros((P, 3))
        w = mesh.weight(idx) / patches.area[mesh.element_patch[idx]]
        for c in range(3):
            out[:, c] = np.bincount(mesh.element_patch[idx], w * values[:, c], minlength=P)
        return out

    refl_e = lambda idx: scene.reflectance[mesh.elements.tri[idx]]  # noqa: E731
    light_power = float(np.pi * np.sum(aggregate(refl_e(leaves) * H_lights[leaves], leaves).sum(axis=1)
                                       * patches.area)) if scene.lights or scene.sky else 0.0
    total_power = emitted + light_power
    stats.emitted_power = total_power
    shot = np.zeros((P, 3))                 # radiance shot so far from each patch
    H = H_lights.copy()                     # incoming at elements
    t0 = time.perf_counter()
    levels_done = 0
    while True:
        leaves = mesh.leaves
        pg.report(0.1, f"solving ({s.method})")
        if s.form_factors == "hemicube" and not ffs.done.all():
            ffs.hemicube(lambda f: pg.report(0.1 + 0.5 * f, "hemicube form factors"))
        pg.stage("refinement" if levels_done else "meshing")
        watch = None
        if observer is not None:
            def watch(shot_now, H_now):
                lv = mesh.leaves
                Hd = _display_H(s, mesh, ffs, H_now, shot_now, E_p, aggregate, refl_e, lv)
                tri_lv = mesh.elements.tri[lv] if cmap is None else cmap.rep[mesh.elements.tri[lv]]
                observer(time.perf_counter() - t_start, tri_lv, mesh.elements.area[lv], Hd)
        _run_method(s, mesh, ffs, E_p, shot, H, H_lights, leaves, aggregate, refl_e, total_power, stats, pg, t0,
                    watch)
        pg.stage("solve")
        if s.near_detail > 0 and not s.adaptive:
            # Near pairs see the patch's elements, not its mean: add the difference as a source
            # term and let the solver carry its consequences on (twice: the source depends on B).
            detail = _NearDetail(s, mesh, ffs, leaves)
            delta = np.zeros_like(H)
            for _ in range(int(s.near_detail)):
                # Reflected radiance only: an emitter's emission is uniform over its patch and
                # cancels in B~ - B_p; leaving it out makes that exact.
                B_e = refl_e(leaves) * H[leaves]
                new = np.zeros_like(H)
                new[leaves] = detail.correction(B_e, aggregate(B_e, leaves))
                base = H - delta
                new = np.maximum(new, -base)          # the correction never makes light negative
                H[:] = base + new
                delta = new
                # Each round gets the full shot budget again (it starts from a converged state).
                s_round = replace(s, max_iterations=stats.iterations + s.max_iterations)
                stats.converged = False
                _run_method(s_round, mesh, ffs, E_p, shot, H, H_lights + delta, leaves, aggregate, refl_e,
                            total_power, stats, pg, t0, watch)
                # Negative unshot light (the correction took some away) can be shot below zero.
                np.maximum(H, 0.0, out=H)
            stats.near_pairs = detail.pairs
            pg.stage("near detail")
        # Adaptive refinement: split leaves whose corners disagree with them, within the level bound.
        if not s.adaptive or levels_done >= s.max_levels:
            break
        leaves = mesh.leaves
        value = _display_H(s, mesh, ffs, H, shot, E_p, aggregate, refl_e, leaves)
        weld = weld_corners(scene, mesh.elements, leaves)
        corners = corner_values(weld, value)
        lum_e = value @ LUMA
        lum_c = corners @ LUMA
        floor = 1e-3 * max(float(np.average(lum_e, weights=mesh.elements.area[leaves])), 1e-30)
        contrast = np.abs(lum_c - lum_e[:, None]).max(axis=1) / np.maximum(lum_e, floor)
        split = leaves[(contrast > s.contrast_threshold) & (mesh.element_level[leaves] < s.max_levels)]
        if split.size == 0:
            break
        if len(mesh.elements) + 4 * split.size > 4 * est["elements"] + 1000:
            stats.warnings.append("adaptive refinement stopped at its element bound")
            break
        new = meshm.split_elements(scene, mesh, split)
        el = mesh.elements
        H = np.concatenate([H, np.zeros((len(new), 3))])
        H_lights = np.concatenate([H_lights, np.zeros((len(new), 3))])
        H_lights[new] = lights_at(new)
        ffs.add_rows(new)
        # New elements gather what has been shot so far; computed columns only (the rest follow).
        H[new] = H_lights[new] + ffs.F[new].astype(np.float64) @ shot
        levels_done += 1
        stats.refinement_levels = levels_done
        pg.stage("refinement")
    pg.stage("solve")
    leaves = mesh.leaves
    H_final = _display_H(s, mesh, ffs, H, shot, E_p, aggregate, refl_e, leaves, reached_only=True)
    stats.n_elements = int(len(leaves))
    stats.n_patches = int(P)
    stats.n_sides = int(len(tris))
    stats.rays_cast = int(caster.rays_cast + caster_all.rays_cast)
    stats.visibility_pairs_skipped = ffs.pairs_skipped / max(ffs.pairs_total, 1)
    stats.seconds = dict(pg.stages)
    # Energy bookkeeping: what came in (emission, first hits of lights) must equal what was
    # absorbed, what escaped the scene and what is still unshot. ``closure`` is the power-weighted
    # fraction of shot power that landed on elements: 1 in a closed room up to form-factor error.
    Hl = H[leaves]
    rho_l = refl_e(leaves)
    A_l = mesh.weight(leaves)
    absorbed = np.pi * float(np.sum(A_l[:, None] * (1 - rho_l) * Hl))
    shot_pw = np.pi * patches.area * shot.sum(axis=1)
    escaped = float(np.sum(shot_pw * (1 - np.where(ffs.done, ffs.closure, 1.0))))
    B_now = E_p + aggregate(rho_l * Hl, leaves)
    unshot_pw = np.pi * float(np.sum(patches.area[:, None] * np.maximum(B_now - shot, 0)))
    # What came in: the emission, and all the lights and sky brought (``total_power`` holds only
    # the part of it reflected, what the solver shoots; the absorbed part is in ``absorbed``).
    came_in = total_power + np.pi * float(np.sum(A_l[:, None] * (1 - rho_l) * H_lights[leaves]))
    stats.energy_balance = (absorbed + escaped + unshot_pw) / max(came_in, 1e-300) - 1.0
    stats.closure = float(np.sum(shot_pw * np.where(ffs.done, ffs.closure, 0.0)) / max(shot_pw.sum(), 1e-300))
    stats.form_factor_rays = int(ffs.rays)
    if not stats.converged:
        stats.warnings.append(f"not converged: residual {stats.residual:.3g} of emitted power after "
                              f"{stats.iterations} iterations (bound {s.max_iterations})")
    pg.report(1.0, "done")
    stats.n_merged_triangles = 0 if cmap is None else int(np.count_nonzero(cmap.merged))
    return Solution(input_scene, s, mesh, ffs, H_final, H_lights, E_p, shot, stats, mesh_scene=scene, cmap=cmap)


def _solve_hierarchical(input_scene, prep, s, rng, pg, stats):
    """``solve`` by hierarchical radiosity (``core.hierarchy``) on ``prepare``'s mesh scene."""
    pg.stage("meshing")
    scene, cmap, tris, caster, caster_all = prep.scene, prep.cmap, prep.tris, prep.caster, prep.caster_all
    offset = 2e-5 * scene.diagonal
    h, links, H_leaf, H_direct, B = hierarchy.solve(scene, s, prep.tree(), caster, caster_all, offset, rng, pg, stats)
    stats.n_elements = int(len(H_leaf))
    stats.n_patches = 0
    stats.n_sides = int(len(tris))
    stats.rays_cast = int(caster.rays_cast + caster_all.rays_cast)
    stats.seconds = dict(pg.stages)
    lv = h.leaves()
    stats.emitted_power = np.pi * float(np.sum(h.area[lv][:, None] * scene.side_emission(h.tri[lv], h.side[lv])))
    if not stats.converged:
        stats.warnings.append(f"not converged: residual {stats.residual:.3g} after {stats.iterations} sweeps "
                              f"(bound {s.max_iterations})")
    stats.n_merged_triangles = 0 if cmap is None else int(np.count_nonzero(cmap.merged))
    pg.report(1.0, "done")
    return HierarchicalSolution(input_scene, s, h, links, H_leaf, H_direct, B, stats, caster, caster_all, offset,
                                mesh_scene=scene, cmap=cmap)
