"""Hierarchical radiosity (``Settings(method='hierarchical')``, ``core.hierarchy``): the tree,
the projected-area representation, and solutions against analytic answers and the two-level solver."""

import numpy as np
import pytest

import core
from core.hierarchy.tree import CLUSTER, SURFACE, Hierarchy, basis, evaluate
from core.samples import quad, room, scene_from_objects
from scenes import room_beside_a_lit_roof

LUMA = np.array([0.2126, 0.7152, 0.0722])


def _room_scene(emitting=("Ceiling",), rho=0.5, size=(4.0, 3.0, 2.5)):
    objs = room(size)
    for name, o in objs.items():
        o["emission"] = np.ones(3) if (emitting == "all" or name in emitting) else np.zeros(3)
        o["reflectance"] = np.full(3, rho)
    scene, names = scene_from_objects(objs, two_sided=np.zeros(2 * len(objs), bool))
    return scene, names


def _object_means(sol, scene, names, quantity):
    H = sol.values(quantity) @ LUMA
    oid = scene.object_id[sol.element_triangle]
    return np.array([np.average(H[oid == o], weights=sol.element_area[oid == o]) for o in range(len(names))])


def test_projected_area_is_exact_for_one_normal_per_bin():
    # A box's six faces (one normal per bin) and a wall's two sides: sum_k A_k max(0, n_k.w) exactly.
    rng = np.random.default_rng(3)
    normals = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
    c, s = np.cos(0.3), np.sin(0.3)
    normals[:4, :2] = normals[:4, :2] @ np.array([[c, -s], [s, c]])      # turned about z, as the Cornell boxes
    areas = rng.uniform(0.1, 2.0, 6)
    m = (areas[:, None] * basis(normals)).sum(axis=0)
    w = rng.normal(size=(500, 3))
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    exact = (areas[None, :] * np.maximum(w @ normals.T, 0.0)).sum(axis=1)
    np.testing.assert_allclose(evaluate(np.repeat(m[None], 500, axis=0), w), exact, rtol=1e-12, atol=1e-12)


def test_tree_covers_every_side_once_and_sums_its_children():
    scene, _ = core.samples.cornell_box_scene()
    tris = np.arange(scene.T)
    h = Hierarchy.build(scene, tris, np.ones(scene.T, np.int8), np.random.default_rng(0))
    assert h.kind[h.root] == CLUSTER and h.parent[h.root] == -1
    # Every side root reaches the root, once.
    for leaf in range(h.n_roots):
        a, steps = leaf, 0
        while h.parent[a] >= 0:
            a, steps = h.parent[a], steps + 1
            assert steps < 64
        assert a == h.root
    cl = np.flatnonzero(h.kind == CLUSTER)
    ch = h.children[cl]
    np.testing.assert_allclose(h.area[cl], np.where(ch >= 0, h.area[np.maximum(ch, 0)], 0).sum(axis=1))
    np.testing.assert_allclose(h.area[h.root], scene.areas.sum())
    # Children enclose: each child's bounding sphere lies in its parent's.
    kids = ch[ch >= 0]
    par = h.parent[kids]
    reach = np.linalg.norm(h.centre[kids] - h.centre[par], axis=1) + h.radius[kids]
    assert np.all(reach <= h.radius[par] * (1 + 1e-9) + 1e-12)
    # Splitting a side gives four children of a quarter of its area each.
    new = h.split(scene, [0])
    assert len(new) == 4 and np.all(h.kind[new] == SURFACE)
    np.testing.assert_allclose(h.area[new], h.area[0] / 4)


def test_closed_room_is_furnace_exact():
    # Every wall emits 1 with albedo 0.5 in a closed room: H = E / (1 - rho) = 2 everywhere.
    scene, names = _room_scene("all")
    sol = core.solve(scene, core.Settings.from_quality("PREVIEW", method="hierarchical"))
    H = sol.element_incoming @ LUMA
    assert abs(np.average(H, weights=sol.element_area) - 2.0) < 0.01
    assert sol.stats.converged and sol.stats.n_links > 0


def test_parallel_plates_match_the_analytic_form_factor():
    # Two 1 m squares 1 m apart, one emitting 1: the other's mean H is F = 0.1998 (Howell C-11).
    objs = {"Emitter": quad([(0, 0, 1), (0, 1, 1), (1, 1, 1), (1, 0, 1)], (0.0, 0.0, 0.0), (1.0, 1.0, 1.0)),
            "Receiver": quad([(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)], (0.5, 0.5, 0.5))}
    scene, names = scene_from_objects(objs, two_sided=np.zeros(4, bool))
    sol = core.solve(scene, core.Settings(method="hierarchical", element_size=0.1))
    means = _object_means(sol, scene, names, "incoming")
    assert means[1] == pytest.approx(0.1998, rel=0.02)


