"""Solvers against the furnace and each other; bad input; progress, cancel and memory refusal."""

import numpy as np
import pytest

import core
from core import samples
from scenes import object_mean, quads_scene, room_beside_a_lit_roof, unit_cube_faces


def cube(rho, emit_top=1.0):
    faces = unit_cube_faces()
    return quads_scene(faces, [rho] * 6, [0.0, emit_top, 0, 0, 0, 0], two_sided=[False] * 6)


@pytest.mark.parametrize("rho", [0.5, 0.9, 0.99])
@pytest.mark.parametrize("method", ["shooting", "direct", "gauss_seidel"])
def test_furnace(rho, method):
    # Closed cube, one reflectance everywhere, top face E = 1:
    # sum A_i L_i = sum A_i E_i / (1 - rho), whatever the geometry (FACTS.md).
    scene = cube(rho)
    settings = core.Settings(element_size=0.2, adaptive=False, method=method, tolerance=1e-4,
                             overshoot=1.5 if rho > 0.95 and method == "shooting" else 1.0)
    sol = core.solve(scene, settings)
    total = float(np.sum(sol.element_radiance[:, 0] * sol.element_area))
    assert np.all(np.isfinite(sol.element_radiance))
    assert sol.stats.converged, sol.stats.summary()
    assert total == pytest.approx(1.0 / (1.0 - rho), rel=5e-3)


def test_cube_faces_converge_under_refinement():
    # FACTS.md's per-face values (B_top 1.090909, B_bottom 0.181746 for rho = 0.5) are the
    # six-patch constant-radiosity answer. The continuous answer differs: light bounces between
    # the emitter and the bright strips of the side walls next to it, so the top ends near 1.103
    # and the bottom near 0.172. What must hold: the solution converges as elements shrink, the
    # sides agree with each other by symmetry, and the total is emitted / (1 - rho) = 2.
    scene = cube(0.5)
    means = []
    for es in (0.1, 0.05):
        sol = core.solve(scene, core.Settings(element_size=es, adaptive=False, method="direct"))
        means.append(np.array([object_mean(sol, scene, i)[0] for i in range(6)]))
    assert np.allclose(means[0], means[1], rtol=3e-3)
    m = means[1]
    assert np.allclose(m[2:], m[2:].mean(), rtol=3e-3)
    assert m.sum() == pytest.approx(2.0, rel=2e-3)
    assert m[1] > 12 / 11 and m[0] < 2 / 11       # more light near the emitter than six patches give


def test_methods_agree_on_the_cornell_box():
    scene, _ = samples.cornell_box_scene()
    base = dict(element_size=0.35, adaptive=False, tolerance=1e-7, seed=1)
    results = {m: core.solve(scene, core.Settings(method=m, **base)) for m in
               ("shooting", "gauss_seidel", "jacobi", "direct")}
    ref = results["direct"].element_radiance
    for m, sol in results.items():
        err = np.abs(sol.element_radiance - ref).max() / np.abs(ref).max()
        assert err < 1e-3, (m, err)


def test_shooting_history_decreases_and_stats_are_filled():
    scene, _ = samples.cornell_box_scene()
    sol = core.solve(scene, core.Settings.from_quality("PREVIEW"))
    h = sol.stats.unshot_history
    assert h[0] == pytest.approx(1.0, rel=1e-6) and h[-1] < h[0]
    assert sol.stats.rays_cast > 0 and sol.stats.n_elements == sol.E
    assert set(sol.stats.seconds) >= {"meshing", "solve"}
    assert sol.stats.converged


def test_progress_and_cancel():
    scene, _ = samples.cornell_box_scene()
    seen = []
    core.solve(scene, core.Settings.from_quality("PREVIEW"), progress=lambda f, m: seen.append(f))
    assert seen[0] == 0.0 and seen[-1] == 1.0
    calls = []

    def cancel():
        calls.append(1)
        return len(calls) > 3

    with pytest.raises(core.Cancelled):
        core.solve(scene, core.Settings.from_quality("PREVIEW"), cancel=cancel)


def test_memory_budget_refuses_before_allocating():
    scene, _ = samples.cornell_box_scene()
    settings = core.Settings(element_size=0.005, memory_budget=1 << 30)
    est = core.estimate(scene, settings)
    assert est["bytes"] > 1 << 30
    with pytest.raises(core.InputError, match="element size"):
        core.solve(scene, settings)


def test_back_faces_only_where_light_reaches():
    # In the Cornell box no wall's back is lit; only the light quad's top (it faces the ceiling)
    # gets a back side, and the boxes' insides stay without elements.
    scene, names = samples.cornell_box_scene()
    sol = core.solve(scene, core.Settings.from_quality("PREVIEW"))
    back_objects = set(scene.object_id[sol.element_triangle[sol.element_side < 0]])
    assert back_objects == {names.index("Light")}
    assert sol.stats.n_back_sides_skipped == int(scene.two_sided.sum()) - 2


