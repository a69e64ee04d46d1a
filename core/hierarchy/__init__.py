"""Hierarchical radiosity with clustering: ``solve`` for ``Settings(method='hierarchical')``.

Stages (each one module):
  * ``tree``: clusters (a bounding-volume tree over the active triangle sides) above, each side's
    midpoint subdivision below, in one node index space;
  * ``links``: links from the root's link to itself, refined by an error oracle (the power a link
    would carry, estimated from radiance moments and projected areas; partial visibility by a few
    rays between stored sample points) down to where each transfer is below the tolerance;
  * ``solver``: gathering with push-pull over the links (Anderson-accelerated sweeps);
  * ``solution``: the leaves as the Solution's elements (the add-on and lightmaps read them as
    they read the two-level mesh's).
Memory and time grow with links and nodes, not with the square of the scene.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..lights import direct_from_lights
from ..sampling import _stratified_cosine_block, fixed_frames
from . import links as linkm
from .solution import point_values
from .solver import PushPull
from .tree import N_MOMENTS, SURFACE, Hierarchy

# Bytes (``_bytes``): the tree's arrays per node (``Hierarchy._FIELDS``, held at up to 1.5 x in
# their capacity) and the solver's per node (E, rho, B, H, the binned incoming light twice, the
# cluster moments buffer, the oracle's moments); per final link 400, measured (the peak RSS of
# solves of the Cornell box and the offices at N = 2 and 4 over their counts; at N = 2, 4, 8 these
# sizes over the solve's own counts give 1.12, 1.23 and 1.01 x its peak RSS: ``Links``, 56, twice
# while the relink rounds concatenate, the sweep's index arrays, and a cluster source's bin
# directions, 144, and moments while gathered, 432); per candidate link of the refinement's
# largest level its arrays (ends, weights, the oracle's figures); the CHUNK links each thread
# assesses at once with their rays (2.5 kB each, padded to the most rays of the chunk); the ray casters per triangle.
TREE_NODE_BYTES = sum(np.dtype(dt).itemsize * int(np.prod(shape)) for shape, dt, _ in Hierarchy._FIELDS.values())
SOLVER_NODE_BYTES = 8 * (4 * 3 + 3 * N_MOMENTS * 3 + N_MOMENTS)
LINK_BYTES = 400
CANDIDATE_BYTES = 8 + 8 + 8 + 24 + 8 * 6 + 4
CHUNK_BYTES = 2500 * linkm.CHUNK
TRIANGLE_BYTES = 400
LIGHT_POINTS = 4
K_PROBE_POINTS = 4
SOURCE_FACTOR = 8.0     # a source of uneven radiance is split when its links carry this many eps
ROUND_TOLERANCE = 3e-2  # residual of the rounds before the last (they only steer the relinking): the
                        # light still to come, about 3 x the last change that stopped them at 1e-2
MAX_SWEEPS = 1000       # sweeps per solve at most (plain ones at albedo 0.99 needed about 700 for 1e-3)
# The estimate's sampled refinement (``_probe``): candidate links it follows per level, of those
# with an emitting end (32 rays each at PREVIEW) and of the rest (4 rays). Measured on the
# offices (six seeds each): its final links vary by 4, 4 and 5 % (standard deviation) at
# N = 2, 4 and 8, within 8 % of the unsampled refinement's, and it takes 1, 2-4 and 8-12 s.
SAMPLE_CAP = (1_000, 5_000)
# Final links over the first refinement's, with the relink rounds (they re-examine every link
# with the solved radiance). Measured, the solve's links over the sampled first refinement's
# (mean over seeds): Cornell box 1.30 (PREVIEW) and 1.39 (MEDIUM), offices at N = 2, 4, 8:
# 1.15, 1.50, 1.49; 1.3 is within 15 % of each.
RELINK_GROWTH = 1.3
PROBE_LIGHT_RATIO = 4   # the estimate casts this many times fewer rays to the lights and sky
PROBE_SEED = 0x357


def _bytes(nodes, links, candidates, triangles, threads):
    """Bytes of a hierarchical solve of ``nodes`` nodes, ``links`` final links, ``candidates``
    candidate links in its largest level and ``triangles`` scene triangles (counts, floats
    allowed), on ``threads`` threads (each assesses a chunk of links at once)."""
    return int(nodes * (1.5 * TREE_NODE_BYTES + SOLVER_NODE_BYTES) + links * LINK_BYTES +
               candidates * CANDIDATE_BYTES + CHUNK_BYTES * min(candidates / linkm.CHUNK, max(int(threads), 1)) +
               triangles * TRIANGLE_BYTES)


_PROBES = {}


def estimate(scene, s, n_sides: int, probe: bool = True) -> dict:
    """Predicted nodes, links and bytes of a hierarchical solve of ``n_sides`` active sides.

    The tree alone has at least 2 F - 1 nodes for the F front sides among them (a solve keeps
    every front side): where those are over the memory budget, that lower bound is returned
    (``bound`` True, links 0) without looking further.
    Otherwise the counts come from a sampled run of the solve's own first refinement
    (``_probe``, once per scene and settings): the tree over the scene's sides, the singular
    lights at them, the oracle fed as the solve feeds it, and ``links.refine`` with each level
    cut to SAMPLE_CAP candidates per stratum, drawn in proportion to the links each stands for
    (``links._resample``). What becomes of a link depends only on its two nodes and the
    oracle, so the weighted counts of final links and of candidates of the largest level are
    unbiased estimates of the full refinement's (see SAMPLE_CAP for their spread); surface
    nodes made are counted from the nodes the drawn links split (too few: a node few links
    split is often missed; the tree's nodes, exact, are most of them). The relink rounds after
    the solve re-examine links with the solved radiance and add RELINK_GROWTH x more. For
    another ``n_sides`` than the scene's (what would fit), the scene's counts per side are
    scaled. Bytes: ``_bytes``. Refinement also stops at the memory budget (with a warning).
    """
    from ..solve.sides import _emits
    S = max(int(n_sides), 1)
    T = int(scene.T)
    # The sides every solve keeps (the front sides; back sides only where light reaches them).
    cand = scene.valid & (scene.receives_light | _emits(scene))
    fronts = max(S * np.count_nonzero(cand) / max(np.sum(1 + scene.two_sided[cand]), 1), 1.0)
    floor = _bytes(2 * fronts - 1, 0, 0, T, s.threads)
    if not probe or floor > s.memory_budget:
        return dict(elements=int(fronts), nodes=int(2 * fronts - 1), links=0, patches=0, bytes=floor, bound=True)
    p = _probe(scene, s)
    f = S / max(p["sides"], 1)
    grow = RELINK_GROWTH if int(s.relink_rounds) > 0 else 1.0
    nodes = (p["tree"] + p["made"] * grow) * f
    links, cand = p["links"] * grow * f, p["candidates"] * f
    surface = nodes - (p["roots"] - 1) * f
    leaves = p["roots"] * f + 0.75 * (surface - p["roots"] * f)
    return dict(elements=int(leaves), nodes=int(nodes), links=int(links), patches=0,
                bytes=_bytes(nodes, links, cand, T, s.threads), bound=False)


def _probe(scene, s) -> dict:
    """The sampled first refinement of ``estimate`` (cached per scene object and settings), on
    what the solve will use (``core.solve.prepare``, kept for it: the mesh scene, its ray scenes
    and active sides, the tree, whose probe splits are taken back). dict(sides: counted as
    ``core.estimate`` counts them, roots: the sides the tree holds, tree: its nodes before the
    refinement, made: surface nodes the refinement made, links: its final links, candidates:
    those of its largest level), the last three weighted."""
    import weakref

    from ..solve.prepare import prepare
    from ..solve.sides import _emits
    key = (id(scene), repr(s))
    if key in _PROBES:
        return _PROBES[key]
    rng = np.random.default_rng(PROBE_SEED)
    cand = np.flatnonzero(scene.valid & (scene.receives_light | _emits(scene)))
    prep = prepare(scene, s, keep=True)
    h = prep.tree()
    n_built = len(h)
    offset = 2e-5 * prep.scene.diagonal
    # The lights at the sides with a quarter of the solve's shadow and sky rays.
    few = replace(s, light_samples=max(4, s.light_samples // PROBE_LIGHT_RATIO),
                  sky_samples=max(4, s.sky_samples // PROBE_LIGHT_RATIO))
    try:
        h, eps, min_edge, oracle_for, B0, H0 = _start(prep.scene, few, h, prep.caster, offset, rng, None)
        n_tree = len(h)
        orc = oracle_for(B0, H0)
        orc.max_links = 1 << 62
        _, st = linkm.refine(h, prep.scene, prep.caster, offset, orc, [h.root], [h.root], sample=(SAMPLE_CAP, rng))
    finally:
        h.truncate(n_built)
    out = dict(sides=int(np.sum(1 + scene.two_sided[cand])), roots=int(h.n_roots), tree=n_tree, made=st["nodes"],
               links=st["links"], candidates=st["peak_candidates"])
    _PROBES[key] = out
    weakref.finalize(scene, _PROBES.pop, key, None)
    return out


def _node_materials(scene, h):
    """(N, 3) emission and reflectance of every surface node (zeros for clusters)."""
    N = len(h)
    surf = np.flatnonzero(h.kind == SURFACE)
    E = np.zeros((N, 3))
    rho = np.zeros((N, 3))
    E[surf] = scene.side_emission(h.tri[surf], h.side[surf])
    rho[surf] = scene.reflectance[h.tri[surf]]
    return E, rho


def _lights_at(scene, h, nodes, caster, offset, rng, s):
    """(n, 3) H of the singular lights and the sky averaged over LIGHT_POINTS samples of each node,
    and (n,) the spread of luminance among those points (for light-driven splits)."""
    n = len(nodes)
    if n == 0 or not (scene.lights or scene.sky is not None):
        return np.zeros((n, 3)), np.zeros(n)
    k = LIGHT_POINTS
    pts = h.samples[nodes][:, :k].reshape(-1, 3)
    nrm = np.repeat(h.normal[nodes], k, axis=0)
    Hk = direct_from_lights(scene, caster, pts, nrm, offset, rng, max(1, s.light_samples // k),
                            max(1, s.sky_samples // k)).reshape(n, k, 3)
    lum = Hk @ linkm.LUMA
    return Hk.mean(axis=1), lum.max(axis=1) - lum.min(axis=1)


def _resize(a, n):
    """``a`` with rows appended (zeros / False) up to ``n`` rows."""
    if len(a) >= n:
        return a
    return np.concatenate([a, np.zeros((n - len(a),) + a.shape[1:], a.dtype)])


def _first_bounce_power(scene, h, H_l):
    """Power / pi (luminance radiance x m^2) the leaves emit plus what they reflect of the singular
    lights and the sky H_l (N, 3): the scale of the oracle's tolerance."""
    lv = h.leaves()
    E = scene.side_emission(h.tri[lv], h.side[lv])
    B = E + scene.reflectance[h.tri[lv]] * H_l[lv]
    return max(float(np.sum(h.area[lv] * (B @ linkm.LUMA))), 1e-300)


def _enclosed(h, nodes, caster_all, offset, rng, rays=64):
    """(n,) bool: every one of ``rays`` cosine-distributed probe rays from points of each surface
    node hits a surface (the node is inside a closed room)."""
    n = len(nodes)
    if n == 0:
        return np.zeros(0, bool)
    P = K_PROBE_POINTS
    k = rays // P
    nrm = h.normal[nodes]
    # Each of a node's P sample points casts k directions over the whole hemisphere: one
    # stratified pattern per point (``sampling._stratified_cosine_block``: one sine and cosine
    # per point, none per ray), rotated per point. A chunk of nodes at a time (about 1 M rays:
    # bounded temporaries). Any hit will do: Embree's occlusion query, not the nearest hit's.
    frames, xi = np.repeat(fixed_frames(nrm), P, axis=0), rng.random((n * P, 2))
    out = np.empty(n, bool)
    per = max(1, (1 << 20) // (P * k))
    for lo in range(0, n, per):
        hi = min(n, lo + per)
        dirs = _stratified_cosine_block(frames, xi, P * lo, P * hi, k)                    # (m P k, 3)
        pts = np.repeat(h.samples[nodes[lo:hi]][:, :P].reshape(-1, 3), k, axis=0)
        org = pts + offset * np.repeat(nrm[lo:hi], P * k, axis=0)
        hit = caster_all.occluded(org, dirs, np.full(len(org), np.inf))
        out[lo:hi] = hit.reshape(hi - lo, -1).all(axis=1)
    return out


def _start(scene, s, h, caster, offset, rng, pg, state=None):
    """The solve up to its first refinement, on the tree ``h`` over the sides (as built): the
    singular lights and the sky at the sides (those whose sample points disagree split while
    what they would reflect differently is over eps), the tolerance, and the first radiance
    estimate.

    Returns (h, eps, min_edge, oracle_for(B_nodes, H_nodes, src_weight=None, max_links=...) ->
    Oracle, B (N, 3) first radiance of every node, H (N, 3) its incoming light); ``state``
    (a dict) receives H_l and lit (N,) for the solve's later rounds.
    """
    if pg is not None:
        pg.report(0.05, f"hierarchy: {h.n_roots} sides, {len(h) - h.n_roots} clusters")
    min_edge = float(s.element_size) * float(s.min_element_ratio)
    has_lights = bool(scene.lights) or scene.sky is not None

    # Singular lights and the sky at the sides; split sides whose sample points disagree (a
    # shadow edge, a sun patch's outline) while what they would reflect differently is over eps.
    H_l = np.zeros((len(h), 3))
    lit = np.zeros(len(h), bool)
    todo = h.leaves()
    eps = s.link_tolerance * _first_bounce_power(scene, h, H_l)
    for _ in range(16 if has_lights else 0):
        if todo.size == 0:
            break
        H_l, lit = _resize(H_l, len(h)), _resize(lit, len(h))
        H_l[todo], spread = _lights_at(scene, h, todo, caster, offset, rng, s)
        lit[todo] = True
        eps = s.link_tolerance * _first_bounce_power(scene, h, H_l)
        rho_lum = scene.reflectance[h.tri[todo]] @ linkm.LUMA
        todo = h.split(scene, todo[(rho_lum * spread * h.area[todo] > eps) & (h.edge[todo] > min_edge)])
    if pg is not None:
        pg.stage("direct lights")
    ref_power = _first_bounce_power(scene, h, _resize(H_l, len(h)))

    def oracle_for(B_nodes, H_nodes, src_weight=None, max_links=1 << 62):
        E_now, _ = _node_materials(scene, h)
        return linkm.Oracle(eps=eps, min_edge=min_edge, near=s.near_ratio,
                            rays=int(s.rays_per_ff), emitter_rays=int(s.emitter_rays),
                            M_lum=linkm.luminance_moments(h, B_nodes), B_max=linkm.brightest(h, B_nodes),
                            emits=linkm.brightest(h, E_now) > 0, max_links=max_links,
                            H_rcv=_area_mean(h, H_nodes @ linkm.LUMA), relative=float(s.link_relative),
                            src_weight=src_weight)

    # The oracle's first radiance: the first bounce plus an ambient estimate (the emitted and lit
    # power spread over every side, times the bounce series 1 / (1 - mean albedo)): a wall no
    # light reaches directly still reflects.
    E, rho = _node_materials(scene, h)
    pp = PushPull(h, linkm.Links.empty(), E, rho)
    lv = pp.leaves
    rho_mean = float(np.average(rho[lv] @ linkm.LUMA, weights=h.area[lv]))
    H_amb = ref_power / max(float(h.area[lv].sum()), 1e-300) / max(1.0 - rho_mean, 0.05)
    if state is not None:
        state.update(H_l=H_l, lit=lit)
    return h, eps, min_edge, oracle_for, pp.pull(E[lv] + rho[lv] * (H_l[lv] + H_amb)), pp.pull(H_l[lv] + H_amb)


def solve(scene, s, h, caster, caster_all, offset, rng, pg, stats):
    """Hierarchical solve of ``scene`` (the mesh scene) on the tree ``h`` over its sides (as
    built: ``core.solve.prepare``; the solve splits it).

    Returns (h, links, H_leaf (Lv, 3) incoming, H_direct (Lv, 3) its first-bounce part, B (N, 3)
    radiance of every surface node) and fills ``stats``.
    """
    state = {}
    h, eps, min_edge, oracle_for, B, H0 = _start(scene, s, h, caster, offset, rng, pg, state)
    H_l, lit = state["H_l"], state["lit"]
    has_lights = bool(scene.lights) or scene.sky is not None
    budget_links = max(int((s.memory_budget - _bytes(len(h), 0, linkm.CHUNK * max(int(s.threads), 1), scene.T, s.threads)) // LINK_BYTES), 1000)
    links, lst = linkm.refine(h, scene, caster, offset, oracle_for(B, H0, max_links=budget_links), [h.root], [h.root],
                              progress=lambda lvl, n: pg.report(0.1, f"linking: level {lvl}, {n:,} links"))
    pg.stage("links")

    enc, probed = np.zeros(len(h), bool), np.zeros(len(h), bool)
    rate = None                                      # the sweeps' convergence rate, round to round
    rounds = int(s.relink_rounds)
    final = rounds == 0
    for rnd in range(2 + rounds):
        # The singular lights at leaves made by the refinement, then the sweeps on the links
        # (after the first round, from the last round's radiance: new leaves take their parent's).
        H_l, lit = _resize(H_l, len(h)), _resize(lit, len(h))
        new = h.leaves()
        new = new[~lit[new]]
        if new.size and has_lights:
            H_l[new] = _lights_at(scene, h, new, caster, offset, rng, s)[0]
        lit[new] = True
        E, rho = _node_materials(scene, h)
        pp = None                                    # (the last round's buffers go before the new ones)
        pp = PushPull(h, links, E, rho)
        pp.threads = int(s.threads)
        lv = pp.leaves
        enc = _resize(enc, len(h))
        probe = lv[~probed[lv]] if len(probed) >= len(h) else lv[~_resize(probed, len(h))[lv]]
        probed = _resize(probed, len(h))
        enc[probe] = _enclosed(h, probe, caster_all, offset, rng)
        probed[probe] = True
        F_sum = pp.normalise(enc[lv])
        B0 = None if rnd == 0 else pp.pull(_inherit(h, pp, B)[lv])
        # Rounds whose radiance only feeds the relinking stop at a looser residual.
        tol = s.tolerance if final else max(float(s.tolerance), ROUND_TOLERANCE)
        H_leaf, B, sweeps, residual, converged = pp.solve(
            H_l[lv], tolerance=tol, max_sweeps=min(int(s.max_iterations), MAX_SWEEPS), B0=B0, rate=rate,
            progress=lambda i, r: pg.report(0.5, f"solving: sweep {i}, residual {r:.2e}"))
        rate = pp.rate
        stats.iterations += sweeps
        stats.residual, stats.converged = residual, converged
        pg.stage("solve")
        if final:
            break
        # What receivers see of each source: the radiance at every node's samples (over the
        # node's mean). Every link is re-examined with the solved radiance (its error does not
        # depend on V). Partly visible links are cast again with it once, after the first solve:
        # the later rounds change it little (on the 2 x 2 office, casting them again every round
        # moved the vertex colours by 0.11 %, area-weighted), and links made since are cast with
        # their round's.
        weights = _sample_weights(scene, h, B, int(s.threads))
        orc = oracle_for(B, pp.pull(H_leaf), weights, max_links=budget_links)
        err = linkm.link_errors(h, links.rcv, links.src, orc.M_lum, orc.B_max, threads=int(s.threads))
        if rnd == 0:
            links = _revisit(h, links, caster, offset,
                             linkm.link_rays(orc, links.src, err, orc.tolerance(h, links.rcv)), weights)
        # Refine those now over the tolerance.
        can = linkm.splittable(h, links.rcv, min_edge) | linkm.splittable(h, links.src, min_edge)
        redo = (err > eps) & can
        # A source of uneven radiance (the ceiling round a light 1 cm under it) whose links each
        # carry under eps but together much more is split: its links go to its children.
        total = np.bincount(links.src, err, minlength=len(h))
        B_lum = B @ linkm.LUMA
        uneven = (orc.B_max > 1.5 * np.maximum(B_lum, 1e-300)) & (total > SOURCE_FACTOR * eps) & \
            (h.children[:, 0] >= 0)
        by_src = uneven[links.src] & ~redo
        final = rnd + 1 >= rounds or not (redo.any() or by_src.any())
        if not (redo.any() or by_src.any()):
            continue
        keep = links.take(~(redo | by_src))
        ch = h.children[links.src[by_src]]
        ok = ch >= 0
        cand_r = np.concatenate([links.rcv[redo], np.repeat(links.rcv[by_src], ok.sum(axis=1))])
        cand_s = np.concatenate([links.src[redo], ch[ok]])
        orc.max_links = max(budget_links - len(keep), 1000)
        more, st2 = linkm.refine(h, scene, caster, offset, orc, cand_r, cand_s)
        for key in ("rays", "candidates", "dropped_behind", "dropped_occluded"):
            lst[key] += st2[key]
        lst["capped"] |= st2["capped"]
        links = linkm.Links.concat([keep, more])
        pg.stage("links")

    # The first-bounce part: one gather of the emission alone, plus the singular lights.
    lv = pp.leaves
    H_em = pp.leaf_light(E[lv])
    stats.closure = float(np.average(np.minimum(F_sum, 1.0), weights=h.area[lv]))
    stats.n_enclosed = int(np.count_nonzero(enc[lv]))
    H_direct = H_l[lv] + H_em
    stats.rays_cast += lst["rays"]
    stats.form_factor_rays = lst["rays"]
    stats.n_links = len(links)
    stats.n_nodes = len(h)
    stats.n_clusters = int(np.count_nonzero(h.kind != SURFACE))
    depth = h.depth[links.rcv]
    stats.links_per_level = {int(d): int(c) for d, c in zip(*np.unique(depth, return_counts=True))}
    if lst["capped"]:
        stats.warnings.append(f"link refinement stopped at the memory budget ({len(links):,} links): "
                              "raise memory_budget or link_tolerance")
    return h, links, H_leaf, H_direct, B


def _area_mean(h, v):
    """(N,) ``v`` (N,) of the surface nodes, with every cluster's the area-weighted mean of its
    children's (bottom up)."""
    out = np.asarray(v, np.float64).copy()
    for nodes in reversed(h.by_depth()):
        cl = nodes[h.kind[nodes] != SURFACE]
        if cl.size:
            ch = h.children[cl]
            a = np.where(ch >= 0, h.area[np.maximum(ch, 0)], 0.0)
            out[cl] = np.einsum("nk,nk->n", a, out[np.maximum(ch, 0)]) / np.maximum(a.sum(axis=1), 1e-300)
    return out


def _sample_weights(scene, h, B, threads=1):
    """(N, K) luminance radiance B (N, 3) reconstructed at every node's samples, over their
    mean (``links.sample_weights``), on ``threads`` threads."""
    lv = h.leaves()
    at = point_values(scene, h, lv, (B[lv] @ linkm.LUMA)[:, None], threads)
    return linkm.sample_weights(h, lambda nodes, uv: at(nodes, uv)[:, 0])


def _revisit(h, links, caster, offset, rays, weights):
    """``links`` with the visibility of every partly visible one cast again with ``rays`` (n,) per
    link (``links.link_rays``), each ray counting by the radiance ``weights`` (N, K) at its
    source point (``links.visibility``). Wholly visible links keep V = 1 (their source's mean is
    what the receiver sees); hidden ones stay dropped."""
    part = np.flatnonzero((links.V > 0) & (links.V != 1.0))
    rays = rays[part]
    # In link chunks (the rays' buffers stay bounded), on the caster's threads.
    V_new = np.concatenate([np.zeros(0)] + linkm.link_chunks(
        lambda a, b: linkm.visibility(h, caster, offset, links.rcv[part[a:b]], links.src[part[a:b]],
                                      rays[a:b], weights), len(part), caster))
    k, V = links.k.copy(), links.V.copy()
    k[part] = links.k[part] / links.V[part] * V_new
    V[part] = V_new
    return linkm.Links(links.rcv, links.src, k, links.w, V)


def _inherit(h, pp, B):
    """B (n_old, 3) carried to the current nodes: nodes made since take their parent's radiance."""
    full = _resize(B, len(h))
    for nodes in pp.levels[1:]:
        new = nodes[nodes >= len(B)]
        if new.size:
            full[new] = full[h.parent[new]]
    return full