def test_lit_room_agrees_with_the_two_level_solver():
    # A closed room lit by its ceiling: direct and indirect light per wall within 2 %.
    scene, names = _room_scene(("Ceiling",))
    hier = core.solve(scene, core.Settings.from_quality("PREVIEW", method="hierarchical"))
    two = core.solve(scene, core.Settings.from_quality("PREVIEW"))
    for q in ("direct", "indirect"):
        a, b = _object_means(hier, scene, names, q), _object_means(two, scene, names, q)
        lit = b > 1e-6
        np.testing.assert_allclose(a[lit], b[lit], rtol=0.02, err_msg=q)


def test_sweeps_stop_when_what_is_still_to_come_is_within_the_tolerance():
    # A closed room of albedo 0.75 lit by its ceiling, beside a 20 x 20 m emitting plane that sees
    # nothing (a sunlit roof): the sweeps' stopping rule must not count the plane's power, and must
    # count the light still to come (the last change times q / (1 - q)), not the last change.
    # Stopped on the last change over all the power, the room came out up to 4.5 % dark. The rule
    # bounds the reflected power still to come by the tolerance (1e-3) times the emitted-plus-lit
    # power; this room's indirect light is about a third of that (measured: the last sweep 7.3e-4
    # of it off, the indirect object means 2.3e-3), so they may be up to about 3e-3 off.
    scene, names = room_beside_a_lit_roof()
    s = core.Settings.from_quality("PREVIEW", method="hierarchical")
    sol = core.solve(scene, s)
    tight = core.solve(scene, core.Settings.from_quality("PREVIEW", method="hierarchical", tolerance=1e-9))
    a, b = _object_means(sol, scene, names, "indirect"), _object_means(tight, scene, names, "indirect")
    assert sol.stats.converged and sol.stats.residual < s.tolerance
    np.testing.assert_allclose(a[:6], b[:6], rtol=3e-3)


def test_sweeps_converge_in_far_fewer_steps_than_the_albedo_would_take():
    # A closed cube of albedo 0.9 lit by its top face: plain sweeps converge like 0.9^n (86 of
    # them to 1e-3), the accelerated ones (each started from the best mix of the last few) in
    # an eighth of that, and a tighter tolerance moves the answer by less than it. The total
    # is emitted / (1 - rho) to the hierarchy's kernel error (0.6 %), amplified tenfold here.
    from scenes import quads_scene, unit_cube_faces
    scene = quads_scene(unit_cube_faces(), [0.9] * 6, [0.0, 1.0, 0, 0, 0, 0], two_sided=[False] * 6)
    totals = []
    for tol in (1e-3, 1e-5):
        sol = core.solve(scene, core.Settings(element_size=0.2, method="hierarchical", tolerance=tol))
        assert sol.stats.converged and sol.stats.residual < tol
        totals.append(float(np.sum(sol.element_radiance[:, 0] * sol.element_area)))
    assert sol.stats.iterations < 30, sol.stats.summary()
    assert totals[0] == pytest.approx(totals[1], rel=1e-3)
    assert totals[1] == pytest.approx(1.0 / (1.0 - 0.9), rel=0.01)


def test_solution_answers_like_the_two_level_one():
    # The add-on's and the lightmaps' queries work on the hierarchy's leaves.
    scene, names = _room_scene(("Ceiling",))
    sol = core.solve(scene, core.Settings.from_quality("PREVIEW", method="hierarchical"))
    corners = sol.triangle_corner_values("incoming")
    assert corners.shape == (scene.T, 3, 3) and np.all(np.isfinite(corners)) and corners.min() >= 0
    tri = np.array([0, 0, 1])
    vals = sol.sample(tri, np.array([0.2, 0.3, 0.1]), np.array([0.2, 0.3, 0.5]), np.ones(3), "incoming")
    floor = _object_means(sol, scene, names, "incoming")[0]
    assert np.all(np.abs(vals @ LUMA / floor - 1) < 0.3)
    pts = np.array([[2.0, 1.5, 0.0], [1.0, 1.0, 0.0]])
    H = core.incoming_at(sol, pts, np.array([[0, 0, 1.0], [0, 0, 1.0]]))
    assert np.all(np.abs(H @ LUMA / floor - 1) < 0.3)