def test_no_light_is_an_input_error():
    scene = quads_scene(unit_cube_faces(), [0.5] * 6, [0.0] * 6)
    with pytest.raises(core.InputError, match="no light"):
        core.solve(scene)


GOOD = dict(positions=np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.0]]), triangles=np.array([[0, 1, 2]]),
            reflectance=np.array([[0.5, 0.5, 0.5]]), emission=np.array([[1.0, 1.0, 1.0]]))


@pytest.mark.parametrize("field,value,match", [
    ("positions", np.array([[0, 0, np.nan], [1, 0, 0], [0, 1, 0]]), "finite"),
    ("positions", np.array([[0, 0, np.inf], [1, 0, 0], [0, 1, 0]]), "finite"),
    ("positions", np.zeros((3, 2)), "shape"),
    ("triangles", np.array([[0, 1, 3]]), "indices"),
    ("triangles", np.array([[0, -1, 2]]), "indices"),
    ("triangles", np.array([0, 1, 2]), "shape"),
    ("reflectance", np.array([[1.5, 0.5, 0.5]]), r"\[0, 1\]"),
    ("reflectance", np.array([[-0.1, 0.5, 0.5]]), r"\[0, 1\]"),
    ("reflectance", np.zeros((2, 3)), "shape"),
    ("emission", np.array([[-1.0, 0, 0]]), ">= 0"),
    ("emission", np.array([[np.nan, 0, 0]]), ">= 0"),
    ("triangles", np.zeros((0, 3), int), "empty"),
])
def test_bad_input_raises_input_error(field, value, match):
    kw = dict(GOOD)
    kw[field] = value
    if field == "triangles" and value.ndim == 2 and len(value) == 0:
        kw["reflectance"] = np.zeros((0, 3))
        kw["emission"] = np.zeros((0, 3))
    with pytest.raises(core.InputError, match=match):
        core.Scene(**kw)


def test_all_degenerate_is_empty_and_some_degenerate_is_counted():
    with pytest.raises(core.InputError, match="degenerate"):
        core.Scene(np.zeros((3, 3)), [[0, 1, 2]], [[0.5] * 3], [[1.0] * 3])
    pos = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 0, 0.0]])
    scene = core.Scene(pos, [[0, 1, 2], [0, 1, 3]], [[0.5] * 3] * 2, [[1.0] * 3] * 2)
    assert scene.n_degenerate == 1 and scene.valid.tolist() == [True, False]


def test_input_error_is_a_value_error_and_settings_are_checked():
    assert issubclass(core.InputError, ValueError)
    scene, _ = samples.cornell_box_scene()
    with pytest.raises(core.InputError, match="method"):
        core.solve(scene, core.Settings(method="magic"))
    with pytest.raises(core.InputError, match="element_size"):
        core.solve(scene, core.Settings(element_size=-1.0))


def test_auto_method_picks_by_the_two_level_mesh_size():
    # method='auto': two-level shooting where its element x patch pairs are few, the hierarchy
    # where they would exceed AUTO_PAIRS (or the budget); Stats.method says which ran.
    from core.solve import AUTO_PAIRS
    scene, _ = core.samples.cornell_box_scene()
    small = core.Settings.from_quality("PREVIEW", method="auto")
    assert small.validated(scene).method == "shooting"
    two = core.estimate(scene, core.Settings.from_quality("PREVIEW"))
    assert two["elements"] * two["patches"] < AUTO_PAIRS
    fine = core.Settings.from_quality("PREVIEW", method="auto", element_size=0.01)
    two_fine = core.estimate(scene, core.Settings.from_quality("PREVIEW", element_size=0.01))
    assert two_fine["elements"] * two_fine["patches"] > AUTO_PAIRS
    assert fine.validated(scene).method == "hierarchical"
    assert core.estimate(scene, fine) == core.estimate(scene, core.Settings.from_quality(
        "PREVIEW", method="hierarchical", element_size=0.01))
    sol = core.solve(scene, small)
    assert sol.stats.method == "shooting" and sol.stats.summary().startswith("shooting: ")


@pytest.mark.parametrize("method", ["shooting", "jacobi"])
def test_two_level_stops_on_the_power_of_the_patches_that_exchange_light(method):
    # Beside a sunlit roof that sees nothing (17 x the room's power), the tolerance is a share of
    # the power of the patches that receive light from others: the room comes out as a tightly
    # converged solve has it. As a share of all the power, both stopped the room 4.4-4.6 % dark.
    scene, names = room_beside_a_lit_roof()
    s = core.Settings.from_quality("PREVIEW", method=method)
    sol = core.solve(scene, s)
    tight = core.solve(scene, core.Settings.from_quality("PREVIEW", method=method, tolerance=1e-8))
    assert sol.stats.converged and sol.stats.residual <= s.tolerance
    for obj in range(6):
        np.testing.assert_allclose(object_mean(sol, scene, obj, "indirect"), object_mean(tight, scene, obj, "indirect"),
                                   rtol=2e-3, err_msg=names[obj])