def test_estimate_predicts_the_links_and_nodes_of_the_solve():
    # The Cornell box: links and nodes estimated before allocating within 30 % of the solve's,
    # and the bytes within 30 % of what the counts take (the same per-item sizes); links per
    # level reported for every link.
    import core.hierarchy as hier
    from core.samples import cornell_box_scene
    scene, _ = cornell_box_scene()
    s = core.Settings.from_quality("PREVIEW", method="hierarchical")
    est = core.estimate(scene, s)
    sol = core.solve(scene, s)
    st = sol.stats
    assert not est["bound"]
    assert abs(est["links"] / st.n_links - 1) < 0.3, (est, st.n_links)
    assert abs(est["nodes"] / st.n_nodes - 1) < 0.3, (est, st.n_nodes)
    assert abs(est["elements"] / st.n_elements - 1) < 0.3, (est, st.n_elements)
    assert sum(st.links_per_level.values()) == st.n_links
    held = hier._bytes(st.n_nodes, st.n_links, 0, scene.T, s.threads)
    assert 0.7 * held < est["bytes"] < 1.3 * held + hier.CHUNK_BYTES * s.threads
    # Another side count (what would fit) scales the scene's counts; a tree over the budget is a bound.
    sv = s.validated(scene)
    assert abs(hier.estimate(scene, sv, 50)["links"] / hier.estimate(scene, sv, 100)["links"] - 0.5) < 0.01
    tiny = hier.estimate(scene, core.Settings.from_quality("PREVIEW", method="hierarchical",
                                                           memory_budget=1000).validated(scene), 38)
    assert tiny["bound"] and tiny["bytes"] > 1000


def _first_refinement(scene, s, sample=None):
    """The hierarchical solve's first refinement of ``scene``: (links, refine's stats, surface
    nodes it made)."""
    import core.hierarchy as hier
    import core.hierarchy.links as linkm
    from core.raycast import RayCaster
    from core.solve.sides import _active_sides
    s = s.validated(scene)
    lo, hi = scene.bounds
    centre, scale = 0.5 * (lo + hi), scene.diagonal
    every = np.flatnonzero(scene.valid)
    caster = RayCaster(scene.corners[every], every, centre, scale, 1)
    tris, signs, _ = _active_sides(scene, caster, caster, np.random.default_rng(1))
    offset = 2e-5 * scene.diagonal
    tree = hier.Hierarchy.build(scene, tris, signs, np.random.default_rng(2))
    h, _, _, oracle_for, B, H = hier._start(scene, s, tree, caster, offset, np.random.default_rng(2), None)
    n = len(h)
    links, st = linkm.refine(h, scene, caster, offset, oracle_for(B, H), [h.root], [h.root], sample=sample)
    return links, st, len(h) - n


def test_a_solve_after_its_estimate_is_the_solve_without_one():
    # The estimate probes the merged scene, sides and tree the solve then takes over: its probe's
    # splits are taken back, so the solve is the same to the bit as one that made them itself.
    from core.samples import cornell_box_scene
    s = core.Settings.from_quality("PREVIEW", method="hierarchical")
    alone = core.solve(cornell_box_scene()[0], s)
    scene, _ = cornell_box_scene()
    core.estimate(scene, s)
    after = core.solve(scene, s)
    assert after.stats.n_nodes == alone.stats.n_nodes and after.stats.n_links == alone.stats.n_links
    assert np.array_equal(after.element_incoming, alone.element_incoming)
    assert np.array_equal(after.links.k, alone.links.k)
    # A second solve of the same scene makes its own (the estimate's was taken once).
    again = core.solve(scene, s)
    assert np.array_equal(again.element_incoming, alone.element_incoming)


def test_an_estimate_keeps_nothing_alive_once_its_scene_is_gone():
    # What an estimate keeps for the solve (the mesh scene, ray scenes, tree) goes with the scene
    # when no solve takes it (a refused or cancelled bake): unmerged, the mesh scene is the scene.
    import gc
    import weakref
    from core.samples import cornell_box_scene
    scene, _ = cornell_box_scene()
    core.estimate(scene, core.Settings.from_quality("PREVIEW", method="hierarchical", merge_coplanar=False))
    gone = weakref.ref(scene)
    del scene
    gc.collect()
    assert gone() is None


def test_sampled_refinement_counts_what_the_full_one_makes():
    # With caps above every level's candidates no link is left out: the weighted counts are the
    # full refinement's exactly. With caps of 2,000 links per level (of up to ~16,000) they are
    # estimates: the links within 20 % of the full count (0.93-1.11 over four seeds); the
    # nodes seen are fewer (0.78-0.83), never more.
    from core.samples import cornell_box_scene
    scene, _ = cornell_box_scene()
    s = core.Settings.from_quality("PREVIEW", method="hierarchical")
    links, full, made = _first_refinement(scene, s)
    assert len(links) > 20_000 and made > 1000
    none, every, _ = _first_refinement(scene, s, sample=((1 << 40, 1 << 40), np.random.default_rng(3)))
    assert len(none) == 0 and every["links"] == len(links) and every["nodes"] == made
    assert every["peak_candidates"] >= every["candidates"] / every["levels"]
    _, few, _ = _first_refinement(scene, s, sample=((2000, 2000), np.random.default_rng(3)))
    assert few["candidates"] < 0.4 * full["candidates"]
    assert abs(few["links"] / len(links) - 1) < 0.2, (few["links"], len(links))
    assert few["nodes"] < 1.1 * made


def test_resampling_keeps_the_weight_of_every_stratum():
    # _resample: self links all kept; of the emitting and the other links at most their cap,
    # drawn from the candidates; below the cap nothing changes. Where no link is over its
    # tolerance (all drawn alike) a stratum's summed weight is kept exactly; where links are
    # (up to 1e3 x over it, drawn up to 16 x as often) every link's weight is kept on
    # average over draws (unbiased): within 2 % summed, within 10 % over each tenth of them.
    import core.hierarchy.links as linkm
    from types import SimpleNamespace
    rng = np.random.default_rng(5)
    n_nodes, n = 100, 4000
    h = SimpleNamespace(centre=rng.random((n_nodes, 3)), area=rng.random(n_nodes) + 0.1)
    emits = np.zeros(n_nodes, bool)
    emits[:5] = True
    code = rng.choice(n_nodes * n_nodes, n, replace=False)           # distinct pairs
    r, s = code // n_nodes, code % n_nodes
    wt = rng.random(n) * 3
    stratum = lambda r, s: np.where(r == s, 0, np.where(emits[r] | emits[s], 1, 2))
    for spread in (0.0, 3.0):
        B_max = (1e-6 if spread == 0 else 1.0) * 10.0 ** rng.uniform(-spread, spread, n_nodes)
        orc = linkm.Oracle(eps=1.0, min_edge=0.1, near=1.0, rays=4, emitter_rays=32, M_lum=np.zeros((n_nodes, 18)),
                           B_max=B_max, emits=emits, max_links=1 << 40, H_rcv=np.ones(n_nodes), relative=0.0)
        kept = np.zeros(n)
        draws = 1 if spread == 0 else 400
        for _ in range(draws):
            r2, s2, w2 = linkm._resample(h, orc, r, s, wt, (100, 200), rng)
            i = np.searchsorted(np.sort(code), r2 * n_nodes + s2)
            assert np.array_equal(np.sort(code)[i], r2 * n_nodes + s2)   # drawn from the candidates
            kept[np.argsort(code)[i]] += w2 / draws
            for k, cap in ((0, None), (1, 100), (2, 200)):
                a, b = stratum(r, s) == k, stratum(r2, s2) == k
                assert b.sum() == a.sum() if cap is None else a.sum() > cap >= b.sum() > 0.2 * cap
        for k in (0, 1, 2):
            a = stratum(r, s) == k
            if spread == 0:
                assert np.isclose(kept[a].sum(), wt[a].sum())
            else:
                assert abs(kept[a].sum() / wt[a].sum() - 1) < 0.02, k
        if spread > 0:
            a = np.flatnonzero(stratum(r, s) == 2)
            for part in np.array_split(a[np.argsort(B_max[s[a]])], 10):
                assert abs(kept[part].sum() / wt[part].sum() - 1) < 0.1
    same = linkm._resample(h, orc, r, s, wt, (n, n), rng)
    assert all(np.array_equal(x, y) for x, y in zip(same, (r, s, wt)))


def test_link_refinement_stops_at_the_memory_budget_and_says_so(monkeypatch):
    # An estimate short of the links (as if the relink rounds added none) passes the check before
    # allocating; the refinement then stops at the budget and says so.
    import core.hierarchy as hier
    scene, names = _room_scene(("Ceiling",))
    free = core.solve(scene, core.Settings.from_quality("PREVIEW", method="hierarchical"))
    monkeypatch.setattr(hier, "RELINK_GROWTH", 0.3)
    s = core.Settings.from_quality("PREVIEW", method="hierarchical")
    s.memory_budget = core.estimate(scene, s)["bytes"]          # passes the check before allocating
    tight = core.solve(scene, s)
    assert tight.stats.n_links < free.stats.n_links
    assert any("memory budget" in w for w in tight.stats.warnings)
    assert not any("memory budget" in w for w in free.stats.warnings)
    assert np.all(np.isfinite(tight.element_incoming)) and tight.element_incoming.min() >= 0


def test_lightmaps_from_the_hierarchy_match_the_two_level_ones():
    # The Cornell box at 8 texels/m: every object's mean texel within 6 % of the two-level bake
    # (direct light per texel is the same computation; the indirect part comes from the leaves).
    from core.lightmap import LightmapSettings, bake_lightmaps, unwrap
    scene, names = core.samples.cornell_box_scene()
    ls = LightmapSettings(texels_per_meter=8)
    layout = unwrap(scene, ls, names)
    maps = {}
    for method in ("shooting", "hierarchical"):
        sol = core.solve(scene, core.Settings.from_quality("PREVIEW", method=method))
        maps[method] = bake_lightmaps(sol, scene, ls, names, layout=layout).lightmaps
    for two, hier in zip(maps["shooting"], maps["hierarchical"]):
        covered = two.kind == 1
        a, b = hier.image[covered] @ LUMA, two.image[covered] @ LUMA
        assert np.all(np.isfinite(a)) and a.min() >= 0
        assert a.mean() == pytest.approx(b.mean(), rel=0.06), names[two.objects[0]]


def _links_and_rays(sol, B_leaf, rays_per_leaf, rng):
    """(H over the links, H ray-traced) (Lv,) luminance at every leaf, both from the same
    piecewise-constant leaf radiance B_leaf (Lv, 3): what the links deliver against what the
    scene's geometry delivers (cosine-distributed rays from random points of each leaf)."""
    from core.hierarchy import _node_materials
    from core.hierarchy.solution import locate_leaf
    from core.hierarchy.solver import PushPull
    from core.sampling import _cosine_dirs
    h = sol.hierarchy
    lv = h.leaves()
    pp = PushPull(h, sol.links, *_node_materials(sol._mscene, h))
    H_links = pp.push(*pp.gather(pp.pull(B_leaf)))[lv] @ LUMA
    n, M = len(lv), rays_per_leaf
    r1, r2 = rng.random((2, n * M))
    s1 = np.sqrt(r1)
    bary = np.stack([1 - s1, s1 * (1 - r2), s1 * r2], axis=1)
    x = np.einsum("nk,nkd->nd", bary, np.repeat(h.vertices[lv], M, axis=0))
    nx = np.repeat(h.normal[lv], M, axis=0)
    hit, _, u, v, back = sol._caster_all.intersect(x + sol._offset * nx, _cosine_dirs(nx, rng), barycentrics=True)
    node = np.full(len(hit), -1)
    ok = hit >= 0
    node[ok] = sol._root_of[2 * hit[ok] + back[ok]]
    good = np.flatnonzero(node >= 0)
    leaf, _ = locate_leaf(h, node[good], u[good], v[good])
    val = np.zeros(len(hit))
    val[good] = B_leaf[sol._leaf_pos[leaf]] @ LUMA
    return H_links, val.reshape(n, M).mean(axis=1)


def test_links_carry_what_rays_see_among_furniture():
    # The computer room (desks, monitors, lights 1 cm under the ceiling): the light the links
    # carry from the solved radiance, against rays from the same radiance, per group of objects.
    # Coarse cluster links once gave monitors 0.6 of it and the room 0.86-0.94 (the visibility
    # of a cluster taken at samples on its back, power-weighted source samples).
    scene, names = scene_from_objects(core.samples.computer_room())
    sol = core.solve(scene, core.Settings.from_quality("PREVIEW", method="hierarchical"))
    B = sol.element_radiance - sol.element_emission
    H_links, H_rays = _links_and_rays(sol, B, 64, np.random.default_rng(5))
    oid = scene.object_id[sol.element_triangle]
    A = sol.element_area
    groups = {"room": ("Floor", "Ceiling", "BackWall", "LeftWall", "RightWall", "FrontWall"),
              "furniture": tuple(n for n in names if n.startswith(("Desk", "Monitor")))}
    ratio = {}
    for g, members in groups.items():
        m = np.isin(oid, [names.index(n) for n in members])
        ratio[g] = float(np.sum(A[m] * H_links[m]) / np.sum(A[m] * H_rays[m]))
    assert abs(ratio["room"] - 1) < 0.05 and abs(ratio["furniture"] - 1) < 0.12, ratio   # measured 0.995, 0.94


def test_spread_of_binned_light_matches_the_clamped_cosine_sum():
    # Light from many directions in one orientation bin (a floor under a plant, a wall beside a
    # monitor) reaches a tilted surface through the directions above its horizon: the vector sum
    # alone cancels them (13-17 % low over random normals); each bin as a cone of the spread its
    # vector and scalar sums give is within 2 % on average and 4 % RMS.
    from core.hierarchy.tree import N_BINS, bin_of, evaluate_spread
    rng = np.random.default_rng(5)
    w = rng.normal(size=(60_000, 3))
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    n = rng.normal(size=(400, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    for sel in (w[:, 2] >= 0.5, w[:, 2] >= 0.0, w @ np.array([0.6, 0.0, 0.8]) >= 0.0, np.ones(len(w), bool)):
        ws = w[sel]
        q = np.full(len(ws), 1.0 / len(ws))
        V = np.zeros((N_BINS, 3))
        S = np.zeros(N_BINS)
        np.add.at(V, bin_of(ws), q[:, None] * ws)
        np.add.at(S, bin_of(ws), q)
        exact = np.maximum(n @ ws.T, 0.0) @ q
        m = np.repeat(V.reshape(1, -1, 1), len(n), axis=0)
        got = evaluate_spread(m, np.repeat(S.reshape(1, -1, 1), len(n), axis=0), n)[:, 0]
        old = evaluate(m[:, :, 0], n)
        assert abs(got.mean() / exact.mean() - 1) < 0.02
        assert np.sqrt(np.mean((got - exact) ** 2)) < 0.04 * exact.mean()
        assert old.mean() < 0.9 * exact.mean()              # what the vector sum alone gives
    # A collimated bin is the vector form exactly.
    one = basis(np.array([[0.3, -0.2, 0.932]]) / np.linalg.norm([0.3, -0.2, 0.932]))
    s = np.zeros((1, N_BINS, 1))
    s[0, bin_of(one.reshape(N_BINS, 3)[[4]])[0], 0] = 1.0
    assert evaluate_spread(one[:, :, None], s, n[:1])[0, 0] == pytest.approx(evaluate(one, n[:1])[0], abs=1e-12)


def test_vector_factor_gives_lambert_form_factors_and_solid_angles():
    # A cluster linked to a large surface source bins the triangle's vector form factor and solid
    # angle (the cone the light arrives in): n . Phi is Lambert's form factor for every normal
    # with the triangle above its horizon, and omega the triangle's solid angle: a cube's face seen
    # from its centre (two triangles) is 4 pi / 6.
    from core.formfactors import lambert_triangle, vector_factor
    rng = np.random.default_rng(2)
    tri = np.array([[0.0, 0.0, 1.0], [1.5, 0.0, 1.2], [0.0, 2.0, 0.8]])
    p = rng.uniform(-0.5, 0.5, (200, 3)) * [1, 1, 0.4]
    rel = tri[None] - p[:, None, :]
    phi, omega = vector_factor(rel)
    n = rng.normal(size=(200, 3))
    n[:, 2] = np.abs(n[:, 2]) + 2.0
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    above = (np.einsum("nkd,nd->nk", rel, n) > 0).all(axis=1)
    np.testing.assert_allclose(np.einsum("nd,nd->n", phi, n)[above], lambert_triangle(rel, n)[above], rtol=1e-10)
    assert np.all(np.linalg.norm(phi, axis=1) <= omega / np.pi + 1e-12)
    face = np.array([[[-1, -1, 1], [1, -1, 1], [1, 1, 1]], [[-1, -1, 1], [1, 1, 1], [-1, 1, 1]]], float)
    assert vector_factor(face)[1].sum() == pytest.approx(4 * np.pi / 6, rel=1e-12)
    far = tri[None] * 1e-3 + [0.0, 0.0, 10.0]
    ph, om = vector_factor(far)
    assert np.linalg.norm(ph) == pytest.approx(om[0] / np.pi, rel=1e-6)      # a small source: collimated
